"""Step 2/3 of the method: a joint point whose distance to every marker stays constant.

Theory of operation
-------------------
For a pair of bodies A, B with markers ``m_i(t)`` (both bodies pooled), the joint is a free
point ``c_t`` per frame and a radius ``r_i`` per marker. The cost (Kirk et al. 2005) is::

    E = mean_i Var_t |c_t - m_i(t)|  +  w * mean_{i,t} |c_t - m_i(t)|

No body rotation is needed, which is what lets the method work with one or two markers
per bone. Writing ``d_it = |c_t - m_i(t)|``, for fixed ``c`` the best radii are
``r_i = mean_t d_it``; for fixed radii, since ``(d - r)^2 + w d = (d - (r - w/2))^2 + const``,
each frame is a multilateration towards the shrunk radii ``r_i - w/2``: the distance
penalty just pulls the point a hair towards the markers, which is enough to stop it
running off to infinity. We alternate one radius update with one damped Gauss-Newton step
on every ``c_t``; all pairs and all frames are processed together as padded, weighted
``(P, F, N)`` arrays, so a whole stage is a few dozen batched 3x3 solves.

Local minima are real (a frame can sit in a mirror solution; a pair can converge far from
the joint). We run several starts (the midpoint of the two bodies, and a joint fixed in a
rigid frame of one body when it has three or more points - a sphere fit that is linear
and close to the answer) and keep the best per pair; then every frame is retried from its
neighbours' solution and kept where that is better.

Residual degrees of freedom: with ``n`` markers and 3 free coordinates per frame, a
perfect-noise fit still leaves ``n - 3`` residual dimensions per frame, so the raw cost
of pairs with few markers is biased low. :func:`dof_corrected` rescales the mean squared
residual by ``n / (n - 3)`` (infinite below four markers), which is the fair score for a
topology edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.rigid_frames import body_frames

Array = NDArray[np.float64]

DISTANCE_WEIGHT = 0.125e-3
"""Weight of the mean-distance term, in metres (0.125 with distances in mm, as published)."""


@dataclass(frozen=True)
class FreeJointFit:
    """Result of a batched free-point joint fit over P problems and F frames."""

    centres: Array  # (P, F, 3) joint point per frame; NaN where 1-2 markers left it free
    radii: Array  # (P, N) constant distance to each (padded) marker
    rms: Array  # (P,) RMS of d_it - r_i over the weighted samples, metres
    mean_distance: Array  # (P,) mean joint-to-marker distance, metres
    frame_rms: Array  # (P, F) per-frame RMS residual
    n_markers: NDArray[np.intp]  # (P,) real (unpadded) markers per problem
    cost: Array  # (P,) the objective E


def pack_pairs(
    markers: Array, groups: list[NDArray[np.intp]]
) -> tuple[Array, Array, NDArray[np.intp]]:
    """Stack marker subsets into padded ``(P, F, N, 3)`` arrays with weights ``(P, F, N)``."""
    P = len(groups)
    F = markers.shape[0]
    N = max(len(g) for g in groups)
    X = np.zeros((P, F, N, 3))
    W = np.zeros((P, F, N))
    for p, g in enumerate(groups):
        sub = markers[:, g]
        seen = np.all(np.isfinite(sub), axis=2)
        X[p, :, : len(g)] = np.where(seen[..., None], sub, 0.0)
        W[p, :, : len(g)] = seen
    return X, W, np.array([len(g) for g in groups], np.intp)


def fit_free_joints(
    X: Array,
    W: Array,
    start: Array,
    *,
    distance_weight: float = DISTANCE_WEIGHT,
    n_iter: int = 15,
    min_seen: int = 4,
    smooth: float = 0.0,
) -> FreeJointFit:
    """Minimise the Kirk cost for P problems at once.

    Parameters
    ----------
    X : (P, F, N, 3) marker positions (padded, any value where ``W == 0``), metres.
    W : (P, F, N) sample weights (0 = missing or padding).
    start : (P, F, 3) initial joint points (no NaN).
    distance_weight : weight of the mean-distance term, metres.
    n_iter : maximum joint Gauss-Newton iterations.
    min_seen : frames with fewer seen markers do not enter the radius update or the
        residual (they are weakly constrained and were the main error source under
        occlusion); their point is still solved, damped towards its start (and reported
        as NaN, without ``smooth``, where only one or two markers are seen).
    smooth : weight of a pull of each frame's point towards the mean of its two
        neighbours in the frame sequence (use on consecutive frames only).

    Layout: inside, vectors are held coordinate-major, ``(P, 3, F, N)``, and every 3x3
    per frame as six ``(P, F)`` arrays of its entries, so each step is a few passes of
    plain elementwise arithmetic over contiguous blocks; numpy's batched ``matmul`` and
    ``einsum`` over millions of tiny 3x3 and 3xN blocks cost 2-3 times as much (measured:
    0.45 s against 0.19 s for the 70 pairs of 300 frames the topology of a 60 s human
    scores, with the same radii and residuals to 1e-11 m; only the point of a frame with
    one or two markers, which nothing fixes, ended elsewhere: it is NaN now, see below).
    """
    P, F, N, _ = X.shape
    Xc = np.ascontiguousarray(X.transpose(0, 3, 1, 2))  # (P, 3, F, N)
    c = np.ascontiguousarray(start.transpose(0, 2, 1))  # (P, 3, F)
    nseen = W.sum(axis=2)  # (P, F)
    frame_ok = (nseen >= min_seen).astype(np.float64)
    Wr = W * frame_ok[..., None]
    denom_r = np.maximum(Wr.sum(axis=1), 1e-12)  # (P, N)
    shrink = 0.5 * distance_weight
    diff = c[..., None] - Xc
    r = (Wr * _lengths(diff)).sum(axis=1) / denom_r
    pad = W.sum(axis=1) == 0  # (P, N) padded or never-seen columns
    Hrr = Wr.sum(axis=1) + pad  # (P, N) diagonal of the radius block
    diag = np.arange(N)
    K = np.empty_like(Xc)
    for _it in range(n_iter):
        # Joint Gauss-Newton on (c_t, r_i): block-diagonal in the frames, so the radii are
        # solved through the (N x N) Schur complement and each c_t by a 3x3 adjugate.
        np.subtract(c[..., None], Xc, out=diff)
        d = _lengths(diff)
        u = diff / d[:, None]  # unit vectors from the markers to the point
        wu = diff * (W / d)[:, None]
        e = d - (r[:, None] - shrink)
        # Hcc = sum_n W u u^T (+ damping), as its six entries per frame
        h = {(i, j): np.einsum("pfn,pfn->pf", wu[:, i], u[:, j]) for i, j in _UPPER}
        lam = 1e-3 * (h[0, 0] + h[1, 1] + h[2, 2]) / 3 + 1e-9
        gc = np.einsum("pifn,pfn->pif", wu, e)  # (P, 3, F)
        if smooth > 0 and F >= 3:
            nb = np.empty_like(c)
            nb[:, :, 1:-1] = 0.5 * (c[:, :, :-2] + c[:, :, 2:])
            nb[:, :, 0] = c[:, :, 1]
            nb[:, :, -1] = c[:, :, -2]
            lam = lam + smooth
            gc = gc + smooth * (c - nb)
        for i in range(3):
            h[i, i] = h[i, i] + lam
        hi = _inv3_entries(h)
        # d e_i / d r_i = -1: the coupling block Hcr is -wru, (3 x N) per frame
        wru = wu * frame_ok[:, None, :, None]
        gr = -(Wr * e).sum(axis=1)  # (P, N)
        # K = Hcc^-1 Hcr, per frame
        for i in range(3):
            np.multiply(hi[i, 0][..., None], wru[:, 0], out=K[:, i])
            K[:, i] += hi[i, 1][..., None] * wru[:, 1]
            K[:, i] += hi[i, 2][..., None] * wru[:, 2]
        K *= -1.0
        A = wru.reshape(P, 3 * F, N)
        Kf = K.reshape(P, 3 * F, N)
        S = np.matmul(A.swapaxes(1, 2), Kf)  # -sum_t Hcr^T K, (P, N, N)
        S[:, diag, diag] += Hrr * (1 + 1e-6) + 1e-12
        rhs = -gr + np.matmul(gc.reshape(P, 1, 3 * F), Kf)[:, 0]
        dr = np.linalg.solve(S, rhs[..., None])[..., 0]
        dr[pad] = 0.0
        v = gc - np.matmul(A, dr[:, :, None])[..., 0].reshape(P, 3, F)
        dc = np.empty_like(c)
        for i in range(3):
            dc[:, i] = -(hi[i, 0] * v[:, 0] + hi[i, 1] * v[:, 1] + hi[i, 2] * v[:, 2])
        # Cap the step so a bad frame cannot fling its point across the room.
        norm = np.sqrt((dc**2).sum(axis=1, keepdims=True))
        dc *= np.minimum(1.0, 0.05 / np.maximum(norm, 1e-12))
        c += dc
        r = r + np.clip(dr, -0.05, 0.05)
        if float(np.abs(dc).max()) < 2e-6 and float(np.abs(dr).max()) < 2e-6:
            break
    np.subtract(c[..., None], Xc, out=diff)
    d = np.sqrt(np.einsum("pifn,pifn->pfn", diff, diff))
    r = (Wr * d).sum(axis=1) / denom_r
    res2 = (d - r[:, None]) ** 2
    wsum = np.maximum(Wr.sum(axis=(1, 2)), 1e-12)
    msq = (res2 * Wr).sum(axis=(1, 2)) / wsum
    mean_d = (Wr * d).sum(axis=(1, 2)) / wsum
    frame_rms = np.sqrt((res2 * W).sum(axis=2) / np.maximum(nseen, 1))
    n_real = (W.sum(axis=1) > 0).sum(axis=1)
    centres = np.ascontiguousarray(c.transpose(0, 2, 1))
    if smooth <= 0:
        # One or two seen markers leave the point anywhere on a sphere or a circle, and
        # the steps wander along it, so the last digit of a sum decides where it ends
        # (measured: 0.4-0.7 m apart between two orderings of the same arithmetic); said
        # as NaN rather than passed on as a start or a borrowed point. Three markers leave
        # two mirror points and the steps stay by the start's: kept.
        centres[nseen < 3] = np.nan
    return FreeJointFit(
        centres=centres,
        radii=r,
        rms=np.sqrt(msq),
        mean_distance=mean_d,
        frame_rms=frame_rms,
        n_markers=n_real.astype(np.intp),
        cost=msq + distance_weight * mean_d,
    )


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _lengths(diff: Array) -> Array:
    """(P, 3, F, N) coordinate-major vectors -> (P, F, N) lengths, kept off zero."""
    return np.maximum(np.sqrt(np.einsum("pifn,pifn->pfn", diff, diff)), 1e-9)


def _inv3_entries(h: dict[tuple[int, int], Array]) -> dict[tuple[int, int], Array]:
    """Entries of the inverses of many symmetric 3x3 matrices given by their upper
    entries ``h[i, j]`` (i <= j), by the adjugate; returns all nine ``(i, j)``."""
    a, b, c = h[0, 0], h[0, 1], h[0, 2]
    e, f, i = h[1, 1], h[1, 2], h[2, 2]
    A = e * i - f * f
    B = c * f - b * i
    C = b * f - c * e
    E = a * i - c * c
    F = b * c - a * f
    I_ = a * e - b * b
    det = a * A + b * B + c * C
    q = 1.0 / np.where(np.abs(det) > 1e-300, det, 1e-300)
    A, B, C, E, F, I_ = A * q, B * q, C * q, E * q, F * q, I_ * q
    return {
        (0, 0): A, (0, 1): B, (0, 2): C,
        (1, 0): B, (1, 1): E, (1, 2): F,
        (2, 0): C, (2, 1): F, (2, 2): I_,
    }  # fmt: skip


def dof_corrected(fit: FreeJointFit, distance_weight: float = DISTANCE_WEIGHT) -> Array:
    """Edge score: DoF-corrected variance plus the distance term, as an RMS (metres).

    With ``n`` markers and 3 free coordinates per frame the residual variance of a perfect
    fit is biased low by ``(n - 3) / n``; we undo that (for ``n <= 3`` nothing is left to
    measure and the variance is counted four-fold). The distance term ``w * mean d`` is
    kept in the score as in the published cost: it is what stops a pair of unrelated
    bodies from scoring well with a joint far from both.
    """
    n = fit.n_markers.astype(np.float64)
    factor = np.where(n > 3, n / np.maximum(n - 3, 1.0), 4.0)
    return np.sqrt(fit.rms**2 * factor + distance_weight * fit.mean_distance)


def nan_centroid(points: Array) -> Array:
    """(T, n, 3) -> (T, 3) centroid of the seen points, NaN where none is seen."""
    seen = np.all(np.isfinite(points), axis=2)
    s = np.where(seen[..., None], points, 0.0).sum(axis=1)
    k = seen.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = s / k[:, None]
    out[k == 0] = np.nan
    return out


def fill_nan_time(x: Array) -> Array:
    """Fill NaN rows of a (F, 3) series by nearest-neighbour in time (for starts only)."""
    ok = np.all(np.isfinite(x), axis=1)
    if ok.all():
        return x
    if not ok.any():
        return np.zeros_like(x)
    idx = np.flatnonzero(ok)
    pos = np.searchsorted(idx, np.arange(len(x)))
    pos = np.clip(pos, 0, len(idx) - 1)
    prev = np.clip(pos - 1, 0, len(idx) - 1)
    ar = np.arange(len(x))
    choose = np.where(np.abs(idx[prev] - ar) < np.abs(idx[pos] - ar), idx[prev], idx[pos])
    return x[choose]


BodyFrame = tuple[Array, Array, NDArray[np.bool_]]


def anchor_frame(anchor: Array) -> BodyFrame | None:
    """Per-frame rigid frame ``(R, t, ok)`` of a body with >= 3 points, or None."""
    R, t, ok, shape = body_frames(anchor)
    if shape is None or ok.sum() < 10:
        return None
    return R, t, ok


def sphere_fit_start(anchor: Array, moving: Array, frame: BodyFrame | None = None) -> Array | None:
    """Joint fixed in the rigid frame of ``anchor`` (>= 3 points): a linear sphere fit.

    Each ``moving`` point, seen from the anchor's frame, stays on a sphere about the joint.
    Solving ``2 y.p + k_i = |y|^2`` (``k_i = rho_i^2 - |p|^2``) is linear least squares; it
    is biased for small motion ranges but lands next to the answer, which is all a start
    needs. ``frame`` may pass the anchor's precomputed :func:`anchor_frame`. Returns
    (F, 3) world joint points, or None when the anchor has no frame.
    """
    fr = frame if frame is not None else anchor_frame(anchor)
    if fr is None:
        return None
    R, t, ok = fr
    y = np.einsum("tji,tnj->tni", R, moving - t[:, None])[ok]  # into anchor frame
    n = moving.shape[1]
    good = np.all(np.isfinite(y), axis=2)  # (F', n)
    if (good.sum(axis=0) >= 10).sum() == 0:
        return None
    # Stack every (frame, marker) sample as one row: [2 y, one-hot marker] . [p, k] = |y|^2
    yy = np.where(good[..., None], y, 0.0)
    A = np.zeros((*good.shape, 3 + n))
    A[..., :3] = 2 * yy
    A[..., 3:] = np.eye(n)[None] * good[..., None]
    b = (yy**2).sum(axis=2)
    A = A[good]
    b = b[good]
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    p = sol[:3]
    if not np.isfinite(p).all():
        return None
    world = np.einsum("tij,j->ti", R, p) + t
    world[~ok] = np.nan
    return fill_nan_time(world)
