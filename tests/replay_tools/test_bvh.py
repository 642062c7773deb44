"""BVH export, read back with the independent ``bvhio`` reader."""

from __future__ import annotations

import numpy as np
import pytest

bvhio = pytest.importorskip("bvhio")

from replay_tools.bvh import bvh_joint_names, bvh_node_bodies, write_bvh  # noqa: E402
from replay_tools.synth import make_case  # noqa: E402
from service.cli import main  # noqa: E402
from solver.axes import convert_positions  # noqa: E402
from solver.ik import PoseSolver  # noqa: E402
from solver.skeleton import Skeleton  # noqa: E402
from tests.solver.ik_fixtures import (  # noqa: E402
    make_take,
    random_tree_skeleton,
    two_humans_skeleton,
)


def bvh_positions(path, n_frames):
    """World position of every BVH joint per frame, as bvhio computes it: (T, K, 3)."""
    root = bvhio.readAsHierarchy(str(path))
    layout = root.layout()
    out = np.zeros((n_frames, len(layout), 3))
    for f in range(n_frames):
        root.loadPose(f)
        for k, (joint, _, _) in enumerate(layout):
            out[f, k] = tuple(joint.PositionWorld)
    return [j.Name for j, _, _ in layout], out


def expected_positions(skel: Skeleton, poses, forest="virtual_root"):
    """Our joint positions in BVH order: a body's proximal joint, a root's origin."""
    joint_of = {skel.body_index[j.child]: k for k, j in enumerate(skel.joints)}
    cols = []
    for b in bvh_node_bodies(skel, forest):
        if b < 0:
            cols.append(np.zeros((poses.n_frames, 3)))
        elif b in joint_of:
            cols.append(poses.joint_positions[:, joint_of[b]])
        else:
            cols.append(poses.body_positions[:, b])
    return np.stack(cols, axis=1)


def test_forest_round_trip_within_a_millimetre(tmp_path):
    skel = two_humans_skeleton()
    x, _ = make_take(skel, T=24, seed=3, amp=0.9)  # large rotations: Euler order matters
    P = PoseSolver(skel).solve_take(x, rate=120.0)
    path = write_bvh(tmp_path / "two.bvh", skel, P)
    names, got = bvh_positions(path, 24)
    assert names == bvh_joint_names(skel)
    assert names[0] == "world" and "A:pelvis" in names and "B:pelvis" in names
    want = convert_positions(expected_positions(skel, P), "yup") * 100.0  # Y up, cm
    assert np.abs(got - want).max() < 0.1  # 1 mm
    text = path.read_text()
    assert "Frame Time: 0.00833333" in text and "Frames: 24" in text


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX"])
def test_general_rest_frames_orders_and_metres(tmp_path, order):
    rng = np.random.default_rng(5)
    skel = random_tree_skeleton(rng, n_bodies=7, markers=(3, 4), general=True)
    x, _ = make_take(skel, T=15, seed=5, amp=1.0)
    P = PoseSolver(skel).solve_take(x, rate=60.0)
    path = write_bvh(tmp_path / "g.bvh", skel, P, units="m", order=order, forest="first")
    _, got = bvh_positions(path, 15)
    want = convert_positions(expected_positions(skel, P, "first"), "yup")
    assert np.abs(got - want).max() < 1e-3
    assert f"CHANNELS 3 {' '.join(a + 'rotation' for a in order)}" in path.read_text()


def test_first_tree_only_and_unsolved_frames(tmp_path):
    skel = two_humans_skeleton()
    x, _ = make_take(skel, T=10, seed=4)
    x[:3] = np.nan  # nothing seen yet: those frames repeat the first solved one
    P = PoseSolver(skel).solve_take(x, rate=100.0)
    path = write_bvh(tmp_path / "a.bvh", skel, P, forest="first")
    names, got = bvh_positions(path, 10)
    assert names[0] == "A:pelvis" and not any(n.startswith("B:") for n in names)
    np.testing.assert_allclose(got[0], got[3], atol=1e-4)
    assert np.isfinite(got).all()


def test_export_bvh_command(tmp_path, capsys):
    synth = make_case("human", seed=1, duration=1.0)
    synth.save(tmp_path / "take.c3d")
    skel = synth.truth.to_skeleton()
    skel.save(tmp_path / "skel.json")
    out = tmp_path / "take.bvh"
    args = ["export-bvh", str(tmp_path / "take.c3d"), "--skeleton", str(tmp_path / "skel.json")]
    assert main([*args, "--out", str(out)]) == 0
    assert "written to" in capsys.readouterr().out
    T = synth.take.n_frames
    names, got = bvh_positions(out, T)
    assert names[0] == "pelvis" and len(names) == len(skel.bodies)
    # against the true joint centres: Y up, centimetres
    joint_of = {j.child: j.name for j in skel.joints}
    ji = [synth.truth.joints.index(joint_of[n]) for n in names[1:]]
    want = convert_positions(synth.truth.joint_centres[:, ji], "yup") * 100.0
    assert np.median(np.linalg.norm(got[:, 1:] - want, axis=-1)) < 0.3  # 3 mm
    assert main([*args, "--out", str(tmp_path / "x.txt")]) == 2
