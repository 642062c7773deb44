"""The free-point joint fit (solver.jointfit) against joints it is handed the truth of."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from solver.jointfit import fit_free_joints, pack_pairs


def _two_bodies(
    rng: np.random.Generator, n_a: int, n_b: int, frames: int, noise: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Markers of two bodies turning about one shared point that itself wanders: returns
    ``(markers (F, n_a + n_b, 3), joint (F, 3), true radii (n_a + n_b,))``."""
    t = np.linspace(0.0, 2 * np.pi, frames)
    joint = np.stack([0.3 * np.sin(t), 0.2 * np.cos(2 * t), 1.0 + 0.1 * np.sin(3 * t)], axis=1)
    # offsets 6-25 cm from the joint, in each body's frame
    off = rng.normal(size=(n_a + n_b, 3))
    off *= rng.uniform(0.06, 0.25, size=(n_a + n_b, 1)) / np.linalg.norm(off, axis=1)[:, None]
    # each body turns through about +-60 degrees about a changing axis
    rot_a = Rotation.from_rotvec(0.5 * np.stack([np.sin(t), np.cos(1.3 * t), 0 * t], 1))
    rot_b = Rotation.from_rotvec(1.0 * np.stack([np.cos(0.7 * t), np.sin(t), np.sin(2 * t)], 1))
    X = np.empty((frames, n_a + n_b, 3))
    for i in range(n_a + n_b):
        rot = rot_a if i < n_a else rot_b
        X[:, i] = joint + rot.apply(off[i])
    X += rng.normal(scale=noise, size=X.shape)
    return X, joint, np.linalg.norm(off, axis=1)


def test_joint_points_and_radii_match_the_truth_for_a_padded_batch() -> None:
    """Three pairs with 4, 6 and 8 markers in one padded batch, 10 % of the samples
    missing, 0.5 mm of noise, started 8 cm off: each frame's point within noise of the
    true joint and the radii within a millimetre of the true distances. A batch must not
    mix its problems: the 4-marker pair alone gives the same answer as in the batch."""
    rng = np.random.default_rng(3)
    F = 240
    sizes = [(2, 2), (3, 3), (4, 4)]
    cols, truth, radii = [], [], []
    for n_a, n_b in sizes:
        X, joint, r = _two_bodies(rng, n_a, n_b, F, noise=0.0005)
        cols.append(X)
        truth.append(joint)
        radii.append(r)
    markers = np.concatenate(cols, axis=1)
    markers[rng.random(markers.shape[:2]) < 0.10] = np.nan
    groups, first = [], 0
    for n_a, n_b in sizes:
        groups.append(np.arange(first, first + n_a + n_b))
        first += n_a + n_b
    Xp, Wp, _ = pack_pairs(markers, groups)
    start = np.stack(truth) + np.array([0.05, -0.05, 0.04])
    fit = fit_free_joints(Xp, Wp, start, n_iter=30)
    for p, (n_a, n_b) in enumerate(sizes):
        enough = Wp[p].sum(axis=1) >= 4
        err = np.linalg.norm(fit.centres[p] - truth[p], axis=1)[enough]
        assert np.median(err) < 0.002, (p, np.median(err))
        np.testing.assert_allclose(fit.radii[p, : n_a + n_b], radii[p], atol=0.001)
        assert fit.rms[p] < 0.001
        assert fit.n_markers[p] == n_a + n_b
    alone = fit_free_joints(Xp[:1, :, :4], Wp[:1, :, :4], start[:1], n_iter=30)
    enough = Wp[0].sum(axis=1) >= 4
    np.testing.assert_allclose(alone.centres[0][enough], fit.centres[0][enough], atol=1e-9)
    np.testing.assert_allclose(alone.radii[0], fit.radii[0, :4], atol=1e-9)


def test_smoothing_keeps_the_point_on_a_smooth_joint() -> None:
    """The step-3 refit's pull towards neighbouring frames: with 3 mm of noise on five
    markers the per-frame point scatters; smoothed it is closer to the true path."""
    rng = np.random.default_rng(5)
    X, joint, _ = _two_bodies(rng, 2, 3, 400, noise=0.003)
    Xp, Wp, _ = pack_pairs(X, [np.arange(5)])
    start = joint[None] + 0.03
    plain = fit_free_joints(Xp, Wp, start, n_iter=30)
    smooth = fit_free_joints(Xp, Wp, start, n_iter=30, smooth=0.3)
    e_plain = np.median(np.linalg.norm(plain.centres[0] - joint, axis=1))
    e_smooth = np.median(np.linalg.norm(smooth.centres[0] - joint, axis=1))
    assert e_smooth < 0.8 * e_plain, (e_smooth, e_plain)
    assert e_smooth < 0.006


def test_frames_that_fix_nothing_are_nan_unless_smoothed() -> None:
    """One or two seen markers leave the point anywhere on a sphere or a circle: without
    the smoothing pull the fit says NaN there (it used to pass on wherever its steps had
    wandered, which differed by 0.4-0.7 m between two orderings of the same sums); three
    markers are kept; with the pull, the gap is bridged close to the true path."""
    rng = np.random.default_rng(7)
    X, joint, _ = _two_bodies(rng, 3, 3, 300, noise=0.0005)
    X[100:110, 2:] = np.nan  # two markers seen
    X[150:155, 3:] = np.nan  # three seen
    Xp, Wp, _ = pack_pairs(X, [np.arange(6)])
    start = joint[None] + 0.02
    plain = fit_free_joints(Xp, Wp, start, n_iter=30).centres[0]
    assert np.isnan(plain[100:110]).all()
    assert np.isfinite(np.delete(plain, np.s_[100:110], axis=0)).all()
    assert np.linalg.norm(plain[150:155] - joint[150:155], axis=1).max() < 0.01
    smooth = fit_free_joints(Xp, Wp, start, n_iter=30, smooth=0.3).centres[0]
    assert np.isfinite(smooth).all()
    assert np.linalg.norm(smooth[100:110] - joint[100:110], axis=1).max() < 0.02
