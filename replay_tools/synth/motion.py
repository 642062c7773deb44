"""Range-of-motion generation and forward kinematics.

A calibration take has to exercise every joint over a good fraction of its range, or the
joint is not identifiable (a ball joint needs rotations about two axes at least; a hinge
gives only its axis). Each joint angle here is a smooth random sum of sinusoids, rescaled
so that over the take it sweeps exactly its ``limits`` interval (knees and elbows flex
0-120 deg, hips, shoulders and the neck move on all three axes, off-axis angles of the
hinges a few degrees). The root roams slowly in the capture volume and turns round.
Everything is a deterministic function of the generator handed in.

The ``still`` variant keeps the neutral stance with postural sway well under a degree: the
take a solver must refuse to calibrate from.

All arrays are time first; angles in radians, positions in metres, quaternions ``xyzw``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d, maximum_filter1d
from scipy.spatial.transform import Rotation

from replay_tools.synth.bodies import Body

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Motion:
    """What drives a body: root pose and joint angles per frame.

    root_position : (T, 3) metres, world position of the root segment origin.
    root_rotation : (T, 4) xyzw, world_from_root.
    joint_angles : (T, J, 3) radians, intrinsic Euler angles in each joint's ``seq``
        (joints in ``body.joints`` order; unused trailing axes are zero).
    """

    root_position: Array
    root_rotation: Array
    joint_angles: Array


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Segment poses and joint centres per frame (the ground truth of a body).

    positions : (T, S, 3) world position of each segment origin (its proximal joint).
    rotations : (T, S, 4) xyzw world_from_segment.
    local_rotations : (T, S, 4) xyzw parent_from_segment (root: world_from_root).
    joint_centres : (T, J, 3) world position of each joint (= its child's origin).
    """

    positions: Array
    rotations: Array
    local_rotations: Array
    joint_centres: Array

    @cached_property
    def matrices(self) -> Array:
        """(T, S, 3, 3) world_from_segment rotation matrices, computed once."""
        T, S, _ = self.rotations.shape
        return Rotation.from_quat(self.rotations.reshape(-1, 4)).as_matrix().reshape(T, S, 3, 3)

    def shifted(self, dz: Array) -> Kinematics:
        """Translate everything by ``dz`` (T,) metres along world Z."""
        off = np.zeros((dz.shape[0], 1, 3))
        off[:, 0, 2] = dz
        out = Kinematics(
            positions=self.positions + off,
            rotations=self.rotations,
            local_rotations=self.local_rotations,
            joint_centres=self.joint_centres + off,
        )
        if "matrices" in self.__dict__:  # rotations are unchanged: keep the cache
            out.__dict__["matrices"] = self.__dict__["matrices"]
        return out


def smooth_signals(
    rng: np.random.Generator,
    n_frames: int,
    rate: float,
    n: int,
    f_lo: float,
    f_hi: float,
    n_terms: int = 4,
) -> Array:
    """``(n_frames, n)`` smooth random signals, each rescaled to span exactly [0, 1].

    A sum of ``n_terms`` sinusoids with log-uniform frequencies in ``[f_lo, f_hi]`` Hz and
    random phases and weights: smooth (jerk bounded by the top frequency), not periodic over
    the take, and rescaling to its own extremes guarantees the range is covered whatever
    the duration.
    """
    t = np.arange(n_frames, dtype=np.float64) / rate
    f = np.exp(rng.uniform(math.log(f_lo), math.log(f_hi), size=(n, n_terms)))
    phase = rng.uniform(0.0, 2.0 * math.pi, size=(n, n_terms))
    amp = rng.uniform(0.4, 1.0, size=(n, n_terms))
    s = np.einsum("nk,tnk->tn", amp, np.sin(2.0 * math.pi * t[:, None, None] * f + phase))
    lo = s.min(axis=0)
    span = s.max(axis=0) - lo
    return (s - lo) / np.where(span > 0, span, 1.0)


def _freq_band(duration: float, lo: float, hi: float) -> tuple[float, float]:
    """Keep at least about one cycle in the take whatever its length."""
    f_lo = max(lo, 1.0 / max(duration, 1e-9))
    return f_lo, max(hi, 1.5 * f_lo)


def range_of_motion(
    body: Body,
    n_frames: int,
    rate: float,
    rng: np.random.Generator,
    centre: tuple[float, float] = (0.0, 0.0),
    roam: float = 1.2,
    still: bool = False,
) -> Motion:
    """Generate a range-of-motion (or standing still) motion for ``body``.

    Parameters
    ----------
    n_frames, rate : take length (frames) and rate (Hz).
    rng : the only source of randomness.
    centre : (x, y) metres, where in the volume the subject roams about.
    roam : half-width (m) of the square the root stays in.
    still : neutral stance with sub-degree sway instead of a range of motion.
    """
    joints = body.joints
    J = len(joints)
    duration = n_frames / rate
    angles = np.zeros((n_frames, J, 3))
    root = body.segments[0]
    base = np.array(root.origin, dtype=np.float64)

    if still:
        # Postural sway: 0.3 deg, 0.1-0.6 Hz; the root drifts by a few millimetres.
        sway = smooth_signals(rng, n_frames, rate, J * 3, *_freq_band(duration, 0.1, 0.6))
        sway = (sway.reshape(n_frames, J, 3) - 0.5) * math.radians(0.6)
        for j, jt in enumerate(joints):
            k = len(jt.seq)
            angles[:, j, :k] = np.asarray(jt.neutral) + sway[:, j, :k]
        drift = smooth_signals(rng, n_frames, rate, 6, *_freq_band(duration, 0.05, 0.3)) - 0.5
        yaw0 = rng.uniform(-math.pi, math.pi)
        pos = base + np.array([centre[0], centre[1], 0.0]) + drift[:, :3] * 0.006
        eul = np.column_stack(
            [yaw0 + drift[:, 3] * math.radians(1.0), drift[:, 4:6] * math.radians(0.6)]
        )
        rot = Rotation.from_euler("ZYX", eul)
        return Motion(root_position=pos, root_rotation=rot.as_quat(), joint_angles=angles)

    u = smooth_signals(rng, n_frames, rate, J * 3, *_freq_band(duration, 0.05, 0.45))
    u = u.reshape(n_frames, J, 3)
    for j, jt in enumerate(joints):
        for a, (lo, hi) in enumerate(jt.limits):
            angles[:, j, a] = lo + (hi - lo) * u[:, j, a]

    r = smooth_signals(rng, n_frames, rate, 6, *_freq_band(duration, 0.015, 0.08))
    if body.kind == "human":
        # Walk about the volume, turn right round, tilt the pelvis a little, bob a little.
        pos = np.column_stack(
            [
                centre[0] + roam * (2.0 * r[:, 0] - 1.0),
                centre[1] + roam * (2.0 * r[:, 1] - 1.0),
                base[2] + 0.04 * (r[:, 2] - 0.5),
            ]
        )
        eul = np.column_stack(
            [
                math.radians(170.0) * (2.0 * r[:, 3] - 1.0),
                math.radians(10.0) * (2.0 * r[:, 4] - 1.0),
                math.radians(8.0) * (2.0 * r[:, 5] - 1.0),
            ]
        )
    else:
        # A hand-held linkage: the base turns every way, in a smaller volume.
        q = smooth_signals(rng, n_frames, rate, 3, *_freq_band(duration, 0.04, 0.2))
        pos = np.column_stack(
            [
                centre[0] + 0.4 * (2.0 * r[:, 0] - 1.0),
                centre[1] + 0.4 * (2.0 * r[:, 1] - 1.0),
                1.3 + 0.2 * (2.0 * r[:, 2] - 1.0),
            ]
        )
        eul = np.column_stack(
            [
                math.radians(180.0) * (2.0 * q[:, 0] - 1.0),
                math.radians(60.0) * (2.0 * q[:, 1] - 1.0),
                math.radians(90.0) * (2.0 * q[:, 2] - 1.0),
            ]
        )
    rot = Rotation.from_euler("ZYX", eul)
    return Motion(root_position=pos, root_rotation=rot.as_quat(), joint_angles=angles)


def euler_matrices(seq: str, angles: Array) -> Array:
    """(T, 3, 3) rotation matrices of intrinsic Euler ``angles`` (T, len(seq)), radians.

    Same convention as ``Rotation.from_euler(seq.upper(), angles)`` (intrinsic: the first
    axis is fixed in the parent frame), written out because a handful of elementwise
    products is several times faster than scipy's general path at this size.
    """
    T = angles.shape[0]
    out = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
    for k, axis in enumerate(seq.upper()):
        c, s = np.cos(angles[:, k]), np.sin(angles[:, k])
        m = np.zeros((T, 3, 3))
        i = "XYZ".index(axis)
        a, b = (i + 1) % 3, (i + 2) % 3
        m[:, i, i] = 1.0
        m[:, a, a] = c
        m[:, b, b] = c
        m[:, a, b] = -s
        m[:, b, a] = s
        out = out @ m
    return out


def forward_kinematics(body: Body, motion: Motion) -> Kinematics:
    """Segment poses and joint centres for ``motion`` (one vectorised pass per segment).

    Because segment frames are parallel to the world at rest and have their origin at the
    proximal joint, ``world_from_child = world_from_parent @ parent_from_child`` and the
    child origin is the parent pose applied to the joint's rest offset.
    """
    T = motion.root_position.shape[0]
    S = len(body.segments)
    index = {s.name: i for i, s in enumerate(body.segments)}
    pos = np.empty((T, S, 3))
    world = np.empty((T, S, 3, 3))
    local = np.empty((T, S, 3, 3))
    j = 0
    joint_idx = []
    for i, seg in enumerate(body.segments):
        if seg.parent is None or seg.joint is None:
            local[:, i] = Rotation.from_quat(motion.root_rotation).as_matrix()
            world[:, i] = local[:, i]
            pos[:, i] = motion.root_position
        else:
            p = index[seg.parent]
            k = len(seg.joint.seq)
            local[:, i] = euler_matrices(seg.joint.seq, motion.joint_angles[:, j, :k])
            world[:, i] = world[:, p] @ local[:, i]
            pos[:, i] = pos[:, p] + world[:, p] @ np.asarray(seg.origin, dtype=np.float64)
            joint_idx.append(i)
            j += 1
    kin = Kinematics(
        positions=pos,
        rotations=Rotation.from_matrix(world.reshape(-1, 3, 3)).as_quat().reshape(T, S, 4),
        local_rotations=Rotation.from_matrix(local.reshape(-1, 3, 3)).as_quat().reshape(T, S, 4),
        joint_centres=pos[:, joint_idx].copy(),
    )
    kin.__dict__["matrices"] = world  # exact, and saves converting the quaternions back
    return kin


def floor_lift(min_z: Array, rate: float, clearance: float = 0.0, stand: bool = True) -> Array:
    """(T,) vertical shift that keeps ``min_z`` (T,) at or above ``clearance`` metres.

    With ``stand`` the subject stands on the floor: the lowest sole point is brought down
    to it (a subject flexing both hips and knees squats rather than hovering), otherwise
    the shift only lifts feet that would go through the floor. The shift is smoothed so the
    root's vertical motion stays smooth (its acceleration drives the soft-tissue wobble);
    where smoothing would sink a foot the exact requirement wins.
    """
    need = clearance - min_z
    if not stand:
        need = np.maximum(0.0, need)
        if not need.any():
            return need
    # A max filter 6 sigma wide first, so the smoothed curve stays above the requirement.
    w = max(1, round(0.6 * rate))
    smooth = gaussian_filter1d(maximum_filter1d(need, size=w, mode="nearest"), 0.1 * rate)
    return np.maximum(smooth, need)
