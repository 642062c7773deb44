"""Spanning-tree choices of solver.topology on hand-built weights."""

from __future__ import annotations

import numpy as np

from solver.topology import PairScores, spanning_forest


def _scores(n: int) -> PairScores:
    s = np.full((n, n), 0.005)
    np.fill_diagonal(s, np.inf)
    return PairScores(score=s, rms=s.copy(), mean_distance=np.full((n, n), 0.15))


def test_near_tie_goes_to_the_edge_measured_over_more_pairs() -> None:
    # thorax (4 markers) and two clavicles (2 each): the measured near-tie of human seed 2
    motion = np.array([[np.inf, 8.79, 8.61], [8.79, np.inf, 8.76], [8.61, 8.76, np.inf]]) * 1e-3
    tree = spanning_forest(_scores(3), np.array([4, 2, 2]), motion)
    assert {frozenset(e) for e in tree.edges} == {frozenset((0, 1)), frozenset((0, 2))}


def test_a_clear_difference_in_motion_alone_is_not_overruled() -> None:
    # clavicle-clavicle clearly stiller (16 %) and every joint fit alike: kept
    motion = np.array([[np.inf, 7.64, 8.01], [7.64, np.inf, 6.90], [8.01, 6.90, np.inf]]) * 1e-3
    tree = spanning_forest(_scores(3), np.array([4, 2, 2]), motion)
    assert frozenset((1, 2)) in {frozenset(e) for e in tree.edges}


def _clavicles(gap_m: float) -> PairScores:
    """Thorax (0) and two clavicles (1, 2); the clavicle-clavicle joint ``gap_m`` from
    clavicle_r's joint to the thorax."""
    s = _scores(3)
    F = 50
    j_tr = np.tile([0.0, -0.02, 0.0], (F, 1))
    j_tl = np.tile([0.0, 0.02, 0.0], (F, 1))
    j_rl = j_tr + np.array([gap_m, 0.0, 0.0])
    return PairScores(s.score, s.rms, s.mean_distance, {(0, 1): j_tr, (0, 2): j_tl, (1, 2): j_rl})


# clavicle-clavicle 3 % stiller than clavicle_l-thorax (human seed 3, measured)
_MOTION = np.array([[np.inf, 6.98, 8.51], [6.98, np.inf, 8.26], [8.51, 8.26, np.inf]]) * 1e-3


def test_a_sibling_meeting_the_hub_at_the_same_joint_hangs_from_the_hub() -> None:
    tree = spanning_forest(_clavicles(0.03), np.array([4, 2, 2]), _MOTION)
    assert {frozenset(e) for e in tree.edges} == {frozenset((0, 1)), frozenset((0, 2))}


def test_a_joint_elsewhere_on_the_sibling_keeps_the_chain() -> None:
    # an upper arm hangs from its clavicle 15 cm from the clavicle's thorax joint: kept
    tree = spanning_forest(_clavicles(0.15), np.array([4, 2, 2]), _MOTION)
    assert frozenset((1, 2)) in {frozenset(e) for e in tree.edges}


def test_two_marker_pairs_are_fitted_from_both_sides_of_their_markers_plane() -> None:
    """Two two-marker bodies (Plug-in Gait's limbs) give four markers, which leave the
    joint a near-mirror twin through their plane. Fitted from the bodies' midpoint alone,
    the ball joints of the synthetic ``two_per_limb`` subject (shoulders, wrists, ankles;
    the true bodies handed in) came out 4-37 mm off, median 20 mm; from both sides of the
    plane as well, 4-8 mm. Hinges (knees, elbows) are left out: their centre slides along
    the axis whatever the start."""
    from replay_tools.synth import make_case
    from solver.topology import best_start_fit

    synth = make_case("two_per_limb", seed=1)
    tr = synth.truth
    seg = dict(zip(tr.marker_labels, tr.marker_segments, strict=True))
    labels = list(synth.take.labels)
    X = synth.take.markers[::30]
    centres = np.asarray(tr.joint_centres)[::30]
    names = sorted(set(tr.segments))
    bodies = [np.array([i for i, lab in enumerate(labels) if seg[lab] == g]) for g in names]
    errors = {}
    for k, (a, b) in enumerate(tr.joint_pairs):
        ia, ib = names.index(a), names.index(b)
        if len(bodies[ia]) != 2 or len(bodies[ib]) != 2 or tr.joints[k][:4] in ("knee", "elbo"):
            continue
        c, *_ = best_start_fit(X, bodies, [(ia, ib)])
        errors[tr.joints[k]] = float(np.nanmedian(np.linalg.norm(c[0] - centres[:, k], axis=1)))
    assert len(errors) == 6, errors
    assert np.median(list(errors.values())) < 0.012, errors
    assert max(errors.values()) < 0.020, errors
