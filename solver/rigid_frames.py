"""Rigid point sets: batched absolute orientation, reference shapes and body frames.

Everything here is vectorised over frames: one batched rotation fit over ``(T, 3, 3)``
covariances (:func:`solver.rotations.absolute_rotations`). Missing
points (NaN) simply get zero weight, so a body whose markers are partly occluded still
gets a frame whenever three of its points are seen.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from solver.rotations import absolute_rotations, uses_quaternion_fit

Array = NDArray[np.float64]


def kabsch(
    ref: Array, obs: Array, weights: Array | None = None
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Best rotation and translation with ``obs ≈ R @ ref + t``, per frame.

    Parameters
    ----------
    ref : (n, 3) or (T, n, 3) reference points.
    obs : (T, n, 3) observed points, NaN where missing.
    weights : optional (n,) or (T, n) non-negative weights.

    Returns
    -------
    R : (T, 3, 3) rotations (world_from_ref), identity where undetermined.
    t : (T, 3) translations, NaN where undetermined.
    ok : (T,) True where at least three non-collinear points were seen.
    """
    obs = np.asarray(obs, np.float64)
    T, n, _ = obs.shape
    ref_b = np.broadcast_to(ref, (T, n, 3))
    seen = np.all(np.isfinite(obs), axis=2) & np.all(np.isfinite(ref_b), axis=2)
    w = seen.astype(np.float64)
    if weights is not None:
        w = w * np.broadcast_to(weights, (T, n))
    wsum = w.sum(axis=1)
    safe = np.maximum(wsum, 1e-300)[:, None]
    o = np.where(seen[..., None], obs, 0.0)
    r = np.where(seen[..., None], ref_b, 0.0)
    co = (w[..., None] * o).sum(axis=1) / safe
    cr = (w[..., None] * r).sum(axis=1) / safe
    a = (r - cr[:, None]) * w[..., None]
    b = np.where(seen[..., None], o - co[:, None], 0.0)
    H = np.einsum("tni,tnj->tij", a, b)
    bound = None
    if uses_quaternion_fit(H):
        # (sum w |r - cr|^2 + sum w |b|^2) / 2 bounds the best fit from above
        ga = np.einsum("tni,tni->t", a, r - cr[:, None])
        bound = 0.5 * (ga + np.einsum("tn,tni,tni->t", w, b, b))
    R, s0, s1 = absolute_rotations(H, bound)
    # Three non-collinear points: the second singular value must be clearly non-zero.
    ok = (seen.sum(axis=1) >= 3) & (s1 > 1e-6 * np.maximum(s0, 1e-300)) & (s0 > 0)
    R[~ok] = np.eye(3)
    t = co - np.einsum("tij,tj->ti", R, cr)
    t[~ok] = np.nan
    return R, t, ok


def reference_shape(points: Array, n_iter: int = 3, max_frames: int = 600) -> Array | None:
    """Mean rigid shape of a point set by generalised Procrustes (centred, arbitrary axes).

    Uses frames where every point is seen, at most ``max_frames`` of them evenly spread;
    returns None when there are none (the caller then falls back to frames with partial
    visibility). Why 600 (was 2000; the callers pass up to 1200): a median over 600
    frames is the same shape to well under the skin's wobble, and the batched rotation
    fits of the Procrustes passes (then 3x3 SVDs) were most of the rigid-skeleton stage.
    Measured 2026-12-23:
    0.65 -> 0.45 s of the 60 s human's fit (1.04 -> 0.51 s on ``two_per_limb`` seed 3,
    1.8 -> 1.5 s on the real-skin subject), joint medians within 0.15 mm on human 0-3,
    occluded 0-1, ``two_per_limb`` 0-3, real-skin 1-7, two subjects and the chain, the
    same clusters and trees there and on the real takes (bones within 2 mm).

    Parameters
    ----------
    points : (T, n, 3) trajectories, NaN where missing.
    """
    full = np.isfinite(points).all(axis=(1, 2))
    idx = np.flatnonzero(full)
    if idx.size == 0:
        return None
    if idx.size > max_frames:
        idx = idx[np.linspace(0, idx.size - 1, max_frames).astype(int)]
    P = points[idx]
    shape = P[idx.size // 2] - P[idx.size // 2].mean(axis=0)
    for _ in range(n_iter):
        R, t, ok = kabsch(shape, P)
        if not ok.any():
            return shape
        # Bring every frame into the shape's axes and average.
        local = np.einsum("tji,tnj->tni", R[ok], P[ok] - t[ok][:, None])
        shape = np.median(local, axis=0)
        shape = shape - shape.mean(axis=0)
    return shape


def body_frames(points: Array) -> tuple[Array, Array, NDArray[np.bool_], Array | None]:
    """Per-frame frame of a rigid point set (markers, possibly with joint points).

    Returns ``(R, t, ok, shape)`` with ``points[t] ≈ R[t] @ shape + t[t]``.
    """
    shape = reference_shape(points)
    if shape is None:
        T = points.shape[0]
        return np.tile(np.eye(3), (T, 1, 1)), np.full((T, 3), np.nan), np.zeros(T, bool), None
    R, t, ok = kabsch(shape, points)
    return R, t, ok, shape


def rigid_spread(points: Array, min_frames: int = 20) -> Array:
    """(n,) RMS distance (metres) of each point from where the best rigid fit of the whole
    set puts it, over the frames a frame could be fitted on; NaN for a point seen on
    fewer than ``min_frames`` of them, or for all when the set has fewer than three
    points or no frame sees them all.

    Why: a pairwise distance statistic judges two markers at a time, and two wobbling
    skin markers drift 11-16 mm apart on one bone; a rigid fit of the whole group shares
    out the wobble and asks the one question that matters, whether the group moves as
    one body.
    """
    n = points.shape[1]
    out = np.full(n, np.nan)
    if n < 3:
        return out
    R, t, ok, shape = body_frames(points)
    if shape is None or not ok.any():
        return out
    pred = np.einsum("tij,nj->tni", R[ok], shape) + t[ok][:, None]
    d2 = ((pred - points[ok]) ** 2).sum(axis=2)  # (t, n), NaN where not seen
    seen = np.isfinite(d2)
    cnt = seen.sum(axis=0)
    ms = np.where(seen, d2, 0.0).sum(axis=0) / np.maximum(cnt, 1)
    return np.where(cnt >= min_frames, np.sqrt(ms), np.nan)
