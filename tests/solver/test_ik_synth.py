"""Inverse kinematics on the synthetic subjects (replay_tools.synth), against their truth.

Two kinds of skeleton:

* the *true* skeleton (``Truth.to_skeleton``: rest pose = the generator's, offsets and
  marker places from the truth, ``sd`` from the true wobble): isolates the IK, whose
  errors then come from marker noise, wobble, occlusion and wrong markers only;
* the skeleton *fitted* by the calibration solver (``fit_skeleton``, slow): the whole
  method end to end. Its joint errors at the rest frame are carried into every frame by
  construction, so the IK is judged against them, and the absolute targets are checked
  separately.
"""

from __future__ import annotations

import numpy as np
import pytest

from replay_tools.synth import make_case
from replay_tools.synth.cases import with_limb_occluded
from solver.ik import PoseSolver, to_skeleton_order
from solver.pose import FROM_PRIOR, HELD, SOLVED_FROM_MARKERS
from solver.rotations import matrix_from_quat, quat_angle, quat_from_matrix
from tests.solver.ik_fixtures import corrupt, drop_random


def solve(skel, take, markers=None):
    x = to_skeleton_order(skel, take.markers if markers is None else markers, take.labels)
    return PoseSolver(skel).solve_take(x, frame=take.frames, time=take.times)


def truth_errors(skel, synth, P):
    """Joint errors (T, J) m and local rotation errors (T, B) rad against the truth."""
    tr = synth.truth
    ji = [tr.joints.index(j) for j in skel.joint_names]
    si = [tr.segments.index(b) for b in skel.body_names]
    je = np.linalg.norm(P.joint_positions - tr.joint_centres[:, ji], axis=-1)
    re = quat_angle(P.local_rotations, tr.local_rotations[:, si])
    return je, re


@pytest.fixture(scope="module")
def human():
    synth = make_case("human", seed=0, duration=12.0)
    return synth, synth.truth.to_skeleton()


def test_true_skeleton_human(human):
    synth, skel = human
    P = solve(skel, synth.take)
    je, re = truth_errors(skel, synth, P)
    assert np.median(je) < 2e-3 and np.percentile(je, 99) < 6e-3
    assert np.degrees(np.median(re)) < 2.0
    tr = synth.truth
    si = [tr.segments.index(b) for b in skel.body_names]
    we = quat_angle(P.body_rotations, tr.segment_rotations[:, si])
    assert np.degrees(np.median(we)) < 1.5


def test_true_skeleton_twenty_percent_dropped(human):
    synth, skel = human
    P = solve(skel, synth.take, drop_random(synth.take.markers, 0.2, seed=3))
    je, _ = truth_errors(skel, synth, P)
    assert np.median(je) < 10e-3
    assert np.median(je) < 3e-3  # well inside the target
    assert np.isfinite(je).all()


def test_true_skeleton_limb_occluded_for_a_second(human):
    synth, skel = human
    occ = with_limb_occluded(synth, "forearm_r", 4.0, 5.0)
    P = solve(skel, occ.take)
    je, _ = truth_errors(skel, occ, P)
    assert np.median(je) < 10e-3
    t = (occ.take.times >= 4.0 + 1e-9) & (occ.take.times < 5.0 - 1e-9)
    limb = [skel.body_index[b] for b in ("forearm_r", "hand_r")]
    assert np.all(P.flags[t][:, limb] & FROM_PRIOR)
    assert not np.any(P.flags[t][:, limb] & SOLVED_FROM_MARKERS)
    assert np.isfinite(P.joint_positions).all()


def test_true_skeleton_one_percent_wrong_markers(human):
    synth, skel = human
    y, bad = corrupt(synth.take.markers, 0.01, seed=4)
    P = solve(skel, synth.take, y)
    je, _ = truth_errors(skel, synth, P)
    assert np.median(je) < 7e-3
    assert np.median(je) < 2.5e-3
    order = np.array([list(synth.take.labels).index(m) for m in skel.marker_labels])
    bad_s = bad[:, order]
    assert (P.rejected & bad_s).sum() > 0.85 * bad_s.sum()


def test_true_skeleton_two_subjects():
    synth = make_case("two_subjects", seed=0, duration=6.0)
    skel = synth.truth.to_skeleton()
    assert len(skel.roots) == 2
    P = solve(skel, synth.take)
    je, re = truth_errors(skel, synth, P)
    assert np.median(je) < 2.5e-3
    assert np.degrees(np.median(re)) < 2.5


def test_true_skeleton_sparse_markers():
    """One or two markers per segment: bodies are solved from neighbours and flagged.

    No body of this subject has three markers, so none is posed by its own markers alone;
    the root (two pelvis markers) is started with the markers near it as one rigid group
    (``solver.ik._group_start``), and the bodies below from its joints. Seeds 0-3, 8 s:
    joints 2.6-2.9 mm median, 90th percentile 9-20 mm (seed 0: 2.6 and 9.3 mm); with
    every frame started from the rest pose (before the group start) 9.8-15.9 mm and 66-99
    mm (seed 0: 14.8 and 92 mm). With a single marker on each link of a chain (the arms)
    a link's twist is not seen, and the data-only prior holds it at the last twist the
    markers determined (the rest twist if never).
    """
    synth = make_case("sparse", seed=0, duration=8.0)
    skel = synth.truth.to_skeleton()
    P = solve(skel, synth.take)
    je, _ = truth_errors(skel, synth, P)
    assert np.isfinite(je).all()
    assert np.median(je) < 5e-3
    assert np.percentile(je, 90) < 20e-3
    one = np.bincount(np.asarray(skel.marker_body_index), minlength=len(skel.bodies)) <= 1
    assert np.mean(P.flags[:, one] & FROM_PRIOR > 0) > 0.9


def test_true_skeleton_sparse_subject_posed_alike_whichever_way_it_faces():
    """The whole scene turned by 90 and 180 degrees: a sparse subject's start came from its
    rest pose before the group start, and the Gauss-Newton's few steps do not turn a whole
    body round, so how well a frame was posed depended on where the performer faced (seed
    1: 90th percentile 83 / 79 / 77 mm at 0 / 90 / 180 degrees). Now the pose turns with
    the scene (18.6 mm at each)."""
    synth = make_case("sparse", seed=1, duration=4.0)
    skel = synth.truth.to_skeleton()
    tr = synth.truth
    ji = [tr.joints.index(j) for j in skel.joint_names]
    base = solve(skel, synth.take).joint_positions
    for deg in (90.0, 180.0):
        a = np.radians(deg)
        turn = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1.0]])
        P = solve(skel, synth.take, synth.take.markers @ turn.T)
        je = np.linalg.norm(P.joint_positions - tr.joint_centres[:, ji] @ turn.T, axis=-1)
        assert np.percentile(je, 90) < 30e-3
        drift = np.linalg.norm(P.joint_positions - base @ turn.T, axis=-1)
        assert np.percentile(drift, 99) < 1e-3


def test_true_skeleton_rod_chain():
    synth = make_case("chain", seed=0, duration=8.0)
    skel = synth.truth.to_skeleton()
    P = solve(skel, synth.take)
    je, re = truth_errors(skel, synth, P)
    assert np.median(je) < 1e-3
    assert np.degrees(np.median(re)) < 1.5  # markers along each rod: its twist is noisiest


# ---------------------------------------------------------------------- fitted skeleton
def _fitted(case="human", seed=0):
    from solver.calibrate import fit_skeleton

    synth = make_case(case, seed=seed)
    skel = fit_skeleton(synth.take.markers, synth.take.rate, labels=synth.take.labels)
    tr = synth.truth
    seg = dict(zip(tr.marker_labels, tr.marker_segments, strict=True))
    body_seg = {}
    for b in skel.bodies:
        segs = [seg[m] for m in b.markers]
        body_seg[b.name] = max(set(segs), key=segs.count)
    pairs = [frozenset(p) for p in tr.joint_pairs]
    jmap = [pairs.index(frozenset((body_seg[j.parent], body_seg[j.child]))) for j in skel.joints]
    return synth, skel, body_seg, np.array(jmap)


@pytest.fixture(scope="module")
def fitted():
    return _fitted()


def fitted_errors(synth, skel, body_seg, jmap, P):
    """Joint errors (T, J) m; local rotation errors (T, B) rad after removing the constant
    offset between rest poses (the fitted rest pose is frame ``rest_frame`` of the take)."""
    tr = synth.truth
    je = np.linalg.norm(P.joint_positions - tr.joint_centres[:, jmap], axis=-1)
    rf = skel.rest_frame or 0
    si = [tr.segments.index(body_seg[b]) for b in skel.body_names]
    Rt = matrix_from_quat(tr.segment_rotations[:, si])
    Rexp = Rt @ np.swapaxes(Rt[rf], -1, -2)[None]  # the truth, as rotation since rest_frame
    par = np.asarray(skel.parent_index)
    Rp = np.where((par < 0)[None, :, None, None], np.eye(3), Rexp[:, np.maximum(par, 0)])
    le = quat_angle(P.local_rotations, quat_from_matrix(np.swapaxes(Rp, -1, -2) @ Rexp))
    return je, le


@pytest.mark.slow
def test_fitted_skeleton_ik_adds_little_to_the_fit(fitted):
    """Each joint's error over the take stays what the fit put into the skeleton."""
    synth, skel, body_seg, jmap = fitted
    P = solve(skel, synth.take)
    je, _ = fitted_errors(synth, skel, body_seg, jmap, P)
    rf = skel.rest_frame or 0
    rest = np.array(
        [
            skel.bodies[skel.body_index[j.parent]].rest_position + np.asarray(j.offset_in_parent)
            for j in skel.joints
        ]
    )
    fit_err = np.linalg.norm(rest - synth.truth.joint_centres[rf, jmap], axis=-1)
    added = np.median(je, axis=0) - fit_err
    report = dict(zip(skel.joint_names, np.round(added * 1e3, 1), strict=True))
    assert np.all(np.abs(added) < 10e-3), report
    assert np.median(np.abs(added)) < 1.5e-3
    assert not np.any(P.flags & HELD)


def local_errors_offset_removed(synth, skel, body_seg, P):  # type: ignore[no-untyped-def]
    """Local rotation errors (T, B) rad "after the constant offset between your rest pose
    and the generator's is removed" (the issue's definition): per body, the constant
    rotation ``C_b`` between the generator's bone frame and the fitted body frame is the
    chordal mean over the take of ``R_true(t)^T R_est(t)``; the truth's local rotations
    are then compared in the fitted frames, ``C_p^T L_true C_b``."""
    tr = synth.truth
    si = [tr.segments.index(body_seg[b]) for b in skel.body_names]
    Rt = matrix_from_quat(tr.segment_rotations[:, si])
    Re = matrix_from_quat(P.body_rotations)
    ok = np.isfinite(Re).all(axis=(2, 3))
    M = np.einsum("tbji,tbjk->bik", np.where(ok[..., None, None], Rt, 0.0), np.nan_to_num(Re))
    U, _, Vt = np.linalg.svd(M)
    C = U @ Vt  # nearest rotation to the summed R_true^T R_est
    C = np.where((np.linalg.det(C) < 0)[:, None, None], U @ np.diag([1, 1, -1]) @ Vt, C)
    Rt = Rt @ C[None]
    par = np.asarray(skel.parent_index)
    Rp = np.where((par < 0)[None, :, None, None], np.eye(3), Rt[:, np.maximum(par, 0)])
    return quat_angle(P.local_rotations, quat_from_matrix(np.swapaxes(Rp, -1, -2) @ Rt))


@pytest.mark.slow
def test_fitted_skeleton_meets_the_targets(fitted):
    """The issue's targets on the skeleton fitted from the same take. Rotations as the
    issue defines them (constant rest-pose offsets removed): 1.7 deg median. Measured
    from the single rest frame instead, which also counts the rest pose's own estimation
    error (one moment of wobbling skin), they are 2.1 deg: kept below 2.5 here."""
    synth, skel, body_seg, jmap = fitted
    P = solve(skel, synth.take)
    je, le = fitted_errors(synth, skel, body_seg, jmap, P)
    frame_med = np.median(je, axis=1)
    assert np.median(je) < 5e-3
    assert np.percentile(frame_med, 99) < 15e-3
    assert np.degrees(np.median(local_errors_offset_removed(synth, skel, body_seg, P))) < 2.0
    assert np.degrees(np.median(le)) < 2.5
    dropped = solve(skel, synth.take, drop_random(synth.take.markers, 0.2, seed=5))
    assert np.median(fitted_errors(synth, skel, body_seg, jmap, dropped)[0]) < 10e-3
    occ = with_limb_occluded(synth, "forearm_l", 20.0, 21.0)
    P2 = solve(skel, occ.take)
    assert np.median(fitted_errors(occ, skel, body_seg, jmap, P2)[0]) < 10e-3
    wrong, _ = corrupt(synth.take.markers, 0.01, seed=6)
    P3 = solve(skel, synth.take, wrong)
    assert np.median(fitted_errors(synth, skel, body_seg, jmap, P3)[0]) < 7e-3
