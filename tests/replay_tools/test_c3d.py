"""read_c3d / write_c3d on the real files, on files made to misbehave, and on garbage."""

from __future__ import annotations

import functools
import re
import shutil
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path

import ezc3d
import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from replay_tools.c3d import read_c3d, write_c3d
from replay_tools.errors import ReaderError
from replay_tools.take import Take, load_take
from tests.replay_tools.human_fixtures import human_walk

# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


@functools.cache
def _real(path: str) -> Take:
    """Each real file is read once per session: the tests only look at the result."""
    return read_c3d(path)


def _spread_m(markers: np.ndarray) -> float:
    pts = markers.reshape(-1, 3)
    pts = pts[~np.isnan(pts).any(axis=1)]
    lo, hi = np.percentile(pts, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))


def _raw_c3d(
    path: Path,
    xyz: np.ndarray,
    labels: Sequence[str],
    *,
    units: str = "mm",
    rate: float = 100.0,
    residuals: np.ndarray | None = None,
    params: Mapping[str, list[str]] | None = None,
) -> Path:
    """Write a C3D with ezc3d directly, exactly as given: file units, zeros and all.

    ``xyz`` is (T, N, 3) in file units; ``residuals`` (T, N); ``params`` extra POINT:<name>.
    """
    c = ezc3d.c3d()
    n_frames, n_points = xyz.shape[:2]
    pts = np.ones((4, n_points, n_frames))
    pts[:3] = np.transpose(xyz, (2, 1, 0))
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    for name, value in (params or {}).items():
        c.add_parameter("POINT", name, list(value))
    c["data"]["points"] = pts
    if residuals is not None:
        c["data"]["meta_points"]["residuals"] = residuals.T[None].astype(np.float64)
    c.write(str(path))
    return path


def _walk(n_frames: int, n_markers: int, seed: int = 0, scale: float = 1.0) -> np.ndarray:
    """Human-sized smooth trajectories in metres (times ``scale`` for other units)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0 * np.pi, n_frames)[:, None, None]
    base = rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 1.8], size=(1, n_markers, 3))
    sway = 0.3 * np.sin(t + rng.uniform(0, 6, size=(1, n_markers, 3)))
    return (base + sway) * scale


# --------------------------------------------------------------------------------------------
# The real files (SOURCES.md)
# --------------------------------------------------------------------------------------------

REAL = {
    # file: (markers, frames, rate, first frame)
    "jointloc_fullbody_44Markers_clean_120fps.c3d": (44, 3972, 120.0, 0),
    "jointloc_arm-4-2-3_clean_120fps.c3d": (9, 10608, 120.0, 0),
    "numediart_03_rolling.c3d": (68, 2305, 175.0, 1367),
    "uqam_pig_gait.c3d": (37, 474, 100.0, 260),
    "uqam_pig_static.c3d": (42, 879, 100.0, 190),
}
PIG_MARKERS = (
    "LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAK LSHO LELB LWRA LWRB LFIN RSHO RELB RWRA RWRB "
    "RFIN LASI RASI LPSI RPSI LTHI LKNE LTIB LANK LHEE LTOE RTHI RKNE RTIB RANK RHEE RTOE"
).split()


@pytest.mark.real_data
def test_every_real_file_is_known(real_data_dir: Path) -> None:
    assert sorted(p.name for p in real_data_dir.glob("*.c3d")) == sorted(REAL)


@pytest.mark.real_data
@pytest.mark.parametrize("name", sorted(REAL))
def test_real_file_shape_rate_and_metres(real_data_dir: Path, name: str) -> None:
    n_markers, n_frames, rate, first = REAL[name]
    take = _real(str(real_data_dir / name))
    assert take.markers.shape == (n_frames, n_markers, 3)
    assert take.markers.dtype == np.float64 and take.markers.flags.c_contiguous
    assert len(take.labels) == len(set(take.labels)) == n_markers
    assert take.rate == rate
    assert take.frames.dtype == np.int64 and take.frames[0] == first
    np.testing.assert_array_equal(np.diff(take.frames), 1)
    np.testing.assert_allclose(take.times, (take.frames - first) / rate)
    # Metres, human-sized: a person in a capture volume spans about 0.5-10 m.
    assert 0.5 < _spread_m(take.markers) < 10.0
    assert not (take.markers == 0.0).all(axis=2).any(), "gaps must be NaN, not zeros"
    # Z up: the median marker is above the floor and below head height.
    assert 0.0 < np.nanmedian(take.markers[..., 2]) < 2.0
    assert take.source.endswith(name)


@pytest.mark.real_data
def test_jointloc_fullbody_gaps(real_data_dir: Path) -> None:
    take = _real(str(real_data_dir / "jointloc_fullbody_44Markers_clean_120fps.c3d"))
    assert take.labels[0] == "M000" and take.labels[-1] == "M043"
    missing = np.isnan(take.markers).any(axis=2)
    assert 0 < missing.mean() < 0.001  # 0.01 %
    assert any("residual < 0" in n for n in take.notes)
    assert any("'mm'" in n for n in take.notes)


@pytest.mark.real_data
def test_jointloc_arm_complete(real_data_dir: Path) -> None:
    take = _real(str(real_data_dir / "jointloc_arm-4-2-3_clean_120fps.c3d"))
    assert not np.isnan(take.markers).any()
    assert take.extra_points == {}


@pytest.mark.real_data
def test_numediart_zero_gaps_become_nan(real_data_dir: Path) -> None:
    take = _real(str(real_data_dir / "numediart_03_rolling.c3d"))
    missing = np.isnan(take.markers).any(axis=2)
    assert missing.mean() == pytest.approx(0.2295, abs=0.001)
    assert missing.any(axis=1).all(), "no frame has every marker"
    assert "LR-SK1" in take.labels and "LL_TH1" in take.labels  # the typo stays
    assert any("exact (0,0,0)" in n for n in take.notes)
    assert any("Y_SCREEN" in n and "kept" in n for n in take.notes)
    # Rolling on the floor: near the floor most of the time.
    assert np.nanpercentile(take.markers[..., 2], 50) < 0.5


@pytest.mark.real_data
@pytest.mark.parametrize("name", ["uqam_pig_gait.c3d", "uqam_pig_static.c3d"])
def test_uqam_plug_in_gait(real_data_dir: Path, name: str) -> None:
    take = _real(str(real_data_dir / name))
    labels = set(take.labels)
    assert set(PIG_MARKERS) <= labels
    unlabelled = sorted(labels - set(PIG_MARKERS))
    assert all(re.fullmatch(r"\*1[01][0-9]", s) for s in unlabelled), unlabelled
    for s in unlabelled:  # kept because they are seen at least once
        assert not np.isnan(take.markers[:, take.labels.index(s)]).all()
    assert not any("Angle" in s or "Force" in s or "Moment" in s or "Power" in s for s in labels)
    assert not any(re.fullmatch(r"[LR]?(FE|TI|HU|PEL)[OALP]", s) for s in labels)
    # The 35 PiG markers are complete.
    pig = [take.labels.index(s) for s in PIG_MARKERS]
    assert not np.isnan(take.markers[:, pig]).any()

    extra = take.extra_points
    for s in ("LFEP", "RFEP", "LFEO", "RFEO", "LTIO", "RTIO", "PELO", "HEDO", "LCLO"):
        assert extra[s].shape == (take.n_frames, 3)
        assert extra[s].dtype == np.float64
    assert not any("Angle" in s or "Power" in s for s in extra)
    for side in "LR":
        femur = np.linalg.norm(extra[f"{side}FEP"] - extra[f"{side}FEO"], axis=1)
        assert np.nanmedian(femur) == pytest.approx(0.35, abs=0.03)
        tibia = np.linalg.norm(extra[f"{side}FEO"] - extra[f"{side}TIO"], axis=1)
        assert 0.28 < np.nanmedian(tibia) < 0.42
        # Knee centre lies about half a knee width medial to the knee marker.
        knee = take.markers[:, take.labels.index(f"{side}KNE")]
        assert 0.03 < np.nanmedian(np.linalg.norm(knee - extra[f"{side}FEO"], axis=1)) < 0.08
    # Head above ankles: Z up.
    head = take.markers[:, take.labels.index("LFHD"), 2]
    ankle = take.markers[:, take.labels.index("LANK"), 2]
    assert np.nanmedian(head - ankle) > 1.0
    assert any("excluded 80" in n for n in take.notes)
    assert any("extra_points" in n for n in take.notes)


@pytest.mark.real_data
def test_uqam_gait_drops_the_never_seen_point(real_data_dir: Path) -> None:
    take = _real(str(real_data_dir / "uqam_pig_gait.c3d"))
    assert "*113" in take.labels and "*114" in take.labels
    assert "*115" not in take.labels
    assert any("never seen" in n and "*115" in n for n in take.notes)


@pytest.mark.real_data
def test_load_take_dispatches_c3d(real_data_dir: Path) -> None:
    take = load_take(real_data_dir / "uqam_pig_gait.c3d")
    assert take.n_markers == 37 and take.n_frames == 474


# --------------------------------------------------------------------------------------------
# What real files do, made on purpose
# --------------------------------------------------------------------------------------------


def test_zero_gaps_and_negative_residuals_become_nan(tmp_path: Path) -> None:
    xyz = _walk(30, 3, scale=1000.0)
    xyz[5:8, 0] = 0.0  # Qualisys-style gap
    res = np.zeros((30, 3))
    res[10:12, 1] = -1.0  # C3D-standard gap on valid-looking coordinates
    take = read_c3d(_raw_c3d(tmp_path / "gaps.c3d", xyz, ["A", "B", "C"], residuals=res))
    missing = np.isnan(take.markers).any(axis=2)
    expected = np.zeros((30, 3), dtype=bool)
    expected[5:8, 0] = expected[10:12, 1] = True
    np.testing.assert_array_equal(missing, expected)
    assert np.isnan(take.markers[missing]).all()
    np.testing.assert_allclose(take.markers[~missing], xyz[~missing] / 1000.0, rtol=1e-6)
    assert any("exact (0,0,0)" in n and "residual < 0" in n for n in take.notes)


@pytest.mark.parametrize(("units", "factor"), [("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)])
def test_declared_units(tmp_path: Path, units: str, factor: float) -> None:
    xyz_m = _walk(20, 2)
    take = read_c3d(_raw_c3d(tmp_path / "u.c3d", xyz_m / factor, ["A", "B"], units=units))
    np.testing.assert_allclose(take.markers, xyz_m, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("units", ["", "furlong"])
def test_unknown_units_are_inferred_from_the_spread(tmp_path: Path, units: str) -> None:
    xyz_m = _walk(20, 4)
    take = read_c3d(_raw_c3d(tmp_path / "u.c3d", xyz_m * 1000.0, list("ABCD"), units=units))
    np.testing.assert_allclose(take.markers, xyz_m, rtol=1e-6, atol=1e-7)
    assert any("inferred mm" in n for n in take.notes)


def test_wrong_units_are_overridden(tmp_path: Path) -> None:
    xyz_m = _walk(20, 4)  # millimetres in a file that says metres: a 2 km "person"
    take = read_c3d(_raw_c3d(tmp_path / "u.c3d", xyz_m * 1000.0, list("ABCD"), units="m"))
    np.testing.assert_allclose(take.markers, xyz_m, rtol=1e-6, atol=1e-7)
    assert any("declared units 'm'" in n and "inferred mm" in n for n in take.notes)


def test_absurd_scale_is_refused(tmp_path: Path) -> None:
    path = _raw_c3d(tmp_path / "huge.c3d", _walk(20, 4) * 1e9, list("ABCD"), units="")
    with pytest.raises(ReaderError, match=r"huge\.c3d.*not a plausible capture volume"):
        read_c3d(path)


def test_y_up_file_is_rotated_to_z_up(tmp_path: Path) -> None:
    xyz = np.tile([[[100.0, 1700.0, 300.0]]], (10, 1, 1))  # a head 1.7 m up, Y-up file
    xyz[:, 0] += np.linspace(0, 1000, 10)[:, None]  # some spread so units are plain
    path = _raw_c3d(tmp_path / "yup.c3d", xyz, ["HEAD"], params={"Y_SCREEN": ["+Y"]})
    take = read_c3d(path)
    np.testing.assert_allclose(take.markers[0, 0], [0.1, -0.3, 1.7], atol=1e-6)
    assert any("rotated" in n for n in take.notes)


def test_model_outputs_are_sorted_out(tmp_path: Path) -> None:
    xyz = _walk(25, 7, scale=1000.0)
    xyz[:, 3] = 0.02  # an "angle" stored 1/1000 like Plug-in Gait
    labels = ["LASI", "RFEO", "hip_centre", "LKneeAngles", "MyThing", "CentreOfMass", "RASI"]
    path = _raw_c3d(
        tmp_path / "pig.c3d",
        xyz,
        labels,
        params={"ANGLES": ["LKneeAngles"], "MOMENTS": ["MyThing"], "MODELED": ["hip_centre"]},
    )
    take = read_c3d(path)
    assert take.labels == ("LASI", "RASI")
    assert sorted(take.extra_points) == ["CentreOfMass", "RFEO", "hip_centre"]
    np.testing.assert_allclose(take.extra_points["RFEO"], xyz[:, 1] / 1000.0, rtol=1e-6)
    assert any("excluded 2" in n for n in take.notes)


def test_model_outputs_by_name_past_prefixes_and_case(tmp_path: Path) -> None:
    """With no POINT:ANGLES/MODELED lists (a file re-written by another tool), the name
    rules still find subject-prefixed and upper-case outputs; a lone LTIA stays a marker
    (tibia anterior), while a full set of LTIO/A/L/P is a model segment."""
    labels = [
        "S1:LASI", "S1:RFEO", "S1:LKNEEANGLES", "S1:LHIPMOMENT", "LTIA", "S1:RASI",
        "S2:LTIO", "S2:LTIA", "S2:LTIL", "S2:LTIP",
    ]  # fmt: skip
    xyz = _walk(25, len(labels), scale=1000.0)
    take = read_c3d(_raw_c3d(tmp_path / "p.c3d", xyz, labels))
    assert take.labels == ("S1:LASI", "LTIA", "S1:RASI")
    assert sorted(take.extra_points) == sorted(
        ["S1:RFEO", "S2:LTIO", "S2:LTIA", "S2:LTIL", "S2:LTIP"]
    )


def test_never_seen_points_dropped_but_seen_once_kept(tmp_path: Path) -> None:
    xyz = _walk(20, 4, scale=1000.0)
    xyz[:, 1] = 0.0  # never seen: all zeros
    xyz[:, 2] = np.nan  # never seen: all NaN
    xyz[1:, 3] = 0.0  # seen once
    take = read_c3d(_raw_c3d(tmp_path / "n.c3d", xyz, ["A", "Z", "N", "*113"]))
    assert take.labels == ("A", "*113")
    assert np.isnan(take.markers[1:, 1]).all() and not np.isnan(take.markers[0, 1]).any()
    assert any(n.startswith("never seen: dropped 2 points") and "Z, N" in n for n in take.notes)


def test_duplicated_trajectory_is_merged_into_the_first(tmp_path: Path) -> None:
    xyz = _walk(20, 3, scale=1000.0)
    xyz[:, 2] = xyz[:, 0]  # C duplicates A ...
    xyz[:5, 2] = 0.0  # ... seen on fewer frames
    xyz[15:, 0] = 0.0  # and A has a gap C fills
    take = read_c3d(_raw_c3d(tmp_path / "d.c3d", xyz, ["A", "B", "C"]))
    assert take.labels == ("A", "B")
    assert not np.isnan(take.markers[:, 0]).any()  # gap filled from C
    np.testing.assert_allclose(take.markers[15:, 0], xyz[15:, 2] / 1000.0, rtol=1e-6)
    assert any("'C' is identical to 'A'" in n for n in take.notes)


def test_distinct_trajectories_are_not_duplicates(tmp_path: Path) -> None:
    xyz = _walk(20, 3, scale=1000.0)
    xyz[:10, 1] = xyz[:10, 0]  # equal on half the frames only
    xyz[10:, 2] = 0.0
    xyz[:10, 0] = 0.0  # A and C are never seen together: not evidence of a copy
    take = read_c3d(_raw_c3d(tmp_path / "d.c3d", xyz, ["A", "B", "C"]))
    assert take.labels == ("A", "B", "C")


def test_labels_are_stripped_and_made_unique(tmp_path: Path) -> None:
    xyz = _walk(10, 4, scale=1000.0)
    take = read_c3d(_raw_c3d(tmp_path / "l.c3d", xyz, [" LASI ", "LASI", "RASI", "LASI"]))
    assert take.labels == ("LASI", "LASI#2", "RASI", "LASI#3")
    assert any("unique" in n for n in take.notes)


# --------------------------------------------------------------------------------------------
# write_c3d
# --------------------------------------------------------------------------------------------


def test_write_read_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    markers = _walk(200, 5, seed=3)
    gaps = rng.random((200, 5)) < 0.1
    markers[gaps] = np.nan
    hip = _walk(200, 1, seed=4)[:, 0]
    hip[50:60] = np.nan
    extras = {"LFEP": hip, "knee_centre": _walk(200, 1, seed=5)[:, 0]}
    path = tmp_path / "take.c3d"
    labels = ["LASI", "RASI", "LR-SK1", "*12", "a b"]
    write_c3d(path, markers, labels, 240.0, first_frame=1000, extra_points=extras)
    take = read_c3d(path)
    assert take.labels == tuple(labels)
    assert take.rate == 240.0
    np.testing.assert_array_equal(take.frames, np.arange(1000, 1200))
    np.testing.assert_allclose(take.times, np.arange(200) / 240.0)
    np.testing.assert_array_equal(np.isnan(take.markers), np.isnan(markers))
    np.testing.assert_allclose(take.markers, markers, atol=1e-6, rtol=0)  # float32 mm
    assert sorted(take.extra_points) == sorted(extras)
    for name, xyz in extras.items():
        np.testing.assert_allclose(take.extra_points[name], xyz, atol=1e-6, rtol=0)
    assert [p.name for p in tmp_path.iterdir()] == ["take.c3d"]  # no temporary left behind


def test_a_header_rate_that_disagrees_with_point_rate_is_noted(tmp_path: Path) -> None:
    """A file edited in one place: header 120 Hz, POINT:RATE 100 Hz. ezc3d reports the
    parameter for both, so the take would replay 17 % slow without a word. The parameter
    is used, and the note says both."""
    path = tmp_path / "take.c3d"
    write_c3d(path, _walk(50, 3, seed=1), ["A", "B", "C"], 100.0)
    assert read_c3d(path).rate == 100.0 and not any("rate" in n for n in read_c3d(path).notes)
    raw = bytearray(path.read_bytes())
    raw[20:24] = struct.pack("<f", 120.0)  # header words 11-12 (an Intel file)
    path.write_bytes(bytes(raw))
    take = read_c3d(path)
    assert take.rate == 100.0
    assert any("header says 120 Hz but POINT:RATE 100 Hz" in n for n in take.notes), take.notes


@settings(max_examples=25, deadline=None)
@given(
    data=hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 12), st.integers(1, 5), st.just(3)),
        elements=st.floats(-3.0, 3.0) | st.just(np.nan),
    ),
    first_frame=st.integers(0, 65534),
    rate=st.floats(1.0, 2000.0),
)
def test_write_read_round_trip_property(
    tmp_path_factory: pytest.TempPathFactory, data: np.ndarray, first_frame: int, rate: float
) -> None:
    """Any gaps, any frame numbering: what read_c3d gives back is what was written."""
    data[0] = np.nan_to_num(data[0], nan=0.5)  # every marker seen once: none dropped
    data[:, :, 0] += np.arange(data.shape[1])  # spread the markers: a human-sized volume
    # distinct trajectories: the reader drops a duplicated one by design (tested apart)
    data[0, :, 2] = 0.1 + 0.7 * np.arange(data.shape[1])
    data[np.isnan(data).any(axis=2)] = np.nan
    path = tmp_path_factory.mktemp("rt") / "p.c3d"
    labels = [f"M{i}" for i in range(data.shape[1])]
    write_c3d(path, data, labels, rate, first_frame=first_frame)
    take = read_c3d(path)
    assert take.labels == tuple(labels)
    assert take.rate == pytest.approx(rate, rel=1e-6)
    assert take.frames[0] == first_frame
    expected = data  # seen at the origin stays seen: the writers nudge it off (0,0,0)
    np.testing.assert_array_equal(np.isnan(take.markers), np.isnan(expected))
    np.testing.assert_allclose(take.markers, expected, atol=1e-6, rtol=0)


def test_write_replaces_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "t.c3d"
    write_c3d(path, _walk(10, 2), ["A", "B"], 100.0)
    write_c3d(path, _walk(30, 3), ["A", "B", "C"], 50.0)
    take = read_c3d(path)
    assert take.markers.shape == (30, 3, 3) and take.rate == 50.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"labels": ["A", "A"]}, "repeat"),
        ({"labels": ["A"]}, "2 marker columns but 1 labels"),
        ({"labels": ["A", " "]}, "empty"),
        ({"rate": 0.0}, "rate"),
        ({"first_frame": -1}, "first_frame"),
        ({"first_frame": 2**32}, "first_frame"),
        ({"first_frame": 1.5}, "first_frame"),
        ({"extra_points": {"A": np.zeros((10, 3))}}, "also used by markers"),
        ({"extra_points": {"X": np.zeros((9, 3))}}, r"\(10, 3\)"),
    ],
)
def test_write_refuses_bad_arguments(tmp_path: Path, kwargs: dict, match: str) -> None:
    args = {"markers": _walk(10, 2), "labels": ["A", "B"], "rate": 100.0} | kwargs
    with pytest.raises(ValueError, match=match):
        write_c3d(tmp_path / "bad.c3d", **args)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("first", [65535, 200_000])
def test_a_take_numbered_past_the_header_is_written_with_its_trial_range(
    tmp_path: Path, first: int
) -> None:
    """A live recording numbered on past frame 65534 (9 minutes at 120 Hz) could not be
    converted to C3D: the header's first-frame word is 16 bits and the writer refused
    (an outside audit). It now writes the TRIAL range, and the header from frame 1 so a
    reader without it still reads every frame; ours and ezc3d read the frames back."""
    path = tmp_path / "late.c3d"
    xyz = _walk(40, 3)
    write_c3d(path, xyz, ["A", "B", "C"], 120.0, first_frame=first)
    assert _header_first_frame(path) == 1
    take = read_c3d(path)
    np.testing.assert_array_equal(take.frames, first + np.arange(40))
    np.testing.assert_allclose(take.markers, xyz, atol=1e-6, rtol=0)
    assert any("TRIAL:ACTUAL_START_FIELD" in n for n in take.notes), take.notes
    assert ezc3d.c3d(str(path))["data"]["points"].shape == (4, 3, 40)


def test_write_into_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_c3d(tmp_path / "no" / "t.c3d", _walk(10, 2), ["A", "B"], 100.0)


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def _good_file(tmp_path: Path) -> Path:
    path = tmp_path / "good.c3d"
    write_c3d(path, _walk(300, 6), list("ABCDEF"), 100.0)
    return path


def test_empty_file(tmp_path: Path) -> None:
    (tmp_path / "e.c3d").write_bytes(b"")
    with pytest.raises(ReaderError, match=r"e\.c3d: empty file"):
        read_c3d(tmp_path / "e.c3d")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match="no such file"):
        read_c3d(tmp_path / "absent.c3d")


def test_a_directory_is_named_as_one(tmp_path: Path) -> None:
    """A folder named like a take (an export folder, a mistyped path) is said to be one,
    not "no such file" about something the user can see."""
    (tmp_path / "take.c3d").mkdir()
    (tmp_path / "take.trc").mkdir()
    for reader in (read_c3d, load_take):
        with pytest.raises(ReaderError, match="a directory, not a take"):
            reader(tmp_path / "take.c3d")
    with pytest.raises(ReaderError, match="a directory, not a take"):
        load_take(tmp_path / "take.trc")


def test_text_file_named_c3d(tmp_path: Path) -> None:
    path = tmp_path / "notes.c3d"
    path.write_text("Frame,X,Y,Z\n1,2,3,4\n")
    with pytest.raises(ReaderError, match=r"notes\.c3d: not a C3D file.*looks like text"):
        read_c3d(path)


@pytest.mark.parametrize("seed", range(4))
def test_random_bytes(tmp_path: Path, seed: int) -> None:
    data = bytearray(np.random.default_rng(seed).integers(0, 256, 20_000, dtype=np.uint8))
    data[1] = 0x00 if data[1] == 0x50 else data[1]
    path = tmp_path / "noise.c3d"
    path.write_bytes(bytes(data))
    with pytest.raises(ReaderError, match=r"noise\.c3d: not a C3D"):
        read_c3d(path)


@pytest.mark.parametrize("seed", range(8))
def test_random_bytes_behind_a_plausible_header(tmp_path: Path, seed: int) -> None:
    """Garbage parameters once made ezc3d try to allocate gigabytes; now a clear error."""
    data = bytearray(np.random.default_rng(seed).integers(0, 256, 20_000, dtype=np.uint8))
    data[0:2] = b"\x02\x50"
    data[2:10] = np.array([3, 0, 1, 10], dtype="<u2").tobytes()  # points, analog, frames
    data[16:18] = np.array([10], dtype="<u2").tobytes()  # data start block
    data[512 + 3] = 84  # Intel
    path = tmp_path / "garbage.c3d"
    path.write_bytes(bytes(data))
    with pytest.raises(ReaderError, match=r"garbage\.c3d: (corrupt|ezc3d cannot parse)"):
        read_c3d(path)


def test_truncated_file(tmp_path: Path) -> None:
    good = _good_file(tmp_path)
    data = good.read_bytes()
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ReaderError, match=r"cut\.c3d: truncated C3D: the header declares 300"):
        read_c3d(cut)
    cut.write_bytes(data[:300])
    with pytest.raises(ReaderError, match="truncated C3D"):
        read_c3d(cut)


@pytest.mark.real_data
def test_truncated_real_file(real_data_dir: Path, tmp_path: Path) -> None:
    data = (real_data_dir / "numediart_03_rolling.c3d").read_bytes()
    cut = tmp_path / "numediart_cut.c3d"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(ReaderError, match=r"numediart_cut\.c3d: truncated C3D.*2305 frames"):
        read_c3d(cut)


def test_header_with_no_frames_or_no_points(tmp_path: Path) -> None:
    data = bytearray(_good_file(tmp_path).read_bytes())
    frames = bytearray(data)
    frames[8:10] = frames[6:8]
    frames[6:8] = (int.from_bytes(frames[6:8], "little") + 1).to_bytes(2, "little")
    (tmp_path / "f.c3d").write_bytes(bytes(frames))
    with pytest.raises(ReaderError, match="no frames"):
        read_c3d(tmp_path / "f.c3d")
    points = bytearray(data)
    points[2:4] = b"\x00\x00"
    (tmp_path / "p.c3d").write_bytes(bytes(points))
    with pytest.raises(ReaderError, match="no 3D points"):
        read_c3d(tmp_path / "p.c3d")


def test_parameter_of_the_wrong_kind(tmp_path: Path) -> None:
    """A number stored as text made ezc3d crash (segfault) in fuzzing: refused before."""
    data = bytearray(_good_file(tmp_path).read_bytes())
    at = data.find(b"RATIO")  # ROTATION:RATIO, an int16
    assert at > 0
    data[at + len(b"RATIO") + 2] = 0xFF  # its type byte: -1, text
    (tmp_path / "kind.c3d").write_bytes(bytes(data))
    with pytest.raises(ReaderError, match=r"ROTATION:RATIO should be a number"):
        read_c3d(tmp_path / "kind.c3d")


def test_parameter_with_too_many_dimensions(tmp_path: Path) -> None:
    data = bytearray(_good_file(tmp_path).read_bytes())
    at = data.find(b"GEN_SCALE")
    data[at + len(b"GEN_SCALE") + 3] = 200  # its dimension count
    (tmp_path / "dims.c3d").write_bytes(bytes(data))
    with pytest.raises(ReaderError, match=r"corrupt C3D parameter section.*200 dimensions"):
        read_c3d(tmp_path / "dims.c3d")


def test_good_file_survives_the_checks(tmp_path: Path) -> None:
    good = _good_file(tmp_path)
    copy = tmp_path / "copy.c3d"
    shutil.copyfile(good, copy)
    assert read_c3d(copy).markers.shape == (300, 6, 3)


def test_labels_that_are_not_utf8_are_read_as_windows_1252() -> None:
    """ezc3d hands non-UTF-8 label bytes over as surrogate escapes, which cannot be printed
    or written to a TRC; they are decoded as the Windows code page instead."""
    from replay_tools.c3d import _decoded_label

    raw = "H\u00fcfte".encode("cp1252").decode("utf-8", "surrogateescape")
    assert _decoded_label(raw) == "H\u00fcfte"
    assert _decoded_label("LASI") == "LASI"
    assert _decoded_label("H\u00fcfte") == "H\u00fcfte"  # real UTF-8 labels are untouched


def _ezc3d_long(tmp_path: Path, T: int = 70000) -> tuple[Path, np.ndarray]:
    """A take ezc3d writes whole but reads back only 65535 frames of (16-bit header
    counter, no larger count in the parameters); marker B is flagged invalid in frames
    100-199 (residual -1). Returns the file and its (T, 2, 3) coordinates in mm."""
    import ezc3d

    x = np.ones((4, 2, T))
    x[:3] = np.array([[100.0], [200.0]])[None] + np.arange(T)[None, None] * 0.001
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [200.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("A", "B")
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = x
    residuals = np.zeros((1, 2, T))
    residuals[0, 1, 100:200] = -1.0
    c["data"]["meta_points"]["residuals"] = residuals
    path = tmp_path / "long.c3d"
    c.write(str(path))
    return path, x[:3].transpose(2, 1, 0)


def test_take_longer_than_the_header_frame_counter_is_read_whole(tmp_path: Path) -> None:
    """ezc3d writes 70000 frames but reads back 65535: the rest is read from the data
    block, not lost (before, a clear error refused the take; before that, 4465 frames were
    silently cut). Also when a writer let POINT:FRAMES wrap (70000 - 65536 = 4464), where
    ezc3d reads only 4464 frames."""
    path, mm = _ezc3d_long(tmp_path)
    raw = bytearray(path.read_bytes())
    at = raw.find(b"FRAMES") + len(b"FRAMES") + 4  # past the offset word, type and dims
    assert raw[at - 2] == 2 and raw[at - 1] == 0  # int16 scalar
    raw[at : at + 2] = (70000 - 65536).to_bytes(2, "little")
    wrapped = tmp_path / "wrapped.c3d"
    wrapped.write_bytes(bytes(raw))
    for f in (path, wrapped):
        take = read_c3d(f)
        assert take.markers.shape == (70000, 2, 3)
        seen = ~np.isnan(take.markers).any(axis=2)
        assert not seen[100:200, 1].any() and seen[:100].all() and seen[200:].all()
        np.testing.assert_allclose(take.markers[seen], mm[seen] / 1000.0, rtol=1e-6)
        assert take.markers[-1, 0, 0] == pytest.approx(0.1 + 69.999e-3, rel=1e-6)
        assert np.array_equal(take.frames, np.arange(70000)), take.frames[[0, -1]]
        assert any("70000 frames, more than the 16-bit header counts" in n for n in take.notes)


def test_long_take_written_here_says_its_length_and_reads_back(tmp_path: Path) -> None:
    """write_c3d gives a take past 65535 frames Vicon's TRIAL frame range, which the reader
    trusts over the file's size; a file cut short of that range is called truncated."""
    T = 66000
    x = np.zeros((T, 2, 3))
    x[:, 0, 0] = np.arange(T) * 1e-5
    x[:, 1] = [0.3, 0.2, 1.0]
    x[-3:, 0] = np.nan
    path = tmp_path / "w.c3d"
    write_c3d(path, x, ["A", "B"], 240.0, first_frame=5)
    take = read_c3d(path)
    assert take.markers.shape == (T, 2, 3)
    assert np.array_equal(np.isnan(take.markers), np.isnan(x))
    np.testing.assert_allclose(take.markers, x, atol=1e-7, equal_nan=True)
    assert take.frames[0] == 5 and take.frames[-1] == 5 + T - 1
    assert any("TRIAL:ACTUAL_START_FIELD/ACTUAL_END_FIELD says 66000" in n for n in take.notes)
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(path.read_bytes()[: -200 * 32])  # 200 frames of 2 float points
    with pytest.raises(ReaderError, match=r"truncated C3D: TRIAL.* declares 66000 frames"):
        read_c3d(cut)


@pytest.mark.parametrize("kind", ["float", "integer"])
def test_points_read_from_the_data_block_equal_ezc3d(tmp_path: Path, kind: str) -> None:
    """The long-take path reads the data block itself; where ezc3d reads the frames too it
    must agree with it: on a float file, and on the same take as an integer file
    (coordinates stored as int16 words times POINT:SCALE, the older C3D form)."""
    import ezc3d

    from replay_tools.c3d_raw import check_header, read_point_block

    path, _ = _ezc3d_long(tmp_path, T=3000)
    header = check_header(path)
    if kind == "integer":
        scale = 0.01
        raw = bytearray(path.read_bytes())
        start = (header.data_start_block - 1) * 512
        words = np.frombuffer(bytes(raw[start : start + 3000 * 8 * 4]), dtype="<f4")
        words = words.reshape(3000, 2, 4).astype(np.float64)
        words[..., :3] /= scale
        ints = np.rint(words).astype("<i2").tobytes()
        raw[12:16] = struct.pack("<f", scale)  # positive header scale: integer data
        at = raw.find(b"SCALE", 512, start) + len(b"SCALE") + 2  # past the offset word
        assert raw[at] == 4  # a float parameter
        data_at = at + 2 + raw[at + 1]  # past type, dims count and dims
        raw[data_at : data_at + 4] = struct.pack("<f", scale)
        path = tmp_path / "int.c3d"
        path.write_bytes(bytes(raw[:start]) + ints + bytes(-len(ints) % 512))
        header = check_header(path)
        assert not header.is_float
    c = ezc3d.c3d(str(path))
    ours, res = read_point_block(path, header, 3000)
    theirs = c["data"]["points"]
    assert ours.shape == theirs.shape == (4, 2, 3000)
    np.testing.assert_array_equal(np.isnan(ours[:3]), np.isnan(theirs[:3]))
    np.testing.assert_allclose(ours[:3], theirs[:3], rtol=1e-6, equal_nan=True)
    assert np.isnan(ours[0, 1, 100:200]).all() and not np.isnan(ours[0, 1, 200:]).any()
    assert np.array_equal(res < 0, c["data"]["meta_points"]["residuals"] < 0)
    if kind == "integer":  # within half a count of the 0.01 mm grid of the float take
        np.testing.assert_allclose(ours[0, 0, 200:], 100.0 + np.arange(200, 3000) * 1e-3, atol=6e-3)


# --------------------------------------------------------------------------------------------
# Units guessed from a human-sized subject
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("units", "factor"), [("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)])
@pytest.mark.parametrize("stated", ["", "units"])
def test_units_not_stated_are_inferred_from_the_subject(
    tmp_path: Path, units: str, factor: float, stated: str
) -> None:
    """A person walking 4 m spans 4.6 m: in cm that is 460 units, a plausible 0.46 m volume
    if read as mm. The size of the person (1.7 m, markers 5-25 cm apart) tells them apart."""
    markers, labels = human_walk()
    file_units = np.where(np.isnan(markers), 0.0, markers / factor)  # gaps as (0,0,0)
    take = read_c3d(_raw_c3d(tmp_path / "walk.c3d", file_units, labels, units=stated))
    np.testing.assert_allclose(take.markers, markers, rtol=1e-6, atol=1e-7)
    assert any(f"inferred {units} from the size of the subject" in n for n in take.notes), (
        take.notes
    )


@pytest.mark.parametrize(("stated", "truth", "factor"), [("mm", "cm", 1e-2), ("cm", "mm", 1e-3)])
def test_a_unit_off_by_ten_is_not_believed(
    tmp_path: Path, stated: str, truth: str, factor: float
) -> None:
    """Centimetres under the exporter's default "mm" (Unity, Unreal and Maya count in cm)
    make a person 17 cm tall with markers 9 mm apart; "cm" on millimetres a 17 m person.
    Both volumes are possible, the spacing of markers on a body is not: inferred, noted.
    (A sparse set, markers 15 cm apart, still reads 15 mm apart in the wrong unit: that
    is a hand's spacing, so it is believed.)"""
    from replay_tools.synth import make_case

    take0 = make_case("human", seed=0, duration=2.0).take
    markers, labels = take0.markers, list(take0.labels)
    file_units = np.where(np.isnan(markers), 0.0, markers / factor)
    take = read_c3d(_raw_c3d(tmp_path / "walk.c3d", file_units, labels, units=stated))
    np.testing.assert_allclose(take.markers, markers, rtol=1e-6, atol=1e-7)
    assert any(
        f"declared units '{stated}'" in n and f"inferred {truth}" in n for n in take.notes
    ), take.notes
    if stated == "mm":  # the sparse set: believed, but the small span is pointed out
        walk, walk_labels = human_walk()
        cm = np.where(np.isnan(walk), 0.0, walk / 1e-2)
        sparse = read_c3d(_raw_c3d(tmp_path / "sparse.c3d", cm, walk_labels, units="mm"))
        np.testing.assert_allclose(sparse.markers, walk / 10.0, rtol=1e-6, atol=1e-7)
        assert any("span only" in n and "cm written as mm" in n for n in sparse.notes)


@pytest.mark.real_data
@pytest.mark.parametrize("name", sorted(REAL))
@pytest.mark.parametrize("factor", [1e-3, 1e-2, 1.0])
def test_real_subjects_are_recognised_in_every_unit(
    real_data_dir: Path, name: str, factor: float
) -> None:
    """Each real take, its units forgotten, in mm, cm and m: the subject decides."""
    from replay_tools.c3d import resolve_length_scale

    markers = _real(str(real_data_dir / name)).markers
    found, notes = resolve_length_scale(None, markers / factor, name)
    assert found == factor, notes


def test_a_lone_marker_falls_back_to_the_capture_volume(tmp_path: Path) -> None:
    """One marker has no size: its path through the volume decides, as before."""
    xyz = _walk(50, 1, scale=1000.0)
    take = read_c3d(_raw_c3d(tmp_path / "one.c3d", xyz, ["A"], units=""))
    np.testing.assert_allclose(take.markers, xyz / 1000.0, rtol=1e-6)
    assert any("inferred mm from the marker spread" in n for n in take.notes), take.notes


# --------------------------------------------------------------------------------------------
# Frame numbering: header first frame 0, 1, 261 or past 65535 (TRIAL)
# --------------------------------------------------------------------------------------------


def _numbered_c3d(
    path: Path,
    first_frame: int,
    *,
    zero_based: bool = False,
    trial: tuple[int, int] | None = None,
    n_frames: int = 30,
) -> Path:
    """A C3D whose header first frame is ``first_frame`` + 1 (or as is when ``zero_based``),
    with Vicon's TRIAL:ACTUAL_START/END_FIELD (two int16 words, low first) when given."""
    c = ezc3d.c3d()
    pts = np.ones((4, 3, n_frames))
    pts[:3] = np.transpose(_walk(n_frames, 3, scale=1000.0), (2, 1, 0))
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("A", "B", "C")
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = pts
    names = ("ACTUAL_START_FIELD", "ACTUAL_END_FIELD") if trial else ()
    for name, frame in zip(names, trial or (), strict=True):
        c.add_parameter("TRIAL", name, [0, 0])
        c["parameters"]["TRIAL"][name]["type"] = 2  # int16, as Vicon writes it
        c["parameters"]["TRIAL"][name]["value"] = np.array([frame & 0xFFFF, frame >> 16])
    c["header"]["points"]["first_frame"] = first_frame
    c.write(str(path), first_frame_as_zero=zero_based)
    return path


def _header_first_frame(path: Path) -> int:
    return int.from_bytes(path.read_bytes()[6:8], "little")


@pytest.mark.parametrize(
    ("first_frame", "zero_based", "stored", "expected", "note"),
    [
        (0, False, 1, 0, None),  # C3D counts from 1: the first frame is frame 0 in the take
        (0, True, 0, 0, "header's first frame is 0"),  # a writer counting from 0: not -1
        (260, False, 261, 260, None),  # a take cropped in Nexus to start at frame 261
        (65534, False, 65535, 65534, None),  # the largest the header can hold
    ],
)
def test_frames_and_times_follow_the_header(
    tmp_path: Path,
    first_frame: int,
    zero_based: bool,
    stored: int,
    expected: int,
    note: str | None,
) -> None:
    path = _numbered_c3d(tmp_path / "f.c3d", first_frame, zero_based=zero_based)
    assert _header_first_frame(path) == stored
    take = read_c3d(path)
    np.testing.assert_array_equal(take.frames, expected + np.arange(30))
    np.testing.assert_allclose(take.times, np.arange(30) / 100.0)  # from 0 on the first frame
    frame_notes = [n for n in take.notes if n.startswith("frames:")]
    assert len(frame_notes) == (note is not None), take.notes
    assert note is None or note in frame_notes[0]


def test_take_starting_past_the_16_bit_header_uses_trial(tmp_path: Path) -> None:
    """A take starting at frame 100000 (counted from 1): the header holds only the low word
    (34464) and a saturated last frame, which read as 31072 frames of a truncated file."""
    path = _numbered_c3d(tmp_path / "late.c3d", 99999, trial=(100000, 100029))
    assert _header_first_frame(path) == 100000 & 0xFFFF
    take = read_c3d(path)
    np.testing.assert_array_equal(take.frames, 99999 + np.arange(30))
    np.testing.assert_allclose(take.times, np.arange(30) / 100.0)
    assert any("100000" in n and "TRIAL:ACTUAL_START_FIELD" in n for n in take.notes)


def test_stale_trial_start_is_noted_not_used(tmp_path: Path) -> None:
    """A tool cropped the take and rewrote the header only: the header is the truth."""
    path = _numbered_c3d(tmp_path / "crop.c3d", 5, trial=(1, 100))
    take = read_c3d(path)
    assert take.frames[0] == 5
    assert any("TRIAL:ACTUAL_START_FIELD says" in n and "kept the header" in n for n in take.notes)


def test_joint_centres_by_name_are_model_outputs(tmp_path: Path) -> None:
    """CGM 2.x / Visual3D name their joint centres LHJC, RKJC ...; a file that lost its
    POINT:MODELED list must not have them fitted as markers (they once made the knee a
    point on the shank and a 3 cm clavicle)."""
    xyz = _walk(20, 6, scale=1000.0)
    labels = ["LASI", "RASI", "LHJC", "RKneeJointCentre", "L_AJC", "T10"]
    take = read_c3d(_raw_c3d(tmp_path / "jc.c3d", xyz, labels, units="mm"))
    assert take.labels == ("LASI", "RASI", "T10")
    assert set(take.extra_points) == {"LHJC", "RKneeJointCentre", "L_AJC"}
    np.testing.assert_allclose(take.extra_points["LHJC"], xyz[:, 2] / 1000.0, rtol=1e-6)
