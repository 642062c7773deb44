"""Per-frame inverse kinematics on a fitted skeleton (method step 5).

Theory of operation
-------------------
Unknowns per frame: the origin ``p_r`` of every root body and the world rotation of every
body. Internally a body's rotation is kept as ``Q_b = R_b · R0_b⁻¹`` (away from the rest
pose, world axes) and every offset is pre-rotated by ``R0_b``, so the rest pose is all
identities whatever the skeleton's rest frames are. The joints are held together *by
construction*: a child's proximal joint is its parent's transform applied to the joint's
``offset_in_parent``, so a marker is

    x_m = p_root + Σ_{e on the path root→b} Q_parent(e) s_e + Q_b (u_m - c_b)

with ``s_e = offset_in_parent(e) - offset_in_child(parent(e))`` the rest vector from one
joint to the next, ``u_m`` the marker offset and ``c_b`` the body's ``offset_in_child``.
We minimise ``Σ_m ||x_m - observed_m||² / σ_m²`` over the markers kept (``σ_m`` is the
marker's ``sd`` from calibration, floored) plus, for bodies with at most one usable marker,
``||log(L_ref⁻¹ L_b)||² / prior_sd²`` pulling the local rotation towards the previous
frame's (``L_b = Q_parent⁻¹ Q_b``). Each frame:

1. **Rigidity screen.** Pairwise distances of a body's markers are pose-independent; a
   marker inconsistent with most of its body's other markers is set aside (not used for
   the start nor the first step, re-tested against the pose later).
2. **Closed-form start.** Weighted absolute orientation (Kabsch, one batched SVD over all
   bodies) from each body's markers; then, in at most ``kabsch_passes - 1`` more passes,
   bodies that could not be solved (fewer than three non-collinear points) are solved again
   with the joints to neighbours already solved added as points. That is how a bone with
   one or two markers gets a start. Bodies left over compose the previous frame's local
   rotations onto their nearest solved ancestor. Root origins follow in closed form (the
   model is linear in ``p_root`` once the rotations are fixed).
3. **Gauss-Newton.** Parameters ``3R + 3B`` (root origins, left-multiplied world rotation
   increments ``Q_b ← exp(δ_b) Q_b``). The derivative of ``x_m`` by ``δ_a`` is
   ``-[v_ma]×`` with ``v_ma`` the chain vector of ancestor ``a`` in ``x_m``, so the normal
   matrix comes from one matrix product ``Vᵀ W V`` of the stacked chain vectors
   (``skew(a)ᵀ skew(b) = (a·b) I - b aᵀ``); the gradient from one more. A small relative
   damping keeps unobservable directions at rest. Every step re-tests all seen markers
   against the current pose: a marker whose residual exceeds
   ``max(reject_k σ_m, reject_min)`` is rejected (and reported); one that fits again is
   taken back. A frame stops when the last step was below ``tol_rot``/``tol_pos`` and the
   set of kept markers did not change.

Live and batch give identical results: the batch runs the very same array code with frames
stacked on a leading axis, and a frame reads the previous frame's pose *only* when it needs
a prior (a body with at most one usable marker, a body without a start, a tree with no
marker). The batch first solves every frame as if independent, then re-solves, in waves of
consecutive dependants, exactly the frames that asked for the previous pose, with the
previous frame's final pose. Where the previous pose is not used it enters only through
``np.where`` selections or exact zero weights, so it cannot change a single bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from solver.errors import BadInputError
from solver.pose import FROM_PRIOR, HELD, OUTLIER_REJECTED, SOLVED_FROM_MARKERS, PoseFrame, Poses
from solver.rotations import EPS, matrix_from_quat, quat_from_matrix, vee_skew_part
from solver.skeleton import Skeleton

F64 = NDArray[np.float64]
Bool = NDArray[np.bool_]

__all__ = [
    "IKSettings",
    "PoseSolver",
    "marker_order",
    "solve_take",
    "to_skeleton_order",
]

_MAX_ABS = 1.0e4  # metres; coordinates beyond are treated as missing (garbage, not a marker)


@dataclass(frozen=True)
class IKSettings:
    """Settings of :class:`PoseSolver`; the defaults suit human-scale optical mocap.

    Attributes
    ----------
    sd_floor : lower bound (m) on a marker's ``sd`` when weighting: a calibration can report
        an sd below the camera noise, which would make one marker dominate.
    reject_k, reject_min : a seen marker is rejected when its residual exceeds
        ``max(reject_k * sd, reject_min)`` (m). Also the tolerance of the rigidity screen on
        pairwise distances (combined sd).
    prior_sd : strength (rad) of the pull towards the previous frame's local rotation for
        bodies with at most ``prior_max_markers`` usable markers.
    prior_max_markers : bodies with this many usable markers or fewer get the prior.
    max_iter : Gauss-Newton steps at most per frame.
    tol_rot, tol_pos : a frame stops when its last step was below both (rad, m) and the
        kept markers did not change. Measured on the human fixture, the error left after a
        step is about ``0.1 * step²`` (a step of 0.03 rad leaves ~1e-4 rad, ~0.05 mm at the
        hand), far below the marker noise; most frames take two steps.
    max_step : cap (rad) on one body's rotation step, a trust region against bad starts.
    huber_k : markers whose residual exceeds ``huber_k * sd`` are down-weighted (Huber
        IRLS) until the retest decides whether to reject them: a wrong marker's pull is
        bounded from the first step, while good markers keep their full weight.
    backtrack : step halvings at most when a step raises the robust cost.
    retest_step : markers are re-tested (rejected or taken back) only after a step whose
        largest rotation was below this (rad): far from the solution a good marker's
        residual is large and rejecting it would lock in the wrong pose.
    kabsch_passes : closed-form passes at most (the first from markers, each next one adds
        the joints to neighbours solved so far); passes stop as soon as one solves nothing
        new, so a chain of two-marker bodies is solved link by link.
    kabsch_min_ratio : a body's point set counts as non-collinear when the second singular
        value of its covariance exceeds this fraction of the first.
    damping : Levenberg term added to the normal matrix diagonal (1/rad², 1/m², against
        marker weights of 1/sd² ~ 1e5-1e6 per metre²): keeps directions no marker or prior
        constrains (a body spinning about the line through its joint and single marker
        without a prior) at rest instead of singular.
    chunk : frames per batched block in :meth:`PoseSolver.solve_take` (memory vs speed).
    """

    sd_floor: float = 0.001
    reject_k: float = 5.0
    reject_min: float = 0.012
    prior_sd: float = 0.15
    prior_max_markers: int = 1
    max_iter: int = 6
    tol_rot: float = 0.03
    tol_pos: float = 1e-3
    max_step: float = 0.8
    retest_step: float = 0.15
    huber_k: float = 3.0
    backtrack: int = 4
    kabsch_passes: int = 32
    kabsch_min_ratio: float = 0.01
    damping: float = 1e-6
    chunk: int = 512

    def __post_init__(self) -> None:
        for name in (
            "sd_floor",
            "reject_k",
            "reject_min",
            "prior_sd",
            "max_step",
            "retest_step",
            "huber_k",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise BadInputError(f"IKSettings.{name} must be a positive number, got {v!r}")
        if self.max_iter < 1 or self.kabsch_passes < 1 or self.chunk < 1:
            raise BadInputError("IKSettings.max_iter, kabsch_passes and chunk must be >= 1")


# ---------------------------------------------------------------------- label order
def marker_order(skeleton: Skeleton, labels: Sequence[str]) -> NDArray[np.intp]:
    """For each skeleton marker, its column in ``labels`` (-1 where ``labels`` lacks it).

    Raises :class:`BadInputError` when ``labels`` repeats a label or shares none with the
    skeleton (the frame is from another subject or marker set).
    """
    labels = tuple(labels)
    pos = {label: i for i, label in enumerate(labels)}
    if len(pos) != len(labels):
        dup = sorted({x for x in labels if labels.count(x) > 1})
        raise BadInputError(f"marker labels repeat: {dup[:5]}; each label must appear once")
    idx = np.array([pos.get(label, -1) for label in skeleton.marker_labels], np.intp)
    if len(idx) and not np.any(idx >= 0):
        raise BadInputError(
            f"none of the {len(labels)} marker labels is in skeleton {skeleton.id!r} "
            f"(expects e.g. {list(skeleton.marker_labels[:4])}, got e.g. {list(labels[:4])}); "
            "wrong skeleton for this recording?"
        )
    return idx


def to_skeleton_order(skeleton: Skeleton, xyz: ArrayLike, labels: Sequence[str]) -> F64:
    """Reorder marker positions ``(..., len(labels), 3)`` into the skeleton's marker order.

    Skeleton markers missing from ``labels`` come out NaN; labels the skeleton does not know
    are dropped. Returns ``(..., M, 3)`` float64.
    """
    a = _as_float(xyz, "marker positions")
    if a.ndim < 2 or a.shape[-2:] != (len(labels), 3):
        raise BadInputError(
            f"marker positions must be (..., {len(labels)}, 3) for {len(labels)} labels, "
            f"got {a.shape}"
        )
    idx = marker_order(skeleton, labels)
    out = np.take(a, np.maximum(idx, 0), axis=-2)
    out[..., idx < 0, :] = np.nan
    return out


def _as_float(x: ArrayLike, what: str) -> F64:
    try:
        return np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"{what} must be numeric, got {type(x).__name__}: {exc}") from exc


# ---------------------------------------------------------------------- the model
def _block_index(blocks: list[tuple[int, int]], P: int) -> NDArray[np.intp]:
    """Flat indices into a (P, P) matrix of the 3x3 blocks whose top-left corners are given."""
    rc = np.asarray(blocks, np.intp).reshape(-1, 2)
    i = np.arange(3)
    rows = rc[:, 0, None, None] + i[None, :, None]
    cols = rc[:, 1, None, None] + i[None, None, :]
    return (rows * P + cols).reshape(-1)


class _Model:
    """Index arrays and rest-aligned offsets derived once from a :class:`Skeleton`.

    Layout: point-like arrays are coordinate-major, ``(N, 3, n_points)``, so sums over
    points (paths of the tree, bodies' markers, subtrees) are single matrix products with
    constant 0/1 matrices built here.
    """

    def __init__(self, skel: Skeleton, st: IKSettings) -> None:
        B = len(skel.bodies)
        M = len(skel.markers)
        Jn = len(skel.joints)
        par = np.asarray(skel.parent_index)
        rest = matrix_from_quat(np.asarray(skel.rest_rotations))
        self.B, self.M, self.J = B, M, Jn
        self.parent = par
        self.rest = rest
        self.rest_identity = bool(np.allclose(rest, np.eye(3), atol=1e-12, rtol=0))
        roots = np.flatnonzero(par < 0)
        self.roots = roots
        R = len(roots)
        self.R = R
        self.P = 3 * R + 3 * B
        tree = np.zeros(B, np.intp)
        depth = np.zeros(B, np.intp)
        for b in range(B):  # set-up only; parents precede children
            if par[b] < 0:
                tree[b] = int(np.flatnonzero(roots == b)[0])
            else:
                tree[b] = tree[par[b]]
                depth[b] = depth[par[b]] + 1
        self.tree, self.depth = tree, depth
        anc = np.zeros((B, B), bool)  # anc[b, a]: a is a strict ancestor of b
        for b in range(B):
            if par[b] >= 0:
                anc[b] = anc[par[b]]
                anc[b, par[b]] = True
        self.anc = anc
        children = [np.flatnonzero(par == b) for b in range(B)]
        self.par_or_self = np.where(par >= 0, par, B)  # index into [Q, I]: roots -> identity

        # Rest-aligned offsets (every body frame turned into world axes at rest).
        pj = np.asarray(skel.proximal_joint_index)
        jp = np.zeros((B, 3))  # offset_in_parent of b's proximal joint (parent's axes)
        jc = np.zeros((B, 3))  # offset_in_child (own axes)
        for b in range(B):
            if pj[b] >= 0:
                jt = skel.joints[pj[b]]
                jp[b] = rest[par[b]] @ np.asarray(jt.offset_in_parent)
                jc[b] = rest[b] @ np.asarray(jt.offset_in_child)
        mbody = np.asarray(skel.marker_body_index).astype(np.intp)
        u = np.zeros((M, 3))
        if M:
            u = np.einsum("mij,mj->mi", rest[mbody], np.asarray(skel.marker_offsets))
        self.jp, self.jc, self.u, self.mbody = jp, jc, u, mbody
        self.mtree = tree[mbody]
        self.joint_child = np.array([skel.body_index[j.child] for j in skel.joints], np.intp)
        self.joint_child = self.joint_child.reshape(Jn)

        # Chain vectors, per body b (all turned by Q_b): the segment vector of each child c
        # (rest vector from b's proximal joint to c's: jp[c] - jc[b]), each marker
        # (u_m - jc[b]), b's origin (-jc[b]); padded with zero columns.
        cols: list[list[tuple[str, int, F64]]] = []
        for b in range(B):
            row = [("seg", int(c), jp[c] - jc[b]) for c in children[b]]
            row += [("mk", int(m), u[m] - jc[b]) for m in np.flatnonzero(mbody == b)]
            row.append(("org", b, -jc[b]))
            cols.append(row)
        Kb = max(len(r) for r in cols) + 1  # >= one zero column per body
        self.Kb = Kb
        off = np.zeros((B, 3, Kb))
        col_seg = np.full(B, Kb - 1, np.intp)  # roots: body 0's zero column
        col_marker = np.zeros(M, np.intp)
        col_origin = np.zeros(B, np.intp)
        for b, row in enumerate(cols):
            for k, (kind, i, vec) in enumerate(row):
                off[b, :, k] = vec
                {"seg": col_seg, "mk": col_marker, "org": col_origin}[kind][i] = b * Kb + k
        self.off = off
        self.col_seg, self.col_marker, self.col_origin = col_seg, col_marker, col_origin
        # path[b, c]: the segment vector of c lies on the path root -> b's proximal joint.
        path = np.zeros((B, B))
        for b in range(B):
            if par[b] >= 0:
                path[b] = path[par[b]]
                path[b, b] = 1.0
        nk = B * Kb
        npts = M + B + Jn
        pts = np.zeros((nk, npts))
        for b in range(B):
            segs = col_seg[path[b] > 0]
            pts[segs, M + b] = 1.0  # origin of b = its proximal joint + origin vector
            pts[col_origin[b], M + b] = 1.0
        for m in range(M):
            pts[col_seg[path[mbody[m]] > 0], m] = 1.0
            pts[col_marker[m], m] = 1.0
        for j in range(Jn):
            pts[col_seg[path[self.joint_child[j]] > 0], M + B + j] = 1.0
        self.pts = pts
        self.pm = np.ascontiguousarray(pts[:, :M])
        self.pts_tree = np.concatenate([self.mtree, tree, tree[self.joint_child]])

        # Normal-equation assembly by subtree moments (see _gn_step).
        sub = np.zeros((M, B))  # sub[m, b]: b is an ancestor-or-self of marker m's body
        for m in range(M):
            sub[m, mbody[m]] = 1.0
            sub[m] += anc[mbody[m]]
        self.sub = sub
        inc2 = np.zeros((M + B, B))  # marker -> its body; segment of c -> c's parent
        inc2[np.arange(M), mbody] = 1.0
        for c in range(B):
            if par[c] >= 0:
                inc2[M + c, par[c]] = 1.0
        self.inc2 = inc2
        self.col_pts = np.concatenate([col_marker, col_seg])
        # Ancestor pairs (a strict ancestor of b; c the child of a towards b).
        pa_, pb_, pc_ = [], [], []
        for b in range(B):
            c = b
            while par[c] >= 0:
                pa_.append(int(par[c]))
                pb_.append(b)
                pc_.append(c)
                c = par[c]
        self.pair_a = np.array(pa_, np.intp)
        self.pair_b = np.array(pb_, np.intp)
        self.pair_c_col = col_seg[np.array(pc_, np.intp)] if pc_ else np.zeros(0, np.intp)
        self.pair_is_parent = (self.pair_a == par[self.pair_b]).astype(np.float64)
        rot0 = 3 * R
        blocks = [(rot0 + 3 * b, rot0 + 3 * b) for b in range(B)]
        blocks += [(rot0 + 3 * a_, rot0 + 3 * b_) for a_, b_ in zip(pa_, pb_, strict=True)]
        blocks += [(rot0 + 3 * b_, rot0 + 3 * a_) for a_, b_ in zip(pa_, pb_, strict=True)]
        blocks += [(3 * tree[b], rot0 + 3 * b) for b in range(B)]
        blocks += [(rot0 + 3 * b, 3 * tree[b]) for b in range(B)]
        blocks += [(3 * r, 3 * r) for r in range(R)]
        self.h_index = _block_index(blocks, self.P)
        self._h_flat: dict[int, NDArray[np.intp]] = {}
        c2p = np.zeros((B, B))
        for c in range(B):
            if par[c] >= 0:
                c2p[c, par[c]] = 1.0
        self.c2p = c2p
        self.body_inc = np.zeros((M, B))
        self.body_inc[np.arange(M), mbody] = 1.0
        self.tree_inc = np.zeros((M, R))
        self.tree_inc[np.arange(M), self.mtree] = 1.0

        sd = np.maximum(np.asarray(skel.marker_sd, np.float64), st.sd_floor)
        self.w0 = 1.0 / sd**2
        tau = np.maximum(st.reject_k * sd, st.reject_min)
        self.hub2 = (st.huber_k * sd) ** 2
        self.tau2 = tau**2

        # Rigidity screen: marker pairs of one body, rest distance, tolerance, incidence.
        pi, pk = [], []
        for b in range(B):
            ms = np.flatnonzero(mbody == b)
            for i1 in range(len(ms)):
                for i2 in range(i1 + 1, len(ms)):
                    pi.append(int(ms[i1]))
                    pk.append(int(ms[i2]))
        self.scr_i = np.array(pi, np.intp)
        self.scr_k = np.array(pk, np.intp)
        self.scr_d0 = np.linalg.norm(u[self.scr_i] - u[self.scr_k], axis=-1)
        self.scr_tol = np.maximum(
            st.reject_k * np.hypot(sd[self.scr_i], sd[self.scr_k]), st.reject_min
        )
        inc = np.zeros((len(pi), M))
        inc[np.arange(len(pi)), self.scr_i] = 1.0
        inc[np.arange(len(pi)), self.scr_k] = 1.0
        self.scr_inc = inc

        # Kabsch slots per body: its markers, then its joints to neighbours. A slot has a
        # model point (b's rest axes, from b's origin) and, for a joint, where the neighbour
        # sees it (its rest axes, from its origin): the proximal joint is offset_in_child in
        # b and offset_in_parent in the parent; the distal joint to child c is
        # offset_in_parent of c in b and offset_in_child of c in c.
        slots: list[list[tuple[int, int, int, F64, F64]]] = []
        for b in range(B):
            srow = [(0, int(m), 0, u[m], np.zeros(3)) for m in np.flatnonzero(mbody == b)]
            if par[b] >= 0:
                srow.append((1, 0, int(par[b]), jc[b], jp[b]))
            for c in children[b]:
                srow.append((1, 0, int(c), jp[c], jc[c]))
            slots.append(srow)
        S = max(1, max(len(r) for r in slots))
        self.S = S
        kind = np.full((B, S), -1, np.int8)
        self.slot_marker = np.zeros((B, S), np.intp)
        self.slot_nb = np.zeros((B, S), np.intp)
        self.slot_model = np.zeros((B, S, 3))
        self.slot_nb_off = np.zeros((B, S, 3))
        for b, srow in enumerate(slots):
            for k, (kd, m, nb, model, nboff) in enumerate(srow):
                kind[b, k] = kd
                self.slot_marker[b, k] = m
                self.slot_nb[b, k] = nb
                self.slot_model[b, k] = model
                self.slot_nb_off[b, k] = nboff
        self.slot_is_marker = kind == 0
        self.slot_is_joint = kind == 1
        self.slot_model_T = np.ascontiguousarray(np.swapaxes(self.slot_model, -1, -2))
        # Nearest solved ancestor: score ancestors by depth so argmax picks the deepest.
        self.anc_score = anc * (depth[None, :] + 1.0)

    def h_flat(self, n: int) -> NDArray[np.intp]:
        """Flat indices of the normal-matrix blocks in an (n, P, P) stack (cached for the
        live size and the chunk size: one scatter per step instead of a strided one)."""
        idx = self._h_flat.get(n)
        if idx is None:
            idx = (np.arange(n)[:, None] * (self.P * self.P) + self.h_index[None]).reshape(-1)
            if len(self._h_flat) < 4:
                self._h_flat[n] = idx
        return idx


# Linear map from a vector (3,) to the 9 entries of -skew(v) (row-major).
_NEG_SKEW = np.einsum("ijk->kij", EPS).reshape(3, 9)


# ---------------------------------------------------------------------- the frame solver
@dataclass
class _Ref:
    """The previous pose as seen by a block of frames (leading axis N, or broadcast)."""

    Q: F64  # (N, B, 3, 3)
    p: F64  # (N, 3, R)
    valid: Bool  # (N, R)


@dataclass
class _Result:
    Q: F64
    p: F64
    valid: Bool
    uses_ref: Bool
    out: dict[str, NDArray[Any]] = field(default_factory=dict)


def _fk(md: _Model, Q: F64, p: F64) -> tuple[F64, F64]:
    """Forward kinematics for rotations Q (n, B, 3, 3) and root origins p (n, 3, R).

    Returns the chain vectors (n, 3, B*Kb) and every point (n, 3, M + B + J): markers,
    body origins, joints. Products are per frame (broadcast ``matmul``), so a frame gives
    the same bits whatever else is in the block.
    """
    n = Q.shape[0]
    VT = (Q @ md.off).transpose(0, 2, 1, 3).reshape(n, 3, md.B * md.Kb)
    return VT, VT @ md.pts + np.take(p, md.pts_tree, axis=2)


def _cayley(v: F64) -> F64:
    """Rotation matrices ``(I - [v/2]x)⁻¹ (I + [v/2]x)`` for steps v (..., 3), radians.

    A retraction (equal to ``exp_so3`` to second order), exactly orthonormal to rounding for
    any step, and cheaper than Rodrigues (no trigonometry): the quaternion ``(v/2, 1)``.
    """
    h = 0.5 * v
    n2 = (h * h).sum(-1)
    k = 2.0 / (1.0 + n2)
    kh = h * k[..., None]
    out = kh[..., :, None] * h[..., None, :]
    out += (kh @ _SKEW9).reshape(out.shape)
    out += (1.0 - k * n2)[..., None, None] * _EYE
    return out


_EYE = np.eye(3)
_EYE.setflags(write=False)
_SKEW9 = -_NEG_SKEW  # v @ _SKEW9 = skew(v) row-major


def _kabsch(a: F64, y: F64, w: F64, min_ratio: float) -> tuple[F64, F64, Bool]:
    """Weighted absolute orientation, batched: model points ``a`` onto observed ``y``.

    a, y : (..., S, 3); w : (..., S) weights, 0 for absent points.
    Returns rotation (..., 3, 3), origin (..., 3) with ``y ≈ origin + R a``, and whether the
    point set determined the rotation (three or more points, not collinear).
    """
    sw = w.sum(-1)
    ok = (w > 0).sum(-1) >= 3
    wn = w / np.where(sw > 0, sw, 1.0)[..., None]
    abar = wn[..., None, :] @ a  # (..., 1, 3)
    ybar = wn[..., None, :] @ y
    H = np.swapaxes(a * wn[..., None], -1, -2) @ y - np.swapaxes(abar, -1, -2) * ybar
    U, s, Vt = np.linalg.svd(H)
    U[..., :, 2] *= np.sign(np.linalg.det(U @ Vt))[..., None]
    R = np.swapaxes(U @ Vt, -1, -2)
    ok &= s[..., 1] > min_ratio * s[..., 0]
    origin = ybar[..., 0, :] - (abar @ np.swapaxes(R, -1, -2))[..., 0, :]
    return R, origin, ok


def _start(md: _Model, st: IKSettings, x0: F64, usable: Bool, ref: _Ref) -> tuple[F64, Bool]:
    """Closed-form start (rotations only): Kabsch passes, then the previous pose's local
    rotations for what is left. Returns Q (N, B, 3, 3) and which frames used ``ref``."""
    N, B = x0.shape[0], md.B
    ys = np.take(x0, md.slot_marker, axis=1)  # (N, B, S, 3) marker slots
    wm = np.take(usable, md.slot_marker, axis=1) & md.slot_is_marker
    Q, org, solved = _kabsch(md.slot_model, ys, wm.astype(np.float64), st.kabsch_min_ratio)
    for _ in range(min(st.kabsch_passes, md.B) - 1):
        n_i, b_i = np.nonzero(~solved)
        if n_i.size == 0:
            break
        nb = md.slot_nb[b_i]  # (L, S)
        n_col = n_i[:, None]
        nbs = solved[n_col, nb] & md.slot_is_joint[b_i]
        if not nbs.any():
            break
        jw = (md.slot_nb_off[b_i][:, :, None, :] @ np.swapaxes(Q[n_col, nb], -1, -2))[..., 0, :]
        y = np.where(nbs[..., None], jw + org[n_col, nb], ys[n_i, b_i])
        Rk, ok_org, ok = _kabsch(
            md.slot_model[b_i], y, (wm[n_i, b_i] | nbs) * 1.0, st.kabsch_min_ratio
        )
        n_ok, b_ok = n_i[ok], b_i[ok]
        Q[n_ok, b_ok] = Rk[ok]
        org[n_ok, b_ok] = ok_org[ok]
        solved[n_ok, b_ok] = True
    uses_ref = np.zeros(N, bool)
    if not solved.all():
        # Q_b = Q_s · Q_ref_s⁻¹ · Q_ref_b for the nearest solved ancestor s (Q_ref_b when
        # none is solved): the previous frame's local rotations below s.
        need = ~solved
        uses_ref = need.any(-1)
        score = np.where(solved[:, None, :], md.anc_score[None], 0.0)
        s_idx = np.argmax(score, axis=-1)  # (N, B)
        has_s = score.max(-1) > 0
        n_ix = np.arange(N)[:, None]
        refQ = np.broadcast_to(ref.Q, (N, B, 3, 3))
        comp = Q[n_ix, s_idx] @ np.swapaxes(refQ[n_ix, s_idx], -1, -2) @ refQ
        Q = np.where(need[..., None, None], np.where(has_s[..., None, None], comp, refQ), Q)
    return Q, uses_ref


def _solve_block(md: _Model, st: IKSettings, x: F64, ref: _Ref) -> _Result:
    """Solve N frames (x: (N, M, 3), NaN = missing) given each frame's previous pose."""
    N = x.shape[0]
    B, M, R = md.B, md.M, md.R
    with np.errstate(invalid="ignore"):
        vis = (np.abs(x) < _MAX_ABS).all(-1)  # NaN compares False
    x0 = np.where(vis[..., None], x, 0.0)
    xT = x0.transpose(0, 2, 1)  # (N, 3, M)

    # 1. rigidity screen: pairwise distances within a body do not depend on the pose.
    usable = vis
    if md.scr_i.size:
        dv = np.take(x0, md.scr_i, axis=1) - np.take(x0, md.scr_k, axis=1)
        dev = np.abs(np.sqrt((dv * dv).sum(-1)) - md.scr_d0)
        both = np.take(vis, md.scr_i, axis=1) & np.take(vis, md.scr_k, axis=1)
        good = both & (dev <= md.scr_tol)
        nbad = (both & ~good) @ md.scr_inc
        usable = vis & ~((nbad > 0) & (nbad >= good @ md.scr_inc))

    # 2. closed-form start; root origins by linear least squares given the rotations.
    Q, uses_ref = _start(md, st, x0, usable, ref)
    VT, pts = _fk(md, Q, np.zeros((N, 3, R)))
    wst = np.where(usable, md.w0, 0.0)
    sw = wst @ md.tree_inc  # (N, R)
    if not (sw > 0).all():  # the screen left a tree nothing: start from all it has seen
        wst = np.where((sw <= 0)[:, md.mtree] & vis, md.w0, wst)
        sw = wst @ md.tree_inc
    p = (
        ((xT - pts[:, :, :M]) * wst[:, None, :])
        @ md.tree_inc
        / np.where(sw > 0, sw, 1.0)[:, None, :]
    )
    held = sw <= 0  # (N, R): the tree has no marker at all this frame
    if held.any():
        uses_ref |= held.any(-1)
        p = np.where(held[:, None, :], ref.p, p)
    held_b = held[:, md.tree]

    # 3. Gauss-Newton (IRLS with Huber weights, backtracking on the robust cost) on the
    # frames still going (``a``; None = all of them, in order).
    pts = pts + np.take(p, md.pts_tree, axis=2)
    r = xT - pts[:, :, :M]
    e2 = (r * r).sum(1)
    inl = usable
    iters = np.zeros(N, np.int64)
    prior_body = np.zeros((N, B), bool)
    a: NDArray[np.intp] | None = None
    Qa, pa, va, xa, hb, ia, ita = Q, p, vis, xT, held_b, inl, iters
    refQ = ref.Q
    lam_p = 1.0 / st.prior_sd**2
    pts_f = pts
    for it in range(st.max_iter):
        n = Qa.shape[0]
        f = np.minimum(1.0, np.sqrt(md.hub2 / np.maximum(e2, 1e-300)))
        w = np.where(ia, md.w0 * f, 0.0)
        pb = (ia @ md.body_inc <= st.prior_max_markers) & ~hb
        lam = e_pr = None
        if pb.any():
            anyp = pb.any(-1)
            if a is None:
                uses_ref |= anyp
            else:
                uses_ref[a] |= anyp
            lam = np.where(pb, lam_p, 0.0)
            e_pr = _prior_err(md, Qa, refQ)
        step = _gn_step(md, Qa, VT, r, w, lam, e_pr, st.damping)
        dp = step[:, : 3 * R].reshape(n, R, 3).transpose(0, 2, 1)
        dr = step[:, 3 * R :].reshape(n, B, 3)
        ang = np.sqrt((dr * dr).sum(-1))
        big = ang > st.max_step
        if big.any():
            sc = np.where(big, st.max_step / np.where(big, ang, 1.0), 1.0)
            dr = dr * sc[..., None]
            ang = ang * sc
        Qn = _cayley(dr) @ Qa
        pn = pa + dp
        VTn, ptsn = _fk(md, Qn, pn)
        rn = xa - ptsn[:, :, :M]
        e2n = (rn * rn).sum(1)
        e_n = None if lam is None else _prior_err(md, Qn, refQ)
        # Large steps (far from the solution, or pulled by a wrong marker) are checked
        # against the robust cost; small ones are in Gauss-Newton's quadratic regime.
        check = ang.max(-1) > st.retest_step
        worse = check
        if check.any():
            cost0 = _cost(md, e2, f, ia, lam, e_pr)
            worse = check & (_cost(md, e2n, None, ia, lam, e_n) > cost0)
        if worse.any():
            # Backtrack: halve the step of the frames whose robust cost rose (a large
            # residual makes plain Gauss-Newton overshoot); no descent at all = done.
            scale = np.ones(n)
            for _ in range(st.backtrack):
                wi = np.flatnonzero(worse)
                scale[wi] *= 0.5
                s_ = scale[wi]
                Qn[wi] = _cayley(dr[wi] * s_[:, None, None]) @ Qa[wi]
                pn[wi] = pa[wi] + dp[wi] * s_[:, None, None]
                VTn[wi], ptsn[wi] = _fk(md, Qn[wi], pn[wi])
                rn[wi] = xa[wi] - ptsn[wi][:, :, :M]
                e2n[wi] = (rn[wi] * rn[wi]).sum(1)
                ew = None
                if lam is not None:
                    ew = _prior_err(md, Qn[wi], refQ if refQ.shape[0] == 1 else refQ[wi])
                    e_n[wi] = ew
                still = _cost(md, e2n[wi], None, ia[wi], None if lam is None else lam[wi], ew)
                worse[wi] = still > cost0[wi]
                if not worse.any():
                    break
            if worse.any():  # keep the old pose of frames that found no descent
                wi = np.flatnonzero(worse)
                Qn[wi], pn[wi], VTn[wi], ptsn[wi], rn[wi], e2n[wi] = (
                    Qa[wi], pa[wi], VT[wi], pts[wi], r[wi], e2[wi]
                )  # fmt: skip
                scale[wi] = 0.0
            ang = ang * scale[:, None]
            dp = dp * scale[:, None, None]
        Qa, pa, VT, pts, r, e2 = Qn, pn, VTn, ptsn, rn, e2n
        ita = ita + 1
        amax = ang.max(-1)
        # Re-test the markers only once the pose has settled: far from the solution good
        # markers have large residuals, and rejecting them would lock in the wrong pose.
        settled = amax < st.retest_step
        new = np.where(settled[:, None], va & (e2 < md.tau2), ia)
        done = (amax < st.tol_rot) & (np.abs(dp).max(axis=(1, 2)) < st.tol_pos)
        done &= ~(new != ia).any(-1)
        ia = new
        if it == st.max_iter - 1:
            done[:] = True
        if done.all() and a is None:
            Q, p, inl, iters, prior_body, pts_f = Qa, pa, ia, ita, pb, pts
            break
        if a is None:  # first split: materialise the per-frame results
            a = np.arange(N)
            inl = inl.copy()
            Q = Q.copy()
            p = p.copy()
            pts_f = np.empty_like(pts)
        if done.any():
            d = a[done]
            Q[d], p[d], inl[d], iters[d], prior_body[d], pts_f[d] = (
                Qa[done], pa[done], ia[done], ita[done], pb[done], pts[done]
            )  # fmt: skip
            keep = ~done
            if not keep.any():
                break
            a = a[keep]
            Qa, pa, va, xa, hb, ia, ita = (
                Qa[keep], pa[keep], va[keep], xa[keep], hb[keep], ia[keep], ita[keep]
            )  # fmt: skip
            VT, pts, r, e2 = VT[keep], pts[keep], r[keep], e2[keep]
            refQ = ref.Q[a]

    # 4. outputs.
    pts = pts_f.transpose(0, 2, 1)  # (N, M + B + J, 3)
    d3 = x0 - pts[:, :M]
    e2 = (d3 * d3).sum(-1)
    rejected = vis & ~inl
    ninl = inl @ md.body_inc
    err = np.sqrt((np.where(inl, e2, 0.0) @ md.body_inc) / np.where(ninl > 0, ninl, 1.0))
    err[ninl <= 0] = np.nan
    flags = (
        (ninl >= 2) * SOLVED_FROM_MARKERS
        | prior_body * FROM_PRIOR
        | (rejected @ md.body_inc > 0) * OUTLIER_REJECTED
        | held_b * (HELD | FROM_PRIOR)
    ).astype(np.uint8)
    valid = ~held | ref.valid
    Qx = np.concatenate([Q, np.broadcast_to(_EYE, (N, 1, 3, 3))], axis=1)
    rot = np.concatenate(
        [Q if md.rest_identity else Q @ md.rest, np.swapaxes(Qx[:, md.par_or_self], -1, -2) @ Q],
        axis=1,
    )
    quats = quat_from_matrix(rot)
    out: dict[str, NDArray[Any]] = {
        "body_positions": pts[:, M : M + B],
        "body_rotations": quats[:, :B],
        "local_rotations": quats[:, B:],
        "joint_positions": pts[:, M + B :],
        "root_positions": p.transpose(0, 2, 1),
        "err": err,
        "flags": flags,
        "rejected": rejected,
        "n_used": inl.sum(-1),
        "iterations": iters,
    }
    if not valid.all():  # a held tree with no pose ever solved: nothing to say
        bad = ~valid[:, md.tree]
        for k in ("body_positions", "body_rotations", "local_rotations"):
            out[k] = np.where(bad[..., None], np.nan, out[k])
        out["joint_positions"] = np.where(
            bad[:, md.joint_child][..., None], np.nan, out["joint_positions"]
        )
        out["root_positions"] = np.where(~valid[..., None], np.nan, out["root_positions"])
    return _Result(Q=Q, p=p, valid=valid, uses_ref=uses_ref, out=out)


def _prior_err(md: _Model, Q: F64, refQ: F64) -> F64:
    """Prior residuals (n, B, 3): ``Q_b vee(L_ref⁻¹ L_b)``, the local rotation's departure
    from the previous frame's, in world axes (its norm is that of ``vee(L_ref⁻¹ L_b)``)."""
    n = Q.shape[0]
    ex = np.broadcast_to(_EYE, (n, 1, 3, 3))
    rq = np.broadcast_to(refQ, Q.shape)
    Qx = np.concatenate([Q, ex], axis=1)
    Rx = np.concatenate([rq, ex], axis=1)
    L = np.swapaxes(np.take(Qx, md.par_or_self, axis=1), -1, -2) @ Q
    Lr = np.swapaxes(np.take(Rx, md.par_or_self, axis=1), -1, -2) @ rq
    return (Q @ vee_skew_part(np.swapaxes(Lr, -1, -2) @ L)[..., None])[..., 0]


def _cost(md: _Model, e2: F64, f: F64 | None, ia: Bool, lam: F64 | None, e_pr: F64 | None) -> F64:
    """Robust cost per frame: Huber on the kept markers' residuals (in units of sd²) plus
    the prior. ``f`` (the Huber weight factor of ``e2``) is recomputed when omitted."""
    if f is None:
        f = np.minimum(1.0, np.sqrt(md.hub2 / np.maximum(e2, 1e-300)))
    rho = np.where(f < 1.0, 2.0 * e2 * f - md.hub2, e2)
    c = np.where(ia, rho, 0.0) @ md.w0
    if lam is not None and e_pr is not None:
        c = c + ((e_pr * e_pr).sum(-1) * lam).sum(-1)
    return c


def _gn_step(
    md: _Model,
    Q: F64,
    VT: F64,
    r: F64,
    w: F64,
    lam: F64 | None,
    e_pr: F64 | None,
    damping: float,
) -> F64:
    """One Gauss-Newton step for n frames: returns (n, P) = [root origins (R, 3), δ (B, 3)].

    With ``v_ma`` the chain vector of rotation ``a`` in marker ``m`` (zero unless ``a`` is
    an ancestor-or-self of the marker's body), the normal blocks are
    ``H_ab = Σ_m w_m ((v_ma·v_mb) I - v_mb v_maᵀ)``. For an ancestor ``a`` of ``b``,
    ``v_ma`` is the same segment vector ``s_c`` for every marker below ``b`` (``c`` the child
    of ``a`` towards ``b``), so every block needs only per-body subtree moments: the weight
    ``W_b``, the first moment ``S_b = Σ w v_mb`` and second ``T_b = Σ w v_mb v_mbᵀ``, each
    a sum of a body's own markers and its children's segment vectors weighted by their
    subtree weights: O(M + B) per frame instead of O(M B²).
    """
    n = Q.shape[0]
    B, M, R, P = md.B, md.M, md.R, md.P
    Wsub = w @ md.sub  # (n, B)
    pts = np.take(VT, md.col_pts, axis=2)  # (n, 3, M + B): marker vectors, then segment vectors
    wp = pts * np.concatenate([w, Wsub], axis=-1)[:, None, :]
    wr = r * w[:, None, :]
    Rsub = wr @ md.sub  # (n, 3, B) weighted residual sums over subtrees
    y = np.concatenate([wr, Rsub], axis=-1)
    # One product gives S (3), T (9) and the gradient (3) per body.
    z = (
        np.concatenate(
            [
                wp,
                (wp[:, :, None, :] * pts[:, None, :, :]).reshape(n, 9, -1),
                pts[:, (1, 2, 0)] * y[:, (2, 0, 1)] - pts[:, (2, 0, 1)] * y[:, (1, 2, 0)],
            ],
            axis=1,
        )
        @ md.inc2
    )  # (n, 15, B)
    S = z[:, :3]
    Tt = z[:, 3:12].transpose(0, 2, 1).reshape(n, B, 3, 3)
    dsum = Tt[..., 0, 0] + Tt[..., 1, 1] + (Tt[..., 2, 2] + damping)  # (n, B)
    if lam is not None:
        dsum = dsum + lam + lam @ md.c2p
    sc = np.take(VT, md.pair_c_col, axis=2)  # (n, 3, L)
    Sb = np.take(S, md.pair_b, axis=2)
    pdot = (sc * Sb).sum(1)
    if lam is not None:
        pdot = pdot - lam[:, md.pair_b] * md.pair_is_parent
    pair = pdot[..., None, None] * _EYE - (Sb[:, :, None, :] * sc[:, None, :, :]).transpose(
        0, 3, 1, 2
    )
    rr = (S.transpose(0, 2, 1) @ _NEG_SKEW).reshape(n, B, 3, 3)  # -skew(S_a)
    blk = np.concatenate(
        [
            dsum[..., None, None] * _EYE - Tt,
            pair,
            np.swapaxes(pair, -1, -2),
            rr,
            np.swapaxes(rr, -1, -2),
            ((w @ md.tree_inc) + damping)[..., None, None] * _EYE,
        ],
        axis=1,
    )
    H = np.zeros(n * P * P)
    H[md.h_flat(n)] = blk.reshape(-1)
    H = H.reshape(n, P, P)
    g = np.concatenate(
        [
            Rsub[:, :, md.roots].transpose(0, 2, 1).reshape(n, 3 * R),
            z[:, 12:].transpose(0, 2, 1).reshape(n, 3 * B),
        ],
        axis=-1,
    )
    if lam is not None and e_pr is not None:
        # The prior residual e_b has Jacobian +I at b and -I at b's parent: the gradient
        # gets -λe at b and +λe at the parent.
        le = e_pr * lam[..., None]
        g[:, 3 * R :] -= (le - md.c2p.T @ le).reshape(n, 3 * B)
    return np.linalg.solve(H, g[..., None])[..., 0]


# ---------------------------------------------------------------------- public API
class PoseSolver:
    """Live and batch pose solving on one fitted :class:`Skeleton`.

    Holds the previous frame's pose (the prior for bodies that are not seen enough).
    ``solve_frame`` solves one frame; ``solve_take`` solves many frames and gives exactly
    what feeding them one by one to ``solve_frame`` would, state included.

    Parameters
    ----------
    skeleton : the fitted skeleton (already validated by its constructor).
    settings : :class:`IKSettings`; defaults when omitted.

    Examples
    --------
    >>> solver = PoseSolver(skeleton)                       # doctest: +SKIP
    >>> frame = solver.solve_frame(xyz)   # xyz: (M, 3) m, skeleton marker order, NaN missing
    >>> frame.joint_positions            # (J, 3)
    """

    def __init__(self, skeleton: Skeleton, settings: IKSettings | None = None) -> None:
        if not isinstance(skeleton, Skeleton):
            raise BadInputError(f"PoseSolver needs a Skeleton, got {type(skeleton).__name__}")
        self.skeleton = skeleton
        self.settings = settings or IKSettings()
        self._md = _Model(skeleton, self.settings)
        self.reset()

    # -- state
    def reset(self) -> None:
        """Forget the previous pose (the next frame starts from the rest pose as its prior)."""
        md = self._md
        self._Q = np.broadcast_to(np.eye(3), (md.B, 3, 3)).copy()
        self._p = np.zeros((3, md.R))
        self._valid = np.zeros(md.R, bool)

    @property
    def n_markers(self) -> int:
        return self._md.M

    def order(self, labels: Sequence[str]) -> Callable[[ArrayLike], F64]:
        """A function reordering ``(..., len(labels), 3)`` arrays into skeleton order.

        Computes the index map once; use it on every frame of a stream with fixed labels.
        """
        idx = marker_order(self.skeleton, labels)
        miss = idx < 0
        take = np.maximum(idx, 0)
        n = len(labels)

        def reorder(xyz: ArrayLike) -> F64:
            a = _as_float(xyz, "marker positions")
            if a.ndim < 2 or a.shape[-2:] != (n, 3):
                raise BadInputError(f"expected (..., {n}, 3) marker positions, got {a.shape}")
            out = np.take(a, take, axis=-2)
            out[..., miss, :] = np.nan
            return out

        return reorder

    # -- solving
    def _check(self, x: F64, lead: int) -> F64:
        M = self._md.M
        if x.ndim != lead + 2 or x.shape[-2:] != (M, 3):
            want = "(M, 3)" if lead == 0 else "(T, M, 3)"
            raise BadInputError(
                f"markers must be {want} with M = {M} in skeleton {self.skeleton.id!r} marker "
                f"order, got shape {x.shape}; use PoseSolver.order(labels) or "
                "to_skeleton_order() to map a labelled frame"
            )
        return x

    def solve_frame(self, xyz: ArrayLike) -> PoseFrame:
        """Solve one frame and remember it as the prior of the next.

        Parameters
        ----------
        xyz : (M, 3) marker positions, metres, native frame, in ``skeleton.marker_labels``
            order; NaN (or inf) where a marker was not seen.

        Returns
        -------
        PoseFrame; a frame without any usable marker repeats the previous pose flagged
        ``HELD`` (NaN before any pose was ever solved). Raises :class:`BadInputError` for
        a wrong shape or non-numeric input.
        """
        x = self._check(_as_float(xyz, "marker positions"), 0)
        ref = _Ref(Q=self._Q[None], p=self._p[None], valid=self._valid[None])
        res = _solve_block(self._md, self.settings, x[None], ref)
        self._Q, self._p, self._valid = res.Q[0], res.p[0], res.valid[0]
        o = res.out
        return PoseFrame(
            body_positions=o["body_positions"][0],
            body_rotations=o["body_rotations"][0],
            local_rotations=o["local_rotations"][0],
            joint_positions=o["joint_positions"][0],
            root_positions=o["root_positions"][0],
            err=o["err"][0],
            flags=o["flags"][0],
            rejected=o["rejected"][0],
            n_used=int(o["n_used"][0]),
            iterations=int(o["iterations"][0]),
        )

    def solve_take(
        self,
        markers: ArrayLike,
        frame: ArrayLike | None = None,
        time: ArrayLike | None = None,
        rate: float | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> Poses:
        """Solve a take; identical to calling :meth:`solve_frame` on each frame in turn.

        Parameters
        ----------
        markers : (T, M, 3) metres, skeleton marker order, NaN where not seen.
        frame, time : (T,) frame numbers and times (s); default ``arange(T)`` and
            ``frame / rate`` (``rate`` default 1).
        progress : called as ``progress(done, total)`` after each block of frames.

        Frames are solved in blocks of ``settings.chunk``: every frame first as if it did not
        depend on the previous one (one vectorised pass), then the frames that did need the
        previous pose are solved again, in waves, from their predecessor's final pose.
        """
        x = self._check(_as_float(markers, "markers"), 1)
        T = x.shape[0]
        md = self._md
        fr = np.arange(T, dtype=np.int64) if frame is None else np.asarray(frame, np.int64)
        tm = fr / float(rate or 1.0) if time is None else np.asarray(time, np.float64)
        if fr.shape != (T,) or tm.shape != (T,):
            raise BadInputError(f"frame and time must have {T} entries")
        keys = (
            "body_positions",
            "body_rotations",
            "local_rotations",
            "joint_positions",
            "root_positions",
            "err",
            "flags",
            "rejected",
            "n_used",
            "iterations",
        )
        outs: dict[str, list[NDArray[Any]]] = {k: [] for k in keys}
        ch = self.settings.chunk
        for s0 in range(0, T, ch):
            blk = self._solve_chunk(x[s0 : s0 + ch])
            for k in keys:
                outs[k].append(blk[k])
            if progress is not None:
                progress(min(T, s0 + ch), T)
        cat = {k: (np.concatenate(v, 0) if v else _empty(k, md)) for k, v in outs.items()}
        return Poses(
            body_names=self.skeleton.body_names,
            joint_names=self.skeleton.joint_names,
            root_names=self.skeleton.roots,
            marker_labels=self.skeleton.marker_labels,
            frame=fr,
            time=tm,
            **cat,
        )

    def _solve_chunk(self, x: F64) -> dict[str, NDArray[Any]]:
        md, st = self._md, self.settings
        n = x.shape[0]
        placeholder = _Ref(
            Q=np.broadcast_to(self._Q, (n, md.B, 3, 3)),
            p=np.broadcast_to(self._p, (n, 3, md.R)),
            valid=np.broadcast_to(self._valid, (n, md.R)),
        )
        # Frame 0 of the chunk sees the true previous pose; the others a stand-in that is
        # only read by frames that will be solved again below.
        res = _solve_block(md, st, x, placeholder)
        Q, p, valid, out = res.Q, res.p, res.valid, res.out
        pending = res.uses_ref.copy()
        pending[0] = False
        while pending.any():
            ready = pending & ~np.concatenate([[False], pending[:-1]])
            t = np.flatnonzero(ready)
            ref = _Ref(Q=Q[t - 1], p=p[t - 1], valid=valid[t - 1])
            r2 = _solve_block(md, st, x[t], ref)
            Q[t], p[t], valid[t] = r2.Q, r2.p, r2.valid
            for k, v in r2.out.items():
                out[k][t] = v
            pending[t] = False
        self._Q, self._p, self._valid = Q[-1].copy(), p[-1].copy(), valid[-1].copy()
        return out


def _empty(key: str, md: _Model) -> NDArray[Any]:
    shapes = {
        "body_positions": ((0, md.B, 3), np.float64),
        "body_rotations": ((0, md.B, 4), np.float64),
        "local_rotations": ((0, md.B, 4), np.float64),
        "joint_positions": ((0, md.J, 3), np.float64),
        "root_positions": ((0, md.R, 3), np.float64),
        "err": ((0, md.B), np.float64),
        "flags": ((0, md.B), np.uint8),
        "rejected": ((0, md.M), np.bool_),
        "n_used": ((0,), np.int64),
        "iterations": ((0,), np.int64),
    }
    shape, dt = shapes[key]
    return np.zeros(shape, dt)


def solve_take(
    skeleton: Skeleton,
    markers: ArrayLike,
    labels: Sequence[str] | None = None,
    settings: IKSettings | None = None,
    **kw: Any,
) -> Poses:
    """Solve a whole take with a fresh :class:`PoseSolver` (convenience).

    ``markers`` (T, L, 3) metres; when ``labels`` is given the columns are mapped to the
    skeleton's marker order first (unknown labels dropped, missing ones NaN). Extra keyword
    arguments go to :meth:`PoseSolver.solve_take`.
    """
    if labels is not None:
        markers = to_skeleton_order(skeleton, markers, labels)
    return PoseSolver(skeleton, settings).solve_take(markers, **kw)
