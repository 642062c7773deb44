"""The plain-array rotation helpers the IK relies on."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from solver.rotations import (
    FAST_MIN_BATCH,
    _quaternion_fit,
    _svd_rotations,
    absolute_rotations,
    cayley,
    exp_so3,
    kabsch,
    log_so3,
    matrix_from_quat,
    quat_angle,
    quat_conjugate,
    quat_from_matrix,
    quat_multiply,
    skew,
)


def test_quaternions_match_scipy_including_half_turns():
    rng = np.random.default_rng(0)
    R = Rotation.random(2000, random_state=rng)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    half = Rotation.from_rotvec(np.pi * axes)
    exact = Rotation.from_rotvec(np.pi * np.eye(3))
    for r in (R, half, exact):
        q = quat_from_matrix(r.as_matrix())
        assert np.all(q[:, 3] >= 0)
        np.testing.assert_allclose(matrix_from_quat(q), r.as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(quat_from_matrix(np.eye(3)), [0, 0, 0, 1])
    assert quat_from_matrix(np.tile(np.eye(3), (2, 4, 1, 1))).shape == (2, 4, 4)


def test_rotation_vectors():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(500, 3))
    v *= (rng.uniform(0, np.pi - 1e-6, 500) / np.linalg.norm(v, axis=1))[:, None]
    v[0] = 0.0
    v[1] = [1e-9, 0, 0]
    R = exp_so3(v)
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(log_so3(R), v, atol=1e-9)
    np.testing.assert_allclose(skew(v) @ v[:, :, None], 0 * v[:, :, None], atol=1e-12)


def test_cayley_is_an_orthonormal_retraction():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(100, 3)) * 0.5
    C = cayley(v)
    np.testing.assert_allclose(
        C @ C.swapaxes(-1, -2), np.broadcast_to(np.eye(3), C.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(C), 1.0, atol=1e-12)
    small = v * 1e-4
    np.testing.assert_allclose(cayley(small), exp_so3(small), atol=1e-12)  # second order


def test_kabsch_recovers_rotation_and_flags_degenerate_sets():
    rng = np.random.default_rng(3)
    R = Rotation.random(64, random_state=rng).as_matrix()
    t = rng.normal(size=(64, 3))
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    a = 0.1 * (base + 0.2 * rng.normal(size=(64, 5, 3)))
    y = np.einsum("nij,nsj->nsi", R, a) + t[:, None]
    w = np.ones((64, 5))
    w[:8, 3:] = 0.0  # three points still determine the rotation
    Rk, org, q = kabsch(a, y, w)
    assert (q > 0.01).all()
    np.testing.assert_allclose(Rk, R, atol=1e-10)
    np.testing.assert_allclose(org, t, atol=1e-10)
    # two points, or points in a line, do not
    w2 = w.copy()
    w2[:, 2:] = 0.0
    assert not kabsch(a, y, w2)[2].any()
    line = np.zeros((1, 4, 3))
    line[0, :, 0] = [0.0, 0.1, 0.2, 0.3]
    assert kabsch(line, line, np.ones((1, 4)))[2][0] < 1e-12


def _covariances(rng, n: int, points: int, noise: float, mirror: bool = False):  # type: ignore[no-untyped-def]
    """Covariances ``sum a y^T`` of centred model points ``a`` and their rotated, noisy
    images ``y``, with the rotations used."""
    a = rng.normal(scale=0.1, size=(n, points, 3))
    a -= a.mean(axis=1, keepdims=True)
    R = Rotation.random(n, random_state=rng).as_matrix()
    if mirror:
        R = R * np.array([1.0, 1.0, -1.0])  # a reflection: the best proper rotation differs
    y = np.einsum("nij,nsj->nsi", R, a) + rng.normal(scale=noise, size=(n, points, 3))
    y -= y.mean(axis=1, keepdims=True)
    return a.swapaxes(1, 2) @ y, R


def test_large_batches_give_the_svd_rotations():
    """Large batches take the vectorised quaternion fit: rotations and singular values as
    the SVD gives them, to rounding, on three- and four-point sets with noise, mirrored
    sets (whose best proper rotation turns the weakest axis), arbitrary covariances; and
    sets that do not determine a rotation (two points, none, a family of equally good
    rotations) keep the SVD's own choice exactly."""
    rng = np.random.default_rng(7)
    n = 4 * FAST_MIN_BATCH
    H3, R3 = _covariances(rng, n, 3, 0.0)
    np.testing.assert_allclose(absolute_rotations(H3)[0], R3, atol=1e-12)  # noise-free: exact
    sets = [
        _covariances(rng, n, 4, 0.005)[0],
        _covariances(rng, n, 3, 0.005)[0],
        _covariances(rng, n, 4, 0.005, mirror=True)[0],
        rng.normal(size=(n, 3, 3)),
    ]
    for H in sets:
        # the fast path is the one tested (the SVD takes sets nearly in a line, and
        # those whose two best rotations nearly tie)
        assert _quaternion_fit(H)[3].mean() > 0.95
        R, s0, s1 = absolute_rotations(H)
        Rs, s0s, s1s = _svd_rotations(H)
        np.testing.assert_allclose(R, Rs, atol=1e-11)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        np.testing.assert_allclose(s1 / s0, s1s / s0s, rtol=1e-8)
    # with the bound kabsch passes, sets nearly in a line settle too
    a = rng.normal(scale=0.1, size=(n, 3, 3))
    a -= a.mean(axis=1, keepdims=True)
    y = np.einsum("nij,nsj->nsi", Rotation.random(n, random_state=rng).as_matrix(), a)
    H = a.swapaxes(1, 2) @ y
    bound = 0.5 * ((a * a).sum(axis=(1, 2)) + (y * y).sum(axis=(1, 2)))
    _, s0, s1, settled = _quaternion_fit(H, bound)
    assert (s1 < 0.02 * s0).any() and settled[s1 > 1e-3 * s0].all()
    # not determined: two points (a line), nothing seen, and s1 == s2 with det < 0
    two, _ = _covariances(rng, n, 2, 0.005)
    family = np.einsum(
        "nij,j,nkj->nik",
        Rotation.random(n, random_state=rng).as_matrix(),
        np.array([1.0, 0.5, -0.5]),
        Rotation.random(n, random_state=rng).as_matrix(),
    )
    for H in (two, np.zeros((n, 3, 3)), family):
        R, s0, s1 = absolute_rotations(H)
        Rs, s0s, s1s = _svd_rotations(H)
        assert np.array_equal(R, Rs)
        assert np.array_equal(s1, s1s)
    # leading axes are kept
    H = sets[0].reshape(4, FAST_MIN_BATCH, 3, 3)
    np.testing.assert_allclose(absolute_rotations(H)[0], _svd_rotations(H)[0], atol=1e-11)


def test_quaternion_algebra():
    rng = np.random.default_rng(4)
    a = Rotation.random(10, random_state=rng)
    b = Rotation.random(10, random_state=rng)
    np.testing.assert_allclose(
        quat_angle(quat_multiply(a.as_quat(), b.as_quat()), (a * b).as_quat()), 0, atol=1e-7
    )
    ident = quat_multiply(a.as_quat(), quat_conjugate(a.as_quat()))
    np.testing.assert_allclose(np.abs(ident[:, 3]), 1.0, atol=1e-12)


def test_continue_signs_keeps_each_body_on_one_side_through_a_half_turn() -> None:
    """A body turning through 180 degrees about z: with ``w >= 0`` per frame its
    quaternion flips sign at the half turn (an outside audit counted 145 such pairs on the
    synthetic human). ``continue_signs`` keeps the rotations and drops the flips, across a
    gap of NaN frames and across chunks (a stream solved frame by frame or in blocks)."""
    from solver.rotations import continue_signs

    ang = np.radians(np.linspace(150, 210, 61))
    q = np.stack([0 * ang, 0 * ang, np.sin(ang / 2), np.cos(ang / 2)], -1)
    q = np.where(q[:, 3:4] < 0, -q, q)  # the per-frame convention
    both = np.stack([q, q], axis=1)
    both[20:30, 1] = np.nan  # the second body unseen for a while
    assert (np.einsum("ti,ti->t", q[1:], q[:-1]) < 0).any()  # the flip is there
    out, last = continue_signs(both)
    for b in (0, 1):
        d = np.einsum("ti,ti->t", out[1:, b], out[:-1, b])
        assert np.nanmin(d) > 0.99
    assert out[30, 1] @ out[19, 1] > 0.9  # across the gap
    np.testing.assert_allclose(np.abs(np.einsum("ti,ti->t", out[:, 0], q)), 1.0)
    assert np.isnan(out[20:30, 1]).all()
    a, la = continue_signs(both[:33])
    b, lb = continue_signs(both[33:], la)
    np.testing.assert_array_equal(np.concatenate([a, b]), out)
    np.testing.assert_array_equal(lb, last)
    one, prev = [], None  # frame by frame, as the live service solves
    for t in range(len(both)):
        o, prev = continue_signs(both[t : t + 1], prev)
        one.append(o)
    np.testing.assert_array_equal(np.concatenate(one), out)
    np.testing.assert_array_equal(prev, last)
    empty, kept = continue_signs(both[:0], last)
    assert empty.shape == (0, 2, 4) and np.array_equal(kept, last)
