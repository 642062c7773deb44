"""read_trc / write_trc: round trips, the variations real writers produce, and bad files."""

from __future__ import annotations

from pathlib import Path

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from replay_tools.errors import ReaderError
from replay_tools.take import load_take
from replay_tools.trc import read_trc, write_trc
from tests.replay_tools.human_fixtures import human_walk

HEADER = (
    "PathFileType\t4\t(X/Y/Z)\tt.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
    "OrigDataStartFrame\tOrigNumFrames\n"
    "{rate}\t{rate}\t{frames}\t2\t{units}\t{rate}\t1\t{frames}\n"
    "Frame#\tTime\tLASI\t\t\tRASI\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
    "\n"
)


def _trc(path: Path, rows: str, *, rate: float = 100, frames: int = 3, units: str = "mm") -> Path:
    path.write_text(HEADER.format(rate=rate, frames=frames, units=units) + rows)
    return path


def _walk(n_frames: int, n_markers: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0 * np.pi, n_frames)[:, None, None]
    base = rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 1.8], size=(1, n_markers, 3))
    return base + 0.3 * np.sin(t + rng.uniform(0, 6, size=(1, n_markers, 3)))


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
def test_write_read_round_trip(tmp_path: Path, units: str) -> None:
    markers = _walk(150, 4)
    gaps = np.random.default_rng(1).random((150, 4)) < 0.15
    markers[gaps] = np.nan
    markers[-5:, 3] = np.nan  # trailing markers missing: rows end in empty cells
    path = tmp_path / "take.trc"
    write_trc(path, markers, ["LASI", "RASI", "LR-SK1", "with space"], 120.0, 11, units)
    take = read_trc(path)
    assert take.labels == ("LASI", "RASI", "LR-SK1", "with space")
    assert take.rate == 120.0
    np.testing.assert_array_equal(take.frames, np.arange(11, 161))
    np.testing.assert_allclose(take.times, np.arange(150) / 120.0, atol=1e-8)
    np.testing.assert_array_equal(np.isnan(take.markers), np.isnan(markers))
    np.testing.assert_allclose(take.markers, markers, atol=1e-7, rtol=0)
    assert take.markers.dtype == np.float64
    assert [p.name for p in tmp_path.iterdir()] == ["take.trc"]


@settings(max_examples=40, deadline=None)
@given(
    data=hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 15), st.integers(1, 6), st.just(3)),
        elements=st.floats(-3.0, 3.0) | st.just(np.nan),
    ),
    units=st.sampled_from(["mm", "cm", "m"]),
    first_frame=st.integers(-5, 10**6),
)
def test_write_read_round_trip_property(
    tmp_path_factory: pytest.TempPathFactory, data: np.ndarray, units: str, first_frame: int
) -> None:
    """Any pattern of empty cells (runs, trailing, whole rows) reads back as written."""
    data[0] = np.nan_to_num(data[0], nan=0.5)  # every marker seen once: none dropped
    data[:, :, 0] += np.arange(data.shape[1])  # spread the markers: a human-sized volume
    data[np.isnan(data).any(axis=2)] = np.nan
    path = tmp_path_factory.mktemp("rt") / "p.trc"
    labels = [f"M{i}" for i in range(data.shape[1])]
    write_trc(path, data, labels, 100.0, first_frame=first_frame, units=units)
    take = read_trc(path)
    expected = data  # seen at the origin stays seen: the writers nudge it off (0,0,0)
    assert take.labels == tuple(labels)
    np.testing.assert_array_equal(take.frames, first_frame + np.arange(len(data)))
    np.testing.assert_array_equal(np.isnan(take.markers), np.isnan(expected))
    np.testing.assert_allclose(take.markers, expected, atol=1e-7, rtol=0)


def test_written_file_is_standard_trc(tmp_path: Path) -> None:
    path = tmp_path / "s.trc"
    write_trc(path, _walk(3, 2), ["A", "B"], 60.0)
    lines = path.read_text().split("\n")
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\ts.trc"
    assert lines[1].split("\t")[:5] == [
        "DataRate",
        "CameraRate",
        "NumFrames",
        "NumMarkers",
        "Units",
    ]
    assert lines[2].split("\t")[:5] == ["60", "60", "3", "2", "mm"]
    assert lines[3] == "Frame#\tTime\tA\t\t\tB\t\t"
    assert lines[4] == "\t\tX1\tY1\tZ1\tX2\tY2\tZ2"
    assert lines[6].split("\t")[:2] == ["1", "0.00000000"]
    assert len(lines[6].split("\t")) == 8


@pytest.mark.parametrize("lead", ["", "\t"])
def test_coordinate_line_without_its_frame_and_time_cells(tmp_path: Path, lead: str) -> None:
    """Line 5 as ``X1<tab>Y1 ...`` or ``<tab>X1 ...``, the Frame# and Time cells (or one of
    them) left out while every other line is standard: its names are counted, not its
    cells from the third on (it was refused: "names 157 coordinates, expected 159")."""
    xyz = _walk(5, 3)
    path = tmp_path / "c.trc"
    write_trc(path, xyz, ["A", "B", "C"], 60.0)
    lines = path.read_text().split("\n")
    assert lines[4].startswith("\t\tX1")
    lines[4] = lead + lines[4].lstrip("\t")
    path.write_text("\n".join(lines))
    np.testing.assert_allclose(read_trc(path).markers, xyz, atol=1e-6)


def test_a_rate_or_unit_no_capture_has_is_named(tmp_path: Path) -> None:
    """DataRate 1e9 had been believed; Units "km" was called "not a length unit"."""
    xyz = _walk(300, 4)
    path = tmp_path / "r.trc"
    write_trc(path, xyz, ["A", "B", "C", "D"], 1e4)
    text = path.read_text().replace("10000\t10000", "1000000000\t1000000000", 1)
    path.write_text(text)
    with pytest.raises(ReaderError, match=r"DataRate 1e\+09 Hz is not a capture rate"):
        read_trc(path)
    write_trc(path, xyz, ["A", "B", "C", "D"], 100.0)
    path.write_text(path.read_text().replace("\tmm\t", "\tkm\t", 1))
    take = read_trc(path)
    assert any("'km' are not a unit this reader knows (cm, ft, in, m, mm)" in n for n in take.notes)


def test_load_take_dispatches_trc(tmp_path: Path) -> None:
    path = tmp_path / "x.trc"
    write_trc(path, _walk(5, 2), ["A", "B"], 50.0)
    assert load_take(path).n_frames == 5


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"labels": ["A", "A"]}, "repeat"),
        ({"labels": ["A", "B\tC"]}, "tabs"),
        ({"units": "in"}, "units"),
        ({"rate": -1.0}, "rate"),
        ({"markers": np.full((4, 2, 3), np.inf)}, "infinit"),
    ],
)
def test_write_refuses_bad_arguments(tmp_path: Path, kwargs: dict, match: str) -> None:
    args = {"markers": _walk(4, 2), "labels": ["A", "B"], "rate": 100.0} | kwargs
    with pytest.raises(ValueError, match=match):
        write_trc(tmp_path / "bad.trc", **args)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# What real writers do
# --------------------------------------------------------------------------------------------


def test_empty_cells_trailing_tabs_short_rows_blank_lines(tmp_path: Path) -> None:
    rows = (
        "1\t0.00\t1\t2\t3\t4\t5\t6\t\t\n"  # trailing tabs
        "2\t0.01\t\t\t\t4\t5\t6\n"  # first marker missing
        "3\t0.02\t7\t8\t9\n"  # stops early: second marker missing
        "\n\n  \n"  # blank lines at the end
    )
    take = read_trc(_trc(tmp_path / "v.trc", rows))
    expected = np.array(
        [[[1, 2, 3], [4, 5, 6]], [[np.nan] * 3, [4, 5, 6]], [[7, 8, 9], [np.nan] * 3]]
    )
    np.testing.assert_allclose(take.markers, expected / 1000.0)
    np.testing.assert_array_equal(take.frames, [1, 2, 3])
    np.testing.assert_allclose(take.times, [0.0, 0.01, 0.02])
    assert take.labels == ("LASI", "RASI")


@pytest.mark.parametrize("end", ["\r\n", "\r\r\n"])
def test_crlf_and_metres(tmp_path: Path, end: str) -> None:
    """CRLF, and CR CR LF: what a script writing "\\r\\n" through a Windows text-mode
    file leaves (it once read as an empty header line)."""
    text = (
        HEADER.format(rate=50, frames=2, units="m")
        + "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.02\t1\t2\t3\t4\t5\t6\n"
    )
    path = tmp_path / "w.trc"
    path.write_bytes(text.replace("\n", end).encode())
    take = read_trc(path)
    np.testing.assert_allclose(take.markers[1], [[1, 2, 3], [4, 5, 6]])
    assert take.rate == 50.0
    assert not any("units" in n for n in take.notes)


def test_zeros_missing_times_and_frame_count(tmp_path: Path) -> None:
    rows = "1\t\t0\t0\t0\t400\t500\t600\n2\t\t100\t200\t300\t400\t500\t600\n"
    take = read_trc(_trc(tmp_path / "z.trc", rows, frames=5))
    assert np.isnan(take.markers[0, 0]).all()
    np.testing.assert_allclose(take.times, [0.0, 0.01])
    notes = " ".join(take.notes)
    assert "(0,0,0)" in notes and "Time" in notes and "NumFrames=5" in notes


def test_never_seen_marker_is_dropped(tmp_path: Path) -> None:
    take = read_trc(_trc(tmp_path / "n.trc", "1\t0\t\t\t\t4\t5\t6\n2\t0.01\n"))
    assert take.labels == ("RASI",)
    assert any("never seen" in n for n in take.notes)


def test_repeated_labels_are_made_unique(tmp_path: Path) -> None:
    path = tmp_path / "r.trc"
    path.write_text(
        HEADER.format(rate=100, frames=1, units="mm").replace("RASI", "LASI")
        + "1\t0\t1\t2\t3\t4\t5\t6\n"
    )
    take = read_trc(path)
    assert take.labels == ("LASI", "LASI#2")
    assert any("unique" in n for n in take.notes)


def test_cm_units(tmp_path: Path) -> None:
    take = read_trc(_trc(tmp_path / "c.trc", "1\t0\t10\t20\t30\t40\t50\t60\n", units="cm"))
    np.testing.assert_allclose(take.markers[0], [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])


def test_inch_units(tmp_path: Path) -> None:
    take = read_trc(_trc(tmp_path / "i.trc", "1\t0\t10\t20\t30\t40\t50\t60\n", units="in"))
    np.testing.assert_allclose(take.markers[0], [[0.254, 0.508, 0.762], [1.016, 1.27, 1.524]])


def test_mm_declared_on_metre_data_is_caught(tmp_path: Path) -> None:
    """A writer that keeps "mm" as a default while writing metres: taken at its word, a
    whole body would fit in 4 mm; the spread decides and the note says so."""
    markers = _walk(40, 5)
    path = tmp_path / "lie.trc"
    write_trc(path, markers, [f"M{i}" for i in range(5)], 100.0, units="m")
    lines = path.read_text().splitlines(keepends=True)
    fields = lines[2].split("\t")
    assert fields[4] == "m"
    fields[4] = "mm"
    lines[2] = "\t".join(fields)
    path.write_text("".join(lines))
    take = read_trc(path)
    np.testing.assert_allclose(take.markers, markers, atol=1e-5)
    assert any("inferred m" in n for n in take.notes), take.notes


# --------------------------------------------------------------------------------------------
# Bad files
# --------------------------------------------------------------------------------------------


def test_non_numeric_cell_names_the_line(tmp_path: Path) -> None:
    rows = "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.01\t1\tabc\t3\t4\t5\t6\n"
    with pytest.raises(ReaderError, match=r"b\.trc: line 8, cell 4 .*'abc' is not a number"):
        read_trc(_trc(tmp_path / "b.trc", rows))


def test_space_separated_rows_are_read(tmp_path: Path) -> None:
    take = read_trc(_trc(tmp_path / "s.trc", "1 0 1 2 3 4 5 6\n2  0.01  7 8 9 10 11 12\n"))
    np.testing.assert_allclose(take.markers[1], [[0.007, 0.008, 0.009], [0.010, 0.011, 0.012]])


def test_space_separated_row_with_a_gap_is_refused_not_shifted(tmp_path: Path) -> None:
    # "2 0.01  4 5 6": the first marker's gap would shift the second marker's values
    with pytest.raises(ReaderError, match=r"line 8: 5 cells separated by spaces, expected 8"):
        read_trc(_trc(tmp_path / "g.trc", "1 0 1 2 3 4 5 6\n2 0.01   4 5 6\n"))


def test_empty_time_cells_follow_the_file_clock(tmp_path: Path) -> None:
    rows = "10\t2.0\t1\t2\t3\t4\t5\t6\n11\t\t1\t2\t3\t4\t5\t6\n12\t2.02\t1\t2\t3\t4\t5\t6\n"
    take = read_trc(_trc(tmp_path / "t.trc", rows))
    np.testing.assert_allclose(take.times, [2.0, 2.01, 2.02])


def test_whitespace_separated_file_msvc_nan_and_windows_labels(tmp_path: Path) -> None:
    """Some tools write the whole file with spaces, print NaN as the Microsoft C runtime
    does, and write labels in the Windows code page."""
    text = (
        "PathFileType 4 (X/Y/Z) t.trc\n"
        "DataRate CameraRate NumFrames NumMarkers Units OrigDataRate OrigDataStartFrame "
        "OrigNumFrames\n"
        "100 100 3 2 mm 100 1 3\n"
        "Frame# Time H\xfcfte_L H\xe4fte_L\n"
        "X1 Y1 Z1 X2 Y2 Z2\n"
        "\n"
        "1 0.00 10 20 30 40 50 60\n"
        "2 0.01 -nan(ind) -nan(ind) -nan(ind) 41 51 61\n"
        "3 0.02 1.#QNAN0 1.#QNAN0 1.#QNAN0 42 52 62\n"
    )
    path = tmp_path / "w.trc"
    path.write_bytes(text.encode("cp1252"))
    take = read_trc(path)
    assert take.labels == ("H\u00fcfte_L", "H\u00e4fte_L")
    assert np.isnan(take.markers[1:, 0]).all()
    np.testing.assert_allclose(take.markers[:, 1, 2], [0.060, 0.061, 0.062])
    assert any("Windows-1252" in n for n in take.notes), take.notes


def test_too_many_cells_names_the_line(tmp_path: Path) -> None:
    rows = "1\t0\t1\t2\t3\t4\t5\t6\n\n2\t0.01\t1\t2\t3\t4\t5\t6\t7\n"
    with pytest.raises(ReaderError, match=r"line 9: 9 cells, expected at most 8"):
        read_trc(_trc(tmp_path / "b.trc", rows))


def test_non_integer_frame(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match=r"line 7: the Frame# cell"):
        read_trc(_trc(tmp_path / "b.trc", "1.5\t0\t1\t2\t3\t4\t5\t6\n"))


def test_missing_header_lines(tmp_path: Path) -> None:
    path = tmp_path / "h.trc"
    path.write_text("".join(HEADER.format(rate=1, frames=1, units="mm").splitlines(True)[:3]))
    with pytest.raises(ReaderError, match=r"h\.trc: truncated TRC header: 3 of 5.*line 4"):
        read_trc(path)


def test_no_data_rows(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match="no data rows"):
        read_trc(_trc(tmp_path / "e.trc", "\n\n"))


def test_label_count_disagrees_with_num_markers(tmp_path: Path) -> None:
    path = tmp_path / "m.trc"
    # the label line stops after the first marker's columns (an empty second label, whose
    # cell is there, names that marker *1: test_an_empty_label_names_its_marker_as_unlabelled)
    path.write_text(HEADER.format(rate=1, frames=1, units="mm").replace("\tRASI\t\t\n", "\n"))
    with pytest.raises(ReaderError, match=r"line 4 names 1 markers but line 3 says NumMarkers=2"):
        read_trc(path)


def test_bad_rate(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match=r"line 3: DataRate should be a number"):
        read_trc(_trc(tmp_path / "r.trc", "1\t0\t1\t2\t3\t4\t5\t6\n", rate="fast"))


def test_not_a_trc(tmp_path: Path) -> None:
    path = tmp_path / "x.trc"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    with pytest.raises(ReaderError, match="not a TRC file"):
        read_trc(path)


def test_empty_file(tmp_path: Path) -> None:
    (tmp_path / "e.trc").write_text("")
    with pytest.raises(ReaderError, match="empty file"):
        read_trc(tmp_path / "e.trc")


# --------------------------------------------------------------------------------------------
# Truncated files (a writer killed mid-file)
# --------------------------------------------------------------------------------------------


def _complete_trc(path: Path, n_frames: int = 6) -> tuple[bytes, np.ndarray]:
    """A small TRC without gaps (so every row has all its cells) and the metres written."""
    markers = _walk(n_frames, 3, seed=2)
    write_trc(path, markers, ["A", "B", "C"], 100.0, units="mm")
    return path.read_bytes(), markers


def test_row_cut_anywhere_is_dropped_with_a_note(tmp_path: Path) -> None:
    """Every cut inside the last row (mid-number, mid-row, after a tab, inside Frame#) loses
    that row, with a note, and never reads as a wrong coordinate or a gap."""
    data, markers = _complete_trc(tmp_path / "full.trc")
    start = data.rstrip(b"\n").rfind(b"\n") + 1
    path = tmp_path / "cut.trc"
    for cut in range(start + 1, len(data) - 1):
        path.write_bytes(data[:cut])
        take = read_trc(path)
        assert take.n_frames == 5, (cut, data[start:cut])
        np.testing.assert_allclose(take.markers, markers[:5], atol=1e-7, rtol=0)
        assert any(n.startswith("truncated: dropped line 12") for n in take.notes), take.notes


def test_whole_last_row_without_line_break_is_kept(tmp_path: Path) -> None:
    data, markers = _complete_trc(tmp_path / "full.trc")
    path = tmp_path / "no_eol.trc"
    path.write_bytes(data.rstrip(b"\n"))
    take = read_trc(path)
    np.testing.assert_allclose(take.markers, markers, atol=1e-7, rtol=0)
    assert not any("truncated" in n for n in take.notes), take.notes


def test_cut_row_of_a_space_separated_file_is_dropped(tmp_path: Path) -> None:
    rows = "1 0.00 10.500 20.500 30.500 40.500 50.500 60.500\n2 0.01 11.500 21.500 31.5"
    take = read_trc(_trc(tmp_path / "s.trc", rows))
    assert take.n_frames == 1
    assert any("truncated" in n and "line 8" in n for n in take.notes), take.notes


def test_only_row_cut_mid_number_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match=r"no data rows after the header.*cut short"):
        read_trc(_trc(tmp_path / "one.trc", "1\t0.00\t1.5\t2.5\t3.5\t4.5\t5.5\t6."))


def test_file_cut_inside_the_header_is_a_clear_error(tmp_path: Path) -> None:
    data, _ = _complete_trc(tmp_path / "full.trc")
    end_of_header = [i for i, b in enumerate(data) if b == 0x0A][4]  # the 5th line break
    path = tmp_path / "cut.trc"
    for cut in range(1, end_of_header + 1):
        path.write_bytes(data[:cut])
        with pytest.raises(ReaderError, match=r"cut\.trc: truncated TRC header: \d of 5.*again"):
            read_trc(path)
    path.write_bytes(data[: end_of_header + 1])  # the header, then nothing
    with pytest.raises(ReaderError, match=r"no data rows after the header.*cut short"):
        read_trc(path)


# --------------------------------------------------------------------------------------------
# Text encodings
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("codec", "bom", "note"),
    [
        ("utf-16-le", b"\xff\xfe", "UTF-16 LE"),
        ("utf-16-be", b"\xfe\xff", "UTF-16 BE"),
        ("utf-16-le", b"", "UTF-16 LE"),
        ("utf-32-le", b"\xff\xfe\x00\x00", "UTF-32 LE"),
        ("utf-8", b"\xef\xbb\xbf", None),
    ],
)
def test_unicode_files_with_and_without_byte_order_mark(
    tmp_path: Path, codec: str, bom: bytes, note: str | None
) -> None:
    """Windows tools write UTF-16 with a byte-order mark (and CRLF line ends)."""
    markers = _walk(20, 3, seed=4)
    markers[3:6, 1] = np.nan
    labels = ["H\u00fcfte_L", "LASI", "Knie \u2116"]
    plain = tmp_path / "plain.trc"
    write_trc(plain, markers, labels, 120.0, units="mm")
    text = plain.read_text(encoding="utf-8").replace("\n", "\r\n")
    path = tmp_path / "wide.trc"
    path.write_bytes(bom + text.encode(codec))
    take = read_trc(path)
    expected = read_trc(plain)
    assert take.labels == tuple(labels)
    np.testing.assert_array_equal(take.markers, expected.markers)
    np.testing.assert_array_equal(take.frames, expected.frames)
    np.testing.assert_array_equal(take.times, expected.times)
    if note is None:
        assert take.notes == expected.notes
    else:
        assert any(note in n for n in take.notes), take.notes


def test_utf16_file_cut_mid_character_drops_the_cut_row(tmp_path: Path) -> None:
    data, markers = _complete_trc(tmp_path / "full.trc")
    path = tmp_path / "wide.trc"
    wide = b"\xff\xfe" + data.decode().encode("utf-16-le")
    path.write_bytes(wide[:-7])  # an odd byte count: half a character at the end
    take = read_trc(path)
    np.testing.assert_allclose(take.markers, markers[:5], atol=1e-7, rtol=0)
    assert any("truncated" in n for n in take.notes) and any("UTF-16" in n for n in take.notes)


# --------------------------------------------------------------------------------------------
# Units guessed from a human-sized subject
# --------------------------------------------------------------------------------------------


def _set_units(path: Path, units: str | None) -> None:
    """Rewrite the Units cell of line 3 (None: drop the field from lines 2 and 3)."""
    lines = path.read_text().split("\n")
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    at = keys.index("Units")
    if units is None:
        del keys[at], values[at]
    else:
        values[at] = units
    lines[1], lines[2] = "\t".join(keys), "\t".join(values)
    path.write_text("\n".join(lines))


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
@pytest.mark.parametrize("stated", ["", None, "units"])
def test_units_not_stated_are_inferred_from_the_subject(
    tmp_path: Path, units: str, stated: str | None
) -> None:
    """A person walking 4 m spans 4.6 m: in cm, 460 units, which as mm would be a plausible
    0.46 m capture volume. The size of the person (1.7 m tall, markers 5-25 cm apart)
    tells the units apart."""
    markers, labels = human_walk()
    path = tmp_path / "walk.trc"
    write_trc(path, markers, labels, 120.0, units=units)
    _set_units(path, stated)
    take = read_trc(path)
    np.testing.assert_allclose(take.markers, markers, atol=1e-7, rtol=0)
    assert any(f"inferred {units} from the size of the subject" in n for n in take.notes), (
        take.notes
    )


def test_centimetres_under_a_mm_header_are_not_believed(tmp_path: Path) -> None:
    """A TRC in cm that says "mm": a person 17 cm tall, markers 9 mm apart. Inferred, noted."""
    from replay_tools.synth import make_case

    take0 = make_case("human", seed=0, duration=2.0).take
    path = tmp_path / "cm.trc"
    write_trc(path, take0.markers * 0.1, list(take0.labels), take0.rate, units="mm")
    take = read_trc(path)
    np.testing.assert_allclose(take.markers, take0.markers, rtol=1e-5, atol=1e-6)
    assert any("declared units 'mm'" in n and "inferred cm" in n for n in take.notes), take.notes


def test_joint_centres_by_name_go_to_extra_points(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (30, 5, 3)) + np.array([0.0, 0.0, 1.0])
    labels = ["LASI", "RHJC", "C7", "LKJC", "RASI"]
    path = tmp_path / "jc.trc"
    write_trc(path, X, labels, 100.0)
    take = read_trc(path)
    assert take.labels == ("LASI", "C7", "RASI")
    assert set(take.extra_points) == {"RHJC", "LKJC"}
    np.testing.assert_allclose(take.extra_points["LKJC"], X[:, 3], atol=1e-6)
    assert any("joint centres moved to extra_points" in n for n in take.notes)


@pytest.mark.parametrize("stated", [12, 1200])
def test_a_stale_header_rate_gives_way_to_the_time_column(tmp_path: Path, stated: int) -> None:
    """Rows 1/120 s apart under a DataRate of 12 (or 1200): the rows are the data."""
    rows = "".join(f"{k + 1}\t{k / 120:.6f}\t1\t2\t{3 + k}\t4\t5\t6\n" for k in range(10))
    path = tmp_path / "r.trc"
    path.write_text(HEADER.format(rate=stated, frames=10, units="m") + rows)
    take = read_trc(path)
    assert take.rate == 120.0
    assert any(f"DataRate is {stated} Hz" in n and "120 Hz used" in n for n in take.notes)


@pytest.mark.parametrize("per_second", [1000, 100, 120], ids=["ms", "cs", "frame numbers"])
def test_a_time_column_not_in_seconds_does_not_set_the_rate(
    tmp_path: Path, per_second: int
) -> None:
    """A Time column in milliseconds, centiseconds or holding the frame index (0, 1, 2 ...)
    under a correct DataRate: the header's 120 Hz, not 0.12, 1.2 or 1 Hz (a 20 s take
    replayed as 40 minutes). Found with files written the way other tools do."""
    rows = "".join(
        f"{k + 1}\t{k * per_second / 120:.4f}\t1\t2\t{3 + k}\t4\t5\t6\n" for k in range(10)
    )
    path = tmp_path / "ms.trc"
    path.write_text(HEADER.format(rate=120, frames=10, units="m") + rows)
    take = read_trc(path)
    assert take.rate == 120.0
    assert any("no capture rate in seconds" in n for n in take.notes)
    np.testing.assert_allclose(take.times, np.arange(10) / 120.0, atol=1e-9)  # seconds


def test_rows_missing_from_the_file_come_back_as_frames_not_seen(tmp_path: Path) -> None:
    """Frame# 1 2 3 6 7: frames 4 and 5 have no row. They are frames with nothing seen,
    so the take keeps one frame per 1/rate (its motion is not sped up)."""
    frames = [1, 2, 3, 6, 7]
    rows = "".join(f"{f}\t{(f - 1) / 50:.4f}\t{f}\t2\t3\t4\t5\t6\n" for f in frames)
    path = tmp_path / "g.trc"
    path.write_text(HEADER.format(rate=50, frames=5, units="m") + rows)
    take = read_trc(path)
    np.testing.assert_array_equal(take.frames, np.arange(1, 8))
    assert np.isnan(take.markers[3:5]).all() and not np.isnan(take.markers[[0, 1, 2, 5, 6]]).any()
    np.testing.assert_allclose(take.markers[5, 0], [6, 2, 3])
    np.testing.assert_allclose(take.times, np.arange(7) / 50.0, atol=1e-9)
    assert any("2 frame numbers have no row" in n for n in take.notes)


def test_a_frame_number_jump_too_long_to_fill_is_noted(tmp_path: Path) -> None:
    """Frame# 1-5 then 100001-100005 (two takes joined, a counter reset): far more numbers
    than rows, so not filled with 100,000 empty frames, but said, not passed over."""
    frames = [1, 2, 3, 4, 5, 100_001, 100_002, 100_003, 100_004, 100_005]
    rows = "".join(f"{f}\t{k / 50:.4f}\t{k}\t2\t3\t4\t5\t6\n" for k, f in enumerate(frames))
    path = tmp_path / "j.trc"
    path.write_text(HEADER.format(rate=50, frames=10, units="m") + rows)
    take = read_trc(path)
    assert take.n_frames == 10
    assert any("Frame# jumps by 99996 after row 5" in n for n in take.notes), take.notes


def test_an_empty_label_names_its_marker_as_unlabelled(tmp_path: Path) -> None:
    """A label cell left empty (a hand-edited or partly labelled export): the marker is
    ``*1`` as in a C3D with an empty label, not a refusal of the whole file; a label that
    heads no marker's columns is still refused."""
    head = HEADER.format(rate=100, frames=3, units="m")
    rows = "".join(f"{k + 1}\t{k / 100:.4f}\t1\t2\t3\t4\t5\t6\n" for k in range(3))
    path = tmp_path / "e.trc"
    path.write_text(head.replace("RASI", "") + rows)
    take = read_trc(path)
    assert take.labels == ("LASI", "*1")
    np.testing.assert_allclose(take.markers[:, 1], [[4, 5, 6]] * 3)
    assert any("1 markers have no label (marker 2)" in n for n in take.notes), take.notes
    # one label for two markers, not heading the second's columns: still refused
    path.write_text(head.replace("RASI", "").replace("LASI\t", "\tLASI") + rows)
    with pytest.raises(ReaderError, match="names 1 markers"):
        read_trc(path)


def test_a_blank_line_in_place_of_the_coordinate_line(tmp_path: Path) -> None:
    """A writer that leaves out the X1 Y1 Z1 line but keeps the blank line after it."""
    rows = "".join(f"{k + 1}\t{k / 100:.4f}\t1\t2\t{3 + k}\t4\t5\t6\n" for k in range(3))
    head = HEADER.format(rate=100, frames=3, units="m").replace("\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n", "")
    path = tmp_path / "b.trc"
    path.write_text(head + rows)
    take = read_trc(path)
    assert take.n_frames == 3
    np.testing.assert_allclose(take.markers[:, 0, 2], [3, 4, 5])
    assert any("line 5 is blank" in n for n in take.notes), take.notes


def test_a_frame_count_printed_as_a_float_is_no_mismatch(tmp_path: Path) -> None:
    """NumFrames written "3.000000" by a tool that prints every number as a float."""
    rows = "".join(f"{k + 1}\t{k / 100:.4f}\t1\t2\t3\t4\t5\t6\n" for k in range(3))
    path = tmp_path / "f.trc"
    path.write_text(HEADER.format(rate=100, frames="3.000000", units="m") + rows)
    take = read_trc(path)
    assert take.n_frames == 3 and not any("NumFrames" in n for n in take.notes), take.notes


# --------------------------------------------------------------------------------------------
# Reader fuzzing: frame rate, last rows, model outputs, header variants, frame numbering
# --------------------------------------------------------------------------------------------


def _rows(frames: np.ndarray, times: list[str]) -> str:
    """Rows of two markers in metres (the first moving along Z) with the given Time cells."""
    return "".join(
        f"{f}\t{t}\t1\t2\t{3 + 0.01 * k:.5f}\t4\t5\t6\n"
        for k, (f, t) in enumerate(zip(frames, times, strict=True))
    )


@pytest.mark.parametrize(
    ("rate", "fmt", "first"),
    [
        (60, "%.6f", 258),  # OpenSim's walk files: (frame - 1) / 60 rounded to 1 ms
        (120, "%.3f", 1),
        (120, "%.2f", 1),
        (150, "%.3f", 1),
        (240, "%.3f", 1),
        (120, "%g", 12001),  # 6 significant digits: 3 decimals past 100 s
    ],
)
def test_a_time_column_printed_with_few_decimals_keeps_the_header_rate(
    tmp_path: Path, rate: int, fmt: str, first: int
) -> None:
    """Rounding to 1 ms makes 1/120 s steps of 0.008 and 0.009 s, whose median is 125 Hz:
    the header's rate stands wherever the column agrees with it to its own precision."""
    frames = first + np.arange(200)
    t = np.round((frames - 1) / rate, 3) if first == 258 else (frames - 1) / rate
    cells = [fmt % x for x in t]
    path = tmp_path / "r.trc"
    path.write_text(HEADER.format(rate=rate, frames=200, units="m") + _rows(frames, cells))
    take = read_trc(path)
    assert take.rate == rate, take.notes
    assert not any(n.startswith("rate") for n in take.notes), take.notes
    np.testing.assert_array_equal(take.times, [float(c) for c in cells])  # the file's clock


def test_a_stale_header_rate_gives_way_to_coarse_times_at_their_rate(tmp_path: Path) -> None:
    """Where the Time column clearly disagrees, its rate is read over the take, not from
    steps between neighbours that rounding skews (0.008 / 0.009 s: 125 Hz)."""
    frames = 1 + np.arange(200)
    path = tmp_path / "r.trc"
    rows = _rows(frames, [f"{(f - 1) / 120:.3f}" for f in frames])
    path.write_text(HEADER.format(rate=12, frames=200, units="m") + rows)
    take = read_trc(path)
    assert take.rate == 120.0
    assert any("DataRate is 12 Hz" in n and "120 Hz used" in n for n in take.notes)


@pytest.mark.parametrize("clock", ["jitter", "float32"])
def test_a_jittered_or_drifting_time_column_keeps_the_header_rate(
    tmp_path: Path, clock: str
) -> None:
    """Times that jitter by 0.5 ms, or drift as a float32 clock rounds each step, still tick
    at the header's rate: neither is a different rate."""
    frames = 1 + np.arange(600)
    if clock == "jitter":
        t = (frames - 1) / 120 + np.random.default_rng(0).normal(0, 0.0005, frames.size)
    else:  # a writer adding float32(1/120) to a float32 clock from 500 s on
        steps = np.r_[np.float32(500), np.full(frames.size - 1, np.float32(1 / 120))]
        t = np.cumsum(steps, dtype=np.float32).astype(np.float64)
    path = tmp_path / "r.trc"
    path.write_text(
        HEADER.format(rate=120, frames=600, units="m") + _rows(frames, [f"{x:.6f}" for x in t])
    )
    take = read_trc(path)
    assert take.rate == 120.0 and not any(n.startswith("rate") for n in take.notes)


def _printed_rows(markers: np.ndarray, number: str, short: bool = False) -> str:
    """Rows of ``markers`` (mm) printed as ``%g`` or shortest repr, NaN as empty cells (and
    cut off after the last marker seen when ``short``), without a line break at the end."""
    rows = []
    for k, frame in enumerate(markers):
        cells = [str(k + 1), repr(k / 100) if number == "repr" else f"{k / 100:g}"]
        for x in frame.ravel() * 1000:
            cells.append("" if np.isnan(x) else repr(float(x)) if number == "repr" else f"{x:g}")
        while short and cells[-1] == "":
            cells.pop()
        rows.append("\t".join(cells))
    return "\n".join(rows)


@pytest.mark.parametrize("number", ["%g", "repr"])
def test_a_complete_last_row_without_line_break_is_kept_in_any_number_format(
    tmp_path: Path, number: str
) -> None:
    """MATLAB's %g and Python's repr print each number with its own digits: a last number
    with fewer decimals than the one before it is not cut for that."""
    markers = _walk(30, 4, seed=3)
    path = tmp_path / "g.trc"
    header = HEADER.replace("\tLASI\t\t\tRASI\t\t", "\tA\t\t\tB\t\t\tC\t\t\tD\t\t")
    header = header.replace("Z2\n", "Z2\tX3\tY3\tZ3\tX4\tY4\tZ4\n")
    path.write_text(
        header.format(rate=100, frames=30, units="mm").replace("\t2\tmm", "\t4\tmm")
        + _printed_rows(markers, number)
    )
    take = read_trc(path)
    assert take.n_frames == 30 and not any("truncated" in n for n in take.notes), take.notes
    np.testing.assert_allclose(take.markers, markers, atol=1e-8, rtol=1e-5)
    text = path.read_bytes()
    start = text.rfind(b"\n") + 1
    for cut in range(start + 1, len(text)):  # every cut is dropped or reads within 1 mm
        path.write_bytes(text[:cut])
        cut_take = read_trc(path)
        if cut_take.n_frames == 30:
            seen = ~np.isnan(cut_take.markers[-1])
            assert seen.all(), text[start:cut]
            np.testing.assert_allclose(cut_take.markers[-1], markers[-1], atol=1e-3, rtol=0)


def test_a_short_last_row_is_kept_where_the_writer_ends_rows_early(tmp_path: Path) -> None:
    """Its last markers missing, the last row ends after the last one seen, as other rows
    of the file do: it is a short row like theirs, not a cut one."""
    markers = _walk(20, 2, seed=5)
    markers[7, 1] = np.nan  # row 7 ends after LASI
    markers[-1, 1] = np.nan  # and so does the last row
    path = tmp_path / "s.trc"
    path.write_text(
        HEADER.format(rate=100, frames=20, units="mm") + _printed_rows(markers, "%g", short=True)
    )
    take = read_trc(path)
    assert take.n_frames == 20 and not any("truncated" in n for n in take.notes), take.notes
    assert np.isnan(take.markers[-1, 1]).all() and not np.isnan(take.markers[-1, 0]).any()


def test_plug_in_gait_outputs_are_left_out_of_the_markers(tmp_path: Path) -> None:
    """A TRC converted from a Plug-in Gait C3D carries its angles, moments, powers, forces
    and segment points as points: told apart by name, by the C3D reader's rule."""
    rng = np.random.default_rng(0)
    labels = ["LASI", "LHipAngles", "LKneeMoment", "LAnklePower", "LGroundReactionForce"]
    labels += ["LFEO", "LFEA", "LFEL", "LFEP", "RASI", "C7"]
    X = rng.uniform(-0.5, 0.5, (30, len(labels), 3)) + np.array([0.0, 0.0, 1.0])
    path = tmp_path / "pig.trc"
    write_trc(path, X, labels, 100.0)
    take = read_trc(path)
    assert take.labels == ("LASI", "RASI", "C7")
    assert set(take.extra_points) == {"LFEO", "LFEA", "LFEL", "LFEP"}
    np.testing.assert_allclose(take.markers[:, 2], X[:, 10], atol=1e-7)
    assert any("excluded 4 non-positional points" in n for n in take.notes), take.notes
    assert any("4 segment points and joint centres moved" in n for n in take.notes)


def test_header_values_separated_by_double_tabs(tmp_path: Path) -> None:
    """MATLAB's writeTRCFile prints '%7.1f\\t\\t%7.1f\\t\\t%7d ...': the empty cells are
    separators, skipped as OpenSim's TRCFileAdapter skips them."""
    values = f"{60:7.1f}\t\t{60:7.1f}\t\t{2:7d}\t\t{2:7d}\t\t mm\t{60:7.1f}\t{1:7d}\t{2:7d}"
    lines = HEADER.format(rate=60, frames=2, units="mm").split("\n")
    lines[2] = values
    path = tmp_path / "matlab.trc"
    path.write_text("\n".join(lines) + "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.01667\t1\t2\t3\t4\t5\t6\n")
    take = read_trc(path)
    assert take.rate == 60.0 and take.labels == ("LASI", "RASI")
    np.testing.assert_allclose(take.markers[0], [[0.001, 0.002, 0.003], [0.004, 0.005, 0.006]])
    assert not any("units" in n and "inferred" in n for n in take.notes), take.notes


def test_infinite_cells_are_missing(tmp_path: Path) -> None:
    rows = "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.01\tinf\tinf\tinf\t4\t5\t6\n3\t0.02\t1\t-inf\t3\t4\t5\t6\n"
    take = read_trc(_trc(tmp_path / "inf.trc", rows, units="m"))
    assert np.isnan(take.markers[1:, 0]).all() and not np.isnan(take.markers[:, 1]).any()
    assert any("2 samples stored as infinite" in n for n in take.notes), take.notes


def test_a_file_without_the_coordinate_line_keeps_its_first_row(tmp_path: Path) -> None:
    # no X1 Y1 Z1 line, no blank line: line 5 is the first row
    header = "".join(HEADER.format(rate=100, frames=3, units="m").splitlines(True)[:4])
    rows = "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.01\t1\t2\t3.5\t4\t5\t6\n3\t0.02\t1\t2\t4\t4\t5\t6\n"
    path = tmp_path / "nocoord.trc"
    path.write_text(header + rows)
    take = read_trc(path)
    np.testing.assert_array_equal(take.frames, [1, 2, 3])
    np.testing.assert_allclose(take.markers[:, 0, 2], [3, 3.5, 4])
    assert any("no X1 Y1 Z1 line" in n for n in take.notes), take.notes
    with pytest.raises(ReaderError, match=r"line 7, cell 4 .*'abc' is not a number"):
        path.write_text(header + rows.replace("\t2\t4", "\tabc\t4"))
        read_trc(path)  # lines still numbered as in the file


def test_repeated_frame_rows_are_dropped_keeping_the_first(tmp_path: Path) -> None:
    """Frames 4-5 written twice (an export joined from overlapping parts)."""
    frames = np.r_[1:6, 4:9]
    rows = "".join(
        f"{f}\t{(f - 1) / 50:.4f}\t1\t2\t{f + (10 if i >= 5 else 0)}\t4\t5\t6\n"
        for i, f in enumerate(frames)
    )
    take = read_trc(_trc(tmp_path / "dup.trc", rows, rate=50, frames=10, units="m"))
    np.testing.assert_array_equal(take.frames, np.arange(1, 9))
    np.testing.assert_allclose(take.markers[:, 0, 2], [1, 2, 3, 4, 5, 16, 17, 18])
    np.testing.assert_allclose(take.times, np.arange(8) / 50, atol=1e-9)
    assert any("dropped 2 rows whose Frame# an earlier row" in n for n in take.notes)


@pytest.mark.parametrize(("k", "rate"), [(2, 60), (20, 6)])
def test_every_kth_frame_numbered_as_captured_is_read_at_the_data_rate(
    tmp_path: Path, k: int, rate: int
) -> None:
    """Frame# 1, 3, 5 ... of a 120 Hz capture exported at 60 Hz: the Time column steps by
    1/60 s a row, so the rows are consecutive samples, not every other frame of 120 Hz."""
    frames = 1 + k * np.arange(12)
    path = tmp_path / "dec.trc"
    rows = _rows(frames, [f"{j / rate:.5f}" for j in range(12)])
    path.write_text(HEADER.format(rate=rate, frames=12, units="m") + rows)
    take = read_trc(path)
    assert take.rate == rate and take.n_frames == 12 and not np.isnan(take.markers).any()
    np.testing.assert_array_equal(take.frames, frames)
    np.testing.assert_allclose(take.times, np.arange(12) / rate, atol=1e-5)
    assert any(f"Frame# steps by {k}" in n for n in take.notes), take.notes


def test_every_other_frame_with_a_sample_missing_and_no_times(tmp_path: Path) -> None:
    """Without times, CameraRate twice DataRate says the same; a sample without its row
    (Frame# 7 absent) comes back as one sample with nothing seen."""
    frames = np.array([1, 3, 5, 9, 11])
    lines = HEADER.format(rate=60, frames=5, units="m").split("\n")
    lines[2] = "60\t120\t5\t2\tm\t60\t1\t5"
    path = tmp_path / "dec.trc"
    path.write_text("\n".join(lines) + _rows(frames, [""] * 5))
    take = read_trc(path)
    assert take.rate == 60.0
    np.testing.assert_array_equal(take.frames, [1, 3, 5, 7, 9, 11])
    assert np.isnan(take.markers[3]).all() and not np.isnan(take.markers[[0, 1, 2, 4, 5]]).any()
    np.testing.assert_allclose(take.times, np.arange(6) / 60, atol=1e-12)
    assert any("CameraRate 120 Hz" in n for n in take.notes), take.notes


def test_frame_numbers_stepping_by_two_on_the_capture_clock_stay_frames(tmp_path: Path) -> None:
    """Frame# 1, 3, 5 with times (frame - 1) / 120 under a DataRate of 120: frames every
    other of which has no row, filled as before (the clock ticks per frame, not per row)."""
    frames = 1 + 2 * np.arange(6)
    rows = _rows(frames, [f"{(f - 1) / 120:.6f}" for f in frames])
    take = read_trc(_trc(tmp_path / "gap.trc", rows, rate=120, frames=6, units="m"))
    assert take.rate == 120.0 and take.n_frames == 11
    assert not any("steps by" in n for n in take.notes), take.notes


def test_a_sparse_set_written_in_cm_under_mm_is_noted(tmp_path: Path) -> None:
    """Twelve markers of a person whose centimetres are labelled mm: ten times too small,
    the person spans about 0.15 m. The spacing test needs a full set (20 markers), so this
    went without a word; the size is now noted (the units are kept: a hand is that small)."""
    from replay_tools.synth import make_case

    synth = make_case("human", seed=0, duration=2.0)
    pick = list(range(0, 48, 4))  # 12 markers spread over the body
    path = tmp_path / "sparse_cm.trc"
    cm_as_mm = synth.take.markers[:, pick] * 0.1  # metres / 10: cm numbers written as mm
    write_trc(path, cm_as_mm, [synth.take.labels[i] for i in pick], synth.take.rate, units="mm")
    take = read_trc(path)
    np.testing.assert_allclose(take.markers, cm_as_mm, atol=1e-6)  # kept as declared
    assert any("span only" in n and "cm written as mm" in n for n in take.notes), take.notes
