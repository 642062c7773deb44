"""The bundle adjustment (solver.bundle): poses and offsets solved together, checked
against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.bundle import bundle_adjust
from solver.ik import PoseSolver, to_skeleton_order
from solver.refine import _free_offsets, _joint_offsets, _usable, _with_offsets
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
    spoiled = _with_offsets(truth, u0, j0)
    poses = PoseSolver(spoiled).solve_take(X)
    R0 = matrix_from_quat(poses.body_rotations)
    roots = np.flatnonzero(truth.parent_index < 0)
    p0 = np.asarray(poses.body_positions)[:, roots]
    w = _usable(spoiled, X, poses).astype(float)
    res = bundle_adjust(
        R0, p0, u0, j0, X, w, truth.parent_index, truth.path_matrix,
        truth.marker_body_index, truth.tree_index, _free_offsets(truth), n_iter=12,
    )  # fmt: skip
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
