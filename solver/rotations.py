"""Batched rotation helpers on plain arrays (rotation matrices and ``x y z w`` quaternions).

Why not scipy ``Rotation`` everywhere: on the live path every call counts. ``Rotation``
builds an object and validates its input, about 50 us for 18 matrices on our machines,
against a few microseconds for the plain-array versions below. Inside the solver, rotations
are ``(..., 3, 3)`` float64 matrices (``world_from_body``); quaternions appear only at the
output edge. All functions broadcast over any leading axes and never loop in Python.

Conventions: quaternions are ``x y z w`` (scalar last, as scipy and the wire protocol);
a rotation vector ``v`` is the axis times the angle in radians, and ``exp_so3(v)`` is the
matrix that turns by ``|v|`` about ``v`` counter-clockwise (right-hand rule).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

# Levi-Civita symbol: skew(v)[i, j] = -EPS[i, j, k] v[k], cross(a, b)[i] = EPS[i, j, k] a[j] b[k].
EPS = np.zeros((3, 3, 3))
EPS[0, 1, 2] = EPS[1, 2, 0] = EPS[2, 0, 1] = 1.0
EPS[0, 2, 1] = EPS[2, 1, 0] = EPS[1, 0, 2] = -1.0
EPS.setflags(write=False)

_SKEW = -EPS  # skew(v) = einsum("ijk,...k->...ij", _SKEW, v)


def skew(v: ArrayLike) -> F64:
    """Cross-product matrices: ``skew(v) @ u == cross(v, u)``. (..., 3) -> (..., 3, 3)."""
    return np.einsum("ijk,...k->...ij", _SKEW, np.asarray(v, np.float64))


def exp_so3(v: ArrayLike) -> F64:
    """Rotation matrices from rotation vectors (Rodrigues). (..., 3) radians -> (..., 3, 3).

    Written as ``cos t I + sinc(t) [v]x + b(t) v v^T`` with ``b = (1 - cos t) / t^2``
    evaluated as ``sinc(t/2)^2 / 2`` so small angles need no special case (no 0/0, exact
    identity at zero) and the result is orthonormal to rounding for any angle.
    """
    v = np.asarray(v, np.float64)
    t2 = np.einsum("...i,...i->...", v, v)
    t = np.sqrt(t2)
    a = np.sinc(t / np.pi)  # sin t / t
    h = np.sinc(t / (2.0 * np.pi))
    b = 0.5 * h * h  # (1 - cos t) / t^2
    c = np.cos(t)
    out = b[..., None, None] * (v[..., :, None] * v[..., None, :])
    out += np.einsum("ijk,...k->...ij", _SKEW, a[..., None] * v)
    out[..., 0, 0] += c
    out[..., 1, 1] += c
    out[..., 2, 2] += c
    return out


def log_so3(r: ArrayLike) -> F64:
    """Rotation vectors of rotation matrices (the inverse of :func:`exp_so3`), radians.

    Accurate for every angle in [0, pi]: near pi the axis is taken from the symmetric part
    (the skew part vanishes there). (..., 3, 3) -> (..., 3).
    """
    return quat_to_rotvec(quat_from_matrix(r))


def vee_skew_part(r: ArrayLike) -> F64:
    """``vee((R - R^T) / 2) = sin(angle) * axis``: a cheap first-order rotation error.

    Equal to the rotation vector to second order in the angle; used for residuals that are
    driven to zero, where only its zero and its first derivative matter. (..., 3, 3) -> (..., 3).
    """
    r = np.asarray(r, np.float64)
    return 0.5 * np.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]],
        axis=-1,
    )


# Shepperd's four candidate quaternions (rows; each proportional to x y z w, scaled by
# 4 * its own largest component) as one linear map of the 9 matrix entries plus a constant.
_SHEP_LIN = np.zeros((9, 4, 4))
_SHEP_C = np.zeros((4, 4))


def _shep(row: int, col: int, terms: tuple[tuple[int, int, float], ...], c: float = 0.0) -> None:
    for i, j, f in terms:
        _SHEP_LIN[3 * i + j, row, col] += f
    _SHEP_C[row, col] = c


for _r, _diag in enumerate(((1, -1, -1), (-1, 1, -1), (-1, -1, 1))):
    _shep(_r, _r, tuple((k, k, float(_diag[k])) for k in range(3)), 1.0)
_shep(3, 3, ((0, 0, 1.0), (1, 1, 1.0), (2, 2, 1.0)), 1.0)
for _row, _col, _i, _j in ((0, 1, 0, 1), (0, 2, 0, 2), (1, 2, 1, 2)):  # symmetric parts
    _shep(_row, _col, ((_i, _j, 1.0), (_j, _i, 1.0)))
    _shep(_col, _row, ((_i, _j, 1.0), (_j, _i, 1.0)))
for _k, (_i, _j) in enumerate(((2, 1), (0, 2), (1, 0))):  # skew parts: 4 w * (x, y, z)
    _shep(_k, 3, ((_i, _j, 1.0), (_j, _i, -1.0)))
    _shep(3, _k, ((_i, _j, 1.0), (_j, _i, -1.0)))
_SHEP_LIN = _SHEP_LIN.reshape(9, 16)
_SHEP_C = _SHEP_C.reshape(16)
_SHEP_LIN.setflags(write=False)
_SHEP_C.setflags(write=False)


def quat_from_matrix(r: ArrayLike) -> F64:
    """Unit quaternions ``x y z w`` with ``w >= 0`` from rotation matrices. (..., 3, 3) -> (..., 4).

    Shepperd's method: of the four algebraically equivalent formulas the one dividing by the
    largest of ``1 + trace``, ``1 + 2 R_ii - trace`` is taken per matrix, so no branch ever
    divides by a small number (exact to rounding at any angle, 180 degrees included). The
    sign is fixed (``w >= 0``) so a rotation always gives the same four numbers, frame after
    frame, without reference to other frames. All four candidates come from one matrix
    product (a few microseconds for a frame's bodies, against about 50 for scipy).
    """
    r = np.asarray(r, np.float64)
    lead = r.shape[:-2]
    cand = (r.reshape(-1, 9) @ _SHEP_LIN + _SHEP_C).reshape(-1, 4, 4)
    pick = np.argmax(cand[:, (0, 1, 2, 3), (0, 1, 2, 3)], axis=-1)
    q = cand[np.arange(cand.shape[0]), pick]
    q *= (np.sign(q[:, 3:4]) + (q[:, 3:4] == 0)) / np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(*lead, 4)


def matrix_from_quat(q: ArrayLike) -> F64:
    """Rotation matrices from quaternions ``x y z w`` (normalised first). (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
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
    """Rotation vectors (radians, angle in [0, pi]) of quaternions ``x y z w``. (..., 4) -> (..., 3)."""
    q = np.asarray(q, np.float64)
    q = np.where(q[..., 3:4] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1)
    ang = 2.0 * np.arctan2(s, q[..., 3])
    # angle / sin(angle/2), finite at zero: 2 / sinc-like limit.
    scale = np.where(
        s > 1e-12, ang / np.where(s > 1e-12, s, 1.0), 2.0 / np.maximum(q[..., 3], 1e-300)
    )
    return q[..., :3] * scale[..., None]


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
