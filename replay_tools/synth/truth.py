"""Ground truth of a synthetic take, and its files beside the C3D.

The truth is what the solver's accuracy tests compare against: which marker rides on
which segment, the tree (a forest for several subjects), joint centres per frame, bone
lengths, segment poses and the rest pose. Frames follow :mod:`solver.skeleton`: segment
axes parallel to the world in the rest pose, origin at the proximal joint (the root's at
the hip-joint midpoint, or the first rod's base), so local rotations are the identity at
rest and a joint's offset in its child frame is zero.

On disk, ``FILE.c3d`` gets ``FILE.truth.npz`` (every array, float64) and
``FILE.truth.json`` (names, tree, marker -> segment, bone lengths, generator settings)
beside it: arrays stay exact and compact, and a person can read the tree.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from replay_tools.errors import ReaderError
from replay_tools.take import Take

if TYPE_CHECKING:
    from solver.skeleton import Skeleton

Array = NDArray[np.float64]
TRUTH_FORMAT = "bonestream.synth.truth"
TRUTH_VERSION = 1

# Arrays stored in the .npz, with the number of leading time axes they carry.
_ARRAYS = (
    "joint_centres",
    "segment_positions",
    "segment_rotations",
    "local_rotations",
    "joint_angles",
    "rest_segment_positions",
    "rest_joint_centres",
    "rest_markers",
    "marker_offsets",
    "marker_wobble",
    "marker_blend_weight",
    "joint_offsets",
    "hinge_axes",
    "end_sites",
)


@dataclass(frozen=True)
class TruthBone:
    """A constant distance between two joints of one segment (metres)."""

    segment: str
    start: str
    end: str
    length: float


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth of a synthetic take: ``T`` frames, ``S`` segments, ``J`` joints, ``M`` markers.

    Names and tree
        segments : S names, parents first.  parents : S parent names (None for roots).
        joints : J names (``hip_l``, ``knee_l``, ...; ``A:`` / ``B:`` prefixes for two
        subjects).  joint_pairs : J ``(parent segment, child segment)``, the tree edges.
        joint_kinds : J of ``ball``/``hinge``/``two_axis``/``universal``.
        joint_seqs : J intrinsic Euler sequences of ``joint_angles``.
        marker_labels : M labels, the take's column order.  marker_segments : M declared
        segments.  marker_blend_segment : M neighbour segments of joint-line markers
        ("" when none).
    Per frame (world, metres; quaternions xyzw)
        joint_centres (T, J, 3); segment_positions (T, S, 3) segment origins;
        segment_rotations (T, S, 4) world_from_segment; local_rotations (T, S, 4)
        parent_from_segment (roots: world_from_segment); joint_angles (T, J, 3) radians
        (trailing unused axes zero).
    Rest pose (all local rotations identity)
        rest_segment_positions (S, 3); rest_joint_centres (J, 3); rest_markers (M, 3).
    Constants
        marker_offsets (M, 3) in the declared segment's frame (the marker's mean place on
        it); marker_wobble (M,) RMS length of the soft-tissue displacement over the take,
        metres (exact; noise and joint-line blending come on top); marker_blend_weight
        (M,) share carried by ``marker_blend_segment``; joint_offsets (J, 3) joint in the
        parent frame; hinge_axes (J, 3) unit main axis in the parent frame (NaN unless
        hinge); end_sites (S, 3) distal end in the segment frame (NaN if none); bones:
        proximal-to-distal joint pairs per segment (for a root, pairs of its child joints).
    settings : how the take was generated (case, seed, noise, ...), JSON-able.
    """

    segments: tuple[str, ...]
    parents: tuple[str | None, ...]
    joints: tuple[str, ...]
    joint_pairs: tuple[tuple[str, str], ...]
    joint_kinds: tuple[str, ...]
    joint_seqs: tuple[str, ...]
    marker_labels: tuple[str, ...]
    marker_segments: tuple[str, ...]
    marker_blend_segment: tuple[str, ...]
    joint_centres: Array
    segment_positions: Array
    segment_rotations: Array
    local_rotations: Array
    joint_angles: Array
    rest_segment_positions: Array
    rest_joint_centres: Array
    rest_markers: Array
    marker_offsets: Array
    marker_wobble: Array
    marker_blend_weight: Array
    joint_offsets: Array
    hinge_axes: Array
    end_sites: Array
    bones: tuple[TruthBone, ...] = ()
    rate: float = 120.0
    settings: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T, S, J, M = self.n_frames, len(self.segments), len(self.joints), len(self.marker_labels)
        shapes = {
            "parents": (len(self.parents), S),
            "joint_pairs": (len(self.joint_pairs), J),
            "marker_segments": (len(self.marker_segments), M),
            "joint_centres": (self.joint_centres.shape, (T, J, 3)),
            "segment_positions": (self.segment_positions.shape, (T, S, 3)),
            "segment_rotations": (self.segment_rotations.shape, (T, S, 4)),
            "local_rotations": (self.local_rotations.shape, (T, S, 4)),
            "joint_angles": (self.joint_angles.shape, (T, J, 3)),
            "rest_markers": (self.rest_markers.shape, (M, 3)),
            "marker_offsets": (self.marker_offsets.shape, (M, 3)),
            "joint_offsets": (self.joint_offsets.shape, (J, 3)),
            "end_sites": (self.end_sites.shape, (S, 3)),
        }
        for what, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"truth {what}: shape {got}, expected {want}")

    # ------------------------------------------------------------------ accessors
    @property
    def n_frames(self) -> int:
        return int(self.segment_positions.shape[0])

    @cached_property
    def marker_segment(self) -> Mapping[str, str]:
        """Marker label -> declared segment."""
        return dict(zip(self.marker_labels, self.marker_segments, strict=True))

    @cached_property
    def segment_index(self) -> Mapping[str, int]:
        return {n: i for i, n in enumerate(self.segments)}

    @cached_property
    def parent_index(self) -> NDArray[np.intp]:
        """(S,) parent index, -1 for roots."""
        si = self.segment_index
        return np.array([-1 if p is None else si[p] for p in self.parents], dtype=np.intp)

    @property
    def roots(self) -> tuple[str, ...]:
        return tuple(s for s, p in zip(self.segments, self.parents, strict=True) if p is None)

    @property
    def edges(self) -> frozenset[frozenset[str]]:
        """Tree edges as unordered segment pairs (what a topology test compares)."""
        return frozenset(frozenset(p) for p in self.joint_pairs)

    def markers_on(self, segment: str) -> tuple[str, ...]:
        """Labels of the markers declared on ``segment``."""
        return tuple(
            m for m, s in zip(self.marker_labels, self.marker_segments, strict=True) if s == segment
        )

    def descendants(self, segment: str) -> tuple[str, ...]:
        """``segment`` and everything below it (a whole limb, for occlusion windows)."""
        if segment not in self.segment_index:
            raise KeyError(f"no segment {segment!r}; segments are {list(self.segments)}")
        out = [segment]
        for s, p in zip(self.segments, self.parents, strict=True):
            if p in out:
                out.append(s)
        return tuple(out)

    def joint_ranges(self) -> Array:
        """(J, 3) range swept by each joint angle over the take, radians (0 where unused)."""
        return np.ptp(self.joint_angles, axis=0)

    def rigid_markers(self) -> Array:
        """(T, M, 3) where each marker would be if rigidly fixed on its declared segment."""
        seg = np.array([self.segment_index[s] for s in self.marker_segments], dtype=np.intp)
        q = self.segment_rotations[:, seg].reshape(-1, 4)
        off = np.broadcast_to(self.marker_offsets, (self.n_frames, len(seg), 3)).reshape(-1, 3)
        carried = Rotation.from_quat(q).apply(off).reshape(self.n_frames, len(seg), 3)
        return self.segment_positions[:, seg] + carried

    def to_skeleton(self, skeleton_id: str = "truth") -> Skeleton:
        """The true skeleton as a :class:`solver.skeleton.Skeleton` (rest = our rest pose).

        The root origins are the generator's (hip-joint midpoint, rod base), not a marker
        centroid as a fitted skeleton's: compare joints and bones, not root origins.
        """
        from solver.skeleton import Body, Bone, Joint, MarkerModel, Skeleton

        bodies = tuple(
            Body(
                name=s,
                parent=p,
                markers=self.markers_on(s),
                rest_position=_v3(self.rest_segment_positions[i]),
            )
            for i, (s, p) in enumerate(zip(self.segments, self.parents, strict=True))
        )
        joints = tuple(
            Joint(
                name=n,
                parent=pc[0],
                child=pc[1],
                offset_in_parent=_v3(self.joint_offsets[j]),
                offset_in_child=(0.0, 0.0, 0.0),
                hinge_axis=None
                if not np.isfinite(self.hinge_axes[j]).all()
                else _v3(self.hinge_axes[j]),
            )
            for j, (n, pc) in enumerate(zip(self.joints, self.joint_pairs, strict=True))
        )
        noise = float(self.settings.get("noise", 0.001))
        markers = tuple(
            (
                label,
                MarkerModel(
                    body=seg,
                    offset=_v3(self.marker_offsets[m]),
                    sd=max(float(self.marker_wobble[m]), noise, 1e-4),
                ),
            )
            for m, (label, seg) in enumerate(
                zip(self.marker_labels, self.marker_segments, strict=True)
            )
        )
        bones = tuple(Bone(b.segment, b.start, b.end, b.length) for b in self.bones)
        return Skeleton(bodies=bodies, joints=joints, markers=markers, bones=bones, id=skeleton_id)

    # ------------------------------------------------------------------ files
    def to_json_dict(self) -> dict[str, Any]:
        return {
            "format": TRUTH_FORMAT,
            "version": TRUTH_VERSION,
            "units": "m",
            "axes": "right-handed, z-up",
            "quaternion_order": "xyzw",
            "rate": self.rate,
            "n_frames": self.n_frames,
            "segments": [
                {"name": s, "parent": p} for s, p in zip(self.segments, self.parents, strict=True)
            ],
            "joints": [
                {"name": n, "parent": pc[0], "child": pc[1], "kind": k, "seq": q}
                for n, pc, k, q in zip(
                    self.joints, self.joint_pairs, self.joint_kinds, self.joint_seqs, strict=True
                )
            ],
            "markers": [
                {"label": label, "segment": s, "blend_with": b or None}
                for label, s, b in zip(
                    self.marker_labels,
                    self.marker_segments,
                    self.marker_blend_segment,
                    strict=True,
                )
            ],
            "bones": [
                {"segment": b.segment, "from": b.start, "to": b.end, "length": b.length}
                for b in self.bones
            ],
            "settings": dict(self.settings),
        }

    def save(self, c3d_path: str | os.PathLike[str]) -> tuple[Path, Path]:
        """Write ``FILE.truth.npz`` and ``FILE.truth.json`` beside ``c3d_path``."""
        npz, js = truth_paths(c3d_path)
        with open(npz, "wb") as fh:
            arrays: dict[str, Any] = {k: np.asarray(getattr(self, k)) for k in _ARRAYS}
            np.savez(fh, **arrays)
        js.write_text(json.dumps(self.to_json_dict(), indent=1, allow_nan=False) + "\n")
        return npz, js


def _v3(a: Array) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def truth_paths(c3d_path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``(FILE.truth.npz, FILE.truth.json)`` for ``FILE.c3d`` (any extension is replaced)."""
    p = Path(c3d_path)
    return p.with_suffix(".truth.npz"), p.with_suffix(".truth.json")


def load_truth(c3d_path: str | os.PathLike[str]) -> Truth:
    """Read the truth files written beside ``c3d_path``.

    Raises :class:`ReaderError` naming the file when either is missing or malformed.
    """
    npz, js = truth_paths(c3d_path)
    for f in (npz, js):
        if not f.exists():
            raise ReaderError(f"{f}: no such truth file (written by `bonestream synth`)")
    try:
        doc = json.loads(js.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReaderError(f"{js}: not a readable truth document: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != TRUTH_FORMAT:
        raise ReaderError(f"{js}: not a bonestream synthetic truth document")
    if doc.get("version") != TRUTH_VERSION:
        raise ReaderError(
            f"{js}: truth version {doc.get('version')!r}, this bonestream reads {TRUTH_VERSION}"
        )
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in _ARRAYS}
        return Truth(
            segments=tuple(s["name"] for s in doc["segments"]),
            parents=tuple(s["parent"] for s in doc["segments"]),
            joints=tuple(j["name"] for j in doc["joints"]),
            joint_pairs=tuple((j["parent"], j["child"]) for j in doc["joints"]),
            joint_kinds=tuple(j["kind"] for j in doc["joints"]),
            joint_seqs=tuple(j["seq"] for j in doc["joints"]),
            marker_labels=tuple(m["label"] for m in doc["markers"]),
            marker_segments=tuple(m["segment"] for m in doc["markers"]),
            marker_blend_segment=tuple(m["blend_with"] or "" for m in doc["markers"]),
            bones=tuple(
                TruthBone(b["segment"], b["from"], b["to"], float(b["length"]))
                for b in doc["bones"]
            ),
            rate=float(doc["rate"]),
            settings=doc.get("settings", {}),
            **arrays,
        )
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise ReaderError(f"{npz}: malformed truth files: {exc!r}") from exc


@dataclass(frozen=True, eq=False)
class SynthTake:
    """A synthetic take and its ground truth.

    ``take`` is exactly what a reader would return (markers ``(T, M, 3)`` metres with NaN
    gaps, lab-style labels, ``frames``/``times``); ``truth`` says what produced it. The
    solver must only ever see ``take``.
    """

    take: Take
    truth: Truth

    def save(self, c3d_path: str | os.PathLike[str]) -> tuple[Path, Path, Path]:
        """Write the C3D (via :func:`replay_tools.c3d.write_c3d`) and the truth beside it."""
        from replay_tools.c3d import write_c3d

        p = Path(c3d_path)
        write_c3d(
            p,
            self.take.markers,
            list(self.take.labels),
            self.take.rate,
            first_frame=int(self.take.frames[0]) if self.take.n_frames else 0,
        )
        npz, js = self.truth.save(p)
        return p, npz, js


def read_synth(c3d_path: str | os.PathLike[str]) -> SynthTake:
    """Read a C3D written by :meth:`SynthTake.save` together with its truth."""
    from replay_tools.c3d import read_c3d

    return SynthTake(take=read_c3d(Path(c3d_path)), truth=load_truth(c3d_path))
