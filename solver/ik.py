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
from solver.rotations import EPS, exp_so3, matrix_from_quat, quat_from_matrix, vee_skew_part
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
        kept markers did not change; GN converges quadratically here, so the remaining
        error is of the order of the square of the last step.
    max_step : cap (rad) on one body's rotation step, a trust region against bad starts.
    kabsch_passes : closed-form passes (the first from markers, the next with joints).
    kabsch_min_ratio : a body's point set counts as non-collinear when the second singular
        value of its covariance exceeds this fraction of the first.
    damping : relative Levenberg damping added to the normal matrix diagonal.
    chunk : frames per batched block in :meth:`PoseSolver.solve_take` (memory vs speed).
    """

    sd_floor: float = 0.001
    reject_k: float = 5.0
    reject_min: float = 0.012
    prior_sd: float = 0.15
    prior_max_markers: int = 1
    max_iter: int = 6
    tol_rot: float = 2e-3
    tol_pos: float = 2e-4
    max_step: float = 0.8
    kabsch_passes: int = 3
    kabsch_min_ratio: float = 0.01
    damping: float = 1e-9
    chunk: int = 512

    def __post_init__(self) -> None:
        for name in ("sd_floor", "reject_k", "reject_min", "prior_sd", "max_step"):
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
class _Model:
    """Index arrays and rest-aligned offsets derived once from a :class:`Skeleton`."""

    def __init__(self, skel: Skeleton, st: IKSettings) -> None:
        B = len(skel.bodies)
        M = len(skel.markers)
        Jn = len(skel.joints)
        par = np.asarray(skel.parent_index)
        rest = matrix_from_quat(np.asarray(skel.rest_rotations))
        self.B, self.M, self.J = B, M, Jn
        self.parent = par
        self.rest = rest
        roots = np.flatnonzero(par < 0)
        self.roots = roots
        R = len(roots)
        self.R = R
        tree = np.zeros(B, np.intp)
        depth = np.zeros(B, np.intp)
        for b in range(B):  # setup only (parents precede children)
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
        self.children = [np.flatnonzero(par == b) for b in range(B)]

        # Rest-aligned offsets.
        pj = np.asarray(skel.proximal_joint_index)
        jp = np.zeros((B, 3))  # offset_in_parent of b's proximal joint, parent's rest axes
        jc = np.zeros((B, 3))  # offset_in_child, own rest axes
        for b in range(B):
            if pj[b] >= 0:
                jt = skel.joints[pj[b]]
                jp[b] = rest[par[b]] @ np.asarray(jt.offset_in_parent)
                jc[b] = rest[b] @ np.asarray(jt.offset_in_child)
        self.jp, self.jc = jp, jc
        mbody = np.asarray(skel.marker_body_index)
        self.mbody = mbody
        u = np.einsum("mij,mj->mi", rest[mbody], np.asarray(skel.marker_offsets)) if M else np.zeros(
            (0, 3)
        )
        self.u = u  # marker offsets from the body origin, rest axes
        self.mtree = tree[mbody]
        # Which body a joint belongs to as child, in skeleton.joints order.
        self.joint_child = np.array([skel.body_index[j.child] for j in skel.joints], np.intp)

        # Chain vectors: k < B: segment vector of body k (rest vector from its parent's
        # proximal joint to its own, rotated by the parent) - zero for roots; then M marker
        # vectors (from the body's proximal joint); then B origin vectors (-c_b).
        seg_off = np.where((par >= 0)[:, None], jp - jc[np.maximum(par, 0)], 0.0)
        self.vec_body = np.concatenate([np.maximum(par, 0), mbody, np.arange(B)])
        self.vec_off = np.concatenate([seg_off, u - jc[mbody], -jc])
        self.K = len(self.vec_body)
        self.k_marker = B  # first marker vector
        self.k_origin = B + M
        # path[b, k]: segment vector k lies on the path root -> b (k = b included).
        path = np.zeros((B, B))
        for b in range(B):
            if par[b] >= 0:
                path[b] = path[par[b]]
                path[b, b] = 1.0
        # Point tables: sum of chain vectors giving each marker / joint / origin.
        pm = np.zeros((M, self.K))
        pm[:, :B] = path[mbody]
        pm[np.arange(M), B + np.arange(M)] = 1.0
        po = np.zeros((B, self.K))
        po[:, :B] = path
        po[np.arange(B), B + M + np.arange(B)] = 1.0
        pjt = path[self.joint_child] if Jn else np.zeros((0, B))
        self.pm = pm
        self.pm_T = np.ascontiguousarray(pm.T)
        self.pts_T = np.ascontiguousarray(
            np.concatenate([pm, po, np.pad(pjt, ((0, 0), (0, self.K - B)))], 0).T
        )
        self.pts_tree = np.concatenate([self.mtree, tree, tree[self.joint_child]])
        # V index: chain vector of ancestor-or-self a in marker m's position (K = zero row).
        vidx = np.full((M, B), self.K, np.intp)
        for m in range(M):
            b = mbody[m]
            vidx[m, b] = B + m
            c = b
            while par[c] >= 0:  # the segment vector of c hangs on its parent
                vidx[m, par[c]] = c
                c = par[c]
        self.vidx = vidx
        self.tree_inc = np.zeros((M, R))
        self.tree_inc[np.arange(M), self.mtree] = 1.0
        self.body_inc = np.zeros((M, B))
        self.body_inc[np.arange(M), mbody] = 1.0
        self.n_markers_body = self.body_inc.sum(0)

        sd = np.maximum(np.asarray(skel.marker_sd), st.sd_floor)
        self.sd = sd
        self.w0 = 1.0 / sd**2
        self.tau = np.maximum(st.reject_k * sd, st.reject_min)

        # Rigidity screen: marker pairs of one body, rest distance, tolerance, incidence.
        pi, pk = [], []
        for b in range(B):
            ms = np.flatnonzero(mbody == b)
            for a_i in range(len(ms)):
                for a_k in range(a_i + 1, len(ms)):
                    pi.append(ms[a_i])
                    pk.append(ms[a_k])
        self.pair_i = np.array(pi, np.intp)
        self.pair_k = np.array(pk, np.intp)
        self.pair_d0 = np.linalg.norm(u[self.pair_i] - u[self.pair_k], axis=-1)
        self.pair_tol = np.maximum(
            st.reject_k * np.hypot(sd[self.pair_i], sd[self.pair_k]), st.reject_min
        )
        inc = np.zeros((len(pi), M))
        inc[np.arange(len(pi)), self.pair_i] = 1.0
        inc[np.arange(len(pi)), self.pair_k] = 1.0
        self.pair_inc = inc

        # Kabsch slots per body: its markers, then its joints to neighbours. A slot has a
        # model point (b's rest axes, from b's origin) and, for a joint, where the neighbour
        # sees it (the neighbour's rest axes, from its origin): the proximal joint is
        # ``offset_in_child`` in b and ``offset_in_parent`` in the parent; a distal joint to
        # child c is ``offset_in_parent`` of c in b and ``offset_in_child`` of c in c.
        slots: list[list[tuple[int, int, int, F64, F64]]] = []
        for b in range(B):
            row = [(0, int(m), 0, u[m], np.zeros(3)) for m in np.flatnonzero(mbody == b)]
            if par[b] >= 0:
                row.append((1, 0, int(par[b]), jc[b], jp[b]))
            for c in self.children[b]:
                row.append((1, 0, int(c), jp[c], jc[c]))
            slots.append(row)
        S = max(1, max(len(r) for r in slots))
        self.S = S
        self.slot_kind = np.full((B, S), -1, np.int8)
        self.slot_marker = np.zeros((B, S), np.intp)
        self.slot_nb = np.zeros((B, S), np.intp)
        self.slot_model = np.zeros((B, S, 3))
        self.slot_nb_off = np.zeros((B, S, 3))
        for b, row in enumerate(slots):
            for s, (kind, m, nb, model, nboff) in enumerate(row):
                self.slot_kind[b, s] = kind
                self.slot_marker[b, s] = m
                self.slot_nb[b, s] = nb
                self.slot_model[b, s] = model
                self.slot_nb_off[b, s] = nboff
        self.slot_is_marker = self.slot_kind == 0
        self.slot_is_joint = self.slot_kind == 1

        # Prior incidence D (B, B): +1 at b, -1 at its parent; D^T D for the normal matrix.
        D = np.eye(B)
        for b in range(B):
            if par[b] >= 0:
                D[b, par[b]] = -1.0
        self.D = D
        # Nearest-ancestor choice: score ancestors by depth so argmax picks the deepest.
        self.anc_score = anc * (depth[None, :] + 1.0)
        self.P = 3 * R + 3 * B


# ---------------------------------------------------------------------- the frame solver
@dataclass
class _Ref:
    """The previous pose as seen by a block of frames (leading axis N, or broadcast)."""

    Q: F64  # (N, B, 3, 3)
    p: F64  # (N, R, 3)
    valid: Bool  # (N, R)


@dataclass
class _Result:
    Q: F64
    p: F64
    valid: Bool
    uses_ref: Bool
    out: dict[str, NDArray[Any]] = field(default_factory=dict)


def _fk_vecs(md: _Model, Q: F64) -> F64:
    """Chain vectors (N, K, 3) for rotations Q (N, B, 3, 3)."""
    return np.einsum("nkij,kj->nki", Q[:, md.vec_body], md.vec_off)


def _kabsch(
    a: F64, y: F64, w: F64, min_ratio: float
) -> tuple[F64, F64, Bool]:
    """Weighted absolute orientation, batched: model points ``a`` onto observed ``y``.

    a, y : (..., S, 3); w : (..., S) weights, 0 for absent points.
    Returns rotation (..., 3, 3), origin (..., 3) with ``y ≈ origin + R a``, and whether the
    point set determined the rotation (at least 3 points, not collinear).
    """
    sw = w.sum(-1)
    ok = np.count_nonzero(w > 0, axis=-1) >= 3
    inv = 1.0 / np.where(sw > 0, sw, 1.0)
    abar = np.einsum("...s,...si->...i", w, a) * inv[..., None]
    ybar = np.einsum("...s,...si->...i", w, y) * inv[..., None]
    H = np.einsum("...s,...si,...sj->...ij", w, a - abar[..., None, :], y - ybar[..., None, :])
    U, s, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt) * np.linalg.det(U))
    d = np.where(d == 0, 1.0, d)
    Vt[..., 2, :] *= d[..., None]
    R = np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)
    ok &= s[..., 1] > min_ratio * s[..., 0]
    ok &= s[..., 0] > 0
    origin = ybar - np.einsum("...ij,...j->...i", R, abar)
    return R, origin, ok


def _solve_block(md: _Model, st: IKSettings, x: F64, ref: _Ref) -> _Result:
    """Solve N frames (x: (N, M, 3), NaN = missing) given each frame's previous pose."""
    N = x.shape[0]
    B, M, R = md.B, md.M, md.R
    vis = np.isfinite(x).all(-1) & (np.abs(x) < _MAX_ABS).all(-1)
    x0 = np.where(vis[..., None], x, 0.0)
    uses_ref = np.zeros(N, bool)

    # 1. rigidity screen ------------------------------------------------------------
    if len(md.pair_i):
        d = np.linalg.norm(x0[:, md.pair_i] - x0[:, md.pair_k], axis=-1)
        both = vis[:, md.pair_i] & vis[:, md.pair_k]
        dev = np.abs(d - md.pair_d0)
        good = (both & (dev <= md.pair_tol)).astype(np.float64)
        bad = (both & (dev > md.pair_tol)).astype(np.float64)
        suspect = (bad @ md.pair_inc) > (good @ md.pair_inc)
        usable = vis & ~suspect
    else:
        usable = vis.copy()

    # 2. closed-form start ----------------------------------------------------------
    Q = np.broadcast_to(np.eye(3), (N, B, 3, 3)).copy()
    org = np.zeros((N, B, 3))
    solved = np.zeros((N, B), bool)
    ys = x0[:, md.slot_marker]  # (N, B, S, 3): marker slots (joint slots filled per pass)
    wm = (usable[:, md.slot_marker] & md.slot_is_marker).astype(np.float64)
    for pas in range(st.kabsch_passes):
        if pas == 0:
            Rk, ok_org, ok = _kabsch(
                np.broadcast_to(md.slot_model, (N, B, md.S, 3)), ys, wm, st.kabsch_min_ratio
            )
            Q, org, solved = Rk, ok_org, ok
            continue
        todo = ~solved
        if not todo.any():
            break
        n_i, b_i = np.nonzero(todo)
        nb = md.slot_nb[b_i]  # (L, S)
        nbs = solved[n_i[:, None], nb] & md.slot_is_joint[b_i]
        if not nbs.any():
            break
        jw = np.einsum("lsij,lsj->lsi", Q[n_i[:, None], nb], md.slot_nb_off[b_i])
        jw += org[n_i[:, None], nb]
        y = np.where(nbs[..., None], jw, ys[n_i, b_i])
        w = wm[n_i, b_i] + nbs
        Rk, ok_org, ok = _kabsch(md.slot_model[b_i], y, w, st.kabsch_min_ratio)
        n_ok, b_ok = n_i[ok], b_i[ok]
        Q[n_ok, b_ok] = Rk[ok]
        org[n_ok, b_ok] = ok_org[ok]
        solved[n_ok, b_ok] = True
    Q = np.where(solved[..., None, None], Q, np.eye(3))
    if not solved.all():
        # Unsolved bodies: previous local rotations composed onto the nearest solved
        # ancestor: Q_b = Q_s · Q_ref_s⁻¹ · Q_ref_b (Q_ref_b alone when none is solved).
        need = ~solved
        uses_ref |= need.any(-1)
        score = np.where(solved[:, None, :], md.anc_score[None], 0.0)
        s_idx = np.argmax(score, axis=-1)  # (N, B)
        has_s = score.max(-1) > 0
        n_ix = np.arange(N)[:, None]
        Qs = Q[n_ix, s_idx]
        Qrs = ref.Q[n_ix, s_idx]
        comp = Qs @ np.swapaxes(Qrs, -1, -2) @ ref.Q
        Qnew = np.where(has_s[..., None, None], comp, ref.Q)
        Q = np.where(need[..., None, None], Qnew, Q)

    vecs = _fk_vecs(md, Q)
    rel = np.einsum("mk,nki->nmi", md.pm, vecs)  # marker minus its root origin
    # A tree whose markers were all set aside by the screen starts from all it has seen.
    wstart = np.where(usable, md.w0, 0.0)
    fallback = ((wstart @ md.tree_inc) <= 0)[:, md.mtree]
    wtree = np.where(fallback & vis, md.w0, wstart)
    sw = wtree @ md.tree_inc  # (N, R)
    p = np.einsum("nm,mr,nmi->nri", wtree, md.tree_inc, x0 - rel)
    p /= np.where(sw > 0, sw, 1.0)[..., None]
    held = sw <= 0  # (N, R): the tree has no marker at all this frame
    if held.any():
        uses_ref |= held.any(-1)
        p = np.where(held[..., None], ref.p, p)

    # 3. Gauss-Newton ---------------------------------------------------------------
    inl = usable
    active = np.ones(N, bool)
    conv = np.zeros(N, bool)
    iters = np.zeros(N, np.int64)
    lam = np.zeros((N, B))
    prior_body = np.zeros((N, B), bool)
    idx = np.arange(N)
    eye3 = np.eye(3)
    lam_p = 1.0 / st.prior_sd**2
    for it in range(st.max_iter + 1):
        a = idx[active]
        if a.size == 0:
            break
        Qa, pa, xa, va = Q[a], p[a], x0[a], vis[a]
        vecs = _fk_vecs(md, Qa)
        xh = np.einsum("mk,nki->nmi", md.pm, vecs) + pa[:, md.mtree]
        r = xa - xh
        if it > 0:
            e = np.linalg.norm(r, axis=-1)
            new_inl = va & (e < md.tau)
            changed = (new_inl != inl[a]).any(-1)
            inl[a] = new_inl
            stop = conv[a] & ~changed
            if it == st.max_iter:
                stop[:] = True
            if stop.any():
                active[a[stop]] = False
                keep = ~stop
                a, Qa, pa, r, vecs = a[keep], Qa[keep], pa[keep], r[keep], vecs[keep]
                if a.size == 0:
                    break
        ia = inl[a]
        w = np.where(ia, md.w0, 0.0)
        n = a.size
        nin = ia.astype(np.float64) @ md.body_inc  # (n, B) kept markers per body
        pb = (nin <= st.prior_max_markers) & ~held[a][:, md.tree]
        prior_body[a] = pb
        lam_a = np.where(pb, lam_p, 0.0)
        lam[a] = lam_a
        uses_ref[a] |= pb.any(-1)
        r = np.where(ia[..., None], r, 0.0)
        # Normal equations.
        vpad = np.concatenate([vecs, np.zeros((n, 1, 3))], axis=1)
        V = vpad[:, md.vidx].reshape(n, M, 3 * B)
        wV = V * w[..., None]
        K2 = np.swapaxes(wV, -1, -2) @ V  # (n, 3B, 3B)
        K4 = K2.reshape(n, B, 3, B, 3)
        tr = np.einsum("naibi->nab", K4)
        H = np.zeros((n, md.P, md.P))
        Hrr = H[:, 3 * R :, 3 * R :].reshape(n, B, 3, B, 3)
        Hrr[...] = -K4.transpose(0, 3, 2, 1, 4)
        Hrr += tr[:, :, None, :, None] * eye3[None, None, :, None, :]
        C = (np.swapaxes(wV, -1, -2) @ r).reshape(n, B, 3, 3)
        g = np.empty((n, md.P))
        g[:, 3 * R :] = np.einsum("ijk,najk->nai", EPS, C).reshape(n, 3 * B)
        wt = w @ md.tree_inc  # (n, R)
        g[:, : 3 * R] = np.einsum("mr,nm,nmi->nri", md.tree_inc, w, r).reshape(n, 3 * R)
        Sv = np.einsum("mr,nmj->nrj", md.tree_inc, wV).reshape(n, R, B, 3)
        Hpr = np.einsum("ijk,nrak->nriaj", EPS, Sv)  # -skew(S)[i, j] = EPS[i, j, k] S[k]
        H[:, : 3 * R, 3 * R :] = Hpr.reshape(n, 3 * R, 3 * B)
        H[:, 3 * R :, : 3 * R] = np.swapaxes(H[:, : 3 * R, 3 * R :], -1, -2)
        Hpp = H[:, : 3 * R, : 3 * R].reshape(n, R, 3, R, 3)
        for rr in range(R):  # R is 1 or 2: a tiny setup-sized loop
            Hpp[:, rr, :, rr, :] = wt[:, rr, None, None] * eye3
        if pb.any():
            # Prior residual e_b = Q_b vee(L_ref⁻¹ L_b), Jacobian +I at b, -I at its parent.
            par = np.maximum(md.parent, 0)
            isroot = md.parent < 0
            Qp = np.where(isroot[None, :, None, None], eye3, Qa[:, par])
            Qrp = np.where(isroot[None, :, None, None], eye3, ref.Q[a][:, par])
            L = np.swapaxes(Qp, -1, -2) @ Qa
            Lr = np.swapaxes(Qrp, -1, -2) @ ref.Q[a]
            E = np.swapaxes(Lr, -1, -2) @ L
            eb = np.einsum("nbij,nbj->nbi", Qa, vee_skew_part(E))
            DtLD = np.einsum("bc,nb,bd->ncd", md.D, lam_a, md.D)
            Hrr += DtLD[:, :, None, :, None] * eye3[None, None, :, None, :]
            g[:, 3 * R :] -= np.einsum("bc,nb,nbi->nci", md.D, lam_a, eb).reshape(n, 3 * B)
        dg = np.einsum("nii->ni", H)
        mu = st.damping * dg.mean(-1) + 1e-12
        H[:, np.arange(md.P), np.arange(md.P)] += mu[:, None] + st.damping * dg
        step = np.linalg.solve(H, g[..., None])[..., 0]
        dp = step[:, : 3 * R].reshape(n, R, 3)
        dr = step[:, 3 * R :].reshape(n, B, 3)
        ang = np.linalg.norm(dr, axis=-1)
        big = ang > st.max_step
        if big.any():
            dr = np.where(big[..., None], dr * (st.max_step / np.maximum(ang, 1e-300))[..., None], dr)
        Q[a] = exp_so3(dr) @ Qa
        p[a] = pa + dp
        iters[a] += 1
        conv[a] = (ang.max(-1) < st.tol_rot) & (np.abs(dp).max(axis=(-1, -2)) < st.tol_pos)

    # 4. outputs --------------------------------------------------------------------
    vecs = _fk_vecs(md, Q)
    pts = np.einsum("kp,nki->npi", md.pts_T, vecs) + p[:, md.pts_tree]
    xh = pts[:, :M]
    origins = pts[:, M : M + B]
    joints = pts[:, M + B :]
    e = np.linalg.norm(x0 - xh, axis=-1)
    # ``inl`` is the kept set tested against the final pose (the one the last step used,
    # unless the iteration cap stopped a frame whose set was still changing).
    rejected = vis & ~inl
    ninl = inl.astype(np.float64) @ md.body_inc
    sse = np.where(inl, e * e, 0.0) @ md.body_inc
    err = np.sqrt(sse / np.where(ninl > 0, ninl, 1.0))
    err = np.where(ninl > 0, err, np.nan)
    held_b = held[:, md.tree]
    flags = np.zeros((N, B), np.uint8)
    flags |= np.where(ninl >= 2, SOLVED_FROM_MARKERS, 0).astype(np.uint8)
    flags |= np.where(prior_body & ~held_b, FROM_PRIOR, 0).astype(np.uint8)
    flags |= np.where((rejected.astype(np.float64) @ md.body_inc) > 0, OUTLIER_REJECTED, 0).astype(
        np.uint8
    )
    flags |= np.where(held_b, HELD | FROM_PRIOR, 0).astype(np.uint8)
    valid = ~held | ref.valid
    Wrot = Q @ md.rest
    par = np.maximum(md.parent, 0)
    Qp = np.where((md.parent < 0)[None, :, None, None], np.eye(3), Q[:, par])
    Lloc = np.swapaxes(Qp, -1, -2) @ Q
    quats = quat_from_matrix(np.concatenate([Wrot, Lloc], axis=1))
    bad_b = ~valid[:, md.tree]
    out: dict[str, NDArray[Any]] = {
        "body_positions": np.where(bad_b[..., None], np.nan, origins),
        "body_rotations": np.where(bad_b[..., None], np.nan, quats[:, :B]),
        "local_rotations": np.where(bad_b[..., None], np.nan, quats[:, B:]),
        "joint_positions": np.where(bad_b[:, md.joint_child][..., None], np.nan, joints),
        "root_positions": np.where(~valid[..., None], np.nan, p),
        "err": err,
        "flags": flags,
        "rejected": rejected,
        "n_used": inl.sum(-1).astype(np.int64),
        "iterations": iters,
    }
    return _Result(Q=Q, p=p, valid=valid, uses_ref=uses_ref, out=out)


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
        self._p = np.zeros((md.R, 3))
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
        cat = {
            k: (np.concatenate(v, 0) if v else _empty(k, md)) for k, v in outs.items()
        }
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
            p=np.broadcast_to(self._p, (n, md.R, 3)),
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
