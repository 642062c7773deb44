"""Step 4 of the method: project markers and joints onto a rigid skeleton, body by body.

Each body's point set is its markers plus its joints' per-frame trajectories (from the
refit of step 3). A generalised Procrustes average over the frames gives its rigid shape;
the shape, rotated into the rest frame's orientation, gives offsets in a body frame whose
axes are parallel to the world in the rest pose and whose origin is the proximal joint.
Bone lengths are medians over frames of joint-to-joint distances (robust to the frames
where few markers constrained a joint). Coverage of each joint's motion and whether its
centre is identifiable are read from the child's direction as seen in the parent frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.preprocess import nanmedian0
from solver.rigid_frames import kabsch, reference_shape
from solver.skeleton import Joint, Skeleton

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]

IDENTIFIABLE_DEG = 4.0  # primary angular spread below which a joint is not located
HINGE_DEG = 4.0  # secondary spread below which the joint moved as a hinge
FULL_COVERAGE_DEG = 25.0  # primary spread counted as full coverage
MIN_JOINT_MARKERS = 4
"""Points two bodies must carry between them for their joint to be located. The joint
is a point per frame held at a constant distance from each of their points: with three
(2 + 1, 1 + 1 + nothing) three spheres meet in a point for *any* radii, so the data
cannot tell one joint position from another however the subject moves. The parent's
located proximal joint can stand in as a fourth point (see :func:`locating_rounds`), but
four points leave one constraint per frame: such a joint is placed, not located."""


Rounds = list[list[tuple[int, tuple[int, ...]]]]
"""Per round, ``(edge index, the joints above it that it uses)`` (:func:`locating_rounds`)."""


def locating_rounds(edges: Sequence[tuple[int, int]], n_markers: Sequence[int]) -> Rounds:
    """Which tree joints step 3 can fit, and from what, in the order they can be fitted.

    ``edges`` are (parent, child) body pairs. Round 0 holds the joints whose two bodies
    carry :data:`MIN_JOINT_MARKERS` markers between them. The parent's proximal joint,
    once fitted, is one more point rigid on the parent (the other end of its bone): the
    hip keeps a constant distance, the femur, from the knee, so a knee between a
    one-marker thigh and a two-marker shank (Plug-in Gait's ``THI`` | ``KNE``, ``TIB``)
    has four spheres to meet and is placed in the next round, and so on out along a
    limb, as a chain is calibrated from the trunk out (placed, not located: four points
    leave one constraint per frame, and the joint stays not identifiable). Only that
    joint is borrowed, not every fitted neighbour: on the rolling take (numediart) an
    acromion body that also borrowed the shoulder below it and the chest's neck joint put
    its sternoclavicular joint 35 cm from the shoulder, and the humanoid mapper could not
    read the arm.
    Each round's entries are ``(edge index, the joints above it that it uses)``; joints in
    no round are left where step 3's markers alone put them.
    """
    proximal = {c: k for k, (_, c) in enumerate(edges)}
    located: set[int] = set()
    rounds: Rounds = []
    pending = list(range(len(edges)))
    while pending:
        this: list[tuple[int, tuple[int, ...]]] = []
        for k in pending:
            p, c = edges[k]
            h = proximal.get(p)
            helpers = (h,) if h is not None and h in located else ()
            if n_markers[p] + n_markers[c] + len(helpers) >= MIN_JOINT_MARKERS:
                this.append((k, helpers))
        if not this:
            break
        rounds.append(this)
        located.update(k for k, _ in this)
        pending = [k for k in pending if k not in located]
    return rounds


def too_few_markers(n_parent: int, n_child: int) -> str:
    """Why a joint between bodies of these marker counts cannot be located ("" if it can)."""
    if n_parent + n_child >= MIN_JOINT_MARKERS:
        return ""
    return (
        f"only {n_parent} + {n_child} markers on its two bodies: a joint needs "
        f"{MIN_JOINT_MARKERS} between them to be located (add a marker to either body)"
    )


def joint_too_few_markers(skel: Skeleton, joint: Joint) -> str:
    """:func:`too_few_markers` for a joint of a skeleton ("" when it can be located)."""
    n = [len(skel.bodies[skel.body_index[b]].markers) for b in (joint.parent, joint.child)]
    return too_few_markers(n[0], n[1])


@dataclass(frozen=True)
class BodyShape:
    """Rigid shape of one body: marker and joint offsets in the body frame."""

    marker_offsets: Array  # (m, 3)
    joint_offsets: Array  # (k, 3) in the order of ``joint_ids``
    joint_ids: tuple[int, ...]
    origin_world_rest: Array  # (3,)
    marker_sd: Array  # (m,)
    R: Array  # (T, 3, 3) world_from_shape per frame (identity where not ok)
    ok: NDArray[np.bool_]  # (T,)


def choose_rest_frame(markers: Array) -> int:
    """The frame, among those seeing the most markers, closest to the median posture."""
    seen = np.all(np.isfinite(markers), axis=2)
    count = seen.sum(axis=1)
    cand = np.flatnonzero(count >= count.max() * 0.98 - 1e-9)
    if cand.size > 2000:
        cand = cand[np.linspace(0, cand.size - 1, 2000).astype(int)]
    centred = markers[cand] - np.nanmean(markers[cand], axis=1, keepdims=True)
    med = nanmedian0(centred)
    dev = np.nansum((centred - med) ** 2, axis=(1, 2))
    return int(cand[int(np.argmin(dev))])


def fit_body_shape(
    marker_traj: Array,
    joint_traj: Array,
    joint_ids: tuple[int, ...],
    proximal: int | None,
    rest_frame: int,
) -> BodyShape:
    """Rigid shape of one body from its markers ``(T, m, 3)`` and joints ``(T, k, 3)``."""
    T, m, _ = marker_traj.shape
    pts = np.concatenate([marker_traj, joint_traj], axis=1)
    n = pts.shape[1]
    shape = reference_shape(pts)
    if shape is None:
        # No frame sees every point: anchor on the most-seen frame, fill from the others.
        cnt = np.all(np.isfinite(pts), axis=2).sum(axis=1)
        f0 = int(np.argmax(cnt))
        shape = pts[f0].copy()
        R, t, ok = kabsch(shape, pts)
        local = np.einsum("tji,tnj->tni", R[ok], pts[ok] - t[ok][:, None])
        with np.errstate(all="ignore"):
            med = np.nanmedian(local, axis=0)
        shape = np.where(np.isfinite(shape), shape, med)
        shape = shape - np.nanmean(shape, axis=0)
    if n >= 3:
        R, t, ok = kabsch(shape, pts)
    else:  # fewer than three points carry no frame
        R, t, ok = np.tile(np.eye(3), (T, 1, 1)), np.full((T, 3), np.nan), np.zeros(T, bool)
    if not ok.any():
        R = np.tile(np.eye(3), (T, 1, 1))
    # residual spread per marker (how much it wobbled on the body)
    if ok.any():
        pred = np.einsum("tij,nj->tni", R[ok], shape) + t[ok][:, None]
        res = np.linalg.norm(pred - pts[ok], axis=2)
        with np.errstate(all="ignore"):
            sd = np.sqrt(np.nanmean(res[:, :m] ** 2, axis=0))
    else:
        sd = np.full(m, np.nan)
    sd = np.where(np.isfinite(sd), np.maximum(sd, 5e-4), 2e-3)
    # orientation at rest: nearest frame with a valid body frame
    if ok.any():
        valid = np.flatnonzero(ok)
        rf = int(valid[np.argmin(np.abs(valid - rest_frame))])
        Rrest = R[rf]
        world_shape = shape @ Rrest.T
        # translate so positions equal the rest frame's observation where seen
        obs = pts[rf]
        good = np.all(np.isfinite(obs), axis=1)
        shift = (obs[good] - world_shape[good]).mean(axis=0)
        world_shape = world_shape + shift
    else:
        # Two points only (one marker and one joint): direction from the rest frame,
        # length from the median distance over frames.
        world_shape = _two_point_shape(pts, rest_frame)
    if proximal is not None:
        origin = world_shape[m + joint_ids.index(proximal)]
    else:
        origin = world_shape[:m].mean(axis=0)
    off = world_shape - origin
    return BodyShape(
        marker_offsets=off[:m],
        joint_offsets=off[m:],
        joint_ids=joint_ids,
        origin_world_rest=origin,
        marker_sd=sd,
        R=R,
        ok=ok,
    )


def _two_point_shape(pts: Array, rest_frame: int) -> Array:
    seen = np.all(np.isfinite(pts), axis=2)
    both = np.flatnonzero(seen.all(axis=1))
    if both.size == 0:
        return np.nan_to_num(pts[rest_frame])
    rf = int(both[np.argmin(np.abs(both - rest_frame))])
    base = pts[rf].copy()
    if pts.shape[1] == 2:
        lengths = np.linalg.norm(pts[both, 0] - pts[both, 1], axis=1)
        L = float(np.median(lengths))
        v = base[0] - base[1]
        nv = np.linalg.norm(v)
        if nv > 0:
            base[0] = base[1] + v / nv * L
    return base


@dataclass(frozen=True)
class JointMotion:
    """How well the calibration motion explored one joint."""

    primary_deg: float
    secondary_deg: float
    coverage: float
    identifiable: bool
    hinge_axis: Array | None  # unit, in the parent body frame (world axes at rest)


def joint_motion(
    parent_R: Array,
    parent_ok: NDArray[np.bool_],
    child_R: Array,
    child_ok: NDArray[np.bool_],
    joint: Array,
    child_points: Array,
    parent_points: Array,
    parent_rest_R: Array,
) -> JointMotion:
    """Angular spread of the child's direction seen from the parent frame.

    The spread of the unit vector joint -> child centroid, expressed in the parent frame,
    is summarised by the two singular values of its tangent-plane scatter: a joint whose
    child never swung (primary spread under ``IDENTIFIABLE_DEG``) has no determined
    centre; one whose child swung in a single plane is a hinge (the centre can slide
    along the axis, which we report instead of pretending to a point).
    """
    use_parent = parent_ok.sum() >= 10
    if use_parent:
        R, ok, pts = parent_R, parent_ok, child_points
    elif child_ok.sum() >= 10:
        R, ok, pts = child_R, child_ok, parent_points
    else:
        return _frame_free_motion(joint, child_points, parent_points)
    cen = _nanmean_points(pts)
    v = cen - joint
    good = ok & np.all(np.isfinite(v), axis=1)
    if good.sum() < 10:
        return JointMotion(0.0, 0.0, 0.0, False, None)
    loc = np.einsum("tji,tj->ti", R[good], v[good])
    u = loc / np.maximum(np.linalg.norm(loc, axis=1, keepdims=True), 1e-12)
    mean = u.mean(axis=0)
    mean /= max(float(np.linalg.norm(mean)), 1e-12)
    tang = u - np.outer(u @ mean, mean)
    s = np.linalg.svd(tang / np.sqrt(len(tang)), compute_uv=False)
    p1 = float(np.degrees(np.arcsin(min(1.0, s[0]))))
    p2 = float(np.degrees(np.arcsin(min(1.0, s[1]))))
    hinge = None
    if p2 < HINGE_DEG and p1 >= IDENTIFIABLE_DEG:
        _w, vec = np.linalg.eigh(u.T @ u)
        axis_shape = vec[:, 0]
        # to body frame axes (world axes at rest) when the parent frame was used
        axis = parent_rest_R @ axis_shape if use_parent else axis_shape
        hinge = axis / np.linalg.norm(axis)
    return JointMotion(
        primary_deg=p1,
        secondary_deg=p2,
        coverage=float(min(1.0, p1 / FULL_COVERAGE_DEG)),
        identifiable=p1 >= IDENTIFIABLE_DEG,
        hinge_axis=hinge,
    )


def _nanmean_points(pts: Array) -> Array:
    seen = np.all(np.isfinite(pts), axis=2)
    s = np.where(seen[..., None], pts, 0.0).sum(axis=1)
    k = seen.sum(axis=1)
    with np.errstate(all="ignore"):
        out = s / k[:, None]
    out[k == 0] = np.nan
    return out


def _frame_free_motion(joint: Array, child_points: Array, parent_points: Array) -> JointMotion:
    """Neither side has a rigid frame: use the range of the angle at the joint."""
    a = _nanmean_points(child_points) - joint
    b = _nanmean_points(parent_points) - joint
    good = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    if good.sum() < 10:
        return JointMotion(0.0, 0.0, 0.0, False, None)
    cosang = (a[good] * b[good]).sum(axis=1) / (
        np.linalg.norm(a[good], axis=1) * np.linalg.norm(b[good], axis=1) + 1e-12
    )
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    spread = float(np.std(ang))
    return JointMotion(
        spread, 0.0, float(min(1.0, spread / FULL_COVERAGE_DEG)), spread >= IDENTIFIABLE_DEG, None
    )
