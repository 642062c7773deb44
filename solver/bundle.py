"""Bundle adjustment of a skeleton: poses and offsets solved together (Levenberg-Marquardt).

Why: the refinement's alternation (IK for the poses, then a linear solve for the offsets
at fixed poses) moves slowly along directions where a pose change and an offset change
trade off, and it is not a descent on one cost (the IK has its own priors and rejections),
so run long it wanders: on the ``two_per_limb`` case (two markers per limb segment) its
marker residual stayed at 2.3-2.4 mm, or grew, while the true skeleton refined reaches
2.0 mm, and knees were left 50-90 mm off. Here the same cost,

    sum_t sum_m w_tm |X_tm - x_m(t)|^2,
    x_m(t) = p_root(t) + sum_{c on the path} R_par(c)(t) j_c + R_b(t) u_m,

is minimised over every frame's root position and body rotations *and* the offsets at
once, by Gauss-Newton steps with Levenberg-Marquardt damping. Each frame's pose block
(3 per root, 3 per body) touches only that frame's markers, so it is eliminated frame by
frame (Schur complement, batched over frames); what remains is one system in the offsets.

The weights ``w`` are fixed for the run: zero for a marker not seen, rejected by the IK or
on a body the IK did not pose, else the marker's weight (the refinement weights markers
that fit far worse than the rest down: :func:`solver.refine.bundle_weights`). Directions
the data cannot see (a body frame's orientation against its offsets, a hinge centre's
slide along its axis) are held by the damping and set afterwards by the caller's
conventions (rest alignment, hinge slide).

The same normal equations, at the run's last iteration, give each joint's covariance
(:func:`joint_covariances`): how well the whole fit locates it, which is what the
skeleton's ``uncertainty`` and its not-identifiable flag for loose joints come from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.rotations import exp_so3, skew
from solver.subsample import evenly_spaced

Array = NDArray[np.float64]

CHUNK_FRAMES = 128  # frames per block of the batched products (bounds the memory)
LAMBDA_START = 1e-3  # Marquardt damping: lambda times each diagonal element of the system
LAMBDA_UP = 4.0
LAMBDA_DOWN = 3.0
PROPAGATION_FRAMES = 50  # frames a joint's covariance is averaged over (joint_covariances)


@dataclass(frozen=True)
class BundleProblem:
    """What a bundle adjustment fits and what it may change; the same for a run and for
    the covariances of its result (:func:`joint_covariances`)."""

    X: Array  # (T, M, 3) markers
    w: Array  # (T, M) weights, 0 where unusable (see module doc)
    par: NDArray[np.intp]  # (B,) parent body, -1 for roots
    path: Array  # (B, B) path matrix
    mb: NDArray[np.intp]  # (M,) each marker's body
    tree_of_body: NDArray[np.intp]  # (B,) each body's tree
    free: NDArray[np.bool_]  # (3M + 3B,) which offset coordinates may change


@dataclass(frozen=True)
class BundleState:
    """Poses and offsets: ``R`` (T, B, 3, 3) body rotations (world from body), ``p``
    (T, K, 3) root origins (one per tree), ``u`` (M, 3) marker and ``j`` (B, 3) joint
    offsets (zero for roots)."""

    R: Array
    p: Array
    u: Array
    j: Array


@dataclass
class BundleResult:
    """Offsets after the run, the poses they go with, and the cost history (metres RMS)."""

    marker_offsets: Array  # (M, 3)
    joint_offsets: Array  # (B, 3), zero for roots
    rotations: Array  # (T, B, 3, 3)
    root_positions: Array  # (T, K, 3)
    rms: list[float]
    linearised: Linearisation | None = None  # the last iteration's, for the covariances

    @property
    def state(self) -> BundleState:
        """Where the run ended."""
        return BundleState(
            self.rotations, self.root_positions, self.marker_offsets, self.joint_offsets
        )


def _levers(R: Array, u: Array, j: Array, mb: NDArray[np.intp], via: NDArray[np.intp]) -> Array:
    """(T, M, B, 3) the world vector each body's rotation turns for each marker.

    A marker on body ``b`` is moved by ``R_k`` through ``R_k j_c`` for each ancestor ``k``
    (``c`` its child on the path, ``via[m, k]``) and through ``R_b u_m`` on its own body.
    """
    M, B = via.shape
    a = np.zeros((M, B, 3))
    anc = via >= 0
    a[anc] = j[via[anc]]
    a[np.arange(M), mb] = u
    return np.einsum("tkab,mkb->tmka", R, a, optimize=True)


def _predict(
    R: Array,
    p: Array,
    u: Array,
    j: Array,
    C: Array,
    par: NDArray[np.intp],
    mb: NDArray[np.intp],
    tree: NDArray[np.intp],
) -> Array:
    """(T, M, 3) model marker positions."""
    Rp = np.where((par < 0)[None, :, None, None], 0.0, R[:, np.maximum(par, 0)])
    jw = np.einsum("tcab,cb->tca", Rp, j)  # (T, B, 3) each joint offset in the world
    origin = p[:, tree[mb]] + np.einsum("mc,tca->tma", C, jw)
    return origin + np.einsum("tmab,mb->tma", R[:, mb], u)


@dataclass(frozen=True)
class _Geometry:
    """What stays fixed through a run: the tree, which body each marker rides on, and the
    index tables the Jacobians are built from."""

    par: NDArray[np.intp]  # (B,) parent body, -1 for roots
    mb: NDArray[np.intp]  # (M,) each marker's body
    tree: NDArray[np.intp]  # (B,) each body's tree
    C: Array  # (M, B) path matrix rows of the markers' bodies
    via: NDArray[np.intp]  # (M, B) the child of ancestor k on the path to marker m's body
    onehot: Array  # (M, K) each marker's tree

    @property
    def sizes(self) -> tuple[int, int, int]:
        """(M, B, K): markers, bodies, trees."""
        return self.mb.size, self.par.size, self.onehot.shape[1]


def _geometry(
    par: NDArray[np.intp],
    path: Array,
    mb: NDArray[np.intp],
    tree_of_body: NDArray[np.intp],
    n_trees: int,
) -> _Geometry:
    C = path[mb]
    M, B = C.shape
    via = np.full((M, B), -1, np.intp)
    for c in range(B):  # setup over bodies, once per run
        if par[c] >= 0:
            via[C[:, c] > 0, par[c]] = c
    onehot = np.eye(n_trees)[tree_of_body[mb]]
    return _Geometry(par, mb, tree_of_body, C, via, onehot)


@dataclass
class _NormalEquations:
    """Gauss-Newton normal equations, pose blocks per frame: ``A`` (T, P, P) each frame's
    pose block, ``B`` (T, P, U) its coupling to the offsets, ``Hoo`` (U, U) the offsets'
    block; ``gp`` (T, P) and ``go`` (U,) the gradients."""

    A: Array
    B: Array
    gp: Array
    Hoo: Array
    go: Array


@dataclass
class Linearisation:
    """A state and its normal equations: the last iteration's, which
    :func:`joint_covariances` reuses rather than build again."""

    state: BundleState
    normal: _NormalEquations


def _normal_equations(
    R: Array, p: Array, u: Array, j: Array, x: Array, w: Array, geo: _Geometry
) -> _NormalEquations:
    """The normal equations at one state, built chunk by chunk over frames (memory)."""
    par, mb, C, onehot = geo.par, geo.mb, geo.C, geo.onehot
    M, B, K = geo.sizes
    T = R.shape[0]
    P = 3 * K + 3 * B
    U = 3 * M + 3 * B
    res = x - _predict(R, p, u, j, C, par, mb, geo.tree)  # (T, M, 3)
    L = _levers(R, u, j, mb, geo.via)  # (T, M, B, 3)
    Rp = np.where((par < 0)[None, :, None, None], 0.0, R[:, np.maximum(par, 0)])
    A_all = np.empty((T, P, P))
    Bm_all = np.empty((T, P, U))
    gp_all = np.empty((T, P))
    Hoo = np.zeros((U, U))
    go = np.zeros(U)
    for s in range(0, T, CHUNK_FRAMES):
        sl = slice(s, min(T, s + CHUNK_FRAMES))
        n = sl.stop - sl.start
        ww = w[sl]
        # pose Jacobian (n, M, 3, P): roots' translation, then each body's rotation
        Jp = np.zeros((n, M, 3, P))
        Jp[:, :, :, : 3 * K] = np.einsum("mk,ab->makb", onehot, np.eye(3)).reshape(M, 3, 3 * K)[
            None
        ]
        Jp[:, :, :, 3 * K :] = -skew(L[sl]).transpose(0, 1, 3, 2, 4).reshape(n, M, 3, 3 * B)
        Jw = Jp * np.sqrt(ww)[:, :, None, None]
        Jf = Jw.reshape(n, 3 * M, P)
        A_all[sl] = np.matmul(Jf.transpose(0, 2, 1), Jf)
        gp_all[sl] = np.einsum("tmap,tm,tma->tp", Jp, ww, res[sl], optimize=True)
        Rm = R[sl][:, mb]  # (n, M, 3, 3)
        Bu = np.einsum("tmap,tm,tmab->tpmb", Jp, ww, Rm, optimize=True)
        Jc = np.einsum("tm,mc,tmap->tcpa", ww, C, Jp, optimize=True)
        Bj = np.einsum("tcpa,tcab->tpcb", Jc, Rp[sl], optimize=True)
        Bm_all[sl] = np.concatenate([Bu.reshape(n, P, 3 * M), Bj.reshape(n, P, 3 * B)], 2)
        # offset block: markers' own, marker-joint and joint-joint parts
        n_m = ww.sum(axis=0)
        Hoo[: 3 * M, : 3 * M] += np.kron(np.diag(n_m), np.eye(3))
        mj = np.einsum("ti,ic,tiab,tcae->ibce", ww, C, Rm, Rp[sl], optimize=True)
        Hoo[: 3 * M, 3 * M :] += mj.reshape(3 * M, 3 * B)
        Nc = np.einsum("ti,ic,id->tcd", ww, C, C, optimize=True)
        Hoo[3 * M :, 3 * M :] += np.einsum(
            "tcd,tcab,tdae->cbde", Nc, Rp[sl], Rp[sl], optimize=True
        ).reshape(3 * B, 3 * B)
        go[: 3 * M] += np.einsum("ti,tiab,tia->ib", ww, Rm, res[sl], optimize=True).reshape(-1)
        wr = np.einsum("ti,ic,tia->tca", ww, C, res[sl], optimize=True)
        go[3 * M :] += np.einsum("tcab,tca->cb", Rp[sl], wr, optimize=True).reshape(-1)
    Hoo[3 * M :, : 3 * M] = Hoo[: 3 * M, 3 * M :].T
    return _NormalEquations(A_all, Bm_all, gp_all, Hoo, go)


def bundle_adjust(start: BundleState, problem: BundleProblem, n_iter: int = 6) -> BundleResult:
    """Minimise the markers' squared residual over poses and offsets together, from
    ``start`` (poses and offsets), for ``problem`` (markers, weights, tree, free offsets)."""
    R, p, u, j = start.R.copy(), start.p.copy(), start.u.copy(), start.j.copy()
    w, par, mb, free = problem.w, problem.par, problem.mb, problem.free
    T, B = R.shape[:2]
    M = u.shape[0]
    K = p.shape[1]
    P = 3 * K + 3 * B
    U = 3 * M + 3 * B
    geo = _geometry(par, problem.path, mb, problem.tree_of_body, K)
    C, tree = geo.C, geo.tree
    x = np.where(w[..., None] > 0, problem.X, 0.0)

    def cost(R: Array, p: Array, u: Array, j: Array) -> float:
        r = x - _predict(R, p, u, j, C, par, mb, tree)
        return float((w * (r * r).sum(axis=2)).sum())

    n_obs = max(float(w.sum()), 1.0)
    f = cost(R, p, u, j)
    hist = [np.sqrt(f / n_obs)]
    lam = LAMBDA_START
    fz = ~free
    last = None
    for _ in range(n_iter):
        ne = _normal_equations(R, p, u, j, x, w, geo)
        last = Linearisation(BundleState(R, p, u, j), ne)
        A_all, Bm_all, gp_all, Hoo, go = ne.A, ne.B, ne.gp, ne.Hoo, ne.go
        dA = np.einsum("tii->ti", A_all)
        scale_p = max(float(dA.mean()), 1e-12)
        scale_o = max(float(np.trace(Hoo)) / U, 1e-12)
        for _attempt in range(6):
            Ad = A_all + (lam * (dA + 1e-6 * scale_p))[:, :, None] * np.eye(P)
            Ainv = np.linalg.inv(Ad)  # batched: far cheaper than a solve with U right sides
            ZB = np.matmul(Ainv, Bm_all)
            Zg = np.einsum("tpq,tq->tp", Ainv, gp_all)
            S = Hoo - Bm_all.reshape(-1, U).T @ ZB.reshape(-1, U)
            rhs = go - np.einsum("tpu,tp->u", Bm_all, Zg)
            d_o = np.zeros(U)
            Sf = S[np.ix_(free, free)]
            Sf = Sf + lam * (np.diag(np.diag(Sf)) + 1e-6 * scale_o * np.eye(Sf.shape[0]))
            d_o[free] = np.linalg.solve(Sf, rhs[free])
            d_o[fz] = 0.0
            d_p = Zg - np.einsum("tpu,u->tp", ZB, d_o)  # (T, P)
            p_new = p + d_p[:, : 3 * K].reshape(T, K, 3)
            R_new = np.matmul(exp_so3(d_p[:, 3 * K :].reshape(T, B, 3)), R)
            u_new = u + d_o[: 3 * M].reshape(M, 3)
            j_new = j + d_o[3 * M :].reshape(B, 3)
            j_new[par < 0] = 0.0
            f_new = cost(R_new, p_new, u_new, j_new)
            if f_new < f:
                R, p, u, j, f = R_new, p_new, u_new, j_new, f_new
                lam = max(lam / LAMBDA_DOWN, 1e-9)
                break
            lam *= LAMBDA_UP
        else:
            break
        hist.append(np.sqrt(f / n_obs))
    return BundleResult(u, j, R, p, [float(h) for h in hist], last)


def _gauge_directions(u: Array, j: Array, geo: _Geometry) -> Array:
    """(U, G) the offset changes that leave every model marker where it is.

    Turning a body's frame by a small ``w`` (and its pose by the inverse) changes its
    markers' and its children's joint offsets by ``v x w`` each; moving a root's origin
    inside the root shifts its markers' and its children's offsets alike. The data cannot
    see these, so the offsets' normal matrix is singular along them; any quantity that
    does not depend on the frames (a joint's world position) is blind to them too.
    """
    par, mb = geo.par, geo.mb
    M, B, _ = geo.sizes
    U = 3 * M + 3 * B
    cols = []
    for b in range(B):  # a loop over bodies, three or six columns each
        rows = [3 * m for m in np.flatnonzero(mb == b)]
        rows += [3 * M + 3 * c for c in np.flatnonzero(par == b)]
        vecs = [u[m] for m in np.flatnonzero(mb == b)] + [j[c] for c in np.flatnonzero(par == b)]
        for a in range(3):
            v = np.zeros(U)
            for r, x in zip(rows, vecs, strict=True):
                v[r : r + 3] = skew(x)[:, a]
            cols.append(v)
            if par[b] < 0:
                t = np.zeros(U)
                for r in rows:
                    t[r + a] = 1.0
                cols.append(t)
    return np.stack(cols, axis=1) if cols else np.zeros((U, 0))


def joint_covariances(
    state: BundleState, problem: BundleProblem, normal: _NormalEquations | None = None
) -> Array:
    """(B, 3, 3) covariance (m^2) of each body's proximal joint, in its parent's frame.

    Why: a joint is *located* when the data pin its position relative to both bodies,
    and how well they pin it is a property of the whole fit, not of one joint's swing or
    marker count (the same two plus two markers locate a knee within 3 mm below a
    four-marker pelvis and not at all in a chain of one-marker bodies). At the state given
    (a bundle adjustment's result or its last linearisation, for the problem it was run
    on) the offsets'
    covariance is ``s^2 S^-1``: ``S`` is the offsets' normal matrix with every frame's
    pose eliminated (so a pose that can absorb an offset change takes its share of the
    doubt), ``s^2`` the residual variance per coordinate. The joint's world position each
    frame is a linear function of offsets and poses; its offset-driven part, the error
    that is the same in every frame, is propagated and averaged over the frames in the
    parent's frame. The frames' gauge (:func:`_gauge_directions`) does not move a world
    position, so stiffening ``S`` along it changes nothing but makes it invertible;
    what stays near-singular (a hinge centre's slide along its axis, a chain no marker
    pins) shows as a large variance. Frames are taken as independent, so on slow skin
    motion the figure is a lower bound. Roots get zeros; coordinates not ``free`` are
    taken as known (with none free, every joint gets zeros: a lone still marker, a floor
    reference, is a one-body tree with nothing free). ``normal``: the normal equations at
    this state if they are at hand (:attr:`BundleResult.linearised`), which saves
    building them again (the larger part of the cost).
    """
    R, p, u, j = state.R, state.p, state.u, state.j
    w, par, path, mb, free = problem.w, problem.par, problem.path, problem.mb, problem.free
    tree_of_body = problem.tree_of_body
    if not free.any():  # nothing to be uncertain about (a lone marker's one-body tree)
        return np.zeros((par.size, 3, 3))
    T, B = R.shape[:2]
    K = p.shape[1]
    M = u.shape[0]
    P, U = 3 * K + 3 * B, 3 * M + 3 * B
    geo = _geometry(par, path, mb, tree_of_body, K)
    x = np.where(w[..., None] > 0, problem.X, 0.0)
    ne = _normal_equations(R, p, u, j, x, w, geo) if normal is None else normal
    dA = np.einsum("tii->ti", ne.A)
    scale_p = max(float(dA.mean()), 1e-12)
    fr = np.flatnonzero(free)
    Ainv = np.linalg.inv(ne.A + 1e-9 * scale_p * np.eye(P))  # batched, as in the run
    Bf = ne.B[:, :, fr]
    ZB = np.matmul(Ainv, Bf)  # (T, P, F)
    Sf = ne.Hoo[np.ix_(fr, fr)] - Bf.reshape(-1, fr.size).T @ ZB.reshape(-1, fr.size)
    V = _gauge_directions(u, j, geo)
    fixed = np.ones(U, bool)
    fixed[fr] = False
    # a frame some fixed coordinate pins has no gauge left to stiffen
    keep = np.linalg.norm(V[fixed], axis=0) <= 1e-9 * np.maximum(np.linalg.norm(V, axis=0), 1e-12)
    Vf = V[np.ix_(fr, np.flatnonzero(keep))]
    scale = max(float(np.trace(Sf)) / max(fr.size, 1), 1e-12)
    Sinv = np.linalg.inv(Sf + scale * (Vf @ Vf.T) + 1e-12 * scale * np.eye(fr.size))
    resid = x - _predict(R, p, u, j, geo.C, par, mb, geo.tree)
    cost = float((w * (resid * resid).sum(axis=2)).sum())
    dof = 3.0 * float(w.sum()) - T * P - fr.size + int(keep.sum())
    s2 = cost / max(dof, 1.0)
    # each body's origin: p_root + sum over the path of R_par(k) j_k
    viaJ = np.full((B, B), -1, np.intp)  # viaJ[c, b]: the child of b on the path to c
    for k in range(B):  # setup over bodies
        if par[k] >= 0:
            viaJ[path[:, k] > 0, par[k]] = k
    a = np.zeros((B, B, 3))
    anc = viaJ >= 0
    a[anc] = j[viaJ[anc]]
    # The frame average of the propagated covariance varies smoothly with the pose: 50
    # frames give it within a few per cent (the information in S comes from all of them).
    at = evenly_spaced(T, PROPAGATION_FRAMES)
    R, ZB, T = R[at], ZB[at], at.size
    Lj = np.einsum("tkab,ckb->tcka", R, a, optimize=True)  # (T, B, B, 3)
    Gp = np.zeros((T, B, 3, P))
    Gp[:, :, :, : 3 * K] = np.einsum("ck,ab->cakb", np.eye(K)[tree_of_body], np.eye(3)).reshape(
        B, 3, 3 * K
    )[None]
    Gp[:, :, :, 3 * K :] = -skew(Lj).transpose(0, 1, 3, 2, 4).reshape(T, B, 3, 3 * B)
    Rp = np.where((par < 0)[None, :, None, None], 0.0, R[:, np.maximum(par, 0)])
    # h: the origin's change per unit offset change once each frame's pose has followed
    h = -np.matmul(Gp.reshape(T, 3 * B, P), ZB)  # (T, 3B, F)
    jf = fr >= 3 * M  # free joint coordinates, among the free ones
    on_path = path * (par >= 0)[None, :]
    Go = np.einsum("ck,tkab->tcakb", on_path, Rp).reshape(T, 3 * B, 3 * B)
    h[:, :, jf] += Go[:, :, fr[jf] - 3 * M]
    hp = np.einsum("tcia,tcif->tcaf", Rp, h.reshape(T, B, 3, fr.size), optimize=True)
    hS = np.matmul(hp.reshape(T * 3 * B, fr.size), Sinv).reshape(T, B, 3, fr.size)
    cov_p = s2 * np.einsum("tcaf,tcbf->cab", hS, hp, optimize=True) / max(T, 1)
    cov_p[par < 0] = 0.0
    return cov_p
