"""The plain-array rotation helpers the IK relies on."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from solver.rotations import (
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


def test_quaternion_algebra():
    rng = np.random.default_rng(4)
    a = Rotation.random(10, random_state=rng)
    b = Rotation.random(10, random_state=rng)
    np.testing.assert_allclose(
        quat_angle(quat_multiply(a.as_quat(), b.as_quat()), (a * b).as_quat()), 0, atol=1e-7
    )
    ident = quat_multiply(a.as_quat(), quat_conjugate(a.as_quat()))
    np.testing.assert_allclose(np.abs(ident[:, 3]), 1.0, atol=1e-12)
