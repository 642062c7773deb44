"""The named synthetic cases and the pipeline that builds any take with its truth.

``make_case("human", seed=0)`` is what tests and benchmarks call; :func:`generate` is the
general entry (any bodies, any settings). The pipeline, per subject: range-of-motion
angles -> forward kinematics -> stand on the floor -> markers on skin (wobble, blend,
noise); then occlusion over all markers together (an occluder does not care whose markers
it hides), and the truth is assembled from the same kinematics.

Each random part has its own stream (``SeedSequence(seed, spawn_key=(subject, part))``),
so changing the noise or the occlusion of a case leaves its motion and geometry as they
were, and ``sparse`` moves exactly like ``human`` for the same seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay_tools.synth.bodies import Body, chain_body, human_body
from replay_tools.synth.motion import (
    Kinematics,
    floor_lift,
    forward_kinematics,
    range_of_motion,
)
from replay_tools.synth.skin import (
    OcclusionSettings,
    SkinSettings,
    carry,
    marker_tables,
    occlusion_mask,
    rest_origins,
    skin_markers,
)
from replay_tools.synth.truth import SynthTake, Truth, TruthBone
from replay_tools.take import Take

Array = NDArray[np.float64]

_BODY, _MOTION, _SKIN = 0, 1, 2
_OCCLUSION_STREAM = 99


class SynthError(ValueError):
    """A synthetic case was asked for with an unknown name or impossible settings."""


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))


@dataclass(frozen=True)
class Subject:
    """One body in the volume: where it roams and whether it moves at all."""

    body: Body
    centre: tuple[float, float] = (0.0, 0.0)
    roam: float = 1.2
    still: bool = False
    keep: frozenset[str] | None = None
    """Labels of the markers to output (None: all). The body moves and its skin is drawn
    as with every marker, so a sparse take is the full take with columns removed."""


@dataclass(frozen=True)
class LimbWindow:
    """Hide ``segment`` and everything below it from ``t0`` to ``t1`` seconds."""

    segment: str
    t0: float
    t1: float


@dataclass(frozen=True)
class Settings:
    """Everything :func:`generate` needs besides the subjects. Units: metres, seconds, Hz."""

    duration: float = 60.0
    rate: float = 120.0
    skin: SkinSettings = field(default_factory=SkinSettings)
    occlusion: OcclusionSettings = field(default_factory=OcclusionSettings)
    limb_windows: tuple[LimbWindow, ...] = ()


def _bones(body: Body) -> list[TruthBone]:
    """Proximal-to-distal joint distances per segment; for a root, between its child joints."""
    index = {s.name: i for i, s in enumerate(body.segments)}
    origins = rest_origins(body)
    children: dict[str, list[int]] = {s.name: [] for s in body.segments}
    for i, s in enumerate(body.segments):
        if s.parent is not None:
            children[s.parent].append(i)
    out = []
    for s in body.segments:
        kids = children[s.name]
        if s.joint is not None:
            pairs = [(index[s.name], k) for k in kids]
        else:
            pairs = [(a, b) for n, a in enumerate(kids) for b in kids[n + 1 :]]
        for a, b in pairs:
            ja, jb = body.segments[a].joint, body.segments[b].joint
            assert ja is not None and jb is not None
            out.append(
                TruthBone(
                    segment=s.name,
                    start=ja.name,
                    end=jb.name,
                    length=float(np.linalg.norm(origins[a] - origins[b])),
                )
            )
    return out


def generate(
    subjects: Sequence[Subject],
    settings: Settings,
    seed: int = 0,
    name: str = "custom",
    extra_settings: Mapping[str, Any] | None = None,
) -> SynthTake:
    """Build a take and its ground truth from ``subjects`` and ``settings``.

    Segment, joint and marker names must be unique across subjects (use
    :meth:`Body.prefixed`). Deterministic in ``seed``.
    """
    rate = float(settings.rate)
    if not (math.isfinite(rate) and rate > 0):
        raise SynthError(f"rate must be a positive number of Hz, got {settings.rate}")
    if not (math.isfinite(settings.duration) and settings.duration > 0):
        raise SynthError(f"duration must be positive seconds, got {settings.duration}")
    if settings.skin.noise < 0:
        raise SynthError(f"noise must be >= 0 metres, got {settings.skin.noise}")
    T = max(2, round(settings.duration * rate))

    parts: dict[str, list[Any]] = {k: [] for k in ("seg", "joint", "mk")}
    markers, groups, n_m = [], [], 0
    for k, subj in enumerate(subjects):
        body = subj.body
        motion = range_of_motion(
            body, T, rate, _rng(seed, k, _MOTION), subj.centre, subj.roam, subj.still
        )
        kin = forward_kinematics(body, motion)
        labels, seg, off = marker_tables(body)
        if body.kind == "human":
            kin = kin.shifted(floor_lift(_lowest_point(body, kin), rate, clearance=0.0))
        skinned = skin_markers(body, kin, rate, settings.skin, _rng(seed, k, _SKIN))
        sel = np.array(
            [i for i, lab in enumerate(labels) if subj.keep is None or lab in subj.keep],
            dtype=np.intp,
        )
        labels, seg, off = tuple(labels[i] for i in sel), seg[sel], off[sel]
        markers.append(skinned.markers[:, sel])
        S = len(body.segments)
        for i in range(S):
            groups.append([n_m + int(v) for v in np.flatnonzero(seg == i)])
        n_m += len(labels)

        shift = np.array([subj.centre[0], subj.centre[1], 0.0])
        origins = rest_origins(body) + shift
        joint_seg = [i for i, s in enumerate(body.segments) if s.joint is not None]
        segs = body.segments
        parts["seg"].append(
            {
                "names": [s.name for s in segs],
                "parents": [s.parent for s in segs],
                "pos": kin.positions,
                "rot": kin.rotations,
                "loc": kin.local_rotations,
                "rest": origins,
                "ends": np.array(
                    [s.end if s.end is not None else (np.nan,) * 3 for s in segs], dtype=np.float64
                ),
            }
        )
        jspecs = [segs[i].joint for i in joint_seg]
        parts["joint"].append(
            {
                "names": [j.name for j in jspecs if j is not None],
                "pairs": [(segs[i].parent, segs[i].name) for i in joint_seg],
                "kinds": [j.kind for j in jspecs if j is not None],
                "seqs": [j.seq for j in jspecs if j is not None],
                "centres": kin.joint_centres,
                "angles": motion.joint_angles,
                "rest": origins[joint_seg],
                "offsets": np.array([segs[i].origin for i in joint_seg]).reshape(-1, 3),
                "axes": np.array(
                    [_hinge_axis(j.kind, j.seq) for j in jspecs if j is not None]
                ).reshape(-1, 3),
                "bones": _bones(body),
            }
        )
        parts["mk"].append(
            {
                "labels": list(labels),
                "segs": [segs[i].name for i in seg],
                "blend": [skinned.blend_segment[i] for i in sel],
                "rest": origins[seg] + off,
                "off": off,
                "amp": skinned.amplitude[sel],
                "bw": skinned.blend_weight[sel],
            }
        )

    all_markers = np.concatenate(markers, axis=1) if markers else np.zeros((T, 0, 3))
    seg_names = [n for p in parts["seg"] for n in p["names"]]
    windows = list(settings.occlusion.windows)
    for w in settings.limb_windows:
        if w.segment not in seg_names:
            raise SynthError(f"limb window on unknown segment {w.segment!r}; segments: {seg_names}")
        below = _descendants(w.segment, parts["seg"])
        idx = [int(m) for n, g in zip(seg_names, groups, strict=True) if n in below for m in g]
        windows.append((tuple(idx), w.t0, w.t1))
    occ = replace(settings.occlusion, windows=tuple(windows))
    nonempty = [g for g in groups if g]
    mask = occlusion_mask(T, nonempty, rate, occ, _rng(seed, _OCCLUSION_STREAM))
    all_markers = np.where(mask[..., None], np.nan, all_markers)

    def cat(key: str, field_: str) -> Any:
        vals = [p[field_] for p in parts[key]]
        if isinstance(vals[0], np.ndarray):
            return np.concatenate(vals, axis=1 if vals[0].ndim == 3 else 0)
        return [v for vs in vals for v in vs]

    achieved = float(mask.mean()) if mask.size else 0.0
    skin = settings.skin
    info: dict[str, Any] = {
        "case": name,
        "seed": int(seed),
        "duration": T / rate,
        "rate": rate,
        "noise": skin.noise,
        "wobble": list(skin.wobble) if isinstance(skin.wobble, tuple) else skin.wobble,
        "blend": list(skin.blend) if isinstance(skin.blend, tuple) else skin.blend,
        "occlusion_target": settings.occlusion.fraction,
        "occlusion": achieved,
        "dropout": settings.occlusion.dropout,
        "limb_windows": [[w.segment, w.t0, w.t1] for w in settings.limb_windows],
        "subjects": [
            {"body": s.body.name, "centre": list(s.centre), "still": s.still} for s in subjects
        ],
        **(extra_settings or {}),
    }
    truth = Truth(
        segments=tuple(seg_names),
        parents=tuple(cat("seg", "parents")),
        joints=tuple(cat("joint", "names")),
        joint_pairs=tuple(tuple(p) for p in cat("joint", "pairs")),
        joint_kinds=tuple(cat("joint", "kinds")),
        joint_seqs=tuple(cat("joint", "seqs")),
        marker_labels=tuple(cat("mk", "labels")),
        marker_segments=tuple(cat("mk", "segs")),
        marker_blend_segment=tuple(cat("mk", "blend")),
        joint_centres=cat("joint", "centres"),
        segment_positions=cat("seg", "pos"),
        segment_rotations=cat("seg", "rot"),
        local_rotations=cat("seg", "loc"),
        joint_angles=cat("joint", "angles"),
        rest_segment_positions=cat("seg", "rest"),
        rest_joint_centres=cat("joint", "rest"),
        rest_markers=cat("mk", "rest"),
        marker_offsets=cat("mk", "off"),
        marker_wobble=cat("mk", "amp"),
        marker_blend_weight=cat("mk", "bw"),
        joint_offsets=cat("joint", "offsets"),
        hinge_axes=cat("joint", "axes"),
        end_sites=cat("seg", "ends"),
        bones=tuple(cat("joint", "bones")),
        rate=rate,
        settings=info,
    )
    frames = np.arange(T, dtype=np.int64)
    take = Take(
        markers=all_markers,
        labels=truth.marker_labels,
        rate=rate,
        frames=frames,
        times=frames / rate,
        notes=(
            f"synthetic case {name!r}, seed {seed}: {len(truth.marker_labels)} markers on "
            f"{len(seg_names)} segments, noise {skin.noise * 1e3:g} mm, "
            f"{achieved * 100:.1f}% occluded",
        ),
        source=f"synth:{name}?seed={seed}",
    )
    return SynthTake(take=take, truth=truth)


def _lowest_point(body: Body, kin: Kinematics) -> Array:
    """(T,) height of the body's lowest point: sole contacts, end sites, joints, markers.

    Every marker of the body counts, also those a ``keep`` filter drops later, so a sparse
    take moves exactly like the full one. A marker is a ball of about 7 mm radius on the
    skin, so its centre may come no closer to the floor than that.
    """
    _, seg, off = marker_tables(body)
    pts = [(i, p) for i, sg in enumerate(body.segments) for p in sg.contacts]
    pts += [(i, sg.end) for i, sg in enumerate(body.segments) if sg.end is not None]
    lowest = np.min(kin.positions[..., 2], axis=1)
    if pts:
        pts_seg = np.array([i for i, _ in pts], dtype=np.intp)
        pts_off = np.array([p for _, p in pts], dtype=np.float64).reshape(-1, 3)
        lowest = np.minimum(lowest, np.min(carry(kin, pts_seg, pts_off)[..., 2], axis=1))
    if len(seg):
        lowest = np.minimum(lowest, np.min(carry(kin, seg, off)[..., 2], axis=1) - 0.007)
    return lowest


def with_limb_occluded(synth: SynthTake, segment: str, t0: float, t1: float) -> SynthTake:
    """A copy of ``synth`` with ``segment`` and everything below it hidden in [t0, t1) s.

    For inverse-kinematics tests on an existing take: the truth is unchanged, so what the
    solver reconstructs for the hidden limb can be compared with it.
    """
    tr = synth.truth
    below = set(tr.descendants(segment))
    cols = [m for m, s in enumerate(tr.marker_segments) if s in below]
    a = max(0, math.floor(t0 * tr.rate))
    b = min(tr.n_frames, math.ceil(t1 * tr.rate))
    markers = synth.take.markers.copy()
    markers[a:b, cols] = np.nan
    take = replace(
        synth.take,
        markers=markers,
        notes=(*synth.take.notes, f"{segment} and below hidden from {t0:g} s to {t1:g} s"),
    )
    return SynthTake(take=take, truth=tr)


def _hinge_axis(kind: str, seq: str) -> tuple[float, float, float]:
    if kind != "hinge":
        return (math.nan, math.nan, math.nan)
    axis = [0.0, 0.0, 0.0]
    axis["XYZ".index(seq[0].upper())] = 1.0
    return (axis[0], axis[1], axis[2])


def _descendants(segment: str, seg_parts: list[dict[str, Any]]) -> set[str]:
    out = {segment}
    for p in seg_parts:
        for n, par in zip(p["names"], p["parents"], strict=True):
            if par in out:
                out.add(n)
    return out


# ---------------------------------------------------------------------- named cases
@dataclass(frozen=True)
class CaseSpec:
    """A named case: what it is for, its defaults, and how to build its subjects."""

    description: str
    subjects: Callable[[int, Mapping[str, Any]], list[Subject]]
    defaults: Mapping[str, Any]


def _human(seed: int, o: Mapping[str, Any], still: bool = False) -> list[Subject]:
    body = human_body(height=float(o.get("height", 1.75)), rng=_rng(seed, 0, _BODY))
    return [Subject(body=body, still=still)]


def _sparse(seed: int, o: Mapping[str, Any]) -> list[Subject]:
    body = _human(seed, o)[0].body
    return [Subject(body=body, keep=frozenset(m.label for _, m in body.markers if m.sparse))]


# Limb markers the ``two_per_limb`` case keeps, two per segment, as Plug-in Gait has them on
# the thigh (THI, KNE), shank (TIB, ANK) and foot (HEE, TOE); trunk, head and pelvis
# keep all theirs.
_TWO_PER_LIMB = tuple("SHO CLV UPA1 ELB WRA WRB FIN MC5 THI2 KNE TIB ANK HEE TOE".split())


def _two_per_limb(seed: int, o: Mapping[str, Any]) -> list[Subject]:
    body = _human(seed, o)[0].body
    limb = {side + m for side in "LR" for m in _TWO_PER_LIMB}
    trunk = {"thorax", "abdomen", "pelvis", "head"}
    keep = frozenset(m.label for seg, m in body.markers if seg in trunk or m.label in limb)
    return [Subject(body=body, keep=keep)]


def _two(seed: int, o: Mapping[str, Any]) -> list[Subject]:
    a = human_body(height=1.80, rng=_rng(seed, 0, _BODY)).prefixed("A:")
    b = human_body(height=1.62, rng=_rng(seed, 1, _BODY)).prefixed("B:")
    return [
        Subject(body=a, centre=(-1.6, 0.0), roam=0.7),
        Subject(body=b, centre=(1.6, 0.0), roam=0.7),
    ]


def _chain(seed: int, o: Mapping[str, Any]) -> list[Subject]:
    return [Subject(body=chain_body(_rng(seed, 0, _BODY)))]


_HUMAN = {"duration": 60.0, "rate": 120.0, "noise": 0.001, "wobble": 0.002, "occlusion": 0.03}

CASES: Mapping[str, CaseSpec] = {
    "human": CaseSpec(
        "adult human range of motion, 18 segments, 53 markers, 1 mm noise, 2 mm wobble, "
        "3% occlusion",
        _human,
        _HUMAN,
    ),
    "human_occluded": CaseSpec(
        "the human with 15% occlusion and 2 mm noise",
        _human,
        {**_HUMAN, "noise": 0.002, "occlusion": 0.15},
    ),
    "human_realskin": CaseSpec(
        "the human with real-skin artefact: per-marker wobble 1-8 mm, joint-line markers "
        "riding 20-30% on the neighbour segment",
        _human,
        {**_HUMAN, "wobble": (0.001, 0.008), "blend": (0.2, 0.3)},
    ),
    "sparse": CaseSpec(
        "the human's motion with one or two markers per segment (25 markers)",
        _sparse,
        _HUMAN,
    ),
    "two_per_limb": CaseSpec(
        "the human's motion with two markers on every limb segment (Plug-in Gait's thigh, "
        "shank and foot), trunk, head and pelvis complete (43 markers)",
        _two_per_limb,
        _HUMAN,
    ),
    "chain": CaseSpec(
        "the paper's linkage: three rigid rods (0.45, 0.40, 0.35 m) joined by universal "
        "joints, 12 rigid markers, 0.5 mm noise, no wobble, 1% occlusion",
        _chain,
        {**_HUMAN, "noise": 0.0005, "wobble": 0.0, "occlusion": 0.01},
    ),
    "two_subjects": CaseSpec(
        "two humans (1.80 m and 1.62 m) about 3 m apart with different motions "
        "(labels A:... and B:...)",
        _two,
        _HUMAN,
    ),
    "still": CaseSpec(
        "the human standing still for 20 s (sway under a degree): joints not identifiable",
        lambda seed, o: _human(seed, o, still=True),
        {**_HUMAN, "duration": 20.0},
    ),
}

OVERRIDES: Mapping[str, str] = {
    "duration": "seconds",
    "rate": "Hz",
    "noise": "per-axis white noise s.d., metres",
    "wobble": "soft-tissue RMS, metres (or (lo, hi) per-marker range)",
    "occlusion": "target fraction of samples missing, 0..0.9",
    "blend": "neighbour weight of joint-line markers (or (lo, hi) range)",
    "dropout": "probability of an isolated lost sample",
    "limb_occlusion": "(segment, t0, t1) or a list of them: hide a whole limb",
    "height": "standing height of the human, metres",
    "seed": "random seed (same as the positional argument)",
}


def case_names() -> tuple[str, ...]:
    return tuple(CASES)


def make_case(name: str, seed: int = 0, **overrides: Any) -> SynthTake:
    """Build the named case. Deterministic in ``seed``; see :data:`CASES`.

    Overrides (SI units): ``duration`` s, ``rate`` Hz, ``noise`` m, ``wobble`` m or
    ``(lo, hi)``, ``occlusion`` fraction, ``blend``, ``dropout``, ``limb_occlusion``
    (``(segment, t0, t1)`` or a list), ``height`` m, ``seed``.

    Raises :class:`SynthError` for an unknown case or override, listing the valid ones.
    """
    if name not in CASES:
        raise SynthError(f"unknown synthetic case {name!r}; cases are: {', '.join(CASES)}")
    bad = sorted(set(overrides) - set(OVERRIDES))
    if bad:
        raise SynthError(
            f"unknown override(s) {bad} for case {name!r}; accepted: {', '.join(OVERRIDES)}"
        )
    seed = int(overrides.pop("seed", seed))
    spec = CASES[name]
    o = {**spec.defaults, **{k: v for k, v in overrides.items() if v is not None}}
    limb = o.get("limb_occlusion") or ()
    if limb and isinstance(limb[0], str):
        limb = (limb,)
    try:
        settings = Settings(
            duration=float(o["duration"]),
            rate=float(o["rate"]),
            skin=SkinSettings(
                noise=float(o["noise"]),
                wobble=_num_or_range(o["wobble"]),
                blend=_num_or_range(o.get("blend", 0.0)),
            ),
            occlusion=OcclusionSettings(
                fraction=float(o["occlusion"]), dropout=float(o.get("dropout", 0.0))
            ),
            limb_windows=tuple(LimbWindow(str(s), float(a), float(b)) for s, a, b in limb),
        )
        return generate(spec.subjects(seed, o), settings, seed=seed, name=name)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, SynthError):
            raise
        raise SynthError(f"case {name!r}: {exc}") from exc


def _num_or_range(v: Any) -> float | tuple[float, float]:
    if isinstance(v, list | tuple):
        lo, hi = v
        return (float(lo), float(hi))
    return float(v)
