"""Which way is up in takes whose files do not say (replay_tools.up_axis), through the readers.

Motive and OpenSim write TRC files Y up, and a C3D without ``POINT:Y_SCREEN`` says nothing:
kept as stored, the performer lay on their back in the skeleton file, the ``--axes``
presets, VMC and BVH (found by writing files the way other tools do)."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np
import pytest

from replay_tools.c3d import read_c3d, write_c3d
from replay_tools.synth import make_case
from replay_tools.take import load_take
from replay_tools.trc import read_trc, write_trc
from replay_tools.up_axis import infer_up

# world (Z up) -> a file whose +Y is up, as Motive and OpenSim write: (x, y, z) -> (x, z, -y)
Z_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@pytest.fixture(scope="module")
def human():  # type: ignore[no-untyped-def]
    return make_case("human_realskin", seed=1, duration=10).take


def _no_screen_c3d(path: Path, xyz_m: np.ndarray, labels: list[str], rate: float) -> Path:
    """A C3D in mm with no POINT:X_SCREEN / Y_SCREEN, as tools that re-write files leave it."""
    c = ezc3d.c3d()
    pts = np.ones((4, xyz_m.shape[1], xyz_m.shape[0]))
    pts[:3] = np.transpose(np.where(np.isnan(xyz_m), 0.0, xyz_m * 1000.0), (2, 1, 0))
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = pts
    c.write(str(path))
    return path


def test_a_y_up_trc_reads_z_up(tmp_path: Path, human) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "motive.trc"
    write_trc(path, human.markers @ Z_TO_Y_UP.T, human.labels, human.rate)
    take = read_trc(path)
    np.testing.assert_allclose(take.markers, human.markers, atol=1e-6)  # the TRC's 0.001 mm
    assert any("+Y is up by the floor" in n for n in take.notes), take.notes


def test_a_y_up_c3d_without_screen_axes_reads_z_up(tmp_path: Path, human) -> None:  # type: ignore[no-untyped-def]
    path = _no_screen_c3d(tmp_path / "y.c3d", human.markers @ Z_TO_Y_UP.T, list(human.labels), 120)
    take = read_c3d(path)
    np.testing.assert_allclose(take.markers, human.markers, atol=1e-6)
    assert any("+Y is up by the floor" in n for n in take.notes), take.notes


def test_z_up_takes_are_kept_as_stored(tmp_path: Path, human) -> None:  # type: ignore[no-untyped-def]
    """The synthetic subjects, also 2 s of one whose head is steadier than its feet there
    (the sign's two cues disagree: nothing turns), and files this project writes, which say
    Z up (POINT:Y_SCREEN +Z)."""
    for case, seconds in (("human", 2.0), ("human", 30.0), ("sparse", 10.0)):
        assert infer_up(make_case(case, seed=0, duration=seconds).take.markers) == (None, [])
    # two performers side by side spread 3.6 m across the room: no one's height, no turn
    rotation, notes = infer_up(make_case("two_subjects", seed=0, duration=10).take.markers)
    assert rotation is None and "shows none" in notes[0], notes
    path = tmp_path / "ours.c3d"
    write_c3d(path, human.markers, human.labels, human.rate)
    assert not any(n.startswith("axes") for n in read_c3d(path).notes)


def test_what_shows_no_up_axis_is_kept_with_a_note() -> None:
    """A mechanical rod of bodies and a static pose of random markers: no floor, no height."""
    rotation, notes = infer_up(make_case("chain", seed=0, duration=10).take.markers)
    assert rotation is None and "shows none" in notes[0], notes
    cloud = np.broadcast_to(np.random.default_rng(0).uniform(0, 3, (1, 12, 3)), (50, 12, 3))
    assert infer_up(cloud)[0] is None


def test_real_takes_keep_their_axes_and_turned_y_up_come_back(real_data_dir: Path) -> None:
    """The five real takes are Z up and stay so. Turned Y up: the 44-marker range of motion
    and the gait come back by their floor, the static trial (no edge moves) by its height.
    The take rolling on the floor, turned Y up, has its markers crowding to the floor side,
    against what its floor edge says: left as stored, with a note, not turned upside down.
    The single arm shows no up axis either way."""
    for name in sorted(p.name for p in real_data_dir.glob("*.c3d")):
        take = load_take(real_data_dir / name)
        assert not any("rotated" in n for n in take.notes if n.startswith("axes")), (
            name,
            take.notes,
        )
        rotation, notes = infer_up(take.markers @ Z_TO_Y_UP.T)
        if name.startswith("numediart"):
            assert rotation is None and "which way is up" in notes[0], notes
            continue
        if name.startswith("jointloc_arm"):  # nine markers on one arm: no floor, no height
            assert rotation is None and "shows none" in notes[0], notes
            continue
        assert rotation is not None, (name, notes)
        np.testing.assert_allclose(rotation @ Z_TO_Y_UP, np.eye(3), atol=1e-12)
        cue = "height" if "static" in name else "the floor"
        assert f"+Y is up by {cue}" in notes[0], (name, notes)
