"""Inverse kinematics against skeletons with known truth (markers from the model itself)."""

from __future__ import annotations

import numpy as np
import pytest

from solver.errors import BadInputError
from solver.ik import IKSettings, PoseSolver, marker_order, solve_take, to_skeleton_order
from solver.pose import FROM_PRIOR, HELD, OUTLIER_REJECTED, SOLVED_FROM_MARKERS
from solver.rotations import quat_angle, quat_from_matrix
from tests.solver.ik_fixtures import (
    corrupt,
    drop_random,
    human_skeleton,
    limb_markers,
    make_take,
    random_tree_skeleton,
    two_humans_skeleton,
)


@pytest.fixture(scope="module")
def human():
    return human_skeleton()


@pytest.fixture(scope="module")
def human_take(human):
    return make_take(human, T=360, seed=3, noise=0.001)


def joint_err(poses, truth):
    return np.linalg.norm(poses.joint_positions - truth.joints, axis=-1)


def rot_err(q, R):
    return quat_angle(q, quat_from_matrix(R))


# ---------------------------------------------------------------------- exactness
@pytest.mark.parametrize(
    ("seed", "n_roots", "general"),
    [(0, 1, False), (1, 1, True), (2, 2, False), (3, 2, True), (4, 1, True)],
)
def test_noise_free_markers_give_back_the_pose(seed, n_roots, general):
    rng = np.random.default_rng(seed)
    skel = random_tree_skeleton(rng, n_bodies=8, n_roots=n_roots, markers=(3, 4), general=general)
    x, truth = make_take(skel, T=40, seed=seed, noise=0.0, amp=0.6)
    P = PoseSolver(skel).solve_take(x)
    assert np.abs(P.joint_positions - truth.joints).max() < 1e-6
    assert np.abs(P.body_positions - truth.origins).max() < 1e-6
    assert np.abs(P.root_positions - truth.roots).max() < 1e-6
    assert rot_err(P.body_rotations, truth.world).max() < 1e-6
    # local = (R_p R0_p⁻¹)⁻¹ (R_b R0_b⁻¹), also with non-identity rest rotations
    assert rot_err(P.local_rotations, truth.local).max() < 1e-6
    assert np.nanmax(P.err) < 1e-6
    assert np.all(P.flags == SOLVED_FROM_MARKERS)
    assert not P.rejected.any()
    # signs kept from frame to frame (a consumer blends them), the first frame w >= 0
    for q in (P.body_rotations, P.local_rotations):
        assert np.all(np.einsum("tbi,tbi->tb", q[1:], q[:-1]) >= 0)
        assert np.all(q[0, :, 3] >= 0)


def test_sparse_random_tree_fits_markers_and_flags_single_marker_bodies():
    rng = np.random.default_rng(7)
    skel = random_tree_skeleton(rng, n_bodies=9, markers=(1, 3))
    x, _ = make_take(skel, T=60, seed=7, noise=0.0, amp=0.4)
    P = PoseSolver(skel, IKSettings(tol_rot=1e-5, tol_pos=1e-6, max_iter=20)).solve_take(x)
    n_mk = np.bincount(np.asarray(skel.marker_body_index), minlength=len(skel.bodies))
    single = n_mk <= 1
    assert np.all((P.flags[:, single] & FROM_PRIOR) > 0)
    assert np.all((P.flags[:, ~single] & SOLVED_FROM_MARKERS) > 0)
    # the markers are still reproduced: the prior mostly fills what they leave open (it
    # costs a little residual where a weakly seen direction is pulled towards its target)
    assert np.nanmax(P.err) < 0.5e-3
    assert np.nanmedian(P.err) < 0.1e-3
    assert np.isfinite(P.joint_positions).all()


def test_human_with_noise_is_accurate(human, human_take):
    x, truth = human_take
    P = PoseSolver(human).solve_take(x)
    je = joint_err(P, truth)
    assert np.median(je) < 1.5e-3
    assert np.percentile(je, 99) < 5e-3
    re = rot_err(P.local_rotations, truth.local)
    assert np.degrees(np.median(re)) < 2.0
    assert np.all(P.flags == SOLVED_FROM_MARKERS)
    assert not P.rejected.any()
    # err is the RMS residual of each body's markers: about the 1 mm noise
    assert 0.3e-3 < np.median(P.err) < 1.5e-3


# ---------------------------------------------------------------------- live == batch
def degraded(skel, x):
    y = drop_random(x, 0.1, seed=4)
    y, _ = corrupt(y, 0.01, seed=5)
    y[100:180, limb_markers(skel, ("forearm_r", "hand_r"))] = np.nan
    y[50] = np.nan
    return y


def test_batch_equals_frame_by_frame(human, human_take):
    x = degraded(human, human_take[0])[:240]
    batch = PoseSolver(human, IKSettings(chunk=64)).solve_take(x)
    live = PoseSolver(human)
    frames = [live.solve_frame(f) for f in x]
    for key in (
        "joint_positions",
        "body_positions",
        "body_rotations",
        "local_rotations",
        "root_positions",
        "err",
    ):
        got = np.stack([getattr(f, key) for f in frames])
        np.testing.assert_allclose(got, getattr(batch, key), rtol=0, atol=1e-9, err_msg=key)
    for key in ("flags", "rejected", "n_used", "iterations"):
        got = np.stack([np.asarray(getattr(f, key)) for f in frames])
        np.testing.assert_array_equal(got, getattr(batch, key), err_msg=key)
    # the prior and the held pose were really used, and the state carries over
    assert (batch.flags & FROM_PRIOR).any() and (batch.flags & HELD).any()
    solver = PoseSolver(human)
    solver.solve_take(x)
    nxt = np.where(np.arange(len(human.markers))[:, None] % 2 == 0, np.nan, x[-1])
    np.testing.assert_allclose(
        solver.solve_frame(nxt).joint_positions, live.solve_frame(nxt).joint_positions, atol=1e-9
    )


def test_solve_take_continues_from_the_solver_state(human, human_take):
    x = degraded(human, human_take[0])[:200]
    whole = PoseSolver(human).solve_take(x)
    s = PoseSolver(human, IKSettings(chunk=30))
    a = s.solve_take(x[:77])
    b = s.solve_take(x[77:])
    np.testing.assert_allclose(
        np.concatenate([a.joint_positions, b.joint_positions]), whole.joint_positions, atol=1e-9
    )
    s.reset()
    np.testing.assert_allclose(s.solve_take(x).joint_positions, whole.joint_positions, atol=1e-9)


# ---------------------------------------------------------------------- degraded input
def test_twenty_percent_dropped(human, human_take):
    x, truth = human_take
    P = PoseSolver(human).solve_take(drop_random(x, 0.2, seed=11))
    je = joint_err(P, truth)
    assert np.isfinite(je).all()
    assert np.median(je) < 3e-3
    assert np.percentile(je, 99) < 15e-3
    assert (P.flags & FROM_PRIOR).any()


def test_limb_occluded_for_a_second(human, human_take):
    x, truth = human_take
    y = x.copy()
    limb = ("forearm_l", "hand_l")
    y[120:240, limb_markers(human, limb)] = np.nan  # 1 s at 120 Hz
    P = PoseSolver(human).solve_take(y)
    bi = [human.body_index[b] for b in limb]
    assert np.all(P.flags[120:240][:, bi] & FROM_PRIOR)
    assert not np.any(P.flags[120:240][:, bi] & SOLVED_FROM_MARKERS)
    assert np.all(np.isnan(P.err[120:240][:, bi]))
    je = joint_err(P, truth)
    assert np.median(je) < 10e-3
    # nothing explodes: the limb holds its last local rotation and follows its parent
    q_held = P.local_rotations[120, bi]
    assert np.degrees(quat_angle(P.local_rotations[120:240, bi], q_held).max()) < 0.01
    assert np.degrees(quat_angle(q_held, P.local_rotations[119, bi]).max()) < 3.0
    assert np.isfinite(P.joint_positions).all()
    others = [
        j for j, jt in enumerate(human.joints) if jt.child not in limb and jt.parent not in limb
    ]
    assert np.percentile(je[120:240][:, others], 99) < 6e-3
    # and it picks the markers up again when they come back
    assert np.all(P.flags[245:, bi] & SOLVED_FROM_MARKERS)
    assert np.median(je[250:]) < 1.5e-3


def test_wrong_markers_are_rejected(human, human_take):
    x, truth = human_take
    y, bad = corrupt(x, 0.01, seed=21)
    P = PoseSolver(human).solve_take(y)
    je = joint_err(P, truth)
    assert np.median(je) < 2e-3
    assert np.percentile(je, 99) < 10e-3
    caught = (P.rejected & bad).sum() / bad.sum()
    false = (P.rejected & ~bad).sum() / (~bad).sum()
    assert caught > 0.9
    assert false < 0.002
    mb = np.asarray(human.marker_body_index)
    t, m = np.nonzero(P.rejected)
    assert np.all(P.flags[t, mb[m]] & OUTLIER_REJECTED)


def test_far_ghost_on_near_collinear_body_does_not_wreck_the_pose(human, human_take):
    x, truth = human_take
    y = x[:5].copy()
    m = human.marker_labels.index("LFIB")
    y[:, m] += [0.0, 0.3, 0.0]  # 30 cm off, on a body whose markers are nearly in a line
    P = PoseSolver(human).solve_take(y)
    assert P.rejected[:, m].all()
    assert np.linalg.norm(P.joint_positions - truth.joints[:5], axis=-1).max() < 6e-3


def _trunk_moved(human, x, frames, shift):  # type: ignore[no-untyped-def]
    """Every marker of the abdomen and thorax, and three of the head's four, moved by
    ``shift`` together in ``frames``: another performer's trunk under these labels."""
    y = x.copy()
    labels = ["L3", "LABD", "RABD", "T10", "C7", "CLAV", "STRN", "LFHD", "RFHD", "LBHD"]
    cols = [human.marker_labels.index(lab) for lab in labels]
    y[np.ix_(frames, cols)] += shift
    return y, cols


def test_a_trunk_moved_away_together_is_set_aside_not_followed(human, human_take):
    """Ten markers moved 5 m together pass the rigidity screen (each body's markers keep
    their distances) and the pose compromised between the two places until every marker
    failed the retest: all 53 rejected, the skeleton held 1.7 m away. Such a frame is
    now solved again with the bodies that break their joints set aside (measured: joints
    within 2-17 mm of the truth in every such frame, against 0.2-4.9 m)."""
    x, truth = human_take
    frames = np.arange(40, 60)
    y, cols = _trunk_moved(human, x, frames, np.array([5.0, 0.0, 0.0]))
    P = PoseSolver(human).solve_take(y)
    legs = [
        human.joints.index(j)
        for j in human.joints
        if j.child.startswith(("thigh", "shank", "foot"))
    ]
    je = joint_err(P, truth)[frames]
    assert np.median(je[:, legs]) < 3e-3, np.median(je[:, legs])
    assert je.max() < 0.03, je.max()  # measured 17 mm (the trunk is posed from its joints)
    assert P.rejected[np.ix_(frames, cols)].all()
    others = np.setdiff1d(np.arange(y.shape[1]), cols)
    assert P.rejected[np.ix_(frames, others)].mean() < 0.05
    # the frames around are untouched, and a live stream gives what the batch does
    assert np.median(joint_err(P, truth)[:40]) < 2e-3
    live = PoseSolver(human)
    for t in range(35, 65):
        f = live.solve_frame(y[t])
        np.testing.assert_allclose(f.joint_positions, P.joint_positions[t], atol=1e-9)


def test_two_performers(human):
    skel = two_humans_skeleton()
    x, truth = make_take(skel, T=120, seed=8, noise=0.001)
    P = PoseSolver(skel).solve_take(drop_random(x, 0.1))
    assert P.root_positions.shape == (120, 2, 3)
    je = joint_err(P, truth)
    assert np.median(je) < 2e-3
    # one performer leaving the volume does not disturb the other, and is held
    y = x.copy()
    bm = [i for i, label in enumerate(skel.marker_labels) if label.startswith("B:")]
    y[60:, bm] = np.nan
    P2 = PoseSolver(skel).solve_take(y)
    P1 = PoseSolver(skel).solve_take(x)
    b_bodies = [i for i, n in enumerate(skel.body_names) if n.startswith("B:")]
    assert np.all(P2.flags[60:, b_bodies] & HELD)
    assert not np.any(P2.flags[60:, :18] & HELD)
    # (equal up to convergence: a frame stops iterating for both performers at once)
    np.testing.assert_allclose(P2.joint_positions[:, :17], P1.joint_positions[:, :17], atol=2e-3)
    held = np.broadcast_to(P2.root_positions[59, 1], (60, 3))
    np.testing.assert_allclose(P2.root_positions[60:, 1], held, atol=1e-12)


# ---------------------------------------------------------------------- bad input
def test_empty_frames_before_and_after_a_pose(human, human_take):
    x = human_take[0]
    s = PoseSolver(human)
    f = s.solve_frame(np.full((len(human.markers), 3), np.nan))
    assert f.held and np.all(f.flags & HELD)
    assert np.isnan(f.joint_positions).all() and np.isnan(f.body_rotations).all()
    assert np.isnan(f.err).all() and f.n_used == 0
    good = s.solve_frame(x[0])
    held = s.solve_frame(np.full((len(human.markers), 3), np.nan))
    assert held.held
    np.testing.assert_allclose(held.joint_positions, good.joint_positions, atol=1e-12)
    np.testing.assert_allclose(held.local_rotations, good.local_rotations, atol=1e-12)


def test_non_finite_and_absurd_values_are_missing(human, human_take):
    x = human_take[0][:3].copy()
    clean = PoseSolver(human).solve_take(x)
    y = x.copy()
    y[0, 0] = np.inf
    y[1, 1] = [1e300, -1e300, 0.0]
    y[2, 2, 1] = -np.inf
    P = PoseSolver(human).solve_take(y)  # warnings are errors under pytest
    assert np.isfinite(P.joint_positions).all()
    np.testing.assert_allclose(P.joint_positions, clean.joint_positions, atol=3e-3)
    assert P.n_used.tolist() == [len(human.markers) - 1] * 3


def test_wrong_shapes_and_types_are_clear_errors(human):
    s = PoseSolver(human)
    M = len(human.markers)
    with pytest.raises(BadInputError, match="markers must be"):
        s.solve_frame(np.zeros((M + 1, 3)))
    with pytest.raises(BadInputError, match="markers must be"):
        s.solve_frame(np.zeros((M, 2)))
    with pytest.raises(BadInputError, match="numeric"):
        s.solve_frame([["a", "b", "c"]] * M)
    with pytest.raises(BadInputError, match=r"\(T, M, 3\)"):
        s.solve_take(np.zeros((M, 3)))
    with pytest.raises(BadInputError):
        PoseSolver("not a skeleton")  # type: ignore[arg-type]
    with pytest.raises(BadInputError):
        IKSettings(prior_sd=0.0)
    with pytest.raises(BadInputError):
        IKSettings(max_iter=0)


def test_label_mapping(human, human_take):
    x = human_take[0][:4]
    labels = list(human.marker_labels)
    perm = np.random.default_rng(0).permutation(len(labels))
    shuffled = [labels[i] for i in perm] + ["GHOST1"]
    xs = np.concatenate([x[:, perm], np.zeros((4, 1, 3))], axis=1)
    np.testing.assert_array_equal(to_skeleton_order(human, xs, shuffled), x)
    idx = marker_order(human, shuffled[:-3])
    assert (idx < 0).sum() == 2
    y = to_skeleton_order(human, xs[:, :-3], shuffled[:-3])
    assert np.isnan(y).any(axis=-1).sum() == 2 * 4
    reorder = PoseSolver(human).order(shuffled)
    np.testing.assert_array_equal(reorder(xs[0]), x[0])
    P = solve_take(human, xs, labels=shuffled)
    np.testing.assert_allclose(P.joint_positions, PoseSolver(human).solve_take(x).joint_positions)
    with pytest.raises(BadInputError, match="wrong skeleton"):
        marker_order(human, ["a", "b"])
    with pytest.raises(BadInputError, match="repeat"):
        marker_order(human, ["LASI", "LASI"])
    with pytest.raises(BadInputError, match="marker positions"):
        reorder(xs[0, :3])


def test_take_metadata_and_progress(human, human_take):
    x = human_take[0][:50]
    seen = []
    P = PoseSolver(human, IKSettings(chunk=20)).solve_take(
        x, frame=np.arange(50) + 1000, rate=100.0, progress=lambda d, t: seen.append((d, t))
    )
    assert seen == [(20, 50), (40, 50), (50, 50)]
    assert P.frame[0] == 1000 and P.time[0] == pytest.approx(10.0)
    assert P.body_names == human.body_names and P.joint_names == human.joint_names
    assert len(P) == 50 and P.frame_at(3).joint_positions.shape == (len(human.joints), 3)
    empty = PoseSolver(human).solve_take(np.zeros((0, len(human.markers), 3)))
    assert empty.joint_positions.shape == (0, len(human.joints), 3)
