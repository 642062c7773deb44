"""The skeleton refinement (IK <-> linear least squares of all offsets, then the hinge
slide) against ground truth: start from the true skeleton with its offsets spoiled and
check that the refinement brings them back."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.ik import PoseSolver, to_skeleton_order
from solver.refine import refine_skeleton
from solver.skeleton import Skeleton

pytestmark = [
    pytest.mark.filterwarnings("ignore:All-NaN slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning"),
]


@pytest.fixture(scope="module")
def human():  # type: ignore[no-untyped-def]
    synth = make_case("human", seed=3, duration=30.0)
    truth = synth.truth.to_skeleton()
    X = to_skeleton_order(truth, synth.take.markers, synth.take.labels)
    return synth, truth, X


def _joint_offsets(s: Skeleton) -> np.ndarray:
    return np.array([j.offset_in_parent for j in s.joints])


def _joint_errors(s: Skeleton, synth, X: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Median over frames of each joint's world error when the skeleton is posed by the
    IK: what a consumer gets, and blind to how each body frame is chosen."""
    poses = PoseSolver(s).solve_take(X[::6])
    tr = synth.truth
    idx = [tr.joints.index(j) for j in s.joint_names]
    err = np.linalg.norm(poses.joint_positions - tr.joint_centres[::6][:, idx], axis=-1)
    return np.median(err, axis=0)


def _spoil(s: Skeleton, joints: np.ndarray, markers: np.ndarray) -> Skeleton:
    js = tuple(
        dataclasses.replace(j, offset_in_parent=tuple(np.asarray(j.offset_in_parent) + d))
        for j, d in zip(s.joints, joints, strict=True)
    )
    ms = tuple(
        (lab, dataclasses.replace(m, offset=tuple(np.asarray(m.offset) + d)))
        for (lab, m), d in zip(s.markers, markers, strict=True)
    )
    return dataclasses.replace(s, joints=js, markers=ms)


def _randomly_spoiled(s: Skeleton, seed: int) -> Skeleton:
    """Every joint moved 15 mm in a random direction, every marker by 5 mm RMS."""
    rng = np.random.default_rng(seed)
    dj = rng.normal(size=(len(s.joints), 3))
    dj *= 0.015 / np.linalg.norm(dj, axis=1, keepdims=True)
    dm = rng.normal(scale=0.005 / np.sqrt(3), size=(len(s.markers), 3))
    return _spoil(s, dj, dm)


def test_spoiled_offsets_come_back(human) -> None:  # type: ignore[no-untyped-def]
    """Joints moved 15 mm and markers 5 mm at random (a step 4 body by body on skin
    markers is off by that much): the refinement brings the joints back to a few mm."""
    synth, truth, X = human
    spoiled = _randomly_spoiled(truth, seed=0)
    refined, rep = refine_skeleton(spoiled, X)
    assert rep.kept and rep.rms_after_m < rep.rms_before_m
    before = _joint_errors(spoiled, synth, X)
    after = _joint_errors(refined, synth, X)
    assert np.median(after) < 0.5 * np.median(before), np.round(after * 1e3, 1)
    assert np.median(after) < 5e-3, np.round(after * 1e3, 1)


def test_hinge_slid_along_its_axis_goes_back_to_the_bone_line(human) -> None:  # type: ignore[no-untyped-def]
    """Knees and elbows moved 30 mm along their axes, children compensated so that no
    marker moves: the data cannot tell, the slide must put them back between their
    neighbours (the true centres lie within a few mm of there)."""
    _, truth, X = human
    names = [j.name for j in truth.joints]
    dj = np.zeros((len(truth.joints), 3))
    dm = np.zeros((len(truth.markers), 3))
    mb = truth.marker_body_index
    moved = []
    for k, jt in enumerate(truth.joints):
        if jt.hinge_axis is None:
            continue
        shift = 0.03 * np.asarray(jt.hinge_axis)  # rest axes: the same in both bodies
        c = truth.body_index[jt.child]
        dj[k] += shift
        dm[mb == c] -= shift
        for q, kid in enumerate(truth.joints):
            if kid.parent == jt.child:
                dj[q] -= shift
        moved.append(k)
    assert {names[k] for k in moved} >= {"knee_l", "knee_r", "elbow_l", "elbow_r"}
    spoiled = _spoil(truth, dj, dm)
    refined, rep = refine_skeleton(spoiled, X)
    assert {names[k] for k in moved} <= set(rep.slid), rep.slid
    synth = human[0]
    err = _joint_errors(refined, synth, X)[moved]
    assert np.all(err < 0.010), np.round(err * 1e3, 1)
    assert np.all(_joint_errors(spoiled, synth, X)[moved] > 0.025)  # the test can fail
    # ball joints are not slid
    assert not ({"hip_l", "hip_r", "shoulder_l", "shoulder_r"} & set(rep.slid))


def test_a_joint_that_barely_moved_is_held(human) -> None:  # type: ignore[no-untyped-def]
    """A joint step 4 reports not identifiable for want of motion keeps its offset (the
    data do not fix it; freed, it once drifted 1.2 m on a walk); a located one, spoiled
    the same way, comes back."""
    _synth, truth, X = human
    k_held = truth.joint_names.index("knee_l")
    k_free = truth.joint_names.index("knee_r")
    dj = np.zeros((len(truth.joints), 3))
    dj[[k_held, k_free]] = [0.0, 0.02, 0.0]
    spoiled = _spoil(truth, dj, np.zeros((len(truth.markers), 3)))
    joints = list(spoiled.joints)
    joints[k_held] = dataclasses.replace(joints[k_held], identifiable=False)
    spoiled = dataclasses.replace(spoiled, joints=tuple(joints))
    refined, rep = refine_skeleton(spoiled, X)
    assert rep.kept
    slid = rep.slid.get("knee_l", 0.0)
    moved = np.linalg.norm(
        np.subtract(
            refined.joints[k_held].offset_in_parent, spoiled.joints[k_held].offset_in_parent
        )
    )
    assert moved <= abs(slid) + 1e-9, (moved, slid)
    back = np.linalg.norm(
        np.subtract(refined.joints[k_free].offset_in_parent, truth.joints[k_free].offset_in_parent)
    )
    assert back < 0.01, back


def test_rest_pose_is_smoothed_over_neighbouring_frames(human) -> None:  # type: ignore[no-untyped-def]
    """The rest pose sets the zero of every streamed rotation. Taken from one frame it
    carries that frame's marker noise; smoothed over +-6 frames it is nearer the pose
    of that frame. Here the true skeleton is re-based at a frame from markers with 3 mm
    of extra noise; the clean markers of that frame then pose each body within the
    re-based skeleton's tilt of identity."""
    from solver.refine import _rest_aligned
    from solver.rotations import matrix_from_quat

    _, truth, X = human
    noisy = X + np.random.default_rng(0).normal(scale=0.003, size=X.shape)
    rf = 1800

    def tilt(s: Skeleton) -> float:
        """Median over bodies of the clean rest frame's rotation away from rest (deg)."""
        R = matrix_from_quat(PoseSolver(s).solve_take(X[rf : rf + 1]).body_rotations[0])
        cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
        return float(np.degrees(np.median(np.arccos(cos))))

    one = tilt(_rest_aligned(truth, noisy, rf, half=0))
    smooth = tilt(_rest_aligned(truth, noisy, rf, half=6))
    assert one > 1.0  # the noise is visible in one frame
    assert smooth < 0.65 * one, (smooth, one)  # measured 0.98 against 1.81 deg


def test_bundle_adjustment_gets_further_than_the_alternation(human) -> None:  # type: ignore[no-untyped-def]
    """From the same spoiled offsets, the alternation followed by the bundle adjustment
    ends with a lower marker residual and joints nearer the truth than the alternation
    alone (solver.bundle: the alternation crawls where poses and offsets trade off).
    Measured: 2.32 -> 2.24 mm residual, joints 3.8 -> 2.8 mm median (IK-posed, world)."""
    synth, truth, X = human
    spoiled = _randomly_spoiled(truth, seed=2)
    alone, rep0 = refine_skeleton(spoiled, X, n_bundle=0)
    both, rep1 = refine_skeleton(spoiled, X)
    assert rep1.bundle_rms_m and rep1.bundle_rms_m[-1] < rep1.bundle_rms_m[0]
    assert rep1.rms_after_m < rep0.rms_after_m
    e0 = _joint_errors(alone, synth, X)
    e1 = _joint_errors(both, synth, X)
    assert np.median(e1) < np.median(e0), (np.round(e0 * 1e3, 1), np.round(e1 * 1e3, 1))


def test_markers_that_fit_far_worse_weigh_less_in_the_bundle(human) -> None:  # type: ignore[no-untyped-def]
    """A marker wobbling 8 mm on skin among markers that sit within the 1 mm noise weighs
    the floor (a quarter) in the bundle adjustment; the others keep weight 1, and a
    marker seen on too few frames to say how it fits keeps weight 1 whatever it did."""
    from solver.refine import BUNDLE_WEIGHT_FLOOR, bundle_weights

    _, truth, X = human
    X = X[::10].copy()
    t = np.arange(len(X)) / 12.0
    wobble = 0.008 * np.stack([np.sin(2.1 * t), np.cos(1.3 * t), np.sin(0.7 * t + 1)], -1)
    soft, brief = 5, 17
    X[:, soft] += wobble
    X[:, brief] += wobble
    X[15:, brief] = np.nan  # seen on 15 frames only
    poses = PoseSolver(truth).solve_take(X)
    w = bundle_weights(truth, X, poses)
    assert w[soft] == pytest.approx(BUNDLE_WEIGHT_FLOOR)
    assert w[brief] == 1.0
    rest = np.delete(w, [soft, brief])
    assert np.all((rest >= BUNDLE_WEIGHT_FLOOR) & (rest <= 1.0))
    assert np.mean(rest == 1.0) >= 0.5  # at or below the median: full weight
