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
    path.write_text(HEADER.format(rate=1, frames=1, units="mm").replace("RASI\t\t\n", "\n"))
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


def test_a_time_column_in_milliseconds_does_not_set_the_rate(tmp_path: Path) -> None:
    rows = "".join(f"{k + 1}\t{k * 1000 / 120:.4f}\t1\t2\t{3 + k}\t4\t5\t6\n" for k in range(10))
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
