"""C3D files as other labs' software writes them, which ezc3d cannot write and does not
always read: written byte by byte (:mod:`tests.replay_tools.c3d_bytes`), read back and
compared with what was written. Every case here was a defect found by an outside audit
(2026-12-25): a crash of the whole process, markers 1-2 m off without a word, a take cut
to a tenth of its length, empty frames added, or a file refused that others read.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replay_tools.c3d import read_c3d
from replay_tools.synth import make_case
from replay_tools.take import Take
from tests.replay_tools import c3d_bytes


@pytest.fixture(scope="module")
def walk() -> tuple[np.ndarray, list[str]]:
    """2.5 s of a synthetic human, the first 20 markers: (T, 20, 3) metres with gaps."""
    take = make_case("human", seed=0, duration=2.5).take
    return take.markers[:, :20], list(take.labels)[:20]


def _assert_same(take: Take, xyz: np.ndarray, labels: list[str], tol: float) -> None:
    """Every written marker read back where it was written (``tol`` metres), seen exactly
    where it was written seen."""
    assert take.markers.shape[0] == xyz.shape[0], (take.markers.shape, xyz.shape)
    seen = ~np.isnan(xyz).any(axis=2)
    kept = [lab for j, lab in enumerate(labels) if seen[:, j].any()]
    assert list(take.labels) == kept
    for lab in kept:
        j, k = labels.index(lab), take.labels.index(lab)
        got = take.markers[:, k]
        np.testing.assert_array_equal(~np.isnan(got).any(axis=1), seen[:, j], err_msg=lab)
        np.testing.assert_allclose(got[seen[:, j]], xyz[seen[:, j], j], atol=tol, err_msg=lab)


def _analog(n_frames: int, channels: int, per_frame: int) -> dict[str, Any]:
    samples = np.arange(n_frames * per_frame * channels, dtype=float).reshape(-1, channels)
    return dict(n_analog=channels, analog_per_frame=per_frame, analog=samples % 97.0)


# name -> (c3d_bytes.write arguments, tolerance in metres, note expected: ezc3d not used)
READ_HERE: dict[str, tuple[dict[str, Any], float, bool]] = {
    "MIPS (big-endian) floats": (dict(proc=86), 1e-6, True),
    "MIPS integers": (dict(proc=86, integer=True, scale=0.1), 6e-5, True),
    "POINT:FRAMES stored as a float": (dict(point_frames="float"), 1e-6, True),
    "integers without POINT:SCALE (the header's scale)": (
        dict(integer=True, scale=1.0, drop=[("POINT", "SCALE")]),
        6e-4,
        True,
    ),
    "analog samples without ANALOG:USED": ({"drop": [("ANALOG", "USED")]}, 1e-6, True),
    "analog samples without ANALOG:RATE": ({"drop": [("ANALOG", "RATE")]}, 1e-6, True),
    "ANALOG:RATE saying one sample per frame, the header two": (
        dict(analog_rate=120.0),
        1e-6,
        True,
    ),
    "DEC integers with analog samples (ezc3d reads it)": (
        dict(proc=85, integer=True, scale=0.1),
        6e-5,
        False,
    ),
}


@pytest.mark.parametrize("name", sorted(READ_HERE))
def test_files_ezc3d_misreads_or_refuses_are_read_right(
    tmp_path: Path, walk: tuple[np.ndarray, list[str]], name: str
) -> None:
    """ezc3d refuses MIPS files and a float POINT:FRAMES, reads integer data as floats
    without POINT:SCALE, and reads the frames at the wrong stride (markers 1-2 m off, no
    word) when the analog parameters and the header disagree on samples per frame: the
    reader goes by the header's layout and reads the data block itself."""
    xyz, labels = walk
    kw, tol, by_hand = READ_HERE[name]
    if "analog" in name.lower():
        kw = {**_analog(xyz.shape[0], 2, 2), **kw}
    path = tmp_path / "other.c3d"
    c3d_bytes.write(path, xyz * 1000.0, labels, 120.0, **kw)
    take = read_c3d(path)
    _assert_same(take, xyz, labels, tol)
    assert take.rate == pytest.approx(120.0)
    assert any(n.startswith("read without ezc3d") for n in take.notes) == by_hand, take.notes


_READ_IN_A_CHILD = """
import sys
import numpy as np
from replay_tools.c3d import read_c3d
take = read_c3d(sys.argv[1])
np.savez(
    sys.argv[2], markers=take.markers, labels=np.array(take.labels), notes=np.array(take.notes)
)
"""

CRASHED_EZC3D: dict[str, dict[str, Any]] = {
    "no ANALOG:OFFSET": {"drop": [("ANALOG", "OFFSET")]},
    "no ANALOG:SCALE": {"drop": [("ANALOG", "SCALE")]},
    "POINT:RATE with no value": {"empty": [("POINT", "RATE", 4)]},
    "ANALOG:RATE with no value": {"empty": [("ANALOG", "RATE", 4)]},
    "POINT:SCALE with no value": {"empty": [("POINT", "SCALE", 4)]},
    "POINT:FRAMES with no value": {"empty": [("POINT", "FRAMES", 2)]},
}


@pytest.mark.parametrize("name", sorted(CRASHED_EZC3D))
def test_files_that_crashed_ezc3d_are_read_in_a_process_that_survives(
    tmp_path: Path, walk: tuple[np.ndarray, list[str]], name: str
) -> None:
    """ezc3d died of a segmentation fault on these (``bonestream fit`` exited -11 and said
    nothing). Read in a child process, so that a crash fails this test only."""
    xyz, labels = walk
    path = tmp_path / "crash.c3d"
    kw = CRASHED_EZC3D[name]
    if "ANALOG" in name:
        kw = {**_analog(xyz.shape[0], 2, 2), **kw}
    c3d_bytes.write(path, xyz * 1000.0, labels, 120.0, **kw)
    out = tmp_path / "read.npz"
    run = subprocess.run(
        [sys.executable, "-c", _READ_IN_A_CHILD, str(path), str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, (run.returncode, run.stderr[-500:])
    got = np.load(out)
    seen = ~np.isnan(xyz).any(axis=2)
    assert list(got["labels"]) == [lab for j, lab in enumerate(labels) if seen[:, j].any()]
    np.testing.assert_allclose(got["markers"], xyz[:, seen.any(axis=0)], atol=1e-6)
    assert any(str(n).startswith("read without ezc3d") for n in got["notes"])


def _long(xyz: np.ndarray, n_frames: int) -> np.ndarray:
    reps = -(-n_frames // xyz.shape[0])
    return np.concatenate([xyz] * reps)[:n_frames].copy()


@pytest.mark.parametrize("n_frames", [65535, 70001])
def test_the_last_blocks_padding_is_not_read_as_frames(
    tmp_path: Path, walk: tuple[np.ndarray, list[str]], n_frames: int
) -> None:
    """A saturated header (last frame 65535) and Vicon's TRIAL range: ezc3d read the zero
    padding of the last 512-byte block as frames (65536 and 70005 frames, all empty)."""
    xyz, labels = walk
    X = _long(xyz[:, :6], n_frames)
    path = tmp_path / "pad.c3d"
    c3d_bytes.write(
        path, X * 1000.0, labels[:6], 120.0, integer=True, scale=0.1, trial=(1, X.shape[0])
    )
    take = read_c3d(path)
    _assert_same(take, X, labels[:6], 6e-5)


@pytest.mark.parametrize("count", ["long_frames", "trial"])
def test_a_header_wrapped_past_65535_gives_way_to_the_declared_count(
    tmp_path: Path, walk: tuple[np.ndarray, list[str]], count: str
) -> None:
    """The header's last frame and POINT:FRAMES stored modulo 65536 (6465 of 72001), the
    take's length in POINT:LONG_FRAMES or the TRIAL range: 6465 frames had come back, and
    no note."""
    xyz, labels = walk
    T = 72001
    X = _long(xyz[:, :4], T)
    extra: dict[str, Any] = {"long_frames": T} if count == "long_frames" else {"trial": (1, T)}
    path = tmp_path / "wrapped.c3d"
    c3d_bytes.write(
        path,
        X * 1000.0,
        labels[:4],
        120.0,
        header_last=T & 0xFFFF,
        point_frames=("int", T & 0xFFFF),
        **extra,
    )
    take = read_c3d(path)
    _assert_same(take, X, labels[:4], 1e-6)
    assert any(n.startswith(f"frames: {T} frames") for n in take.notes), take.notes


def test_real_empty_frames_at_the_end_are_not_taken_for_padding(
    tmp_path: Path, walk: tuple[np.ndarray, list[str]]
) -> None:
    """No count past the saturated header and gaps stored as (0, 0, 0) with residual 0
    (Qualisys): the last three frames, where nothing was seen, are frames of the take
    (640 bytes each: more than any padding holds), not padding. One was dropped."""
    xyz, labels = walk
    T = 66001
    wide = np.concatenate([xyz, xyz + 0.5], axis=1)  # 40 markers
    X = _long(wide, T)
    X[-3:] = np.nan
    names = labels + [f"{lab}_b" for lab in labels]
    path = tmp_path / "zeros.c3d"
    c3d_bytes.write(path, X * 1000.0, names, 120.0, point_frames=("int", 65535), gap_style="zero")
    take = read_c3d(path)
    assert take.markers.shape[0] == T
    _assert_same(take, X, names, 1e-6)


@pytest.mark.real_data
def test_parameters_decoded_here_equal_ezc3d_on_the_real_files(real_data_dir: Path) -> None:
    """The parameter section decoded without ezc3d (for the files it must not read) gives
    every parameter of the real takes as ezc3d does: text, int16 and float, 2-D arrays
    (EVENT:TIMES, SEG:DATA_LIMITS) in ezc3d's order."""
    import ezc3d

    from replay_tools.c3d_raw import check_header, ezc3d_like

    for path in sorted(real_data_dir.glob("*.c3d")):
        ours = ezc3d_like(check_header(path))
        theirs = ezc3d.c3d(str(path))["parameters"]
        n = 0
        for group, names in ours.items():
            for name, d in names.items():
                b = theirs[group][name]["value"]
                if d["type"] == -1:
                    assert d["value"] == [str(x).strip() for x in b], (path.name, group, name)
                else:
                    np.testing.assert_array_equal(np.ravel(d["value"]), np.ravel(b))
                n += 1
        assert n > 20, (path.name, n)


@pytest.mark.real_data
def test_real_files_read_without_ezc3d_give_the_same_take(
    real_data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The path that reads header, parameters and data block itself, forced on the real
    takes, gives what the ezc3d path gives: markers, labels, extra points, rate, frames."""
    import replay_tools.c3d as c3d_module

    for path in sorted(real_data_dir.glob("*.c3d")):
        with monkeypatch.context() as m:
            m.setattr(c3d_module, "ezc3d_unsafe", lambda header: "is told not to (a test)")
            ours = read_c3d(path)
        theirs = read_c3d(path)
        assert ours.labels == theirs.labels, path.name
        np.testing.assert_array_equal(ours.markers, theirs.markers, err_msg=path.name)
        assert ours.rate == theirs.rate and np.array_equal(ours.frames, theirs.frames)
        assert sorted(ours.extra_points) == sorted(theirs.extra_points)
        for k, v in theirs.extra_points.items():
            np.testing.assert_array_equal(ours.extra_points[k], v, err_msg=k)
        assert ours.notes[0].startswith("read without ezc3d, which is told not to")
        assert ours.notes[1:] == theirs.notes, path.name


def test_rates_no_capture_has_are_not_believed(
    tmp_path: Path, walk: tuple[np.ndarray, list[str]]
) -> None:
    """POINT:RATE 1e9 Hz had been believed (and the fit then called the take too short);
    a NaN one made ezc3d fail with "vector::_M_default_append". The header's own rate is
    used where it is one a capture can have, with a note; else a clear error."""
    from replay_tools.errors import ReaderError

    xyz, labels = walk
    for rate in (1e9, float("nan")):
        path = tmp_path / "rate.c3d"
        c3d_bytes.write(path, xyz * 1000.0, labels, rate, header_rate=120.0)
        take = read_c3d(path)
        assert take.rate == 120.0
        assert any("is not a capture rate; the header's 120 Hz used" in n for n in take.notes)
        _assert_same(take, xyz, labels, 1e-6)
        c3d_bytes.write(path, xyz * 1000.0, labels, rate)
        with pytest.raises(ReaderError, match="no frame rate a capture could have"):
            read_c3d(path)


def test_positions_no_capture_volume_holds_are_not_seen(
    tmp_path: Path, walk: tuple[np.ndarray, list[str]]
) -> None:
    """One marker at 1e30 among good ones had been taken for a unit problem ("declared
    units 'mm' give a marker spread of 1.73e+27 m"), and a take of such markers merged
    into one "duplicate": those samples are not seen, and a note names the marker."""
    xyz, labels = walk
    far = xyz.copy()
    far[:, 4] = 1e27  # metres: 1e30 in the file's mm
    path = tmp_path / "far.c3d"
    c3d_bytes.write(path, far * 1000.0, labels, 120.0)
    take = read_c3d(path)
    assert labels[4] not in take.labels  # never seen once those samples are gone
    keep = [j for j in range(len(labels)) if j != 4]
    _assert_same(take, xyz[:, keep], [labels[j] for j in keep], 1e-6)
    assert any(n.startswith("positions:") and labels[4] in n for n in take.notes), take.notes
