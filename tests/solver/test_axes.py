"""Axis presets: hand-computed numbers for the same motion in every preset."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solver.axes import (
    PRESETS,
    convert_matrices,
    convert_poses,
    convert_positions,
    convert_quaternions,
    get_preset,
)
from solver.errors import BadInputError
from solver.ik import PoseSolver
from tests.solver.ik_fixtures import human_skeleton, make_take

S = math.sqrt(0.5)
# A body turned +90 degrees about native Z (counter-clockwise seen from above: x -> y).
QZ90 = np.array([0.0, 0.0, S, S])


@pytest.mark.parametrize(
    ("preset", "point", "quat"),
    [
        # native: right-handed, Z up, metres
        ("native", (1.0, 2.0, 3.0), (0.0, 0.0, S, S)),
        # yup (x, z, -y): up is Y; the turn about up stays +90 about Y (right-handed)
        ("yup", (1.0, 3.0, -2.0), (0.0, S, 0.0, S)),
        # unity (x, z, y), left-handed: the same turn is -90 about Y (Unity's +90 about Y
        # takes +X to -Z; ours takes +X to +Z = native +Y)
        ("unity", (1.0, 3.0, 2.0), (0.0, -S, 0.0, S)),
        # unreal (x, -y, z) in cm, left-handed: -90 about Z (x -> -y in Unreal)
        ("unreal", (100.0, -200.0, 300.0), (0.0, 0.0, -S, S)),
    ],
)
def test_hand_computed_cases(preset, point, quat):
    np.testing.assert_allclose(convert_positions([1.0, 2.0, 3.0], preset), point, atol=1e-12)
    np.testing.assert_allclose(convert_quaternions(QZ90, preset), quat, atol=1e-12)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_rotations_and_points_stay_consistent(preset):
    """Rotating a point and converting equals converting both and rotating in the preset."""
    ps = get_preset(preset)
    rng = np.random.default_rng(0)
    R = Rotation.random(50, random_state=rng)
    p = rng.normal(size=(50, 3))
    q_conv = convert_quaternions(R.as_quat(), ps)
    # the converted quaternion is a proper rotation in the preset's coordinates ...
    rq = Rotation.from_quat(q_conv).as_matrix()
    np.testing.assert_allclose(rq, convert_matrices(R.as_matrix(), ps), atol=1e-12)
    assert np.allclose(np.linalg.det(rq), 1.0)
    # ... and acts on converted points exactly as R acts on native ones
    lhs = convert_positions(R.apply(p), ps)
    rhs = np.einsum("nij,nj->ni", rq, convert_positions(p, ps)) / 1.0
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    assert ps.right_handed == (preset in ("native", "yup"))


def test_unity_turn_in_unity_terms():
    """In Unity's left-handed frame a positive angle about +Y turns +X towards -Z."""
    q = convert_quaternions(Rotation.from_euler("z", 30, degrees=True).as_quat(), "unity")
    # our +30 deg about up (native x -> y, Unity x -> +z) is -30 deg about Unity's +Y
    np.testing.assert_allclose(q, [0, -math.sin(math.radians(15)), 0, math.cos(math.radians(15))])


def test_convert_poses():
    skel = human_skeleton()
    x, _ = make_take(skel, T=5, seed=0)
    P = PoseSolver(skel).solve_take(x)
    U = convert_poses(P, "unreal")
    assert U.axes == "unreal" and U.units == "cm"
    np.testing.assert_allclose(U.joint_positions[..., 1], -100 * P.joint_positions[..., 1])
    np.testing.assert_allclose(U.err, 100 * P.err)
    np.testing.assert_allclose(U.local_rotations[..., 3], P.local_rotations[..., 3])
    with pytest.raises(BadInputError):
        convert_poses(U, "yup")
    with pytest.raises(BadInputError, match="unknown axis preset"):
        get_preset("zup-left")
