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

The weights ``w`` (markers seen, not rejected by the IK, on a body the IK posed) are
fixed for the run. Directions the data cannot see (a body frame's orientation against its
offsets, a hinge centre's slide along its axis) are held by the damping and set
afterwards by the caller's conventions (rest alignment, hinge slide).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.rotations import exp_so3, skew

Array = NDArray[np.float64]

CHUNK_FRAMES = 128  # frames per block of the batched products (bounds the memory)
LAMBDA_START = 1e-3  # Marquardt damping: lambda times each diagonal element of the system
LAMBDA_UP = 4.0
LAMBDA_DOWN = 3.0


@dataclass
class BundleResult:
    """Offsets after the run, the poses they go with, and the cost history (metres RMS)."""

    marker_offsets: Array  # (M, 3)
    joint_offsets: Array  # (B, 3), zero for roots
    rotations: Array  # (T, B, 3, 3)
    root_positions: Array  # (T, K, 3)
    rms: list[float]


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


def bundle_adjust(
    R0: Array,
    p0: Array,
    u0: Array,
    j0: Array,
    X: Array,
    w: Array,
    par: NDArray[np.intp],
    path: Array,
    mb: NDArray[np.intp],
    tree_of_body: NDArray[np.intp],
    free: NDArray[np.bool_],
    n_iter: int = 6,
) -> BundleResult:
    """Minimise the markers' squared residual over poses and offsets together.

    Parameters
    ----------
    R0 : (T, B, 3, 3) body rotations (world from body) to start from.
    p0 : (T, K, 3) root origins (one per tree).
    u0, j0 : (M, 3) marker and (B, 3) joint offsets (``j0`` zero for roots).
    X : (T, M, 3) markers; w : (T, M) 0/1 weights (see module doc).
    par, path, mb, tree_of_body : the skeleton's parent index, (B, B) path matrix, marker
        body index and each body's tree.
    free : (3M + 3B,) which offset coordinates may change.
    """
    T, B = R0.shape[:2]
    M = u0.shape[0]
    K = p0.shape[1]
    P = 3 * K + 3 * B
    U = 3 * M + 3 * B
    C = path[mb]  # (M, B)
    tree = tree_of_body
    # via[m, k]: the child of ancestor k on the path to marker m's body (-1 if none)
    via = np.full((M, B), -1, np.intp)
    for c in range(B):  # setup over bodies, once per run
        if par[c] >= 0:
            via[C[:, c] > 0, par[c]] = c
    onehot = np.eye(K)[tree[mb]]  # (M, K)
    x = np.where(w[..., None] > 0, X, 0.0)
    R, p, u, j = R0.copy(), p0.copy(), u0.copy(), j0.copy()

    def cost(R: Array, p: Array, u: Array, j: Array) -> float:
        r = x - _predict(R, p, u, j, C, par, mb, tree)
        return float((w * (r * r).sum(axis=2)).sum())

    n_obs = max(float(w.sum()), 1.0)
    f = cost(R, p, u, j)
    hist = [np.sqrt(f / n_obs)]
    lam = LAMBDA_START
    fz = ~free
    for _ in range(n_iter):
        # ---- normal equations, frame blocks eliminated chunk by chunk
        pred = _predict(R, p, u, j, C, par, mb, tree)
        res = x - pred  # (T, M, 3)
        L = _levers(R, u, j, mb, via)  # (T, M, B, 3)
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
    return BundleResult(u, j, R, p, [float(h) for h in hist])
