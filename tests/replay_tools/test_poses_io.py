"""Poses files (.npz, .csv) and the ``bonestream solve`` command end to end."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from replay_tools.errors import ReaderError
from replay_tools.poses_io import load_poses, save_poses
from replay_tools.synth import make_case
from service.cli import main
from solver.axes import convert_positions
from solver.ik import PoseSolver
from solver.pose import FLAG_NAMES
from tests.solver.ik_fixtures import drop_random, human_skeleton, make_take


@pytest.fixture(scope="module")
def poses():
    skel = human_skeleton()
    x, _ = make_take(skel, T=30, seed=1)
    x = drop_random(x, 0.2)
    x[:2] = np.nan  # not solved yet: NaN outputs
    return PoseSolver(skel).solve_take(x, rate=120.0)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    synth = make_case("human", seed=2, duration=1.5)
    c3d = d / "take.c3d"
    synth.save(c3d)
    skel = synth.truth.to_skeleton("truth-human")
    skel.save(d / "skeleton.json")
    return d, synth, skel


def test_npz_round_trip(poses, tmp_path):
    p = save_poses(tmp_path / "p.npz", poses, info={"source": "unit test"})
    back = load_poses(p)
    for k in ("body_positions", "body_rotations", "local_rotations", "joint_positions", "err"):
        np.testing.assert_array_equal(getattr(back, k), getattr(poses, k))
    for k in ("flags", "rejected", "frame", "time", "n_used", "iterations"):
        np.testing.assert_array_equal(getattr(back, k), getattr(poses, k))
    assert back.body_names == poses.body_names and back.joint_names == poses.joint_names
    assert back.info["source"] == "unit test"
    with np.load(p, allow_pickle=False) as z:  # readable without bonestream
        assert str(z["quaternion_order"]) == "xyzw"
        assert dict(zip(z["flag_names"], z["flag_bits"], strict=True)) == FLAG_NAMES
        assert z["body_rotations"].shape == (30, 18, 4)


def test_csv_columns_and_missing_cells(poses, tmp_path):
    p = save_poses(tmp_path / "p.csv", poses)
    with open(p, newline="") as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    B, J = len(poses.body_names), len(poses.joint_names)
    assert len(head) == 2 + 13 * B + 3 * J
    assert head[:4] == ["frame", "time", "pelvis.x", "pelvis.y"]
    assert len(rows) == 31 and all(len(r) == len(head) for r in rows)
    first = rows[1]
    assert first[head.index("pelvis.x")] == ""  # NaN written as an empty cell
    last = rows[-1]
    j0 = poses.joint_names[0]
    assert float(last[head.index(f"{j0}.z")]) == pytest.approx(poses.joint_positions[-1, 0, 2])
    assert float(last[head.index("pelvis.qw")]) == pytest.approx(poses.body_rotations[-1, 0, 3])


def test_bad_files(tmp_path):
    with pytest.raises(ReaderError):
        load_poses(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ReaderError, match="not a bonestream poses"):
        load_poses(tmp_path / "other.npz")


def test_solve_command_writes_npz(recording, tmp_path, capsys):
    d, synth, skel = recording
    out = tmp_path / "poses.npz"
    rc = main(
        ["solve", str(d / "take.c3d"), "--skeleton", str(d / "skeleton.json"), "--out", str(out)]
    )
    assert rc == 0
    cap = capsys.readouterr()
    assert "frames solved" in cap.out and "%" in cap.err  # summary, progress bar
    with np.load(out, allow_pickle=False) as z:
        want = "body_names joint_names frame time body_positions body_rotations"
        want += " local_rotations joint_positions err flags"
        for k in want.split():
            assert k in z
        T = synth.take.n_frames
        assert z["joint_positions"].shape == (T, len(skel.joints), 3)
        ji = [synth.truth.joints.index(j) for j in z["joint_names"]]
        je = np.linalg.norm(z["joint_positions"] - synth.truth.joint_centres[:, ji], axis=-1)
        assert np.nanmedian(je) < 3e-3
        np.testing.assert_allclose(z["time"], synth.take.times)
        info = json.loads(str(z["info"]))
        assert info["skeleton_id"] == "truth-human"


def test_solve_command_axes_and_csv(recording, tmp_path):
    d, _, _ = recording
    a, b = tmp_path / "native.npz", tmp_path / "unreal.csv"
    args = [str(d / "take.c3d"), "--skeleton", str(d / "skeleton.json")]
    assert main(["solve", *args, "--out", str(a)]) == 0
    assert main(["solve", *args, "--out", str(b), "--axes", "unreal"]) == 0
    native = load_poses(a)
    with open(b, newline="") as fh:
        rows = list(csv.reader(fh))
    j0 = native.joint_names[0]
    col = rows[0].index(f"{j0}.y")
    want = convert_positions(native.joint_positions[:, 0], "unreal")[:, 1]
    got = np.array([float(r[col]) for r in rows[1:]])
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_solve_command_errors_are_one_line(recording, tmp_path, capsys):
    d, _, skel = recording
    rec, sk = str(d / "take.c3d"), str(d / "skeleton.json")
    out = str(tmp_path / "p.npz")
    # a skeleton file of another format version, and one hand-edited into nonsense
    doc = skel.to_dict()
    (tmp_path / "v9.json").write_text(json.dumps({**doc, "format_version": 9}))
    doc["joints"][0]["child"] = "nobody"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    (tmp_path / "junk.json").write_text("{not json")
    for bad in ("v9.json", "bad.json", "junk.json"):
        assert main(["solve", rec, "--skeleton", str(tmp_path / bad), "--out", out]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0]
    # a skeleton that belongs to another marker set
    other = human_skeleton()
    other_doc = other.to_dict()
    for b in other_doc["bodies"]:
        b["markers"] = ["X" + m for m in b["markers"]]
    other_doc["markers"] = {"X" + k: v for k, v in other_doc["markers"].items()}
    (tmp_path / "other.json").write_text(json.dumps(other_doc))
    assert main(["solve", rec, "--skeleton", str(tmp_path / "other.json"), "--out", out]) == 1
    assert "wrong skeleton" in capsys.readouterr().err
    assert main(["solve", str(tmp_path / "nothere.c3d"), "--skeleton", sk, "--out", out]) == 1
    assert main(["solve", rec, "--skeleton", sk, "--out", str(tmp_path / "p.txt")]) == 2
