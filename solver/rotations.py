"""Batched rotation helpers on plain arrays (rotation matrices and ``x y z w`` quaternions).

Why not scipy ``Rotation`` everywhere: on the live path every call counts. ``Rotation``
builds an object and validates its input, about 50 us for 18 matrices on our machines,
against a few microseconds for the plain-array versions below. Inside the solver, rotations
are ``(..., 3, 3)`` float64 matrices (``world_from_body``); quaternions appear only at the
output edge. All functions broadcast over leading axes and never loop in Python.

Conventions: quaternions are ``x y z w`` (scalar last, as scipy and the wire protocol);
a rotation vector ``v`` is the axis times the angle in radians, and ``exp_so3(v)`` turns
by ``|v|`` about ``v`` counter-clockwise (right-hand rule).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

try:  # the gufuncs behind np.linalg, without its per-call checks (~5 us each)
    from numpy.linalg import _umath_linalg as _ula

    def _svd(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        return _ula.svd_f(a, signature="d->ddd")  # type: ignore[no-any-return,unused-ignore]

    def _det(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return _ula.det(a, signature="d->d")  # type: ignore[no-any-return,unused-ignore]

except (ImportError, AttributeError):  # pragma: no cover - other numpy layouts

    def _svd(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        return tuple(np.linalg.svd(a))

    def _det(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.linalg.det(a)


F64 = NDArray[np.float64]
Bool = NDArray[np.bool_]

# Levi-Civita symbol: cross(a, b)[i] = EPS[i, j, k] a[j] b[k]; skew(v)[i, j] = -EPS[i, j, k] v[k].
EPS = np.zeros((3, 3, 3))
EPS[0, 1, 2] = EPS[1, 2, 0] = EPS[2, 0, 1] = 1.0
EPS[0, 2, 1] = EPS[2, 1, 0] = EPS[1, 0, 2] = -1.0
EPS.setflags(write=False)
SKEW9 = np.ascontiguousarray(-np.einsum("ijk->kij", EPS).reshape(3, 9))
"""``v @ SKEW9`` is ``skew(v)`` flattened row-major (one product for a stack of vectors)."""
SKEW9.setflags(write=False)
EYE = np.eye(3)
EYE.setflags(write=False)


def skew(v: ArrayLike) -> F64:
    """Cross-product matrices: ``skew(v) @ u == cross(v, u)``. (..., 3) -> (..., 3, 3)."""
    a = np.asarray(v, np.float64)
    return (a @ SKEW9).reshape(*a.shape[:-1], 3, 3)


def exp_so3(v: ArrayLike) -> F64:
    """Rotation matrices from rotation vectors (Rodrigues). (..., 3) radians -> (..., 3, 3).

    Written as ``cos t I + sinc(t) [v]x + b(t) v v^T`` with ``b = (1 - cos t) / t^2``
    evaluated as ``sinc(t/2)^2 / 2`` so small angles need no special case.
    """
    vv = np.asarray(v, np.float64)
    t = np.sqrt((vv * vv).sum(-1))
    a = np.sinc(t / np.pi)  # sin t / t
    h = np.sinc(t / (2.0 * np.pi))
    out = (0.5 * h * h)[..., None, None] * (vv[..., :, None] * vv[..., None, :])
    out += skew(a[..., None] * vv)
    out += np.cos(t)[..., None, None] * EYE
    return out


def cayley(v: F64) -> F64:
    """Rotations ``(I - [v/2]x)⁻¹ (I + [v/2]x)`` for steps ``v`` (..., 3), radians.

    A retraction (it agrees with :func:`exp_so3` to second order, which is all a
    Gauss-Newton update needs), exactly orthonormal to rounding for any step and cheaper
    than Rodrigues: no trigonometry, it is the rotation of the quaternion ``(v/2, 1)``.
    """
    h = 0.5 * v
    n2 = np.add.reduce(h * h, -1)
    k = 2.0 / (1.0 + n2)
    kh = h * k[..., None]
    out = kh[..., :, None] * h[..., None, :]
    out += (kh @ SKEW9).reshape(out.shape)
    out += (1.0 - k * n2)[..., None, None] * EYE
    return out


def kabsch(a: F64, y: F64, w: F64) -> tuple[F64, F64, F64]:
    """Absolute orientation, batched: the rotation and origin taking model points ``a``
    onto observed points ``y`` in least squares (Kabsch / Umeyama without scale).

    Parameters
    ----------
    a, y : (..., S, 3) model points (body frame) and observed points (world); broadcast.
    w : (..., S) 0/1 flags of the points present.

    Returns
    -------
    R : (..., 3, 3) proper rotations with ``y ≈ origin + R a``; origin : (..., 3);
    quality : (...) the second singular value of the covariance over the first (0 with
        fewer than three points): how far from collinear the set is, so how well it
        determines the rotation about its long axis. One batched SVD over all sets.
    """
    sw = np.add.reduce(w, -1)
    wn = w * (1.0 / np.maximum(sw, 1.0))[..., None]
    abar = wn[..., None, :] @ a  # (..., 1, 3) centroids
    ybar = wn[..., None, :] @ y
    H = (a * wn[..., None]).swapaxes(-1, -2) @ y - abar.swapaxes(-1, -2) * ybar
    U, s, Vt = _svd(H)
    Rt = U @ Vt
    flip = _det(Rt) < 0
    if flip.any():  # a reflection fits better: turn the weakest axis round
        U[..., :, 2] *= np.where(flip, -1.0, 1.0)[..., None]
        Rt = U @ Vt
    R = Rt.swapaxes(-1, -2)
    quality = (sw >= 3) * (s[..., 1] / np.maximum(s[..., 0], 1e-300))
    origin = ybar[..., 0, :] - (abar @ Rt)[..., 0, :]
    return R, origin, quality


def vee_skew_part(r: ArrayLike) -> F64:
    """``vee((R - R^T) / 2) = sin(angle) * axis``: a cheap first-order rotation error.

    Equal to the rotation vector to second order in the angle; used for residuals that are
    driven to zero, where only its zero and its first derivative matter. (..., 3, 3) -> (..., 3).
    """
    m = np.asarray(r, np.float64)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def log_so3(r: ArrayLike) -> F64:
    """Rotation vectors of rotation matrices (inverse of :func:`exp_so3`), radians, [0, pi]."""
    return quat_to_rotvec(quat_from_matrix(r))


# Shepperd's four candidate quaternions (rows; each proportional to x y z w, scaled by
# 4 * its own largest component) as one linear map of the 9 matrix entries plus a constant.
_SHEP_LIN3 = np.zeros((9, 4, 4))
_SHEP_C2 = np.zeros((4, 4))


def _shep(row: int, col: int, terms: tuple[tuple[int, int, float], ...], c: float = 0.0) -> None:
    for i, j, f in terms:
        _SHEP_LIN3[3 * i + j, row, col] += f
    _SHEP_C2[row, col] = c


for _r, _diag in enumerate(((1, -1, -1), (-1, 1, -1), (-1, -1, 1))):
    _shep(_r, _r, tuple((k, k, float(_diag[k])) for k in range(3)), 1.0)
_shep(3, 3, ((0, 0, 1.0), (1, 1, 1.0), (2, 2, 1.0)), 1.0)
for _row, _col, _i, _j in ((0, 1, 0, 1), (0, 2, 0, 2), (1, 2, 1, 2)):  # symmetric parts
    _shep(_row, _col, ((_i, _j, 1.0), (_j, _i, 1.0)))
    _shep(_col, _row, ((_i, _j, 1.0), (_j, _i, 1.0)))
for _k, (_i, _j) in enumerate(((2, 1), (0, 2), (1, 0))):  # skew parts: 4 w * (x, y, z)
    _shep(_k, 3, ((_i, _j, 1.0), (_j, _i, -1.0)))
    _shep(3, _k, ((_i, _j, 1.0), (_j, _i, -1.0)))
_SHEP_LIN = _SHEP_LIN3.reshape(9, 16)
_SHEP_C = _SHEP_C2.reshape(16)
_SHEP_LIN.setflags(write=False)
_SHEP_C.setflags(write=False)
_DIAG16 = np.array([0, 5, 10, 15])


def quat_from_matrix(r: ArrayLike) -> F64:
    """Unit quaternions ``x y z w`` with ``w >= 0`` from rotation matrices. (..., 3, 3) -> (..., 4).

    Shepperd's method: of the four algebraically equivalent formulas the one dividing by the
    largest of ``1 + trace``, ``1 + 2 R_ii - trace`` is taken per matrix, so no branch ever
    divides by a small number (exact to rounding at any angle, 180 degrees included). The
    sign is fixed (``w >= 0``) so a rotation always gives the same four numbers, frame after
    frame, without reference to other frames. All four candidates come from one matrix
    product (a few microseconds for a frame's bodies, against about 50 for scipy).
    """
    m = np.asarray(r, np.float64)
    lead = m.shape[:-2]
    cand = m.reshape(-1, 9) @ _SHEP_LIN + _SHEP_C  # (K, 16)
    pick = cand.take(_DIAG16, axis=1).argmax(1)
    q = cand.reshape(-1, 4, 4)[np.arange(cand.shape[0]), pick]
    q *= (np.sign(q[:, 3:4]) + (q[:, 3:4] == 0)) / np.sqrt(np.add.reduce(q * q, 1))[:, None]
    return q.reshape(*lead, 4)


def matrix_from_quat(q: ArrayLike) -> F64:
    """Rotation matrices (..., 3, 3) from quaternions ``x y z w`` (..., 4), normalised first."""
    qa = np.asarray(q, np.float64)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    x, y, z, w = qa[..., 0], qa[..., 1], qa[..., 2], qa[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.stack(
        [
            np.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
            np.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
            np.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
        ],
        -2,
    )


def quat_to_rotvec(q: ArrayLike) -> F64:
    """Rotation vectors (..., 3), radians, angle in [0, pi], of quaternions ``x y z w``."""
    qa = np.asarray(q, np.float64)
    qa = np.where(qa[..., 3:4] < 0, -qa, qa)
    s = np.linalg.norm(qa[..., :3], axis=-1)
    ang = 2.0 * np.arctan2(s, qa[..., 3])
    tiny = s <= 1e-12
    scale = np.where(tiny, 2.0 / np.maximum(qa[..., 3], 1e-300), ang / np.where(tiny, 1.0, s))
    return qa[..., :3] * scale[..., None]


def quat_multiply(a: ArrayLike, b: ArrayLike) -> F64:
    """Hamilton product ``a * b`` (``x y z w``): the rotation ``b`` followed by ``a``."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def quat_conjugate(q: ArrayLike) -> F64:
    """Inverse of unit quaternions ``x y z w``."""
    q = np.array(q, np.float64)
    q[..., :3] *= -1.0
    return q


def quat_angle(a: ArrayLike, b: ArrayLike) -> F64:
    """Angle (radians, [0, pi]) of the rotation between unit quaternions ``a`` and ``b``."""
    d = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))
