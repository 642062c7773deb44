"""The bundle adjustment (solver.bundle): poses and offsets solved together, checked
against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.bundle import BundleProblem, BundleState, bundle_adjust, joint_covariances
from solver.ik import PoseSolver, to_skeleton_order
from solver.refine import _free_offsets, _joint_offsets, _usable, with_offsets
from solver.rotations import matrix_from_quat

pytestmark = [
    pytest.mark.filterwarnings("ignore:All-NaN slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning"),
]


def _joint_world(R, p, j, skel):  # type: ignore[no-untyped-def]
    """(T, B, 3) each body's origin (its proximal joint) in the world."""
    par = skel.parent_index
    Rp = np.where((par < 0)[None, :, None, None], 0.0, R[:, np.maximum(par, 0)])
    jw = np.einsum("tcab,cb->tca", Rp, j)
    return p[:, skel.tree_index] + np.einsum("bc,tca->tba", skel.path_matrix, jw)


def test_exact_markers_give_back_the_true_joints() -> None:
    """Markers rigidly on the bones (no noise, no skin): from offsets spoiled by 10 mm
    (joints) and 5 mm (markers) and the IK's poses for them, the joints come back to the
    generator's centres and the markers' residual goes to nothing."""
    synth = make_case("human", seed=0, duration=10.0, noise=0.0, wobble=0.0, occlusion=0.0)
    truth = synth.truth.to_skeleton()
    X = to_skeleton_order(truth, synth.take.markers, synth.take.labels)[::8]
    rng = np.random.default_rng(1)
    dj = rng.normal(size=(len(truth.bodies), 3))
    dj *= 0.010 / np.linalg.norm(dj, axis=1, keepdims=True)
    j0 = _joint_offsets(truth) + np.where((truth.parent_index < 0)[:, None], 0.0, dj)
    u0 = truth.marker_offsets + rng.normal(
        scale=0.005 / np.sqrt(3), size=truth.marker_offsets.shape
    )
    pj = truth.proximal_joint_index
    spoiled = with_offsets(truth, u0, j0)
    poses = PoseSolver(spoiled).solve_take(X)
    R0 = matrix_from_quat(poses.body_rotations)
    roots = np.flatnonzero(truth.parent_index < 0)
    p0 = np.asarray(poses.body_positions)[:, roots]
    w = _usable(spoiled, X, poses).astype(float)
    problem = BundleProblem(
        X, w, truth.parent_index, truth.path_matrix,
        truth.marker_body_index, truth.tree_index, _free_offsets(truth),
    )  # fmt: skip
    res = bundle_adjust(BundleState(R0, p0, u0, j0), problem, n_iter=12)
    assert res.rms[0] > 2e-3  # the spoiled offsets do not fit: the test can fail
    assert res.rms[-1] < 1e-4, res.rms
    tr = synth.truth
    idx = [tr.joints.index(truth.joints[k].name) for k in pj if k >= 0]
    child = np.flatnonzero(pj >= 0)
    centres = tr.joint_centres[::8][:, idx]
    before = np.linalg.norm(_joint_world(R0, p0, j0, truth)[:, child] - centres, axis=-1)
    after = np.linalg.norm(
        _joint_world(res.rotations, res.root_positions, res.joint_offsets, truth)[:, child]
        - centres,
        axis=-1,
    )
    assert np.median(before) > 5e-3
    assert np.median(after) < 1e-3, np.round(np.median(after, axis=0) * 1e3, 2)


def _total_sd(cov: np.ndarray, child: np.ndarray) -> np.ndarray:
    """Each joint's total s.d. from a (B, 3, 3) covariance."""
    return np.sqrt(np.trace(cov[child], axis1=1, axis2=2))


def test_joint_covariances_match_the_scatter_of_repeated_fits() -> None:
    """The covariance the fit reports for each joint is the scatter the joint really has:
    the same markers (rigid on the generator's bones) with fresh 2 mm noise, bundle-
    adjusted from the truth six times, scatter each joint's frame-averaged error (in its
    parent's frame) as much as :func:`joint_covariances` predicts, within sampling error.
    A wrong residual variance, a gauge left in or a pose's share of the doubt left out
    would be off by factors (the knees and elbows, hinges here, 7-9 mm along their axes;
    the hips 1.3 mm)."""
    synth = make_case("human", seed=0, duration=8.0, noise=0.0, wobble=0.0, occlusion=0.0)
    truth = synth.truth.to_skeleton()
    X0 = to_skeleton_order(truth, synth.take.markers, synth.take.labels)[::24]
    poses = PoseSolver(truth).solve_take(X0)
    R0 = matrix_from_quat(poses.body_rotations)
    roots = np.flatnonzero(truth.parent_index < 0)
    p0 = np.asarray(poses.body_positions)[:, roots]
    u0, j0 = truth.marker_offsets, _joint_offsets(truth)
    w = _usable(truth, X0, poses).astype(float)
    free = _free_offsets(truth)
    tree_args = (truth.parent_index, truth.path_matrix, truth.marker_body_index, truth.tree_index)
    par = truth.parent_index
    Rp0 = np.where((par < 0)[None, :, None, None], 0.0, R0[:, np.maximum(par, 0)])
    J0 = _joint_world(R0, p0, j0, truth)
    rng = np.random.default_rng(0)
    errs, covs = [], []
    for _ in range(6):  # repeated fits: the test's samples
        X = X0 + rng.normal(scale=0.002, size=X0.shape)
        problem = BundleProblem(X, w, *tree_args, free)
        res = bundle_adjust(BundleState(R0, p0, u0, j0), problem, n_iter=4)
        J = _joint_world(res.rotations, res.root_positions, res.joint_offsets, truth)
        errs.append(np.einsum("tcia,tci->tca", Rp0, J - J0).mean(axis=0))
        covs.append(joint_covariances(res.state, problem))
    child = par >= 0
    e = np.asarray(errs)[:, child]
    empirical = np.sqrt((e**2).sum(axis=2).mean(axis=0))
    predicted = np.sqrt(np.trace(np.mean(covs, axis=0)[child], axis1=1, axis2=2))
    ratio = empirical / predicted
    assert predicted.max() > 3 * predicted.min()  # hinges and balls differ: it can fail
    assert 0.8 < np.median(ratio) < 1.25, np.round(ratio, 2)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), np.round(ratio, 2)
    # the fit reuses the last iteration's normal equations: nearly the same figures (the
    # hinges' slide, which the last step still moves, differs most: 8 % in s.d.)
    lin = res.linearised
    assert lin is not None
    reused = joint_covariances(lin.state, problem, lin.normal)
    sd = np.sqrt(np.trace(reused[child], axis1=1, axis2=2))
    assert np.all(np.abs(sd / _total_sd(covs[-1], child) - 1.0) < 0.1)
