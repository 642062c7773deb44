"""Per-frame inverse kinematics on a fitted skeleton (method step 5).

Theory of operation
-------------------
Unknowns per frame: the origin ``p_r`` of every root body and the world rotation of every
body. Internally a body's rotation is kept as ``Q_b = R_b · R0_b⁻¹`` (away from the rest
pose, world axes) and every offset is pre-rotated by ``R0_b``, so the rest pose is all
identities whatever the skeleton's rest frames are. The joints are held together *by
construction*: a child's proximal joint is its parent's transform applied to the joint's
``offset_in_parent``, so a marker is

    x_m = p_root + Σ_{c on the path root→b} Q_parent(c) s_c + Q_b (u_m - c_b)

with ``s_c = offset_in_parent(c) - offset_in_child(parent(c))`` the rest vector from one
joint to the next, ``u_m`` the marker offset and ``c_b`` the body's ``offset_in_child``.
We minimise a robust sum over the kept markers of ``||x_m - observed_m||² / σ_m²``
(``σ_m`` the marker's calibration ``sd``, floored; Huber beyond ``huber_k σ_m``) plus, for
bodies with at most one usable marker, ``||vee(T_b⁻¹ L_b)||² / prior_sd²`` pulling the local
rotation ``L_b = Q_parent⁻¹ Q_b`` towards a target ``T_b``: the last local rotation the
markers themselves determined (the closed-form start below, at the latest frame where the
body and its parent both had one). Each frame:

1. **Rigidity screen.** Distances between markers of one body do not depend on the pose;
   a marker inconsistent with at least as many of its body's markers as it agrees with is
   set aside (not used for the start nor the first steps; re-tested against the pose later).
2. **Closed-form start.** Absolute orientation (Kabsch, one batched fit over all bodies)
   from each body's markers; then passes over the bodies still unsolved (fewer than three
   non-collinear points), adding as points the joints to neighbours already solved, until a
   pass solves nothing new. That is how a bone with one or two markers gets a start. A
   root with fewer than three markers still undetermined is posed with the markers near it
   as one rigid group at their rest places (:func:`_group_start`), and the passes go on
   from it. Bodies left over take their prior targets as local rotations below their
   nearest solved ancestor. Root origins follow in closed form (the model is linear in
   ``p_root``).
3. **Gauss-Newton / IRLS.** Parameters ``3R + 3B`` (root origins, left-multiplied world
   rotation steps ``Q_b ← cayley(δ_b) Q_b``). The derivative of ``x_m`` by ``δ_a`` is
   ``-[v_ma]×`` with ``v_ma`` the chain vector of ancestor ``a`` in ``x_m``; the normal
   matrix is assembled from per-body subtree moments in O(M + B) (see :func:`_gn_step`) and
   solved densely (57 unknowns for a human: one LAPACK call per frame). A small damping
   keeps unobservable directions at rest. Steps larger than ``retest_step`` are checked
   against the robust cost and halved if it rose. Once a step is below ``retest_step`` every
   seen marker is re-tested against the pose: one whose residual exceeds
   ``max(reject_k σ_m, reject_min)`` is rejected (and reported), one that fits again is
   taken back. A frame stops when its last step was below ``tol_rot``/``tol_pos`` and its
   kept markers did not change (one or two steps for most frames).
4. **Retry of a failed frame.** A frame whose pose fits under ``retry_below`` of its seen
   markers (a body's markers all wrong together pass the rigidity screen and the pose
   compromised between the two places) is solved again, alone, with the bodies that
   break their joints set aside (:func:`_joint_screen`), and the retry kept if it fits
   more markers. Normal frames never fail.

Live and batch give the same results, and a batch is one vectorised pass. A frame takes
from the frames before it only *data*: the prior targets (closed-form local rotations,
carried forward per body) and, for a tree with no marker at all, the last pose, which it
repeats. It never takes the previous frame's *solution* as a prior: that would chain every
frame to the one before (with 3% occlusion most frames have some hand or foot down to one
marker) and force a batch to solve frame after frame. So the batch computes every frame's
closed-form start at once, carries the targets forward with a cumulative maximum over
frame indices, and runs the Gauss-Newton steps on all frames together; a frame that
converges leaves the active set. The live path is the same code with one frame; the two
differ only by the rounding of BLAS kernels chosen by array size (about 1e-15 m).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from solver.errors import BadInputError
from solver.pose import FROM_PRIOR, HELD, PoseFrame, Poses
from solver.rotations import (
    EPS,
    EYE,
    SKEW9,
    cayley,
    continue_signs,
    kabsch,
    matrix_from_quat,
    quat_from_matrix,
    vee_skew_part,
)
from solver.skeleton import Skeleton

try:  # the gufunc behind np.linalg.solve, without its per-call checks
    from numpy.linalg import _umath_linalg as _ula

    def _solve(H: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
        return _ula.solve1(H, g, signature="dd->d")  # type: ignore[no-any-return,unused-ignore]

except (ImportError, AttributeError):  # pragma: no cover - other numpy layouts

    def _solve(H: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(np.linalg.solve(H, g[..., None])[..., 0], np.float64)


F64 = NDArray[np.float64]
Bool = NDArray[np.bool_]

__all__ = [
    "IKSettings",
    "PoseSolver",
    "marker_order",
    "solve_take",
    "to_skeleton_order",
]

GROUP_DEPTH = 2  # bodies below a sparse root whose markers pose it in the group start
_MAX_ABS = 1.0e4  # metres; coordinates beyond are treated as missing (garbage, not a marker)
_NEG_SKEW = -SKEW9  # v @ _NEG_SKEW = -skew(v), row-major
_EPS9 = EPS.reshape(3, 9)  # cross(a, b)_i = _EPS9 @ vec(a_j b_k)
_add = np.add.reduce
_any = np.logical_or.reduce
_max = np.maximum.reduce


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
    retry_below : a frame whose final pose fits (within the rejection tolerance) fewer
        than this fraction of its seen markers failed, and is solved again with the joint
        screen (:func:`_joint_screen`); the retry is kept if it fits more markers.
        Measured with fitted skeletons: the Plug-in Gait walk, numediart, the 44-marker
        take and the synthetic real-skin and sparse subjects never fit below 87 % of a
        frame's markers; the 9-marker arm take fits under 80 % in 0.2 % of its frames
        (two markers of nine).
    joint_break : in that retry, a joint whose two bodies, posed from their own markers,
        put it further apart than this (m) is broken: the markers of one side are not
        where the skeleton can be (another performer's markers under these labels, a
        limb's labels swapped, a body's markers offset together). Measured on real takes
        with their fitted skeletons: at most 0.12-0.29 m (99.9th percentiles 0.11-0.29 m).
    prior_sd : strength (rad) of the pull towards the last local rotation the markers
        determined, for bodies with at most ``prior_max_markers`` usable markers.
    prior_max_markers : bodies with this many usable markers or fewer get the prior.
    max_iter : Gauss-Newton steps at most per frame.
    tol_rot, tol_pos : a frame stops when its last step was below both (rad, m) and the
        kept markers did not change. Gauss-Newton converges about quadratically from the
        closed-form start: measured on the synthetic human, stopping at 0.15 rad leaves
        0.02 mm median (0.9 mm, 0.8 degrees at the 99th percentile) against a fully
        converged solve, well inside the marker noise, and 60% of frames need one step.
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
    kabsch_min_ratio : a body's point set counts as determining its rotation when the
        second singular value of its covariance exceeds this fraction of the first (three
        points or more, not in a line).
    kabsch_refine : below this quality a body solved from its markers alone is solved again
        with the joints to its neighbours added (limb markers are often nearly in a line).
    damping : Levenberg term added to the normal matrix diagonal (1/rad², 1/m², against
        marker weights of 1/sd² ~ 1e5-1e6 per metre²): keeps directions no marker or prior
        constrains (a body spinning about the line through its joint and single marker
        without a prior) at rest instead of singular.
    chunk : frames per batched block in :meth:`PoseSolver.solve_take`: 128 keeps a block's
        arrays in cache (measured: 5,800 frames/s against 5,000 with 512).
    """

    sd_floor: float = 0.001
    retry_below: float = 0.8
    joint_break: float = 0.15
    reject_k: float = 5.0
    reject_min: float = 0.012
    prior_sd: float = 0.3
    prior_max_markers: int = 1
    max_iter: int = 6
    tol_rot: float = 0.15
    tol_pos: float = 0.01
    max_step: float = 0.8
    retest_step: float = 0.15
    huber_k: float = 3.0
    backtrack: int = 4
    kabsch_passes: int = 32
    kabsch_min_ratio: float = 1e-3
    kabsch_refine: float = 0.02
    damping: float = 1e-6
    chunk: int = 128

    def __post_init__(self) -> None:
        for name in (
            "sd_floor",
            "retry_below",
            "joint_break",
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
    """float64 view or copy of ``x`` (the solver only reads its input)."""
    try:
        return np.asarray(x, dtype=np.float64)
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
        tree = np.asarray(skel.tree_index)
        depth = np.zeros(B, np.intp)
        for b in range(B):  # set-up only; parents precede children
            if par[b] >= 0:
                depth[b] = depth[par[b]] + 1
        self.tree, self.depth = tree, depth
        anc = np.zeros((B, B), bool)  # anc[b, a]: a is a strict ancestor of b
        for b in range(B):
            if par[b] >= 0:
                anc[b] = anc[par[b]]
                anc[b, par[b]] = True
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
        path = np.asarray(skel.path_matrix)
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
        # Unknowns of each tree (its root origin, its bodies' rotations), for forests.
        self.tree_params = [
            np.concatenate(
                [
                    3 * r + np.arange(3),
                    (rot0 + 3 * np.flatnonzero(tree == r)[:, None] + np.arange(3)).ravel(),
                ]
            )
            for r in range(R)
        ]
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
        self.scr_inc_T = np.ascontiguousarray(inc.T)
        diff = inc.copy()
        diff[np.arange(len(pi)), self.scr_k] = -1.0
        self.scr_diff = diff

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
            for ch in children[b]:
                srow.append((1, 0, int(ch), jp[ch], jc[ch]))
            slots.append(srow)
        S = max(1, max(len(r) for r in slots))
        self.S = S
        slot_kind = np.full((B, S), -1, np.int8)
        self.slot_marker = np.zeros((B, S), np.intp)
        self.slot_nb = np.zeros((B, S), np.intp)
        self.slot_model = np.zeros((B, S, 3))
        self.slot_nb_off = np.zeros((B, S, 3))
        for b, srow in enumerate(slots):
            for k, (kd, m, nb, model, nboff) in enumerate(srow):
                slot_kind[b, k] = kd
                self.slot_marker[b, k] = m
                self.slot_nb[b, k] = nb
                self.slot_model[b, k] = model
                self.slot_nb_off[b, k] = nboff
        self.slot_is_marker = slot_kind == 0
        self.slot_is_joint = slot_kind == 1
        self.slot_nbj = np.where(self.slot_is_joint, self.slot_nb, B)  # B: never solved
        self.slot_static = np.concatenate([self.slot_model, self.slot_nb_off], axis=-1)
        self.roots_tree = np.arange(R)

        # Group start (_group_start) for roots their own markers can never pose (fewer
        # than three): the tree's markers near the root (GROUP_DEPTH bodies down, all of
        # them if those are fewer than three), at their rest places from the root origin.
        eye = np.broadcast_to(EYE, (1, B, 3, 3))
        rest_pts = _fk(self, eye, np.zeros((1, 3, R)))[1][0, :, :M].T  # (M, 3), Q = I, p = 0
        rows: list[tuple[int, NDArray[np.intp]]] = []
        for r in range(R):
            if int((mbody == roots[r]).sum()) >= 3:
                continue
            ms = np.flatnonzero((self.mtree == r) & (depth[mbody] - depth[roots[r]] <= GROUP_DEPTH))
            if ms.size < 3:
                ms = np.flatnonzero(self.mtree == r)
            if ms.size >= 3:
                rows.append((r, ms))
        G = max([1] + [len(ms) for _, ms in rows])
        self.grp_tree = np.array([r for r, _ in rows], np.intp)
        self.grp_root = roots[self.grp_tree] if rows else np.zeros(0, np.intp)
        self.grp_marker = np.zeros((len(rows), G), np.intp)
        self.grp_valid = np.zeros((len(rows), G), bool)
        for k, (_, ms) in enumerate(rows):
            self.grp_marker[k, : ms.size] = ms
            self.grp_valid[k, : ms.size] = True
        self.grp_model = rest_pts[self.grp_marker]  # (K, G, 3)

        # Joint screen (_joint_screen): per joint (child c, parent p), the markers of each
        # side padded to a common width, with their rest distance to the joint.
        ec = np.flatnonzero(par >= 0)
        ep = par[ec]
        self.scr_child, self.scr_parent = ec, ep
        width = max([1] + [int((mbody == b).sum()) for b in range(B)])
        self.scr_cm = np.zeros((len(ec), width), np.intp)  # child's markers
        self.scr_pm = np.zeros((len(ec), width), np.intp)  # parent's markers
        self.scr_cd = np.full((len(ec), width), np.nan)  # their rest distances to the joint
        self.scr_pd = np.full((len(ec), width), np.nan)
        for e, (c, pb) in enumerate(zip(ec.tolist(), ep.tolist(), strict=True)):
            for ms, to, idx, dist in (
                (np.flatnonzero(mbody == c), jc[c], self.scr_cm, self.scr_cd),
                (np.flatnonzero(mbody == pb), jp[c], self.scr_pm, self.scr_pd),
            ):
                idx[e, : len(ms)] = ms
                dist[e, : len(ms)] = np.linalg.norm(u[ms] - to, axis=-1)

    def h_flat(self, n: int) -> NDArray[np.intp]:
        """Flat indices of the normal-matrix blocks in an (n, P, P) stack (cached for the
        live size and the chunk size: one scatter per step instead of a strided one)."""
        idx = self._h_flat.get(n)
        if idx is None:
            idx = (np.arange(n)[:, None] * (self.P * self.P) + self.h_index[None]).reshape(-1)
            if len(self._h_flat) < 4:
                self._h_flat[n] = idx
        return idx


# ---------------------------------------------------------------------- the frame solver
_OUT_POSE = (
    "body_positions",
    "body_rotations",
    "local_rotations",
    "joint_positions",
    "root_positions",
)


class _State:
    """What a frame takes from the frames before it (live: the solver; batch: the block).

    ``target()`` (B, 3, 3): each body's last closed-form local rotation, the prior target;
    ``last()`` the last frame's pose outputs (what a tree without any marker repeats), NaN
    before any was solved. Both are kept lazily (the last frame's closed-form rotations and
    outputs, resolved only when a later frame needs them): a clean stream never pays.
    """

    def __init__(
        self,
        target: F64,
        pending: tuple[F64, Bool] | None = None,
        last: dict[str, NDArray[Any]] | None = None,
        last_row: int = -1,
        md: _Model | None = None,
    ) -> None:
        self._target = target
        self._pending = pending  # (Q (B, 3, 3), good (B,)) of the last frame, unresolved
        self._last = last
        self._row = last_row
        self._md = md

    @classmethod
    def initial(cls, md: _Model) -> _State:
        return cls(target=np.broadcast_to(EYE, (md.B, 3, 3)).copy(), md=md)

    def target(self) -> F64:
        if self._pending is not None:
            assert self._md is not None
            Q, good = self._pending
            L = _local(self._md, Q[None])[0]
            self._target = np.where(good[:, None, None], L, self._target)
            self._pending = None
        return self._target

    def last(self, key: str) -> NDArray[Any]:
        if self._last is None:
            assert self._md is not None
            md = self._md
            shape = {
                "body_positions": (md.B, 3),
                "body_rotations": (md.B, 4),
                "local_rotations": (md.B, 4),
                "joint_positions": (md.J, 3),
                "root_positions": (md.R, 3),
            }[key]
            return np.full(shape, np.nan)
        return self._last[key][self._row]


def _fk(md: _Model, Q: F64, p: F64) -> tuple[F64, F64]:
    """Forward kinematics for rotations Q (n, B, 3, 3) and root origins p (n, 3, R).

    Returns the chain vectors (n, 3, B*Kb) and every point (n, 3, M + B + J): markers,
    body origins, joints (coordinate-major, so the path sums are one product per frame).
    """
    n = Q.shape[0]
    VT = (Q @ md.off).transpose(0, 2, 1, 3).reshape(n, 3, md.B * md.Kb)
    return VT, VT @ md.pts + (p if md.R == 1 else p.take(md.pts_tree, axis=2))


def _local(md: _Model, Q: F64) -> F64:
    """Local rotations ``Q_parent⁻¹ Q_b`` (roots: ``Q_b``) of (n, B, 3, 3) rotations."""
    Qx = np.concatenate([Q, np.broadcast_to(EYE, (Q.shape[0], 1, 3, 3))], axis=1)
    return Qx.take(md.par_or_self, axis=1).swapaxes(-1, -2) @ Q


def _closed_form(md: _Model, st: IKSettings, x0: F64, usable: Bool) -> tuple[F64, F64, Bool, Bool]:
    """Kabsch passes: rotations Q (N, B, 3, 3), origins (N, B, 3), which bodies they
    determined (N, B) and which of those their own markers determined (the first pass).

    Pass 1 uses each body's markers. Each next pass takes the bodies still undetermined,
    adding as points the joints to neighbours determined so far; the first of them also
    re-solves bodies whose markers are nearly in a line (quality below ``kabsch_refine``:
    their twist is noisy), which makes their start much closer at no extra pass.
    """
    ys = x0.take(md.slot_marker, axis=1)  # (N, B, S, 3) marker slots
    wm = usable.take(md.slot_marker, axis=1) & md.slot_is_marker
    Q, org, q = kabsch(md.slot_model, ys, wm.astype(np.float64))
    solved = q > st.kabsch_min_ratio
    weak = solved & (q < st.kabsch_refine)
    own = solved & ~weak  # markers nearly in a line leave the twist to noise
    _joint_passes(md, st, Q, org, q, solved, weak, ys, wm)
    if md.grp_root.size and _group_start(md, st, Q, org, q, solved, x0, usable):
        _joint_passes(md, st, Q, org, q, solved, np.zeros_like(solved), ys, wm)
    return Q, org, solved, own


def _group_start(
    md: _Model, st: IKSettings, Q: F64, org: F64, q: F64, solved: Bool, x0: F64, usable: Bool
) -> bool:
    """Pose, in place, the roots the passes left undetermined that their own markers can
    never determine (fewer than three in the model) as one rigid group with the markers
    near them at their rest places; True where any was.

    Why: on a sparse subject (one or two markers per bone) no body has three points, so
    nothing was solved in closed form and every frame started from the rest pose: frames
    where the performer had turned away from it did not converge in the Gauss-Newton's few
    steps, and how well a frame was posed depended on where the performer faced. The
    group's Kabsch is wrong by what the limbs moved since rest, but it has the heading, and
    the passes then pose the bodies hanging from the root (a two-marker thigh with its hip)
    from it. Markers only, as for every closed-form start. Measured with the true skeleton
    of the synthetic sparse subject (seeds 0-3, 8 s): joints 9.8-15.9 -> 2.6-2.9 mm median,
    66-99 -> 9-20 mm at the 90th percentile, the same whichever way the scene is turned.
    Subjects whose root has three markers never come here (the synthetic humans, and every
    real take but the 9-marker arm, which fits to the same marker residual).
    """
    need = ~solved[:, md.grp_root]  # (N, K)
    if not need.any():
        return False
    n_i, k_i = np.nonzero(need)
    mk = md.grp_marker[k_i]  # (L, G)
    w = usable[n_i[:, None], mk] & md.grp_valid[k_i]
    Rg, og, qg = kabsch(md.grp_model[k_i], x0[n_i[:, None], mk], w.astype(np.float64))
    ok = qg > st.kabsch_min_ratio
    if not ok.any():
        return False
    n_ok, b_ok = n_i[ok], md.grp_root[k_i[ok]]
    Q[n_ok, b_ok] = Rg[ok]
    org[n_ok, b_ok] = og[ok]
    q[n_ok, b_ok] = qg[ok]
    solved[n_ok, b_ok] = True
    return True


def _joint_passes(
    md: _Model,
    st: IKSettings,
    Q: F64,
    org: F64,
    q: F64,
    solved: Bool,
    weak: Bool,
    ys: F64,
    wm: Bool,
) -> None:
    """The closed form's later passes, in place: bodies still undetermined (and, in the
    first, the ``weak`` ones) solved again with the joints to neighbours determined so far
    added as points, until a pass solves nothing new."""
    B = md.B
    for pas in range(min(st.kabsch_passes, B) - 1):
        todo = ~solved | weak if pas == 0 else ~solved
        n_i, b_i = np.nonzero(todo)
        if n_i.size == 0:
            break
        nb = md.slot_nb[b_i]  # (L, S) the neighbour seen by each slot
        n_col = n_i[:, None]
        nbs = np.concatenate([solved, np.zeros((len(solved), 1), bool)], 1)[n_col, md.slot_nbj[b_i]]
        if not nbs.any():
            break
        static = md.slot_static[b_i]  # (L, S, 6): model point, point seen from the neighbour
        jw = (static[:, :, None, 3:] @ Q[n_col, nb].swapaxes(-1, -2))[..., 0, :]
        y = np.where(nbs[..., None], jw + org[n_col, nb], ys[n_i, b_i])
        Rk, ok_org, qk = kabsch(static[..., :3], y, (wm[n_i, b_i] | nbs) * 1.0)
        ok = qk > np.maximum(st.kabsch_min_ratio, q[n_i, b_i])
        if not ok.any():
            break
        n_ok, b_ok = n_i[ok], b_i[ok]
        Q[n_ok, b_ok] = Rk[ok]
        org[n_ok, b_ok] = ok_org[ok]
        q[n_ok, b_ok] = qk[ok]
        solved[n_ok, b_ok] = True


def _joint_screen(
    md: _Model, st: IKSettings, x0: F64, Q: F64, org: F64, own: Bool, usable: Bool
) -> Bool | None:
    """Markers to set aside (N, M) where a frame's bodies disagree about a joint by more
    than ``joint_break``; None where no joint does.

    Why: the rigidity screen checks markers within one body, and a body whose markers are
    all wrong together (another performer's markers under these labels, a limb's labels
    swapped, ten markers 5 m off) passes it. The pose then compromised between the two
    places and every marker failed the retest: with the trunk's and head's markers 5 m
    off, all 53 markers were rejected and the whole skeleton was held 1.7 m away. Used
    only to retry a failed frame (:func:`_retry_failed`): on a frame that solved, a
    fitted skeleton's own error (real takes: joints 0.12-0.29 m apart at worst) would
    set good bodies aside.

    A joint is judged where both its bodies were posed from their own markers (the two
    places they put it), or where one was (then each seen marker of the other must stay
    at its rest distance from the joint). Per frame, the bodies joined by joints not seen
    to break form groups; the group with the most markers is taken as right, and a group
    that meets it across a broken joint is set aside (its markers can still come back in
    the retest if they fit the pose). A group met only through a set-aside one is kept:
    nothing says it is wrong. Only frames with a broken joint are walked, one by one (a
    tree of 15-40 bodies).
    """
    c, p = md.scr_child, md.scr_parent
    if not c.size:
        return None
    oc, op = own[:, c], own[:, p]  # (N, E)
    from_p = org[:, p] + (Q[:, p] @ md.jp[c][..., None])[..., 0]  # (N, E, 3)
    from_c = org[:, c] + (Q[:, c] @ md.jc[c][..., None])[..., 0]
    both = oc & op
    gap = np.where(both, np.sqrt(_add((from_p - from_c) ** 2, -1)), 0.0)
    judged = both
    for joint, mk, rest, one in (
        (from_p, md.scr_cm, md.scr_cd, op & ~oc),  # the parent posed: the child's markers
        (from_c, md.scr_pm, md.scr_pd, oc & ~op),  # the child posed: the parent's markers
    ):
        seen = usable.take(mk, axis=1) & np.isfinite(rest)  # (N, E, K)
        dx = x0.take(mk, axis=1) - joint[:, :, None]  # (N, E, K, 3)
        off = np.abs(np.sqrt(_add(dx * dx, -1)) - np.nan_to_num(rest))
        worst = _max(np.where(seen, off, 0.0), -1)
        one &= _any(seen, -1)
        gap = np.where(one, worst, gap)
        judged = judged | one
    broken = judged & (gap > st.joint_break)
    frames = np.flatnonzero(_any(broken, -1))
    if not frames.size:
        return None
    count = usable @ md.body_inc  # (N, B) usable markers per body
    drop = np.zeros((len(usable), md.B), bool)
    for n in frames.tolist():  # only frames with a broken joint
        group = np.arange(md.B)
        for e in np.flatnonzero(~broken[n]).tolist():  # joints not seen to break
            a, b = group[c[e]], group[p[e]]
            group[group == max(a, b)] = min(a, b)
        size = np.bincount(group, weights=count[n], minlength=md.B)
        main = group == int(np.argmax(size))
        for e in np.flatnonzero(broken[n]).tolist():  # groups meeting the main one
            for near, far in ((c[e], p[e]), (p[e], c[e])):
                if main[near] and not main[far]:
                    drop[n] |= group == group[far]
    if not drop.any():
        return None
    return np.asarray(usable & ~(drop @ md.body_inc.T > 0.5))


def _retry_failed(
    md: _Model,
    st: IKSettings,
    x: F64,
    vis: Bool,
    Q: F64,
    org: F64,
    own: Bool,
    usable: Bool,
    out: dict[str, NDArray[Any]],
) -> None:
    """Solve again, in place in ``out``, the frames whose pose fits fewer than
    ``retry_below`` of their seen markers, with the markers :func:`_joint_screen` sets
    aside; a retry that fits more markers replaces the frame's result.

    Each retried frame is solved alone from the initial state (priors at rest), so a batch
    and a live stream retry it alike. Normal frames never get here: the cost of a clean
    stream is one comparison per frame.
    """
    seen = _add(vis, -1)
    failed = np.flatnonzero(out["n_fit"] < st.retry_below * seen)
    if not failed.size:
        return
    x0 = np.where(vis[failed, :, None], x[failed], 0.0)
    screened = _joint_screen(md, st, x0, Q[failed], org[failed], own[failed], usable[failed])
    if screened is None:
        return
    for k, n in enumerate(failed.tolist()):  # failed frames only, one by one
        if (screened[k] == usable[n]).all():
            continue
        again, _ = _solve_block(md, st, x[n : n + 1], _State.initial(md), screened[k : k + 1])
        if again["n_fit"][0] > out["n_fit"][n]:
            for key, v in again.items():
                out[key][n] = v[0]


def _ffill(md: _Model, Q: F64, solved: Bool, state: _State) -> F64:
    """Per frame and body (N, B, 3, 3): the local rotation of the closed-form start at the
    latest frame (this one included) where the body and its parent were both determined;
    from before the block (``state``) where there was none."""
    good = _good(md, solved)
    L = _local(md, Q)
    if good.all():
        return L
    src = np.where(good, np.arange(1, len(Q) + 1)[:, None], 0)
    src = np.maximum.accumulate(src, axis=0)  # 0 = from before this block
    return np.concatenate([state.target()[None], L], axis=0)[src, np.arange(md.B)]


def _targets(md: _Model, base: F64, Q: F64, org: F64, solved: Bool, x0: F64, usable: Bool) -> F64:
    """Prior targets (N, B, 3, 3), from data only (never from a solved pose).

    ``base`` (:func:`_ffill`) carried forward, and for a body down to one marker whose
    parent is determined, turned by the least rotation that points it at the marker: the
    prior then holds the twist the marker cannot see, and does not fight the marker over
    what it can. Never taking a solved pose is what keeps every frame independent of the
    previous frame's solution, so a batch is one vectorised pass.
    """
    N = Q.shape[0]
    par_ok = np.concatenate([solved, np.ones((N, 1), bool)], 1).take(md.par_or_self, axis=1)
    one = ~solved & par_ok & (md.parent >= 0) & (usable @ md.body_inc == 1)
    if not one.any():
        return base
    T = base.copy()
    n_i, b_i = np.nonzero(one)
    # the body's single usable marker
    slot = (usable[n_i[:, None], md.slot_marker[b_i]] & md.slot_is_marker[b_i]).argmax(1)
    m = md.slot_marker[b_i, slot]
    pi = md.parent[b_i]
    Qp = Q[n_i, pi]
    joint = org[n_i, pi] + (Qp @ md.jp[b_i][..., None])[..., 0]
    d = ((x0[n_i, m] - joint)[:, None, :] @ Qp)[:, 0]  # in the parent's axes
    v = (T[n_i, b_i] @ (md.u[m] - md.jc[b_i])[..., None])[..., 0]
    d /= np.maximum(np.sqrt(_add(d * d, -1)), 1e-12)[:, None]
    v /= np.maximum(np.sqrt(_add(v * v, -1)), 1e-12)[:, None]
    c = _add(v * d, -1)
    K = (np.cross(v, d) @ SKEW9).reshape(-1, 3, 3)
    Rm = EYE + K + (K @ K) / np.maximum(1.0 + c, 1e-12)[:, None, None]
    ok = c > -0.99  # nearly opposite: the least rotation is ill-defined; keep the target
    T[n_i[ok], b_i[ok]] = Rm[ok] @ T[n_i[ok], b_i[ok]]
    return T


def _good(md: _Model, solved: Bool) -> Bool:
    """Bodies whose closed-form local rotation is known: they and their parent solved."""
    ext = np.concatenate([solved, np.ones((solved.shape[0], 1), bool)], 1)
    return solved & ext.take(md.par_or_self, axis=1)


def _prior_err(md: _Model, Q: F64, T: F64) -> F64:
    """Prior residuals (n, B, 3): ``Q_b vee(T_b⁻¹ L_b)``, the local rotation's departure
    from its target, turned into world axes (same norm)."""
    return (Q @ vee_skew_part(T.swapaxes(-1, -2) @ _local(md, Q))[..., None])[..., 0]


def _cost(md: _Model, e2: F64, ia: Bool, lam: F64 | None, e_pr: F64 | None) -> F64:
    """Robust cost per frame: Huber on the kept markers' squared residuals ``e2`` (in units
    of sd²) plus the prior."""
    f = np.minimum(1.0, np.sqrt(md.hub2 / np.maximum(e2, 1e-300)))
    rho = np.where(f < 1.0, 2.0 * e2 * f - md.hub2, e2)
    c = np.where(ia, rho, 0.0) @ md.w0
    if lam is not None and e_pr is not None:
        c = c + _add(_add(e_pr * e_pr, -1) * lam, -1)
    return c


def _gn_step(
    md: _Model, Q: F64, VT: F64, r: F64, w: F64, lam: F64 | None, e_pr: F64 | None, damping: float
) -> F64:
    """One Gauss-Newton step for n frames: returns (n, P) = [root origins (R, 3), δ (B, 3)].

    With ``v_ma`` the chain vector of rotation ``a`` in marker ``m`` (zero unless ``a`` is
    an ancestor-or-self of the marker's body), the normal blocks are
    ``H_ab = Σ_m w_m ((v_ma·v_mb) I - v_mb v_maᵀ)``. For an ancestor ``a`` of ``b``,
    ``v_ma`` is the same segment vector ``s_c`` for every marker below ``b`` (``c`` the child
    of ``a`` towards ``b``), so every block needs only per-body subtree moments: the weight
    ``W_b``, the first moment ``S_b = Σ w v_mb`` and the second ``T_b = Σ w v_mb v_mbᵀ``,
    each the sum of the body's own markers and its children's segment vectors weighted by
    their subtree weights. That is O(M + B) per frame instead of O(M B²) for ``JᵀWJ``.
    """
    n = Q.shape[0]
    B, R, P = md.B, md.R, md.P
    Wsub = w @ md.sub  # (n, B) subtree weights
    pts = VT.take(md.col_pts, axis=2)  # (n, 3, M + B): marker vectors, then segment vectors
    wp = pts * np.concatenate([w, Wsub], axis=-1)[:, None, :]
    wr = r * w[:, None, :]
    Rsub = wr @ md.sub  # (n, 3, B) weighted residual sums over subtrees
    y = np.concatenate([wr, Rsub], axis=-1)
    # One product sums, per body, S (3 rows), the outer products v wv (9, giving T) and
    # v y (9, giving the gradient Σ v × y after contracting with the Levi-Civita symbol).
    wy = np.concatenate([wp, y], axis=1)  # (n, 6, K)
    z = np.concatenate([wp, (pts[:, :, None, :] * wy[:, None, :, :]).reshape(n, 18, -1)], 1)
    z = z @ md.inc2  # (n, 21, B): rows S_i, then (i, j) of v_i wv_j and of v_i y_j
    S = z[:, :3]
    zz = z[:, 3:].reshape(n, 3, 6, B)
    Tt = zz[:, :, :3].transpose(0, 3, 1, 2)  # (n, B, 3, 3): Σ w v vᵀ
    grad = _EPS9 @ zz[:, :, 3:].reshape(n, 9, B)  # (n, 3, B): Σ v × y
    dsum = Tt[..., 0, 0] + Tt[..., 1, 1] + (Tt[..., 2, 2] + damping)  # trace + damping
    sc = VT.take(md.pair_c_col, axis=2)  # (n, 3, L) segment vector of each ancestor pair
    Sb = S.take(md.pair_b, axis=2)
    pdot = _add(sc * Sb, 1)
    if lam is not None:  # the prior adds λ I at (b, b) and (p, p), -λ I at (p, b), (b, p)
        dsum = dsum + lam + lam @ md.c2p
        pdot = pdot - lam.take(md.pair_b, axis=1) * md.pair_is_parent
    outer = (Sb[:, :, None, :] * sc[:, None, :, :]).transpose(0, 3, 1, 2)
    pair = pdot[..., None, None] * EYE - outer
    rr = (S.transpose(0, 2, 1) @ _NEG_SKEW).reshape(n, B, 3, 3)  # -skew(S_a)
    blk = np.concatenate(
        [
            dsum[..., None, None] * EYE - Tt,
            pair,
            pair.swapaxes(-1, -2),
            rr,
            rr.swapaxes(-1, -2),
            ((w @ md.tree_inc) + damping)[..., None, None] * EYE,
        ],
        axis=1,
    )
    H = np.zeros(n * P * P)
    H[md.h_flat(n)] = blk.reshape(-1)
    g = np.concatenate(
        [
            (
                Rsub[:, :, md.roots[0]]
                if R == 1
                else Rsub.take(md.roots, axis=2).transpose(0, 2, 1).reshape(n, 3 * R)
            ),
            grad.transpose(0, 2, 1).reshape(n, 3 * B),
        ],
        axis=-1,
    )
    if lam is not None and e_pr is not None:
        # The prior residual e_b has Jacobian +I at b and -I at b's parent: the gradient
        # gets -λe at b and +λe at the parent.
        le = e_pr * lam[..., None]
        g[:, 3 * R :] -= (le - md.c2p.T @ le).reshape(n, 3 * B)
    H = H.reshape(n, P, P)
    if md.R == 1:
        return _solve(H, g)
    # Trees share no marker: the normal matrix is block diagonal by tree, so each tree is
    # its own (smaller) system; LU on R blocks costs about 1/R² of one over all of them.
    step = np.empty((n, P))
    for idx in md.tree_params:
        step[:, idx] = _solve(H[:, idx[:, None], idx], g[:, idx])
    return step


def _solve_block(
    md: _Model,
    st: IKSettings,
    x: F64,
    state: _State,
    usable_as: Bool | None = None,
) -> tuple[dict[str, NDArray[Any]], _State]:
    """Solve N consecutive frames (x: (N, M, 3), NaN = missing) after ``state``.

    ``usable_as`` replaces the rigidity screen's choice of markers (the retry of a failed
    frame, which is then not retried again).
    Returns the outputs (arrays with a leading N axis) and the state after the last frame.
    """
    N = x.shape[0]
    B, M, R = md.B, md.M, md.R
    vis = np.logical_and.reduce(np.abs(x) < _MAX_ABS, -1)  # NaN compares False, silently
    x0 = np.where(vis[..., None], x, 0.0)
    xT = x0.transpose(0, 2, 1)  # (N, 3, M)

    # 1. rigidity screen: pairwise distances within a body do not depend on the pose.
    usable = vis
    if md.scr_i.size:
        dv = md.scr_diff @ x0  # (N, P, 3) marker differences of each pair
        bad = np.abs(np.sqrt(_add(dv * dv, -1)) - md.scr_d0) > md.scr_tol
        both = (vis @ md.scr_inc_T) > 1.5
        bad &= both
        if bad.any():
            nbad = bad @ md.scr_inc
            usable = vis & ~((nbad > 0) & (nbad >= (both ^ bad) @ md.scr_inc))

    # 2. closed-form start; prior targets; bodies left over take their target below the
    # nearest determined ancestor (parents first); root origins by linear least squares.
    if usable_as is not None:
        usable = usable_as & vis
    Q, org, solved, own = _closed_form(md, st, x0, usable)
    T: F64 | None = None
    base: F64 | None = None
    if not solved.all():
        base = _ffill(md, Q, solved, state)
        T = _targets(md, base, Q, org, solved, x0, usable)
        need = ~solved
        bodies = np.flatnonzero(_any(need, 0))
        for d in sorted(set(md.depth[bodies].tolist())):  # parents first
            level = bodies[md.depth[bodies] == d]
            Qp = np.concatenate([Q, np.broadcast_to(EYE, (N, 1, 3, 3))], axis=1)
            Qp = Qp.take(md.par_or_self[level], axis=1)
            Q[:, level] = np.where(need[:, level, None, None], Qp @ T[:, level], Q[:, level])
    Qk = Q  # the closed-form rotations (the GN never writes into this array)
    VT, pts = _fk(md, Q, np.zeros((N, 3, R)))
    wst = np.where(usable, md.w0, 0.0)
    sw = wst @ md.tree_inc  # (N, R)
    if not (sw > 0).all():  # the screen left a tree nothing: start from all it has seen
        wst = np.where((sw <= 0).take(md.mtree, axis=1) & vis, md.w0, wst)
        sw = wst @ md.tree_inc
    p = ((xT - pts[:, :, :M]) * wst[:, None, :]) @ md.tree_inc
    p /= np.maximum(sw, 1e-300)[:, None, :]
    held = sw <= 0  # (N, R): the tree has no marker at all this frame
    held_b = held.take(md.tree, axis=1)
    any_held = bool(held.any())

    # 3. Gauss-Newton / IRLS on the frames still going (``a``; None = all, in order).
    pts += p if R == 1 else p.take(md.pts_tree, axis=2)
    r = xT - pts[:, :, :M]
    e2 = _add(r * r, 1)
    inl = usable
    iters = np.zeros(N, np.int64)
    prior_body = np.zeros((N, B), bool)
    a: NDArray[np.intp] | None = None
    Qa, pa, va, xa, hb, ia, ita = Q, p, vis, xT, held_b, inl, iters
    Ta = T
    lam_p = 1.0 / st.prior_sd**2
    pts_f, e2_f = pts, e2
    for it in range(st.max_iter):
        n = Qa.shape[0]
        if (e2 > md.hub2).any():  # Huber: down-weight large residuals (IRLS)
            w = np.where(ia, md.w0 * np.minimum(1.0, np.sqrt(md.hub2 / np.maximum(e2, 1e-300))), 0)
        else:
            w = np.where(ia, md.w0, 0.0)
        pb = ia @ md.body_inc <= st.prior_max_markers
        if any_held:
            pb &= ~hb
        lam = e_pr = None
        if pb.any():
            lam = np.where(pb, lam_p, 0.0)
            if Ta is None:
                base = _ffill(md, Qk, solved, state)
                T = _targets(md, base, Qk, org, solved, x0, usable)
                Ta = T if a is None else T[a]
            e_pr = _prior_err(md, Qa, Ta)
        step = _gn_step(md, Qa, VT, r, w, lam, e_pr, st.damping)
        dp = step[:, : 3 * R].reshape(n, R, 3).transpose(0, 2, 1)
        dr = step[:, 3 * R :].reshape(n, B, 3)
        ang = np.sqrt(_add(dr * dr, -1))
        amax = _max(ang, -1)
        if amax.max() > st.max_step:  # trust region against bad starts
            sc = np.minimum(1.0, st.max_step / np.maximum(ang, 1e-300))
            dr = dr * sc[..., None]
            ang = ang * sc
            amax = _max(ang, -1)
        Qn = cayley(dr) @ Qa
        pn = pa + dp
        VTn, ptsn = _fk(md, Qn, pn)
        rn = xa - ptsn[:, :, :M]
        e2n = _add(rn * rn, 1)
        # Large steps (far from the solution, or pulled by a wrong marker) are checked
        # against the robust cost and halved if it rose; small ones are in Gauss-Newton's
        # quadratic regime.
        worse = amax > st.retest_step
        if amax.max() > st.retest_step:
            e_n = None if lam is None or Ta is None else _prior_err(md, Qn, Ta)
            cost0 = _cost(md, e2, ia, lam, e_pr)
            worse &= _cost(md, e2n, ia, lam, e_n) > cost0
            scale = np.ones(n)
            for _ in range(st.backtrack):
                if not worse.any():
                    break
                wi = np.flatnonzero(worse)
                scale[wi] *= 0.5
                s_ = scale[wi, None, None]
                Qn[wi] = cayley(dr[wi] * s_) @ Qa[wi]
                pn[wi] = pa[wi] + dp[wi] * s_
                VTn[wi], ptsn[wi] = _fk(md, Qn[wi], pn[wi])
                rn[wi] = xa[wi] - ptsn[wi][:, :, :M]
                e2n[wi] = _add(rn[wi] * rn[wi], 1)
                lw = ew = None
                if lam is not None and Ta is not None:
                    lw = lam[wi]
                    ew = _prior_err(md, Qn[wi], Ta[wi])
                worse[wi] = _cost(md, e2n[wi], ia[wi], lw, ew) > cost0[wi]
            if worse.any():  # no descent found: keep the old pose (and stop there)
                wi = np.flatnonzero(worse)
                Qn[wi], pn[wi], VTn[wi], ptsn[wi], rn[wi], e2n[wi] = (
                    Qa[wi], pa[wi], VT[wi], pts[wi], r[wi], e2[wi]
                )  # fmt: skip
                scale[wi] = 0.0
            amax = amax * scale
            dp = dp * scale[:, None, None]
        Qa, pa, VT, pts, r, e2 = Qn, pn, VTn, ptsn, rn, e2n
        ita = ita + 1
        # Re-test the markers only once the pose has settled: far from the solution good
        # markers have large residuals, and rejecting them would lock in the wrong pose.
        new = va & (e2 < md.tau2)
        if amax.max() >= st.retest_step:
            new = np.where((amax < st.retest_step)[:, None], new, ia)
        done = (amax < st.tol_rot) & (_max(_max(np.abs(dp), 2), 1) < st.tol_pos)
        done &= ~_any(new != ia, -1)
        ia = new
        if it == st.max_iter - 1:
            done[:] = True
        if a is None and done.all():
            Q, p, inl, iters, prior_body, pts_f, e2_f = Qa, pa, ia, ita, pb, pts, e2
            break
        if a is None:  # first split: materialise the per-frame results
            a = np.arange(N)
            inl, Q, p, pts_f, e2_f = inl.copy(), Q.copy(), p.copy(), np.empty_like(pts), e2.copy()
        if done.any():
            d = a[done]
            Q[d], p[d], inl[d], iters[d], prior_body[d], pts_f[d], e2_f[d] = (
                Qa[done], pa[done], ia[done], ita[done], pb[done], pts[done], e2[done]
            )  # fmt: skip
            keep = ~done
            if not keep.any():
                break
            a = a[keep]
            Qa, pa, va, xa, hb, ia, ita = (
                Qa[keep], pa[keep], va[keep], xa[keep], hb[keep], ia[keep], ita[keep]
            )  # fmt: skip
            if Ta is not None:
                Ta = Ta[keep]
            VT, pts, r, e2 = VT[keep], pts[keep], r[keep], e2[keep]

    # 4. outputs.
    pts = pts_f.transpose(0, 2, 1)  # (N, M + B + J, 3)
    e2 = e2_f  # squared residuals at the final pose
    rejected = vis & ~inl
    ninl = inl @ md.body_inc
    err = np.where(
        ninl > 0, np.sqrt((np.where(inl, e2, 0.0) @ md.body_inc) / np.maximum(ninl, 1.0)), np.nan
    )
    flags = (ninl >= 2).view(np.uint8) | (prior_body.view(np.uint8) << 1)
    flags |= ((rejected @ md.body_inc) > 0).view(np.uint8) << 2
    world = Q if md.rest_identity else Q @ md.rest
    quats = quat_from_matrix(np.concatenate([world, _local(md, Q)], axis=1))
    out: dict[str, NDArray[Any]] = {
        "body_positions": pts[:, M : M + B],
        "body_rotations": quats[:, :B],
        "local_rotations": quats[:, B:],
        "joint_positions": pts[:, M + B :],
        "root_positions": p.transpose(0, 2, 1),
        "err": err,
        "flags": flags,
        "rejected": rejected,
        "n_used": _add(inl, -1, dtype=np.int64),
        # seen markers the final pose fits within the rejection tolerance (not the same
        # as n_used: a frame whose steps never settled was never retested)
        "n_fit": _add(vis & (e2 < md.tau2), -1, dtype=np.int64),
        "iterations": iters,
    }
    if usable_as is None:
        _retry_failed(md, st, x, vis, Qk, org, own, usable, out)
    if any_held:
        # A tree without any marker repeats its last pose (NaN before it ever had one).
        flags |= held_b.view(np.uint8) * (HELD | FROM_PRIOR)
        src = np.maximum.accumulate(np.where(held, 0, np.arange(1, N + 1)[:, None]), axis=0)
        for k in _OUT_POSE:
            v = np.concatenate([state.last(k)[None], out[k]], axis=0)
            tree = md.roots_tree if k == "root_positions" else md.tree
            if k == "joint_positions":
                tree = md.tree.take(md.joint_child)
            out[k] = v[src.take(tree, axis=1), np.arange(len(tree))]
    # The next frame's state, lazily: the targets resolve only if a later frame needs them.
    g_last = solved[-1] if solved[-1].all() else _good(md, solved[-1:])[0]
    if g_last.all():  # the last frame alone fixes every body's target
        nxt = _State(target=state._target, pending=(Qk[-1], g_last), md=md)
    else:
        if base is None:
            base = _ffill(md, Qk, solved, state)
        nxt = _State(target=base[-1], md=md)
    nxt._last, nxt._row = out, -1
    return out, nxt


# ---------------------------------------------------------------------- public API
class PoseSolver:
    """Live and batch pose solving on one fitted :class:`Skeleton`.

    Holds what a frame takes from the ones before: per body the last local rotation its
    markers determined (the prior target of a body seen too little) and the last pose (what
    a tree without any marker repeats). ``solve_frame`` solves one frame; ``solve_take``
    solves many frames at once and gives what feeding them one by one would, state
    included.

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
        """Forget the past: the next frame's prior targets are the rest pose, and a tree
        without markers has no pose to repeat (NaN)."""
        self._state = _State.initial(self._md)
        self._last_q: dict[str, F64] = {}  # the quaternions last returned (continue_signs)

    def _signed(self, out: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
        """``out``'s quaternions with signs that do not flip from the frames returned
        before (:func:`solver.rotations.continue_signs`): a stream and a take both read as
        one continuous curve per body, which a consumer interpolating them needs."""
        for key in ("body_rotations", "local_rotations"):
            out[key], self._last_q[key] = continue_signs(out[key], self._last_q.get(key))
        return out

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
        """Solve one frame (and remember what the next frame needs from it).

        Parameters
        ----------
        xyz : (M, 3) marker positions, metres, native frame, in ``skeleton.marker_labels``
            order; NaN (or inf) where a marker was not seen.

        Returns
        -------
        PoseFrame. A tree without any usable marker repeats its last pose, flagged ``HELD``
        (NaN before it was ever seen). Raises :class:`BadInputError` for a wrong shape or
        non-numeric input.
        """
        x = self._check(_as_float(xyz, "marker positions"), 0)
        o, self._state = _solve_block(self._md, self.settings, x[None], self._state)
        o = self._signed(o)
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
        """Solve a take: what calling :meth:`solve_frame` on each frame in turn gives.

        Parameters
        ----------
        markers : (T, M, 3) metres, skeleton marker order, NaN where not seen.
        frame, time : (T,) frame numbers and times (s); default ``arange(T)`` and
            ``frame / rate`` (``rate`` default 1).
        progress : called as ``progress(done, total)`` after each block of frames.

        Frames are solved ``settings.chunk`` at a time, all frames of a block in the same
        array operations (a frame only reads the frames before it through data: see the
        module docstring), so results equal the frame-by-frame ones to rounding.
        """
        x = self._check(_as_float(markers, "markers"), 1)
        T = x.shape[0]
        md = self._md
        fr = np.arange(T, dtype=np.int64) if frame is None else np.asarray(frame, np.int64)
        tm = fr / float(rate or 1.0) if time is None else np.asarray(time, np.float64)
        if fr.shape != (T,) or tm.shape != (T,):
            raise BadInputError(f"frame and time must have {T} entries")
        outs: dict[str, list[NDArray[Any]]] = {k: [] for k in _OUT_KEYS}
        ch = self.settings.chunk
        for s0 in range(0, T, ch):
            blk, self._state = _solve_block(md, self.settings, x[s0 : s0 + ch], self._state)
            blk = self._signed(blk)
            for k in _OUT_KEYS:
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
            **cat,  # type: ignore[arg-type]
        )


_OUT_KEYS = (*_OUT_POSE, "err", "flags", "rejected", "n_used", "iterations")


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
