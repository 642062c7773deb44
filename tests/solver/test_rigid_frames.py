"""Rigid point sets (solver.rigid_frames) against constructed motion with known answers."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from solver.rigid_frames import rigid_spread


def _moving(shape: np.ndarray, T: int, rng: np.random.Generator) -> np.ndarray:
    """(T, n, 3) the points of ``shape`` carried by random rotations and translations."""
    R = Rotation.random(T, random_state=rng).as_matrix()
    t = rng.normal(scale=0.5, size=(T, 3))
    return np.einsum("tij,nj->tni", R, shape) + t[:, None]


def test_rigid_spread_is_each_points_wobble() -> None:
    """A rigid set whose points wobble by known amounts: the wobbliest point spreads
    most, and the spreads' sum of squares is the wobble's less what the fit's six degrees
    of freedom absorb (6 of 3n: 0.6 of it is left for five points). The fit shares out a
    big wobble, so a still point shows some of it. An articulated point stands out by
    its swing."""
    rng = np.random.default_rng(0)
    shape = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.15, 0], [0, 0, 0.2], [0.1, 0.1, 0.1]])
    T = 2000
    P = _moving(shape, T, rng)
    sd = np.array([0.001, 0.002, 0.004, 0.0, 0.008])  # per axis
    P = P + rng.normal(size=P.shape) * sd[None, :, None]
    got = rigid_spread(P)
    rms = sd * np.sqrt(3)
    assert np.argmax(got) == 4 and np.argmin(got) == 0, got
    share = (got**2).sum() / (rms**2).sum()
    assert 0.5 < share < 0.7, share
    # the last point swings +-10 deg about the first in the set's frame (3 cm)
    swing = Rotation.from_rotvec(np.outer(np.sin(np.linspace(0, 20, T)), [0, 0, 0.17]))
    local = np.broadcast_to(shape, (T, 5, 3)).copy()
    local[:, 4] = swing.apply(np.tile(shape[4], (T, 1)))
    R = Rotation.random(T, random_state=rng).as_matrix()
    got = rigid_spread(np.einsum("tij,tnj->tni", R, local))
    assert np.argmax(got) == 4 and got[4] > 0.005, got


def test_rigid_spread_needs_three_points_and_frames() -> None:
    """Two points carry no frame, and a point seen too rarely has no figure: NaN, not a
    number that would pass a skin test."""
    rng = np.random.default_rng(1)
    shape = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    P = _moving(shape, 200, rng)
    assert np.isnan(rigid_spread(P[:, :2])).all()
    P[10:, 3] = np.nan
    got = rigid_spread(P, min_frames=20)
    assert np.isnan(got[3]) and np.allclose(got[:3], 0.0, atol=1e-9), got


def test_kabsch_frames_weighted_and_occluded() -> None:
    """Per-frame fits of a set seen with noise and a point lost in some frames, with and
    without weights, recover the frames the SVD gives (the fit's start is bounded by the
    weighted sums of squares: an unweighted bound would sit below the optimum for weights
    over one)."""
    import solver.rotations as rotations
    from solver.rigid_frames import kabsch

    rng = np.random.default_rng(3)
    shape = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.15, 0], [0, 0, 0.2]])
    obs = _moving(shape, 2000, rng) + rng.normal(scale=0.003, size=(2000, 4, 3))
    obs[::7, 2] = np.nan
    for w in (None, np.array([3.0, 0.5, 2.0, 1.0]), np.array([3.0, 2.5, 2.0, 3.0])):
        R, t, ok = kabsch(shape, obs, w)
        fast = rotations.FAST_MIN_BATCH
        rotations.FAST_MIN_BATCH = 10**12  # every frame by the SVD
        try:
            Rs, ts, oks = kabsch(shape, obs, w)
        finally:
            rotations.FAST_MIN_BATCH = fast
        assert ok.all() and oks.all()
        np.testing.assert_allclose(R, Rs, atol=1e-11)
        np.testing.assert_allclose(t, ts, atol=1e-11)
