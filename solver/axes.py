"""Axis presets applied at the output edge: positions, rotations and quaternions.

The solver works in the native frame: right-handed, Z up, metres. Consumers want other
frames; a preset is a fixed change of basis ``C`` (an orthogonal 3x3 matrix, possibly a
reflection) plus a unit scale ``s``:

* a position ``p`` becomes ``s · C p``;
* a rotation matrix ``R`` becomes ``C R Cᵀ`` (the same physical rotation seen in the new
  axes; still a proper rotation even when ``C`` flips handedness);
* a quaternion ``(v, w)`` becomes ``(det(C) · C v, w)``: the axis of a rotation is a
  pseudovector, so under a reflection it picks up the sign of ``det C`` while the angle is
  unchanged. This equals ``quat(C R Cᵀ)`` exactly.

Presets (``C`` maps native ``(x, y, z)`` to the preset's coordinates):

============  ==========================  ===================  =====
name          frame                       native (x, y, z) ->  units
============  ==========================  ===================  =====
``native``    right-handed, Z up          ``(x, y, z)``        m
``yup``       right-handed, Y up          ``(x, z, -y)``       m
``unity``     left-handed, Y up           ``(x, z, y)``        m
``unreal``    left-handed, Z up           ``(x, -y, z)``       cm
============  ==========================  ===================  =====

``yup`` is the usual Z-up to Y-up turn (-90° about X: glTF, BVH, most DCC tools); ``unity``
is ``yup`` with Z mirrored (Unity's +Z is forward in a left-handed frame); ``unreal`` mirrors
Y (Unreal's +Y points right of +X) and counts in centimetres. Local rotations (relative to
the parent) convert exactly like world ones: ``C (Rp⁻¹ Rb) Cᵀ = (C Rp Cᵀ)⁻¹ (C Rb Cᵀ)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from solver.errors import BadInputError
from solver.pose import Poses

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class AxisPreset:
    """A change of basis from the native frame: ``matrix`` (3x3 orthogonal) and ``scale``."""

    name: str
    matrix: tuple[tuple[float, float, float], ...]
    scale: float
    units: str
    description: str

    @property
    def C(self) -> F64:
        return np.array(self.matrix, np.float64)

    @property
    def det(self) -> float:
        return float(round(np.linalg.det(self.C)))

    @property
    def right_handed(self) -> bool:
        return self.det > 0


PRESETS: dict[str, AxisPreset] = {
    "native": AxisPreset(
        "native", ((1, 0, 0), (0, 1, 0), (0, 0, 1)), 1.0, "m", "right-handed, Z up, metres"
    ),
    "yup": AxisPreset(
        "yup", ((1, 0, 0), (0, 0, 1), (0, -1, 0)), 1.0, "m", "right-handed, Y up, metres"
    ),
    "unity": AxisPreset(
        "unity", ((1, 0, 0), (0, 0, 1), (0, 1, 0)), 1.0, "m", "left-handed, Y up, metres (Unity)"
    ),
    "unreal": AxisPreset(
        "unreal",
        ((1, 0, 0), (0, -1, 0), (0, 0, 1)),
        100.0,
        "cm",
        "left-handed, Z up, centimetres (Unreal)",
    ),
}


def get_preset(preset: str | AxisPreset) -> AxisPreset:
    """The preset of that name (``native``, ``yup``, ``unity``, ``unreal``)."""
    if isinstance(preset, AxisPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise BadInputError(
            f"unknown axis preset {preset!r}; choose one of {sorted(PRESETS)}"
        ) from None


def convert_positions(p: ArrayLike, preset: str | AxisPreset) -> F64:
    """Positions (..., 3) in native metres -> the preset's axes and units."""
    ps = get_preset(preset)
    return np.asarray(p, np.float64) @ (ps.scale * ps.C).T


def convert_quaternions(q: ArrayLike, preset: str | AxisPreset) -> F64:
    """Quaternions ``x y z w`` (..., 4) in native axes -> the preset's axes (``w`` unchanged)."""
    ps = get_preset(preset)
    q = np.asarray(q, np.float64)
    out = np.empty_like(q)
    out[..., :3] = q[..., :3] @ (ps.det * ps.C).T
    out[..., 3] = q[..., 3]
    return out


def convert_matrices(r: ArrayLike, preset: str | AxisPreset) -> F64:
    """Rotation matrices (..., 3, 3) in native axes -> ``C R Cᵀ`` in the preset's axes."""
    C = get_preset(preset).C
    return C @ np.asarray(r, np.float64) @ C.T


def convert_poses(poses: Poses, preset: str | AxisPreset) -> Poses:
    """A copy of native ``poses`` in another preset (positions scaled, rotations turned).

    ``err`` (a residual length) is scaled too; flags and names are unchanged.
    """
    ps = get_preset(preset)
    if poses.axes != "native":
        raise BadInputError(
            f"poses are already in the {poses.axes!r} preset; convert from native poses"
        )
    return replace(
        poses,
        body_positions=convert_positions(poses.body_positions, ps),
        joint_positions=convert_positions(poses.joint_positions, ps),
        root_positions=convert_positions(poses.root_positions, ps),
        body_rotations=convert_quaternions(poses.body_rotations, ps),
        local_rotations=convert_quaternions(poses.local_rotations, ps),
        err=poses.err * ps.scale,
        axes=ps.name,
        units=ps.units,
    )


def convert_skeleton_doc(doc: Mapping[str, Any], preset: str | AxisPreset) -> dict[str, Any]:
    """A skeleton document (``Skeleton.to_dict``) with every geometric field in the preset:
    what a live consumer receives beside poses in that preset, so that a body's rest
    position plus a rotated offset lands where the pose says. Lengths (offsets, rest
    positions, bone lengths, residuals, joint uncertainties, marker ``sd``) are scaled,
    directions turned (a hinge axis, the axis of a rotation, picks up ``det C`` like a
    quaternion's vector), and ``axes``/``units`` name the preset. The native document is
    not modified.
    """
    ps = get_preset(preset)
    if ps.name == "native":
        return dict(doc)

    def vec(v: Any) -> list[float]:
        return [float(x) for x in convert_positions(v, ps)]

    def length(x: Any) -> Any:
        return None if x is None else float(x) * ps.scale

    out = dict(doc)
    out["axes"] = ps.description
    out["units"] = ps.units
    out["bodies"] = [
        {
            **b,
            "rest_position": vec(b["rest_position"]),
            "rest_rotation": [float(x) for x in convert_quaternions(b["rest_rotation"], ps)],
        }
        for b in doc["bodies"]
    ]
    out["joints"] = [
        {
            **j,
            "offset_in_parent": vec(j["offset_in_parent"]),
            "offset_in_child": vec(j["offset_in_child"]),
            "residual": length(j.get("residual")),
            "uncertainty": length(j.get("uncertainty")),
            "hinge_axis": None
            if j.get("hinge_axis") is None
            else [float(x) for x in ps.det * ps.C @ np.asarray(j["hinge_axis"], np.float64)],
        }
        for j in doc["joints"]
    ]
    out["markers"] = {
        lab: {**m, "offset": vec(m["offset"]), "sd": length(m.get("sd"))}
        for lab, m in doc["markers"].items()
    }
    out["bones"] = [{**b, "length": length(b["length"])} for b in doc["bones"]]
    return out
