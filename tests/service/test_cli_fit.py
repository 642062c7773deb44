"""``bonestream synth`` -> ``bonestream fit`` end to end, through real files."""

from __future__ import annotations

import json
import os
import stat

import pytest

from service.cli import main
from solver.skeleton import Skeleton


@pytest.fixture(scope="module")
def chain_c3d(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "chain.c3d"
    assert main(["synth", "chain", "--out", str(out), "--duration", "20"]) == 0
    return out


def test_fit_writes_skeleton_report_and_summary(chain_c3d, tmp_path, capsys) -> None:
    skel_path = tmp_path / "skeleton.json"
    report_path = tmp_path / "report.json"
    rc = main(["fit", str(chain_c3d), "--out", str(skel_path), "--report", str(report_path)])
    assert rc == 0
    out = capsys.readouterr()
    assert "3 bodies, 2 joints" in out.out
    assert "warning: only" not in out.out  # 20 s of motion
    assert "taller than any person" not in out.out  # 1.2 m of rods
    assert "%" in out.err  # the progress bar went to stderr
    skel = Skeleton.load(skel_path)
    doc = json.loads(skel_path.read_text())
    assert doc["format"] == "bonestream.skeleton" and doc["version"] == 1
    assert len(skel.bodies) == 3 and len(skel.joints) == 2
    rep = json.loads(report_path.read_text())
    assert {"clustering", "topology", "joints", "rigid_skeleton"} <= set(rep["stage_seconds"])
    assert len(rep["joints"]) == 2 and all("identifiable" in j for j in rep["joints"])
    assert rep["humanoid_roles"] == {}  # three rods are not a person
    # the rest frame as the take numbers it (C3D frames from 0: the row itself here)
    assert rep["rest_capture_frame"] == doc["rest_pose"]["frame"]
    # readable as open(path, "w") makes files (mkstemp's 0600 had stayed)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(skel_path.stat().st_mode) == 0o666 & ~umask


def test_a_take_bigger_than_any_person_is_warned_about(tmp_path, capsys) -> None:
    """A take in feet stored as metres passes the input check (it refuses spans of 50
    "metres" and more) and fitted 3.28 times too big without a word: a 1.75 m performer
    became 5.7 m. The summary now says the tree is taller than any person and names the
    unit as the likely cause."""
    from replay_tools.c3d import write_c3d
    from replay_tools.synth import make_case

    take = make_case("human", seed=0, duration=6).take
    feet = tmp_path / "feet_as_metres.c3d"
    write_c3d(feet, take.markers * 3.2808, take.labels, take.rate)
    assert main(["fit", str(feet), "--out", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "taller than any person" in out and "feet stored as metres" in out, out


def test_fit_refuses_an_output_it_cannot_write_before_fitting(chain_c3d, tmp_path, capsys) -> None:
    """``fit`` checked its outputs only after the whole fit, then named its temporary
    file in the error; ``solve`` and ``export-bvh`` checked first. Now all do."""
    cases = [
        (["--out", str(tmp_path / "no" / "s.json")], "does not exist"),
        (["--out", str(tmp_path)], "must end in .json"),
        (["--out", str(tmp_path / "s.yaml")], "must end in .json"),
        (["--out", str(tmp_path / "s.json"), "--report", str(tmp_path / "r.txt")], "--report"),
        (["--out", str(tmp_path / "s.json"), "--solve", str(tmp_path / "p.txt")], "--solve"),
    ]
    for args, words in cases:
        assert main(["fit", str(chain_c3d), *args]) == 2
        err = capsys.readouterr().err
        assert words in err and ".tmp" not in err, err
        # checked before the recording is even read: a missing one is not what it says
        assert main(["fit", str(tmp_path / "missing.c3d"), *args]) == 2
        assert words in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


def test_export_bvh_refuses_poses_of_another_take(chain_c3d, tmp_path, capsys) -> None:
    """The BVH's frame time is the recording's rate: poses solved from another take (a
    100 Hz one exported with this 120 Hz recording) had played 1.2 times too fast with
    no word. A CSV given as --poses is named as such."""
    skel = tmp_path / "s.json"
    assert main(["fit", str(chain_c3d), "--out", str(skel)]) == 0
    other = tmp_path / "other.c3d"
    assert main(["synth", "chain", "--out", str(other), "--duration", "5", "--rate", "100"]) == 0
    poses = tmp_path / "p.npz"
    assert main(["solve", str(other), "--skeleton", str(skel), "--out", str(poses)]) == 0
    capsys.readouterr()
    bvh = tmp_path / "x.bvh"
    args = ["export-bvh", str(chain_c3d), "--skeleton", str(skel), "--out", str(bvh)]
    assert main([*args, "--poses", str(poses)]) == 2
    err = capsys.readouterr().err
    assert "100 Hz against the recording's 120 Hz" in err and "500 frames" in err
    assert not bvh.exists()
    assert main([*args, "--poses", str(tmp_path / "p.csv")]) == 2
    assert "takes the .npz" in capsys.readouterr().err
    assert main(["export-bvh", str(other), "--skeleton", str(skel), "--out", str(bvh),
                 "--poses", str(poses)]) == 0  # fmt: skip
    assert "Frame Time: 0.01000000" in bvh.read_text()


def test_fit_refuses_two_outputs_on_one_file(chain_c3d, tmp_path, capsys) -> None:
    """``--report X --out X`` had written the report over the skeleton, then said
    "skeleton written to X" (an outside audit). Refused before any work, X untouched."""
    same = tmp_path / "same.json"
    same.write_text("{}")
    for flags in (["--report", str(same)], ["--report", str(tmp_path / "." / "same.json")]):
        assert main(["fit", str(chain_c3d), "--out", str(same), *flags]) == 2
        assert "--out and --report are the same file" in capsys.readouterr().err
    assert same.read_text() == "{}"


def test_a_failed_fit_names_its_file_and_what_the_reader_noted(tmp_path, capsys) -> None:
    """The reader's notes (a unit inferred, a rate the header disagrees with) often say
    why a fit fails, and had gone unsaid on failure; the solver's message did not name
    the file."""
    still = tmp_path / "still.c3d"
    assert main(["synth", "still", "--out", str(still), "--duration", "8"]) == 0
    capsys.readouterr()
    assert main(["fit", str(still), "--out", str(tmp_path / "s.json")]) == 1
    err = capsys.readouterr().err
    assert f"read {still}:" in err and "units:" in err, err
    assert f"bonestream fit: error: {still}: " in err


def test_export_bvh_says_a_file_is_no_poses_file_without_numpys_advice(
    chain_c3d, tmp_path, capsys
) -> None:
    """numpy's message for a file that is no .npz says to load it with pickles allowed:
    not advice to pass on."""
    skel = tmp_path / "s.json"
    assert main(["fit", str(chain_c3d), "--out", str(skel)]) == 0
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not an npz at all")
    capsys.readouterr()
    args = ["export-bvh", str(chain_c3d), "--skeleton", str(skel), "--poses", str(junk)]
    assert main([*args, "--out", str(tmp_path / "x.bvh")]) == 1
    err = capsys.readouterr().err
    assert "not a bonestream poses file" in err and "allow_pickle" not in err, err


@pytest.mark.parametrize(
    ("content", "words"),
    [(b"", "empty"), (b"not a c3d file at all" * 10, "")],
)
def test_fit_bad_file_is_a_clear_error(tmp_path, capsys, content, words) -> None:
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(content)
    rc = main(["fit", str(bad), "--out", str(tmp_path / "s.json")])
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("bonestream fit: error:")
    assert "Traceback" not in err
    assert words in err
    assert not (tmp_path / "s.json").exists()


def test_fit_truncated_file_is_a_clear_error(chain_c3d, tmp_path, capsys) -> None:
    data = chain_c3d.read_bytes()
    bad = tmp_path / "cut.c3d"
    bad.write_bytes(data[: len(data) // 3])
    rc = main(["fit", str(bad), "--out", str(tmp_path / "s.json")])
    assert rc == 1
    assert "bonestream fit: error:" in capsys.readouterr().err


def test_fit_still_subject_names_the_problem(tmp_path, capsys) -> None:
    still = tmp_path / "still.c3d"
    assert main(["synth", "still", "--out", str(still), "--duration", "8"]) == 0
    rc = main(["fit", str(still), "--out", str(tmp_path / "s.json")])
    assert rc == 1
    assert "did not move" in capsys.readouterr().err


def test_fit_sets_unlabelled_trajectories_aside_unless_asked(chain_c3d, tmp_path, capsys) -> None:
    """A take with a Vicon ``*N`` fragment (here a ghost that jumps between rods): the
    summary names it as set aside; ``--use-unlabelled`` fits it."""
    import numpy as np

    from replay_tools.take import load_take
    from replay_tools.trc import write_trc

    take = load_take(chain_c3d)
    X = take.markers
    T = X.shape[0]
    ghost = np.where(np.arange(T)[:, None] < T // 2, X[:, 0], X[:, -1])[:, None]
    trc = tmp_path / "with_ghost.trc"
    write_trc(trc, np.concatenate([X, ghost], axis=1), [*take.labels, "*7"], take.rate)
    assert main(["fit", str(trc), "--out", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "*7 (unlabelled trajectory)" in out and "3 bodies" in out
    assert "*7" not in Skeleton.load(tmp_path / "a.json").marker_labels
    assert main(["fit", str(trc), "--out", str(tmp_path / "b.json"), "--use-unlabelled"]) == 0
    assert "*7" in Skeleton.load(tmp_path / "b.json").marker_labels


def test_fit_names_a_marker_on_no_segment(chain_c3d, tmp_path, capsys) -> None:
    """A still reference marker beside the rods (a floor marker): the fit ends, the marker
    is a body of its own, and the summary says it is joined to nothing."""
    import numpy as np

    from replay_tools.take import load_take
    from replay_tools.trc import write_trc

    take = load_take(chain_c3d)
    T = take.markers.shape[0]
    floor = np.array([1.0, 0.5, 0.0]) + np.random.default_rng(0).normal(0, 0.0002, (T, 3))
    trc = tmp_path / "with_floor.trc"
    write_trc(
        trc,
        np.concatenate([take.markers, floor[:, None]], axis=1),
        [*take.labels, "FLOOR"],
        take.rate,
    )
    assert main(["fit", str(trc), "--out", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "4 bodies, 2 joints" in out and "2 tree(s)" in out
    line = next(x for x in out.splitlines() if x.startswith("bodies joined to nothing"))
    assert "(FLOOR)" in line
    assert Skeleton.load(tmp_path / "a.json").marker_map["FLOOR"].body in line


def test_fit_sets_a_noisy_marker_aside_unless_asked(chain_c3d, tmp_path, capsys) -> None:
    """One rod marker with 5 mm of noise (the rest 0.5 mm), written to a real TRC: the
    summary names it as too noisy; ``--keep-noisy`` fits it."""
    import numpy as np

    from replay_tools.take import load_take
    from replay_tools.trc import write_trc

    take = load_take(chain_c3d)
    X = take.markers.copy()
    X[:, 5] += np.random.default_rng(0).normal(scale=0.005, size=X[:, 5].shape)
    trc = tmp_path / "noisy.trc"
    write_trc(trc, X, list(take.labels), take.rate)
    assert main(["fit", str(trc), "--out", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert f"{take.labels[5]} (too noisy" in out and "3 bodies" in out, out
    assert f"read {trc}:" in out and "units:" in out  # the reader's notes are shown too
    assert take.labels[5] not in Skeleton.load(tmp_path / "a.json").marker_labels
    assert main(["fit", str(trc), "--out", str(tmp_path / "b.json"), "--keep-noisy"]) == 0
    assert take.labels[5] in Skeleton.load(tmp_path / "b.json").marker_labels


def test_fit_of_a_short_take_warns(tmp_path, capsys) -> None:
    """Four seconds fit, but bodies and tree from so little motion may be wrong: said."""
    short = tmp_path / "short.c3d"
    assert main(["synth", "chain", "--out", str(short), "--duration", "4"]) == 0
    capsys.readouterr()
    assert main(["fit", str(short), "--out", str(tmp_path / "s.json")]) == 0
    assert "warning: only 4.0 s of motion" in capsys.readouterr().out


def test_fit_says_when_it_low_passed_a_noisy_take(chain_c3d, tmp_path, capsys) -> None:
    """Every rod marker with 2 mm of white noise, through a real TRC: the fit still finds
    the three rods and the summary says the tracks were filtered and for what noise."""
    import numpy as np

    from replay_tools.take import load_take
    from replay_tools.trc import write_trc

    take = load_take(chain_c3d)
    X = take.markers + np.random.default_rng(1).normal(scale=0.002, size=take.markers.shape)
    trc = tmp_path / "noisy.trc"
    write_trc(trc, X, list(take.labels), take.rate)
    rep = tmp_path / "r.json"
    assert main(["fit", str(trc), "--out", str(tmp_path / "a.json"), "--report", str(rep)]) == 0
    out = capsys.readouterr().out
    assert "3 bodies" in out and "low-passed (15 ms Gaussian)" in out, out
    assert "camera noise 2." in out
    assert json.loads(rep.read_text())["smoothed_s"] == pytest.approx(0.015)


def test_fit_summary_names_a_persons_bodies_by_role(tmp_path, capsys) -> None:
    """A person's bodies are listed with their humanoid roles, and report.json maps them."""
    take = tmp_path / "human.c3d"
    assert main(["synth", "human", "--out", str(take), "--duration", "15"]) == 0
    capsys.readouterr()
    rep = tmp_path / "r.json"
    assert main(["fit", str(take), "--out", str(tmp_path / "s.json"), "--report", str(rep)]) == 0
    out = capsys.readouterr().out
    thigh = next(line for line in out.splitlines() if "LTHI1" in line and "markers:" in line)
    assert "LeftUpperLeg" in thigh, out
    roles = json.loads(rep.read_text())["humanoid_roles"]
    assert sorted(roles.values())[:3] == ["Chest", "Head", "Hips"] and len(roles) == 18
