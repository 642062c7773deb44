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


FAST_MIN_BATCH = 256
"""Batches of at least this many point sets get their rotations from the vectorised
quaternion fit (:func:`_quaternion_fit`); smaller ones from LAPACK's SVD, whose cost is per
matrix (3-6 us for a 3x3 here) while the fit's is some 400 array operations whatever the
batch: on a live frame's 18 bodies the SVD is as fast, at 300 sets the fit x1.45, at
1,000 x3.5 (`benchmarks/bench_rotations.py`)."""

FAST_MIN_QUALITY = 1e-4
"""Below this ratio of the covariance's second singular value to its first (points in a
line, or too few), a set's rotation and figures come from the SVD even in a large batch.
Above it the quaternion fit's rotation is exact to about 1e-12 (its eigenvalue gap is
twice that ratio times the first singular value) and its ratio to about 1e-8 of itself,
so the callers' thresholds on it (1e-3 and 0.02 in the IK) decide as they did; the
rigidity test's 1e-6 lies below, in the SVD's range. Half of the IK's point sets in a fit
are nearly in a line (median ratio 0.03: a body seen through two markers and a joint)."""


def uses_quaternion_fit(H: F64) -> bool:
    """Whether :func:`absolute_rotations` fits this batch of covariances by the quaternion
    fit (and so has a use for its ``bound``, which callers then need not compute)."""
    return H.size // 9 >= FAST_MIN_BATCH


def absolute_rotations(H: F64, bound: F64 | None = None) -> tuple[F64, F64, F64]:
    """Proper rotations ``R`` maximising ``sum y_i . R a_i`` for covariances
    ``H = sum a_i y_i^T`` (..., 3, 3), with the covariances' first two singular values.

    ``bound`` (...), optional: ``(sum |a_i|^2 + sum |y_i|^2) / 2`` over the same (centred,
    weighted) points, an upper bound of the best ``sum y_i . R a_i`` that is within the
    fit's squared residual of it, so the quaternion fit's Newton steps start next to their
    root (from the generic bound, sets nearly in a line did not settle in time).

    The Kabsch rotation of a batch, without the batched SVD where the batch is large: the
    SVDs were a sixth of a fit, 0.8-1.2 s of the 60 s human's (:data:`FAST_MIN_BATCH`).
    Returns ``R`` (..., 3, 3) and ``s0 >= s1`` (...). Where the set does not determine its
    rotation the SVD's choice is returned, as before.
    """
    H = np.asarray(H, np.float64)
    if not uses_quaternion_fit(H):
        return _svd_rotations(H)
    n = H.size // 9
    start = None if bound is None else np.broadcast_to(bound, H.shape[:-2]).reshape(n)
    flat = H.reshape(n, 3, 3)
    R, s0, s1, ok = _quaternion_fit(flat, start)
    weak = ~(ok & (s1 > FAST_MIN_QUALITY * s0))
    if weak.any():
        R[weak], s0[weak], s1[weak] = _svd_rotations(flat[weak])
    shape = H.shape[:-2]
    return R.reshape(*shape, 3, 3), s0.reshape(shape), s1.reshape(shape)


def _svd_rotations(H: F64) -> tuple[F64, F64, F64]:
    """:func:`absolute_rotations` by one batched SVD (a reflection that fits better turns
    the weakest axis round)."""
    U, s, Vt = _svd(H)
    Rt = U @ Vt
    flip = _det(Rt) < 0
    if flip.any():
        U[..., :, 2] *= np.where(flip, -1.0, 1.0)[..., None]
        Rt = U @ Vt
    return Rt.swapaxes(-1, -2), s[..., 0], s[..., 1]


def _det3(a0: F64, a1: F64, a2: F64, b0: F64, b1: F64, b2: F64, c0: F64, c1: F64, c2: F64) -> F64:
    """Determinants of 3x3 matrices given row by row as component arrays."""
    return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)


NEWTON_STEPS = (12, 8)
"""Newton steps for the largest eigenvalue of Horn's matrix, from the generic upper bound
and from the caller's closer one: the characteristic polynomial has real roots only, so
the steps fall monotonically onto the largest, quadratically once nearer than the next
root. A set not settled after these goes to the SVD. Over two fits (human and real-skin,
20 s) 8 steps from the closer bound settled 78.75 % of the sets, 12 steps 78.84 %, 20
steps as many; the rest are nearly in a line, with the two largest roots close."""


ADJUGATE_MIN = 1e-4
"""Smallest length of the adjugate column, relative to the cube of the largest eigenvalue,
that the quaternion fit takes as its eigenvector (rounding in it is then below 1e-11)."""


def _quaternion_fit(H: F64, bound: F64 | None = None) -> tuple[F64, F64, F64, NDArray[np.bool_]]:
    """Horn's closed form, vectorised over ``H`` (n, 3, 3): the rotation's quaternion is
    the eigenvector of the largest eigenvalue of a traceless symmetric 4x4 matrix built
    from ``H``. That eigenvalue comes from Newton steps on the characteristic polynomial
    (the QCP method, Theobald 2005), the eigenvector from a column of the adjugate of
    ``K - lambda I`` (the longest of the four, as the matrix has rank 3 there), and the
    singular values of ``H`` from the eigenvalues of ``H^T H``. Every step is an
    elementwise operation on arrays of n, about 1 us per set in all against 3-6 us for a
    LAPACK SVD. Returns ``R``, ``s0``, ``s1`` and where the fit holds: the Newton steps
    settled and the largest eigenvalue is single (:data:`ADJUGATE_MIN`).
    """
    n = H.shape[0]
    h = np.ascontiguousarray(H.reshape(n, 9).T)
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz = h
    k00, k11 = sxx + syy + szz, sxx - syy - szz
    k22, k33 = syy - sxx - szz, szz - sxx - syy
    k01, k02, k03 = syz - szy, szx - sxz, sxy - syx
    k12, k13, k23 = sxy + syx, szx + sxz, syz + szy
    f2 = np.einsum("ij,ij->j", h, h)
    det_h = _det3(sxx, sxy, sxz, syx, syy, syz, szx, szy, szz)
    # det K by the complementary 2x2 minors of rows (0, 1) and (2, 3)
    r0, r1 = (k00, k01, k02, k03), (k01, k11, k12, k13)
    r2, r3 = (k02, k12, k22, k23), (k03, k13, k23, k33)

    def m(a: tuple[F64, ...], b: tuple[F64, ...], i: int, j: int) -> F64:
        return a[i] * b[j] - a[j] * b[i]

    det_k = (
        m(r0, r1, 0, 1) * m(r2, r3, 2, 3)
        - m(r0, r1, 0, 2) * m(r2, r3, 1, 3)
        + m(r0, r1, 0, 3) * m(r2, r3, 1, 2)
        + m(r0, r1, 1, 2) * m(r2, r3, 0, 3)
        - m(r0, r1, 1, 3) * m(r2, r3, 0, 2)
        + m(r0, r1, 2, 3) * m(r2, r3, 0, 1)
    )
    # det(K - lam I) = lam^4 + c2 lam^2 + c1 lam + c0; lam_max <= s0 + s1 + s2 <= sqrt(3 f2)
    c2, c1 = -2.0 * f2, -8.0 * det_h
    lam = np.sqrt(3.0 * f2)
    if bound is not None:  # rounding must not put the start below the root
        lam = np.minimum(lam, np.where(np.isfinite(bound), bound, np.inf) * (1.0 + 1e-9))
    step = lam
    for _ in range(NEWTON_STEPS[bound is not None]):
        l2 = lam * lam
        p = (l2 + c2) * l2 + c1 * lam + det_k
        dp = (4.0 * l2 + 2.0 * c2) * lam + c1
        step = p / np.where(dp > 0, dp, np.inf)
        lam = lam - step
    settled = np.abs(step) <= 1e-10 * np.maximum(lam, 1e-300)
    a = (k00 - lam, k01, k02, k03)
    b = (k01, k11 - lam, k12, k13)
    c = (k02, k12, k22 - lam, k23)
    d = (k03, k13, k23, k33 - lam)

    def cofactors(p: tuple[F64, ...], q: tuple[F64, ...], r: tuple[F64, ...]) -> F64:
        return np.stack(
            [
                _det3(p[1], p[2], p[3], q[1], q[2], q[3], r[1], r[2], r[3]),
                -_det3(p[0], p[2], p[3], q[0], q[2], q[3], r[0], r[2], r[3]),
                _det3(p[0], p[1], p[3], q[0], q[1], q[3], r[0], r[1], r[3]),
                -_det3(p[0], p[1], p[2], q[0], q[1], q[2], r[0], r[1], r[2]),
            ]
        )

    v = cofactors(b, c, d)
    best = np.einsum("ij,ij->j", v, v)
    for rows in ((a, c, d), (a, b, d), (a, b, c)):
        u = cofactors(*rows)
        nu = np.einsum("ij,ij->j", u, u)
        longer = nu > best
        v = np.where(longer, u, v)
        best = np.where(longer, nu, best)
    v = v * (1.0 / np.sqrt(np.maximum(best, 1e-300)))
    qw, qx, qy, qz = v
    ww, xx, yy, zz = qw * qw, qx * qx, qy * qy, qz * qz
    xy, xz, yz, wx, wy, wz = qx * qy, qx * qz, qy * qz, qw * qx, qw * qy, qw * qz
    R = np.stack(
        [
            ww + xx - yy - zz, 2.0 * (xy - wz), 2.0 * (xz + wy),
            2.0 * (xy + wz), ww - xx + yy - zz, 2.0 * (yz - wx),
            2.0 * (xz - wy), 2.0 * (yz + wx), ww - xx - yy + zz,
        ],
        axis=-1,
    ).reshape(n, 3, 3)  # fmt: skip
    # singular values: the largest from the eigenvalues of H^T H (trigonometric form,
    # accurate for the largest), the second from invariants (the trigonometric form loses
    # the smaller two where they nearly coincide, i.e. for points nearly in a line)
    g00 = sxx * sxx + syx * syx + szx * szx
    g11 = sxy * sxy + syy * syy + szy * szy
    g22 = sxz * sxz + syz * syz + szz * szz
    g01 = sxx * sxy + syx * syy + szx * szy
    g12 = sxy * sxz + syy * syz + szy * szz
    g02 = sxx * sxz + syx * syz + szx * szz
    e_big = np.maximum(_sym3_largest_eigenvalue(g00, g11, g22, g01, g12, g02), 1e-300)
    # sum of the products of eigenvalue pairs = sum of the squared 2x2 minors of H
    # (Cauchy-Binet); their product = det(H)^2
    minors2 = np.zeros_like(f2)
    for i0, i1 in ((0, 1), (0, 2), (1, 2)):
        for j0, j1 in ((0, 1), (0, 2), (1, 2)):
            minor = h[3 * i0 + j0] * h[3 * i1 + j1] - h[3 * i0 + j1] * h[3 * i1 + j0]
            minors2 += minor * minor
    prod_small = det_h * det_h / e_big
    sum_small = (minors2 - prod_small) / e_big
    e_mid = 0.5 * (sum_small + np.sqrt(np.maximum(sum_small * sum_small - 4.0 * prod_small, 0.0)))
    # the adjugate's longest column is the product of the other eigenvalues' gaps to the
    # largest (times at least a half): a near-double largest eigenvalue (a family of
    # equally good rotations) leaves it short, and its direction to rounding
    ok = settled & (np.sqrt(best) > ADJUGATE_MIN * lam**3) & np.isfinite(lam)
    return R, np.sqrt(e_big), np.sqrt(np.maximum(e_mid, 0.0)), ok


def _sym3_largest_eigenvalue(a: F64, b: F64, c: F64, d: F64, e: F64, f: F64) -> F64:
    """Largest eigenvalue of symmetric 3x3 matrices ``[[a, d, f], [d, b, e], [f, e, c]]``
    (component arrays), by the trigonometric solution of the cubic."""
    q = (a + b + c) / 3.0
    aa, bb, cc = a - q, b - q, c - q
    p = np.sqrt((aa * aa + bb * bb + cc * cc + 2.0 * (d * d + e * e + f * f)) / 6.0)
    inv = 1.0 / np.where(p > 0, p, 1.0)
    aa, bb, cc, d, e, f = aa * inv, bb * inv, cc * inv, d * inv, e * inv, f * inv
    half_det = 0.5 * (aa * (bb * cc - e * e) - d * (d * cc - e * f) + f * (d * e - bb * f))
    return q + 2.0 * p * np.cos(np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0)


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
        determines the rotation about its long axis. Vectorised over all sets
        (:func:`absolute_rotations`).
    """
    sw = np.add.reduce(w, -1)
    wn = w * (1.0 / np.maximum(sw, 1.0))[..., None]
    abar = wn[..., None, :] @ a  # (..., 1, 3) centroids
    ybar = wn[..., None, :] @ y
    H = (a * wn[..., None]).swapaxes(-1, -2) @ y - abar.swapaxes(-1, -2) * ybar
    bound = None
    if uses_quaternion_fit(H):  # the quaternion fit's start; a live frame needs none
        # sums of squares about the centroids: sum wn |p|^2 - |pbar|^2
        ga = np.add.reduce(wn * np.add.reduce(a * a, -1), -1)
        gy = np.add.reduce(wn * np.add.reduce(y * y, -1), -1)
        ga -= np.add.reduce(abar * abar, (-1, -2))
        gy -= np.add.reduce(ybar * ybar, (-1, -2))
        bound = 0.5 * (ga + gy)
    R, s0, s1 = absolute_rotations(H, bound)
    quality = (sw >= 3) * (s1 / np.maximum(s0, 1e-300))
    origin = ybar[..., 0, :] - (abar @ R.swapaxes(-1, -2))[..., 0, :]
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


def continue_signs(q: ArrayLike, last: ArrayLike | None = None) -> tuple[F64, F64]:
    """``q`` (T, B, 4) with each body's sign chosen so that it does not flip from one frame
    to the next (nor from ``last``, (B, 4), the quaternions sent before): (q, each body's
    last quaternion). The same rotations, as a consumer interpolating them needs.

    Why: a quaternion and its negative are one rotation, and :func:`quat_from_matrix` fixes
    ``w >= 0`` frame by frame, so a body turned near 180 degrees from its rest alternated
    between ``q`` and ``-q`` from frame to frame (an outside audit: 145 such pairs on the
    synthetic human, a 1.3 degree turn where a linear blend of the two had norm 0.01).
    NaN quaternions (a tree not seen yet) stay NaN; the next finite one follows the last
    finite one before them.
    """
    qa = np.array(q, np.float64)
    T, B = qa.shape[:2]
    prev = np.full((B, 4), np.nan) if last is None else np.array(last, np.float64)
    if T == 0:
        return qa, prev
    if T == 1:  # the live path, a frame at a time: 17 us against 37 for the general one
        q0 = qa[0]
        with np.errstate(invalid="ignore"):
            q0[(q0 * prev).sum(axis=1) < 0] *= -1.0
        return qa, np.where(np.isnan(q0).any(axis=1)[:, None], prev, q0)
    ok = np.isfinite(qa).all(axis=2)  # (T, B)
    # each frame's reference: the last finite quaternion before it (``prev`` before any)
    at = np.where(ok, np.arange(T)[:, None], -1)
    before = np.concatenate([np.full((1, B), -1), np.maximum.accumulate(at, axis=0)[:-1]])
    ref = np.where((before >= 0)[..., None], qa[np.maximum(before, 0), np.arange(B)], prev)
    with np.errstate(invalid="ignore"):
        neg = ok & (np.einsum("tbi,tbi->tb", qa, ref) < 0)  # NaN compares False
    # the sign of each frame relative to its reference's: a running product
    qa *= np.cumprod(np.where(neg, -1.0, 1.0), axis=0)[..., None]
    seen: NDArray[np.bool_] = np.asarray(ok.any(axis=0), bool)
    last_at = np.maximum.accumulate(at, axis=0)[-1]
    out_last = np.where(seen[:, None], qa[np.maximum(last_at, 0), np.arange(B)], prev)
    return qa, out_last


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
