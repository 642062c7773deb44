"""The fitted, immutable skeleton and its JSON document.

Conventions (the consumers' contract, see README "Skeleton file"):

* Units are metres; the native frame is right-handed with Z up; quaternions are ``x y z w``.
* Bodies are listed parents first. A body with ``parent is None`` is a root; a take with
  two performers gives a forest (two roots).
* **Body frames.** Every body has a frame whose axes are parallel to the world axes in the
  *rest pose* and whose origin is the body's proximal joint (for a root: the centroid of its
  markers in the rest pose). So ``rest_rotation`` is the identity for every body we fit, and
  a body's world rotation in a frame *is* its rotation away from the rest pose. We keep the
  field so hand-made or converted skeletons with other rest frames stay representable.
* **Rest pose.** The calibration frame picked by the fitter (``rest_frame``): the frame,
  among those where most markers were seen, closest to the median posture of the take.
* ``offset_in_parent`` / ``offset_in_child`` locate a joint in each body's frame. With the
  origin at the proximal joint, ``offset_in_child`` is zero for fitted skeletons.
* Marker offsets are in their body's frame; ``sd`` is how much the marker wobbled on its
  body during calibration (metres) and is used to weight it in inverse kinematics.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solver.errors import SkeletonFileError
from solver.rotations import matrix_from_quat

FORMAT = "bonestream.skeleton"
VERSION = 1
NATIVE_AXES = "right-handed, z-up"  # the world frame of every skeleton file

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
IDENTITY_XYZW: Quat = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Body:
    """One rigid body (bone segment)."""

    name: str
    parent: str | None
    markers: tuple[str, ...]
    rest_position: Vec3 = (0.0, 0.0, 0.0)
    rest_rotation: Quat = IDENTITY_XYZW


@dataclass(frozen=True)
class Joint:
    """A ball joint between ``parent`` and ``child``.

    ``residual`` is the fit cost (RMS deviation of joint-to-marker distances, metres);
    ``identifiable`` is False when the data do not pin the point down: the joint barely
    moved (a hinge that never left its axis), its two bodies carry fewer than 4 markers,
    or ``uncertainty`` is over the fit's limit; ``coverage`` (0..1) says how much of
    the joint's rotation range the calibration motion explored; ``hinge_axis`` (unit, in
    the parent frame) is set when the joint moved like a hinge, whose centre is only
    determined up to a slide along that axis. ``uncertainty`` (metres, None where the
    fit did not estimate it) is the standard deviation of the centre's position the fit's
    residuals leave, in its worst direction (for a hinge, the worst across its axis).
    """

    name: str
    parent: str
    child: str
    offset_in_parent: Vec3
    offset_in_child: Vec3
    residual: float = 0.0
    identifiable: bool = True
    coverage: float = 1.0
    hinge_axis: Vec3 | None = None
    uncertainty: float | None = None


@dataclass(frozen=True)
class MarkerModel:
    """Where a marker sits on its body (offset in the body frame, metres)."""

    body: str
    offset: Vec3
    sd: float = 0.002


@dataclass(frozen=True)
class Bone:
    """A bone length: distance between two joints (or joint and origin) of one body."""

    body: str
    start: str
    end: str
    length: float


@dataclass(frozen=True)
class Skeleton:
    """A fitted skeleton. Immutable; derived index arrays are computed once on demand."""

    bodies: tuple[Body, ...]
    joints: tuple[Joint, ...]
    markers: tuple[tuple[str, MarkerModel], ...]
    bones: tuple[Bone, ...] = ()
    id: str = "skeleton"
    skeleton_version: int = 1
    rest_frame: int | None = None
    info: tuple[tuple[str, Any], ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        _validate(self)

    # ------------------------------------------------------------------ accessors
    @cached_property
    def body_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bodies)

    @cached_property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @cached_property
    def marker_labels(self) -> tuple[str, ...]:
        return tuple(label for label, _ in self.markers)

    @cached_property
    def marker_map(self) -> Mapping[str, MarkerModel]:
        return dict(self.markers)

    @cached_property
    def body_index(self) -> Mapping[str, int]:
        return {n: i for i, n in enumerate(self.body_names)}

    @cached_property
    def parent_index(self) -> NDArray[np.intp]:
        """(B,) index of each body's parent, -1 for roots. Parents precede children."""
        bi = self.body_index
        return np.array([-1 if b.parent is None else bi[b.parent] for b in self.bodies], np.intp)

    @cached_property
    def proximal_joint_index(self) -> NDArray[np.intp]:
        """(B,) index into ``joints`` of the joint to each body's parent, -1 for roots."""
        out = np.full(len(self.bodies), -1, np.intp)
        bi = self.body_index
        for j, jt in enumerate(self.joints):
            out[bi[jt.child]] = j
        return out

    @cached_property
    def tree_index(self) -> NDArray[np.intp]:
        """(B,) the tree each body belongs to, as the position of its root in ``roots``."""
        par = self.parent_index
        tree = np.zeros(len(par), np.intp)
        n_roots = 0
        for b in range(len(par)):  # parents precede children
            if par[b] < 0:
                tree[b] = n_roots
                n_roots += 1
            else:
                tree[b] = tree[par[b]]
        tree.flags.writeable = False
        return tree

    @cached_property
    def path_matrix(self) -> NDArray[np.float64]:
        """(B, B): 1 at ``[b, c]`` where ``c`` is ``b`` or an ancestor of ``b`` and not a
        root, i.e. the proximal joints (and their ``offset_in_parent``) on the way from
        ``b``'s root to ``b``'s origin."""
        par = self.parent_index
        path = np.zeros((len(par), len(par)))
        for b in range(len(par)):  # parents precede children
            if par[b] >= 0:
                path[b] = path[par[b]]
                path[b, b] = 1.0
        return _ro(path)

    @cached_property
    def marker_body_index(self) -> NDArray[np.intp]:
        """(M,) body index of each marker in ``marker_labels`` order."""
        bi = self.body_index
        return np.array([bi[m.body] for _, m in self.markers], np.intp)

    @cached_property
    def marker_offsets(self) -> NDArray[np.float64]:
        """(M, 3) marker offsets in their body frames."""
        return _ro(np.array([m.offset for _, m in self.markers], np.float64).reshape(-1, 3))

    @cached_property
    def marker_sd(self) -> NDArray[np.float64]:
        return _ro(np.array([m.sd for _, m in self.markers], np.float64))

    @cached_property
    def rest_positions(self) -> NDArray[np.float64]:
        return _ro(np.array([b.rest_position for b in self.bodies], np.float64).reshape(-1, 3))

    @cached_property
    def rest_rotations(self) -> NDArray[np.float64]:
        return _ro(np.array([b.rest_rotation for b in self.bodies], np.float64).reshape(-1, 4))

    @cached_property
    def rest_marker_positions(self) -> NDArray[np.float64]:
        """(M, 3) where the model puts each marker in the rest pose (world, metres): a
        marker is a point there whatever body it rides on, which is how a fit's markers are
        carried onto other bodies (:mod:`solver.warm_start`)."""
        mb = self.marker_body_index
        R = matrix_from_quat(self.rest_rotations)[mb]
        return _ro(self.rest_positions[mb] + np.einsum("mab,mb->ma", R, self.marker_offsets))

    @cached_property
    def roots(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bodies if b.parent is None)

    # ------------------------------------------------------------------ document
    def to_dict(self) -> dict[str, Any]:
        """The documented JSON document (also the PROTOCOL.md ``skeleton`` payload body)."""
        return {
            "format": FORMAT,
            "format_version": VERSION,
            # PROTOCOL.md lists the document's "id, version" beside the pose's "skel" and
            # "sver": ``version`` is the skeleton's version, the one a pose's ``sver``
            # matches (1 for a fresh fit, as the file issue 2 defined shows it); the
            # layout's own version is ``format_version``. ``skeleton_version`` repeats it
            # for readers of earlier files.
            "version": self.skeleton_version,
            "id": self.id,
            "skeleton_version": self.skeleton_version,
            "units": "m",
            "axes": NATIVE_AXES,
            "quaternion_order": "xyzw",
            "rest_pose": {
                "frame": self.rest_frame,
                "body_frames": "axes parallel to world in the rest pose; origin at the "
                "proximal joint (root: centroid of its markers)",
            },
            "bodies": [
                {
                    "name": b.name,
                    "parent": b.parent,
                    "markers": list(b.markers),
                    "rest_position": list(b.rest_position),
                    "rest_rotation": list(b.rest_rotation),
                }
                for b in self.bodies
            ],
            "joints": [
                {
                    "name": j.name,
                    "parent": j.parent,
                    "child": j.child,
                    "offset_in_parent": list(j.offset_in_parent),
                    "offset_in_child": list(j.offset_in_child),
                    "residual": j.residual,
                    "identifiable": j.identifiable,
                    "coverage": j.coverage,
                    "hinge_axis": None if j.hinge_axis is None else list(j.hinge_axis),
                    "uncertainty": j.uncertainty,
                }
                for j in self.joints
            ],
            "markers": {
                label: {"body": m.body, "offset": list(m.offset), "sd": m.sd}
                for label, m in self.markers
            },
            "bones": [
                {"body": b.body, "from": b.start, "to": b.end, "length": b.length}
                for b in self.bones
            ],
            "info": dict(self.info),
        }

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Skeleton:
        """Build from a document, checking format, version and consistency.

        Raises :class:`SkeletonFileError` naming the first problem found.
        """
        if not isinstance(doc, Mapping):
            raise SkeletonFileError(f"skeleton document must be a map, got {type(doc).__name__}")
        if doc.get("format") != FORMAT:
            raise SkeletonFileError(
                f"not a bonestream skeleton: format is {doc.get('format')!r}, expected {FORMAT!r}"
            )
        # files from before format_version: "version" was the layout's version (1)
        layout = doc["format_version"] if "format_version" in doc else doc.get("version")
        if layout != VERSION:
            raise SkeletonFileError(
                f"skeleton file format version {layout!r} is not supported "
                f"(this bonestream reads version {VERSION}); refit or convert it"
            )
        if doc.get("units", "m") != "m":
            raise SkeletonFileError(f"skeleton units must be 'm', got {doc.get('units')!r}")
        # A document converted for a consumer (solver.axes.convert_skeleton_doc, what the
        # service publishes under --axes) has other axes or quaternions: loaded as native
        # it had solved rotations 90-160 deg off without a word.
        for key, native in (("axes", NATIVE_AXES), ("quaternion_order", "xyzw")):
            if key in doc and doc[key] != native:
                raise SkeletonFileError(
                    f"skeleton {key} {doc[key]!r} is not the native {native!r}: this "
                    "document was converted for a consumer (an --axes preset); load the "
                    "native skeleton (bonestream fit --out, or the service's save)"
                )
        try:
            bodies = tuple(
                Body(
                    name=_str(b["name"], "body name"),
                    parent=None if b.get("parent") is None else _str(b["parent"], "parent"),
                    markers=tuple(_str(m, "marker label") for m in b.get("markers", [])),
                    rest_position=_vec(b.get("rest_position", (0, 0, 0)), 3, "rest_position"),
                    rest_rotation=_vec(b.get("rest_rotation", IDENTITY_XYZW), 4, "rest_rotation"),
                )
                for b in doc["bodies"]
            )
            joints = tuple(
                Joint(
                    name=_str(j["name"], "joint name"),
                    parent=_str(j["parent"], "joint parent"),
                    child=_str(j["child"], "joint child"),
                    offset_in_parent=_vec(j["offset_in_parent"], 3, "offset_in_parent"),
                    offset_in_child=_vec(j["offset_in_child"], 3, "offset_in_child"),
                    residual=_num(j.get("residual", 0.0), "residual"),
                    identifiable=bool(j.get("identifiable", True)),
                    coverage=_num(j.get("coverage", 1.0), "coverage"),
                    hinge_axis=None
                    if j.get("hinge_axis") is None
                    else _vec(j["hinge_axis"], 3, "hinge_axis"),
                    uncertainty=None
                    if j.get("uncertainty") is None
                    else _num(j["uncertainty"], "uncertainty"),
                )
                for j in doc["joints"]
            )
            markers = tuple(
                (
                    _str(label, "marker label"),
                    MarkerModel(
                        body=_str(m["body"], "marker body"),
                        offset=_vec(m["offset"], 3, "marker offset"),
                        sd=_num(m.get("sd", 0.002), "marker sd"),
                    ),
                )
                for label, m in doc["markers"].items()
            )
            bones = tuple(
                Bone(
                    body=_str(b["body"], "bone body"),
                    start=_str(b["from"], "bone from"),
                    end=_str(b["to"], "bone to"),
                    length=_num(b["length"], "bone length"),
                )
                for b in doc.get("bones", [])
            )
            rest = doc.get("rest_pose") or {}
            rest_frame = rest.get("frame") if isinstance(rest, Mapping) else None
            info = doc.get("info") or {}
            return cls(
                bodies=bodies,
                joints=joints,
                markers=markers,
                bones=bones,
                id=str(doc.get("id", "skeleton")),
                skeleton_version=_skeleton_version(doc),
                rest_frame=None if rest_frame is None else int(rest_frame),
                info=tuple(info.items()) if isinstance(info, Mapping) else (),
            )
        except SkeletonFileError:
            raise
        except KeyError as exc:
            raise SkeletonFileError(
                f"malformed skeleton document: the field {exc.args[0]!r} is missing"
            ) from exc
        except (TypeError, ValueError, AttributeError) as exc:
            raise SkeletonFileError(f"malformed skeleton document: {exc!r}") from exc

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> Skeleton:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SkeletonFileError(f"skeleton file is not valid JSON: {exc}") from exc
        return cls.from_dict(doc)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write atomically (temp file in the same directory + rename), readable as a plain
        ``open(path, "w")`` would make it (``mkstemp``'s 0600 widened to the umask's mode).
        Errors name ``path``, not the temporary file."""
        path = Path(path)
        text = self.to_json()
        where = path.parent if str(path.parent) else Path(".")
        if not where.is_dir():
            raise FileNotFoundError(f"cannot write {path}: the directory {where} does not exist")
        if path.is_dir():
            raise IsADirectoryError(f"cannot write {path}: it is a directory")
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=where)
        except OSError as exc:  # a directory we may not write in
            raise OSError(f"cannot write {path}: {exc.strerror or exc}") from exc
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                if hasattr(os, "fchmod"):  # POSIX; Windows files take no mode bits
                    os.fchmod(fh.fileno(), _FILE_MODE)
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Skeleton:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise SkeletonFileError(f"cannot read skeleton file {path}: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise SkeletonFileError(f"skeleton file {path} is not UTF-8 text") from exc
        try:
            return cls.from_json(text)
        except SkeletonFileError as exc:  # which file: a service loads on command
            raise SkeletonFileError(f"{path}: {exc}") from exc

    def with_version(self, skeleton_version: int, skeleton_id: str | None = None) -> Skeleton:
        """A copy with another version/id (the service bumps it on every recalibration)."""
        from dataclasses import replace

        return replace(self, skeleton_version=skeleton_version, id=skeleton_id or self.id)


# ---------------------------------------------------------------------- helpers
_UMASK = os.umask(0)
os.umask(_UMASK)  # read once, at import: os.umask can only be read by setting it
_FILE_MODE = 0o666 & ~_UMASK  # what open(path, "w") gives; mkstemp's file is 0600


def _ro(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a.setflags(write=False)
    return a


def _str(x: Any, what: str) -> str:
    if not isinstance(x, str) or not x:
        raise SkeletonFileError(f"{what} must be a non-empty string, got {x!r}")
    return x


def _num(x: Any, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise SkeletonFileError(f"{what} must be a finite number, got {x!r}")
    return float(x)


def _vec(x: Any, n: int, what: str) -> Any:
    if not isinstance(x, Sequence) or isinstance(x, str) or len(x) != n:
        raise SkeletonFileError(f"{what} must be a list of {n} numbers, got {x!r}")
    return tuple(_num(v, what) for v in x)


def _validate(s: Skeleton) -> None:
    """Cross-check the document; a hand-edited file must fail here, not in the IK."""
    if not s.bodies:
        raise SkeletonFileError("skeleton has no bodies")
    seen: dict[str, Body] = {}
    for b in s.bodies:
        if b.name in seen:
            raise SkeletonFileError(f"body {b.name!r} is listed twice")
        if b.parent is not None and b.parent not in seen:
            raise SkeletonFileError(
                f"body {b.name!r} has parent {b.parent!r}, which is not listed before it "
                "(bodies must be listed parents first)"
            )
        q = np.asarray(b.rest_rotation)
        if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise SkeletonFileError(f"body {b.name!r} rest_rotation is not a unit quaternion")
        seen[b.name] = b
    children = [b.name for b in s.bodies if b.parent is not None]
    jchildren = [j.child for j in s.joints]
    if sorted(children) != sorted(jchildren):
        raise SkeletonFileError(
            "joints do not match the body tree: every non-root body needs exactly one joint "
            f"to its parent (bodies with parents: {sorted(children)}, joint children: "
            f"{sorted(jchildren)})"
        )
    for j in s.joints:
        if j.child not in seen or seen[j.child].parent != j.parent:
            raise SkeletonFileError(
                f"joint {j.name!r} joins {j.parent!r}->{j.child!r}, which is not a parent-child "
                "pair of the body tree"
            )
    labels = [label for label, _ in s.markers]
    if len(set(labels)) != len(labels):
        raise SkeletonFileError("a marker label is listed twice")
    for label, m in s.markers:
        if m.body not in seen:
            raise SkeletonFileError(f"marker {label!r} is on unknown body {m.body!r}")
        if label not in seen[m.body].markers:
            raise SkeletonFileError(
                f"marker {label!r} says body {m.body!r}, but that body does not list it"
            )
        if not m.sd > 0:
            raise SkeletonFileError(f"marker {label!r} sd must be > 0")
    listed = {m for b in s.bodies for m in b.markers}
    missing = listed - set(labels)
    if missing:
        raise SkeletonFileError(f"bodies list markers with no offset: {sorted(missing)}")
    for bone in s.bones:
        if bone.body not in seen or not bone.length >= 0:
            raise SkeletonFileError(f"bad bone on body {bone.body!r}")


def _skeleton_version(doc: Mapping[str, Any]) -> int:
    """The skeleton's version: ``version`` in current files, ``skeleton_version`` in files
    from before ``format_version`` (whose ``version`` was the layout's)."""
    v = doc.get("version") if "format_version" in doc else doc.get("skeleton_version", 1)
    if isinstance(v, bool) or not isinstance(v, int | float) or not float(v).is_integer() or v < 0:
        raise SkeletonFileError(f"skeleton version must be a non-negative integer, got {v!r}")
    return int(v)
