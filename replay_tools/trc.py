"""TRC (Motion Analysis track row column) files in and out, in the array convention.

The format, as written by Cortex, OpenSim, Vicon and others::

    PathFileType  4  (X/Y/Z)  take.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  ...
    120       120         3000       41          mm     120           1                   ...
    Frame#  Time   LASI                RASI  ...
                   X1     Y1    Z1     X2  ...
    <blank line>
    1       0.000  12.3   45.6  78.9   ...

with tabs between cells. Writers differ in the details, and the reader accepts what they do:
empty cells (missing samples, as are ``inf`` cells), trailing tabs, rows that stop early when
their last markers are missing, blank lines, doubled tabs between header values (MATLAB's
``writeTRCFile``), no X1 Y1 Z1 line, CRLF (and CR CR LF) line ends, mm/cm/m, UTF-16 (as
Windows tools write it), byte-order marks and no line break after the last row. A missing or
unknown ``Units`` is inferred from the size of the subject (see
:func:`replay_tools.c3d.resolve_length_scale`). The header's rate stands unless the Time
column clearly disagrees with it (not merely printed with few decimals). Rows repeating an
earlier Frame# are dropped; rows missing between frame numbers come back as frames with
nothing seen, except in an export of every k-th frame numbered as captured, whose rows are
consecutive samples. A last row cut mid-way, as a writer that was stopped leaves it, is
dropped. Model outputs are told by name as in a C3D without its POINT lists: segment points
(``LFEO``) and joint centres (``LHJC``) go to ``extra_points``; angles, forces, moments and
powers (``LKneeAngles``) are left out. Each of these is in ``Take.notes``. Anything else (a row
with too many values, a cell that is not a number, a missing or cut header line) is a
:class:`ReaderError` naming the line.

TRC has no up-axis metadata (Motive's and OpenSim's files are Y up): the up axis comes from
the motion where it shows one (:mod:`replay_tools.up_axis`), with a note; else the axes are
kept as stored.

The data block is parsed without a Python loop over rows: the bytes are normalised with a few
regular expressions (empty cells become ``nan``, short rows are padded) and handed to numpy's
C tokenizer; per-line checks (blank lines, surplus cells) run on numpy views of the bytes.
Only the error path walks the lines one by one, to name the first bad one.
"""

from __future__ import annotations

import codecs
import io
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from replay_tools.atomic import atomic_write_bytes
from replay_tools.c3d import (
    classify_points,
    far_note,
    far_samples,
    listing,
    resolve_length_scale,
    unique_labels,
)
from replay_tools.errors import ReaderError
from replay_tools.take import Take
from replay_tools.up_axis import infer_up
from solver.preprocess import MAX_RATE_HZ

__all__ = ["read_trc", "write_trc"]

_HEADER_LINES = 5
_WRITE_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
# Decimals per unit so that every unit keeps about 10 nm: far below marker noise.
_WRITE_DECIMALS = {"mm": 5, "cm": 6, "m": 8}


def _cells(line: str) -> list[str]:
    """A header line's cells: tab separated as written by Vicon, Cortex and OpenSim; some
    tools write spaces instead, so a line without any tab is split on runs of whitespace
    (labels with spaces then cannot be told apart, which such files cannot express)."""
    return line.split("\t") if "\t" in line else line.split()


def _header_fields(path: Path, lines: list[str]) -> dict[str, str]:
    """The ``DataRate ... OrigNumFrames`` block (lines 2 and 3) as a key -> value map.

    Cells pair by position, so that an empty value (a blank ``Units``) stays empty. A line
    whose empty cells are only doubled separators (MATLAB's widely copied ``writeTRCFile``
    prints ``'%7.1f\\t\\t%7.1f ...'``) has as many values as names once they are skipped, as
    OpenSim's TRCFileAdapter skips them; such lines pair without their empty cells.
    """
    keys = [k.strip() for k in _cells(lines[1])]
    values = [v.strip() for v in _cells(lines[2])]
    if "DataRate" not in keys and "CameraRate" not in keys:
        raise ReaderError(
            f"{path}: line 2 should name the header fields (DataRate CameraRate NumFrames "
            f"NumMarkers Units ...), got {lines[1][:80]!r}"
        )
    named = [k for k in keys if k]
    given = [v for v in values if v]
    if len(given) == len(named) and _trimmed(keys) != _trimmed(values):
        keys, values = named, given
    fields = {k: v for k, v in zip(keys, values, strict=False) if k}
    if "NumMarkers" not in keys:
        raise ReaderError(f"{path}: line 2 has no NumMarkers field")
    if not fields.get("NumMarkers"):
        raise ReaderError(f"{path}: line 3 gives no value for NumMarkers")
    return fields


def _trimmed(cells: list[str]) -> int:
    """The number of cells up to the last non-empty one (trailing tabs are not cells)."""
    return max((i + 1 for i, c in enumerate(cells) if c), default=0)


def _number(path: Path, fields: dict[str, str], key: str, line: int) -> float:
    try:
        return float(fields[key])
    except (KeyError, ValueError) as exc:
        raise ReaderError(
            f"{path}: line {line}: {key} should be a number, got {fields.get(key)!r}"
        ) from exc


# Byte-order marks, UTF-32 first: its little-endian mark starts with UTF-16's.
_BOMS = (
    (codecs.BOM_UTF32_LE, "utf-32-le", "UTF-32 LE"),
    (codecs.BOM_UTF32_BE, "utf-32-be", "UTF-32 BE"),
    (codecs.BOM_UTF16_LE, "utf-16-le", "UTF-16 LE"),
    (codecs.BOM_UTF16_BE, "utf-16-be", "UTF-16 BE"),
)
_HEADER_CONTENT = (
    "the PathFileType line",
    "the DataRate ... field names",
    "the header values",
    "the Frame# Time <labels> line",
    "the X1 Y1 Z1 ... line",
)


def _as_utf8(raw: bytes) -> tuple[bytes, str | None]:
    """The file's bytes as UTF-8 (or as the single-byte text they were), and a note when
    they had to be converted.

    Windows tools (Notepad's "Unicode", .NET and PowerShell defaults) write UTF-16 with a
    byte-order mark: every character is then two bytes, which the byte-level parsing below
    cannot read. A UTF-8 mark is simply dropped. UTF-16 without a mark is recognised by the
    "PathFileType" every TRC starts with.
    """
    if raw.startswith(codecs.BOM_UTF8):
        return raw[len(codecs.BOM_UTF8) :], None
    for bom, codec, name in _BOMS:
        if raw.startswith(bom):
            return _transcoded(raw[len(bom) :], codec), f"encoding: the file is {name} text"
    for codec, name in (("utf-16-le", "UTF-16 LE"), ("utf-16-be", "UTF-16 BE")):
        if raw.startswith("PathFileType".encode(codec)):
            note = f"encoding: the file is {name} text (without a byte-order mark)"
            return _transcoded(raw, codec), note
    return raw, None


def _transcoded(body: bytes, codec: str) -> bytes:
    """``body`` re-encoded as UTF-8. A file cut mid-character (its writer killed) loses that
    character (replaced, so the cut last row is recognised and dropped later), not the file."""
    unit = 4 if "32" in codec else 2
    body = body[: len(body) - len(body) % unit]
    return body.decode(codec, errors="replace").encode("utf-8")


def _split_header(path: Path, raw: bytes) -> tuple[list[str], bytes, str | None]:
    """The five header lines as text, the data block after them, and a note when the labels
    had to be read as Windows-1252.

    Raises :class:`ReaderError` for a file that is not a TRC or whose header is cut short:
    each of the five header lines must end with a line break, else the file was truncated
    inside its header (a header line cut mid-way would otherwise be misread, e.g. as fewer
    markers).
    """
    parts = raw.split(b"\n", _HEADER_LINES)
    note = None
    try:
        head = [line.decode("utf-8") for line in parts[:_HEADER_LINES]]
    except UnicodeDecodeError:
        # not UTF-8: labels written by a Windows tool in its code page; cp1252 maps every
        # byte, so distinct labels stay distinct
        head = [line.decode("cp1252", errors="replace") for line in parts[:_HEADER_LINES]]
        note = "labels: the header is not UTF-8; read as Windows-1252"
    complete = len(parts) - 1  # lines ended by a line break
    cut_in_first = complete == 0 and bool(head[0]) and "PathFileType".startswith(head[0])
    if not (head[0].startswith("PathFileType") or cut_in_first):
        raise ReaderError(
            f"{path}: not a TRC file: line 1 should start with 'PathFileType', got {head[0][:60]!r}"
        )
    if complete < _HEADER_LINES:
        cut = f", and line {complete + 1} is cut off" if parts[-1].strip() else ""
        raise ReaderError(
            f"{path}: truncated TRC header: {complete} of {_HEADER_LINES} header lines{cut} "
            f"(line {complete + 1} should be {_HEADER_CONTENT[complete]}); the file was cut "
            "short (its writer stopped early?): export or copy it again"
        )
    return head, parts[_HEADER_LINES], note


_NUMBER_SHAPE = re.compile(rb"^[+-]?(\d*)(?:\.(\d*))?(?:[eE][+-]?(\d+))?$")
_LOOK_BACK_ROWS = 20
# A number cut before its decimal point reads as a tenth (or less) of what it was: a value
# below this share of the one above it, with fewer digits before the point, was cut there.
_CUT_MAGNITUDE = 0.15


def _number_shape(cell: bytes) -> tuple[int, int] | None:
    """(digits after the point, exponent digits) of a printed number; None for other text.

    Writers that print every coordinate with the same format (``%.5f``) give every number the
    same shape, so a last number with fewer digits than the others was cut while being written.
    """
    m = _NUMBER_SHAPE.match(cell)
    if m is None or not any(ch in b"0123456789" for ch in cell):
        return None
    return len(m.group(2) or b""), len(m.group(3) or b"")


def _significant_digits(cell: bytes) -> int:
    """Digits of a printed number's mantissa past its leading zeros ("0.0120" has 3)."""
    mantissa = re.split(rb"[eE]", cell, maxsplit=1)[0]
    return len(mantissa.lstrip(b"+-").replace(b".", b"").lstrip(b"0"))


def _integer_digits(cell: bytes) -> int | None:
    """Digits before the point past leading zeros ("0.5" has none); None in e-notation."""
    m = _NUMBER_SHAPE.match(cell)
    if m is None or m.group(3) is not None:
        return None
    return len(m.group(1).lstrip(b"0"))


def _rows_above(block: bytes, end: int) -> list[bytes]:
    """Up to a few non-blank lines before byte ``end``, nearest first (a short walk back
    from the end of the block, not a split of the whole block)."""
    rows: list[bytes] = []
    while end > 0 and len(rows) < _LOOK_BACK_ROWS:
        start = block.rfind(b"\n", 0, end - 1) + 1
        line = block[start : end - 1]
        if line.strip(b"\t"):
            rows.append(line)
        end = start
    return rows


def _has_short_rows(block: bytes, width: int) -> bool:
    """Whether any non-blank line of ``block`` has fewer than ``width`` cells: whether the
    writer ends a row after its last marker seen (numpy over the bytes, no loop over rows)."""
    buf = np.frombuffer(block, dtype=np.uint8)
    ends = np.flatnonzero(buf == 0x0A)
    starts = np.r_[0, ends[:-1] + 1]
    tab_pos = np.flatnonzero(buf == 0x09)
    tabs = np.searchsorted(tab_pos, ends) - np.searchsorted(tab_pos, starts)
    blank = (ends - starts) == tabs
    return bool((~blank & (tabs + 1 < width)).any())


def _cut_reason(last: bytes, above: list[bytes], width: int, short_rows: bool) -> str | None:
    """Why an unterminated last line looks cut mid-row, or None when it looks whole.

    A row is cut only where it is incomplete in a way no row of the file is: a row without
    its line break is otherwise complete. It may be short (its last markers missing) if the
    writer ends other rows early too, but it must still end where a row can end: after a
    marker's Z, or after the Time cell when nothing was seen.
    """
    cells = last.split(b"\t")
    j = max(k for k, c in enumerate(cells) if c)  # the last value written
    value = cells[j].decode("latin-1")[:30]
    try:
        float(cells[j])
    except ValueError:
        return f"its last cell {value!r} is not a number"
    if j >= 2 and (j - 2) % 3 != 2:
        return f"stops inside marker {(j - 2) // 3 + 1} (after its {'XYZ'[(j - 2) % 3]})"
    times_above = [r.split(b"\t", 2)[1:2] for r in above]  # [] or [the Time cell]
    if j == 0 and any(t and t[0] for t in times_above):
        return "stops after its Frame# cell where the rows above have a Time"
    if len(cells) < width and not short_rows:
        return f"has {len(cells)} cells where every other row has {width}"
    if _number_looks_cut(cells, j, above):
        return f"its last number {value!r} has fewer digits than the numbers written before it"
    return None


def _number_looks_cut(cells: list[bytes], j: int, above: list[bytes]) -> bool:
    """Whether cell ``j``, the last of the row, was cut while being written, judged against
    the numbers before it: the coordinates of its row and of the rows above (for Frame# and
    Time, the same column above).

    A writer with one format for every number (``%.5f``, ``%.6e``) gives them all one shape,
    and a cut number has another. Writers with shortest or ``%g`` printing give each number
    its own digits, so there a cut number is one with fewer significant digits than any other,
    one ending in its decimal point, or one cut before its point (a tenth of the value above).
    """
    rows = [r.split(b"\t") for r in above]
    if j >= 2:
        ref = [c for c in cells[2:j] if c] + [c for r in rows for c in r[2:] if c]
    else:
        ref = [r[j] for r in rows if j < len(r) and r[j]]
    # exact zeros are left out: some writers print a gap as "0" in any format
    ref = [c for c in ref if _number_shape(c) is not None and c.strip(b"+-0.") != b""]
    if not ref:
        return False
    cell = cells[j]
    shapes = {_number_shape(c) for c in ref}
    if len(shapes) == 1:
        return _number_shape(cell) not in shapes
    if cell.endswith(b".") and not any(c.endswith(b".") for c in ref):
        return True
    if _significant_digits(cell) < min(_significant_digits(c) for c in ref):
        return True
    column = next((r[j] for r in rows if j < len(r) and r[j]), None)
    if column is None or j < 1:
        return False
    mine, theirs = _integer_digits(cell), _integer_digits(column)
    if mine is None or theirs is None or mine >= theirs:
        return False
    return abs(float(cell)) < _CUT_MAGNITUDE * abs(float(column))


def _drop_cut_row(block: bytes, width: int, first_line: int) -> tuple[bytes, str | None]:
    """The normalised data block without a last row cut mid-way, and a note when dropped.

    A writer that is killed leaves a file whose last line has no line break and may stop
    inside a number ("612.34567" cut to "61"), which would read as a wrong coordinate, or
    inside a row, which would read as missing markers. Such a line is dropped when it looks
    cut (see :func:`_cut_reason`). An unterminated line that looks whole is kept: many
    writers (MATLAB scripts, pandas joins) simply end the file without a line break.
    """
    if block.endswith(b"\n"):
        return block, None
    start = block.rfind(b"\n") + 1
    last = block[start:]
    if not last.strip(b"\t"):
        return block, None
    short_rows = last.count(b"\t") + 1 < width and _has_short_rows(block[:start], width)
    reason = _cut_reason(last, _rows_above(block, start), width, short_rows)
    if reason is None:
        return block, None
    line = first_line + block.count(b"\n")
    return block[:start], (
        f"truncated: dropped line {line}, the last, which ends without a line break and "
        f"{reason}: the file was cut short mid-row (its writer stopped?)"
    )


def read_trc(path: str | os.PathLike[str]) -> Take:
    """Read a TRC file into a :class:`Take` in the array convention.

    Parameters
    ----------
    path : a ``.trc`` file.

    Returns
    -------
    Take
        ``markers`` ``(T, M, 3)`` float64 metres, NaN where a cell is empty or infinite (or
        a marker is exactly (0, 0, 0), which some writers use for gaps); ``frames`` from the
        ``Frame#`` column (stepping by k in an export of every k-th frame); ``times`` from
        the ``Time`` column (``(frame - first) / rate`` where empty); ``rate`` from
        ``DataRate``, unless the Time column clearly disagrees. Markers never seen are
        dropped, repeated labels made unique with ``#2`` and model outputs set aside, as
        for C3D; each correction is in ``notes``.

    Raises
    ------
    ReaderError
        Missing, malformed or cut-off (truncated file) header lines, label and coordinate
        lines that disagree with ``NumMarkers``, rows with too many cells or non-numeric
        cells, no data rows, or units no length unit makes plausible. The message names the
        line. A last row cut mid-way is dropped with a note instead.
    """
    p = Path(path)
    if not p.is_file():
        raise ReaderError(f"{p}: {'a directory, not a take' if p.is_dir() else 'no such file'}")
    raw = p.read_bytes()
    if not raw.strip():
        raise ReaderError(f"{p}: empty file; expected a TRC file")
    raw, encoding_note = _as_utf8(raw)
    # CRLF, CR, and CR CR LF (a script writing "\r\n" through a Windows text-mode file)
    raw = re.sub(rb"\r+\n", b"\n", raw).replace(b"\r", b"\n")
    head, block, label_note = _split_header(p, raw)
    fields = _header_fields(p, head)
    n_markers_f = _number(p, fields, "NumMarkers", 3)
    if n_markers_f != int(n_markers_f) or n_markers_f < 1:
        raise ReaderError(
            f"{p}: line 3: NumMarkers should be a positive integer, got {n_markers_f}"
        )
    n_markers = int(n_markers_f)
    rate_key = "DataRate" if fields.get("DataRate") else "CameraRate"
    rate = _number(p, fields, rate_key, 3)
    if not (np.isfinite(rate) and rate > 0):
        raise ReaderError(f"{p}: line 3: {rate_key} should be positive, got {rate}")
    if rate > MAX_RATE_HZ:
        raise ReaderError(
            f"{p}: line 3: {rate_key} {rate:g} Hz is not a capture rate (believed: at most "
            f"{MAX_RATE_HZ:g} Hz)"
        )

    label_cells = _cells(head[3])
    if [c.strip().lower() for c in label_cells[:2]] != ["frame#", "time"]:
        raise ReaderError(f"{p}: line 4 should start with 'Frame#<tab>Time', got {head[3][:40]!r}")
    labels = [c.strip() for c in label_cells[2:] if c.strip()]
    empty_note = None
    if len(labels) != n_markers and "\t" in head[3]:
        labels, empty_note = _positional_labels(label_cells[2:], n_markers, labels)
    if len(labels) != n_markers:
        raise ReaderError(
            f"{p}: line 4 names {len(labels)} markers but line 3 says NumMarkers={n_markers}"
        )
    first_line = _HEADER_LINES + 1  # of the data rows
    coord_note = None
    if _is_data_row(head[4]):
        # some writers leave the X1 Y1 Z1 line out: line 5 is then the first row of data
        block = head[4].encode("utf-8") + b"\n" + block
        first_line = _HEADER_LINES
        coord_note = "header: no X1 Y1 Z1 line; line 5 is a row of data and read as the first"
    elif not head[4].strip():
        # no X1 Y1 Z1 line, but the blank line that follows it kept: the data come next
        coord_note = "header: line 5 is blank (no X1 Y1 Z1 line); the data follow it"
    else:
        # Tab-separated files leave the Frame#/Time cells empty (some writers drop those
        # cells, or one of them); whitespace splitting drops them too: the names count.
        n_coords = sum(1 for c in _cells(head[4]) if c.strip())
        if n_coords != 3 * n_markers:
            raise ReaderError(
                f"{p}: line 5 names {n_coords} coordinates (X1 Y1 Z1 ...), expected "
                f"3 x {n_markers} markers = {3 * n_markers}"
            )

    width = 2 + 3 * n_markers
    block, spaced = _normalised(block)
    block, cut_note = _drop_cut_row(block, width, first_line)
    data, line_no = _parse_rows(p, block, width, first_line, spaced)
    notes = [n for n in (encoding_note, label_note, empty_note, coord_note, cut_note) if n]
    frames_f, times, xyz = data[:, 0], data[:, 1], data[:, 2:].reshape(-1, n_markers, 3)

    bad_frame = ~np.isfinite(frames_f) | (frames_f != np.round(frames_f))
    if bad_frame.any():
        k = int(np.flatnonzero(bad_frame)[0])
        raise ReaderError(
            f"{p}: line {line_no[k]}: the Frame# cell should be an integer, got {frames_f[k]!r}"
        )
    frames = frames_f.astype(np.int64)
    declared_frames = fields.get("NumFrames", "")
    if declared_frames and _optional_number(declared_frames) != len(frames):  # "2400.000000"
        notes.append(
            f"frames: header says NumFrames={declared_frames}, file has {len(frames)} rows"
        )
    times = np.where(np.isfinite(times), times, np.nan)  # an infinite time is no time
    frames, times, xyz, repeat_note = _drop_repeated_frames(frames, times, xyz)
    camera_rate = _optional_number(fields.get("CameraRate"))
    step, step_note = _sample_step(rate, camera_rate, frames, times)
    rate, rate_note, seconds = _rate_from_times(rate, rate_key, (frames - frames[0]) // step, times)
    notes += [n for n in (repeat_note, step_note, rate_note) if n]
    if not seconds:  # recomputed from Frame# and the rate below
        times = np.full_like(times, np.nan)
    frames, times, xyz, gap_note = _fill_missing_rows(frames, times, xyz, step)
    if gap_note:
        notes.append(gap_note)
    if np.isnan(times).any():
        fill = np.isnan(times)
        # on the file's own clock: from the first row that has a time, else from zero
        known = np.flatnonzero(~fill)
        t0, f0 = (times[known[0]], frames[known[0]]) if known.size else (0.0, frames[0])
        times = np.where(fill, t0 + (frames - f0) / (step * rate), times)
        notes.append(f"times: {int(fill.sum())} empty Time cells computed from Frame# and rate")

    labels, label_notes = unique_labels(labels)
    notes += label_notes
    # Model outputs by name, by the rule of the C3D reader (for a C3D without its POINT
    # lists): a TRC converted from a Plug-in Gait C3D carries them all as points.
    kinds = classify_points(labels, {})
    kinetic = kinds == "kinetic"
    if kinetic.all():
        raise ReaderError(
            f"{p}: no marker trajectories: all {len(labels)} columns are model outputs by name "
            f"(angles, forces, moments, powers): {listing(labels)}"
        )
    if kinetic.any():
        gone = [s for s, k in zip(labels, kinetic, strict=True) if k]
        notes.append(
            f"model outputs: excluded {len(gone)} non-positional points (angles, forces, "
            f"moments, powers): {listing(gone)}"
        )
        xyz = xyz[:, ~kinetic]
        labels = [s for s, k in zip(labels, kinetic, strict=True) if not k]
        kinds = kinds[~kinetic]

    unseen = ~np.isfinite(xyz)  # empty cells (NaN) and inf, as the C3D reader reads them
    infinite = np.isinf(xyz).any(axis=2)
    far = far_samples(xyz)
    partial = unseen.any(axis=2) & ~unseen.all(axis=2)
    zero = (xyz == 0.0).all(axis=2)
    missing = unseen.any(axis=2) | zero | far
    xyz[missing] = np.nan
    if infinite.any():
        notes.append(f"gaps: {int(infinite.sum())} samples stored as infinite set to NaN")
    notes += far_note(far, labels)
    if partial.any():
        notes.append(f"gaps: {int(partial.sum())} samples with only some coordinates set to NaN")
    if zero.any():
        notes.append(f"gaps: {int(zero.sum())} samples stored as exact (0,0,0) set to NaN")

    never = missing.all(axis=0)
    if never.all():
        raise ReaderError(f"{p}: no marker is ever seen (every cell is empty or zero)")
    if never.any():
        gone = [s for s, n in zip(labels, never, strict=True) if n]
        notes.append(
            f"never seen: dropped {len(gone)} markers with no valid sample: {listing(gone)}"
        )
        xyz = xyz[:, ~never]
        labels = [s for s, n in zip(labels, never, strict=True) if not n]
        kinds = kinds[~never]

    # segment points and joint centres exported beside the markers (LFEO, LHJC ...)
    model = kinds == "positional"
    if model.all():
        model[:] = False  # nothing else to fit: keep them, the user asked for these
    units = fields.get("Units") or None  # missing or empty: inferred from the data
    factor, unit_notes = resolve_length_scale(units, xyz[:, ~model], str(p))
    notes += unit_notes
    if not unit_notes and factor != 1.0:
        notes.append(f"units: Units {units!r}, scaled by {factor:g} to metres")
    markers = xyz[:, ~model] * factor
    # TRC has no axis metadata: Motive and OpenSim write Y up (replay_tools.up_axis)
    rotation, axis_notes = infer_up(markers)
    notes += axis_notes
    if rotation is not None:
        markers = markers @ rotation.T
    world_from_file = factor * (rotation if rotation is not None else np.eye(3))
    extra = {
        s: np.ascontiguousarray(xyz[:, j] @ world_from_file.T)
        for j, s in enumerate(labels)
        if model[j]
    }
    if extra:
        names = listing(list(extra))
        notes.append(
            f"model outputs: {len(extra)} segment points and joint centres moved to "
            f"extra_points: {names}"
        )
    return Take(
        markers=np.ascontiguousarray(markers, dtype=np.float64),
        labels=tuple(s for s, m in zip(labels, model, strict=True) if not m),
        rate=rate,
        frames=frames,
        times=np.ascontiguousarray(times, dtype=np.float64),
        extra_points=extra,
        notes=tuple(notes),
        source=str(p),
    )


def _positional_labels(
    cells: list[str], n_markers: int, named: list[str]
) -> tuple[list[str], str | None]:
    """Labels by position (every third cell: each marker's label heads its X Y Z columns)
    when some are empty, as a hand-edited or a partly labelled export leaves them; the
    empty ones are named ``*<index>`` as the C3D reader names an empty C3D label (Vicon's
    name for unlabelled trajectories). ``named`` is returned unchanged where the cells do
    not line up that way (labels shifted by a missing tab: refused by the caller)."""
    cells = [c.strip() for c in cells]
    span = cells[: 3 * n_markers]
    at = span[::3]
    between = [c for k, c in enumerate(span) if k % 3]
    beyond = cells[3 * n_markers :]
    if len(at) != n_markers or any(between) or any(beyond) or [c for c in at if c] != named:
        return named, None
    empty = [k for k, c in enumerate(at) if not c]
    labels = [c or f"*{k}" for k, c in enumerate(at)]
    return labels, (
        f"labels: {len(empty)} markers have no label (marker {empty[0] + 1}"
        f"{' ...' if len(empty) > 1 else ''}): named *<index>, as unlabelled trajectories"
    )


def _is_data_row(line: str) -> bool:
    """Whether a header line is a row of numbers (Frame#, Time, coordinates) rather than
    the X1 Y1 Z1 names that should stand there."""
    cells = [c.strip() for c in _cells(line) if c.strip()]
    if len(cells) < 2:
        return False
    try:
        [float(c) for c in cells]
    except ValueError:
        return False
    return True


def _optional_number(text: str | None) -> float | None:
    """A header value as a number, or None where it is missing or not a number."""
    try:
        return float(text) if text else None
    except ValueError:
        return None


def _drop_repeated_frames(
    frames: NDArray[np.int64], times: NDArray[np.float64], xyz: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], str | None]:
    """The rows without those whose Frame# an earlier row already has, and a note.

    Takes exported in overlapping parts and joined (frames 291-300 at the end of one part
    and the start of the next), or a writer that appended over itself, repeat frames; kept,
    the motion would run back in time. The first row of each frame is kept, in file order.
    """
    _, first = np.unique(frames, return_index=True)
    if first.size == frames.size:
        return frames, times, xyz, None
    keep = np.sort(first)
    n = frames.size - keep.size
    return (
        frames[keep],
        times[keep],
        xyz[keep],
        (
            f"frames: dropped {n} rows whose Frame# an earlier row already has (overlapping "
            "or repeated rows); the first row of each frame is kept"
        ),
    )


def _sample_step(
    rate: float,
    camera_rate: float | None,
    frames: NDArray[np.int64],
    times: NDArray[np.float64],
) -> tuple[int, str | None]:
    """How many capture frames one sample spans (1 but for decimated exports), and a note.

    An export of every k-th frame that keeps the capture frame numbers (Frame# 1, 3, 5 ...
    under a DataRate of 60 from a 120 Hz capture) has rows one sample apart: the Time column
    steps by 1 / DataRate per row (or, without times, CameraRate is k times DataRate).
    Read by their frame numbers they would be every other frame of a 120 Hz take, half of
    it empty. Where every Frame# step is a multiple of k > 1 and the clock agrees with one
    row per sample, the rows are consecutive samples; otherwise frame numbers count samples.
    """
    if frames.size < 2:
        return 1, None
    d = np.diff(frames)
    if not (d > 0).all():
        return 1, None
    k = int(np.gcd.reduce(d))
    if k == 1:
        return 1, None
    ok = np.isfinite(times)
    if ok.sum() >= _MIN_TIMES:
        one_per_sample = _header_agrees(rate, ((frames - frames[0]) // k)[ok], times[ok])
        evidence = "the Time column"
    else:
        one_per_sample = (
            camera_rate is not None and abs(camera_rate / (k * rate) - 1.0) <= _RATE_TOLERANCE
        )
        evidence = f"CameraRate {camera_rate:g} Hz" if camera_rate is not None else ""
    if not one_per_sample:
        return 1, None
    return k, (
        f"frames: Frame# steps by {k} (one capture frame in {k} exported, numbered as "
        f"captured) while {evidence} steps by one sample at {rate:g} Hz: rows read as "
        "consecutive samples, the frame numbers kept"
    )


_RATE_TOLERANCE = 0.01  # header rate and Time column may differ by rounding, not more
# A Time column implying a rate outside this, under a header it disagrees with, is not in
# seconds: no optical capture runs below 10 Hz, and a column holding the frame index
# (0, 1, 2 ...) or centiseconds implies 1 or 1.2 Hz under a correct DataRate of 120.
_PLAUSIBLE_RATE_HZ = (10.0, 20_000.0)
_MAX_FILL_RATIO = 10  # absent rows filled only up to this many times the rows present
_MIN_TIMES = 3  # Time cells needed to judge the header's rate by
_MAX_TIME_DECIMALS = 9


def _printed_step(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """The step of each value's last printed decimal (0.001 for "1.234"), 0 where unknown.

    The file's text is gone once parsed, but a decimal number comes back as the nearest
    double, so the fewest decimals that give it back are those printed (or fewer, for a
    value that ends in zeros: a coarser step, which only makes its cell more lenient). This
    follows ``%.3f`` and ``%g`` alike (6 significant digits leave 3 decimals past 100 s).
    """
    step = np.zeros(values.shape)
    todo = np.isfinite(values)
    for d in range(_MAX_TIME_DECIMALS + 1):
        scaled = values * 10.0**d
        exact = todo & (np.abs(scaled - np.round(scaled)) <= 1e-9 + 1e-15 * np.abs(scaled))
        step[exact] = 10.0**-d
        todo &= ~exact
    return step


def _median_step(samples: NDArray[np.int64], times: NDArray[np.float64]) -> float | None:
    """The Time advance per sample, or None: the median over pairs of rows half the take
    apart. A median is not thrown by a stray time, and over so many samples the printing
    is too fine to skew it (neighbouring rows printed to 3 decimals at 120 Hz step by 0.008
    or 0.009 s, whose median is 125 Hz)."""
    lag = max(1, samples.size // 2)
    ds = (samples[lag:] - samples[:-lag]).astype(np.float64)
    dt = times[lag:] - times[:-lag]
    forward = ds > 0
    if not forward.any():
        return None
    per = float(np.median(dt[forward] / ds[forward]))
    return per if np.isfinite(per) and per > 0 else None


def _header_agrees(rate: float, samples: NDArray[np.int64], times: NDArray[np.float64]) -> bool:
    """Whether the Time cells (all finite) agree with ``samples / rate`` on some clock.

    They agree when one start time puts every row within half its printed step (times
    printed to 0.01 s at 120 Hz round by up to 5 ms) or within half a sample (jitter) of
    its sample time: what a column printed from that rate looks like, however coarsely. Or
    when the median step per sample is within rounding of ``1 / rate``: a clock that drifts
    (times accumulated in float32) but ticks at that rate, or jitters more than that.
    """
    tol = np.maximum(0.5 * _printed_step(times), 0.5 / rate) + 1e-9 * (1.0 + np.abs(times))
    offset = times - samples / rate
    if float(np.max(offset - tol)) <= float(np.min(offset + tol)):
        return True
    per = _median_step(samples, times)
    return per is not None and abs(1.0 / (per * rate) - 1.0) <= _RATE_TOLERANCE


def _rate_from_times(
    rate: float, key: str, samples: NDArray[np.int64], times: NDArray[np.float64]
) -> tuple[float, str | None, bool]:
    """The frame rate, from the Time column where it clearly disagrees with the header; a
    note; and whether the Time column is in seconds at all.

    The Time cells are written row by row with the data; the header's rate is one number
    that an editor or a resampling script may leave stale (a DataRate of 12 over rows
    1/120 s apart). The header stands wherever the Time column agrees with it to within the
    column's own rounding (see :func:`_header_agrees`); where the rows clearly disagree they
    win, with a note. ``samples`` is each row's sample number from the first.
    """
    ok = np.isfinite(times)
    if ok.sum() < _MIN_TIMES:
        return rate, None, True
    s, t = samples[ok], times[ok]
    if _header_agrees(rate, s, t):
        return rate, None, True
    per_frame = _median_step(s, t)
    if per_frame is None:
        return rate, None, True
    if not _PLAUSIBLE_RATE_HZ[0] <= 1.0 / per_frame <= _PLAUSIBLE_RATE_HZ[1]:
        # a Time column in other units (ms, cs, frame numbers): the header stays
        return (
            rate,
            (
                f"rate: the Time column advances {per_frame:.6g} per frame, which is no "
                f"capture rate in seconds; the header's {key} of {rate:g} Hz is used"
            ),
            False,
        )
    implied = 1.0 / per_frame
    near = round(implied)
    implied = float(near) if near > 0 and abs(implied / near - 1.0) < 1e-3 else implied
    return (
        implied,
        (
            f"rate: the header's {key} is {rate:g} Hz but the Time column advances "
            f"{per_frame:.6g} s per frame: {implied:g} Hz used"
        ),
        True,
    )


def _fill_missing_rows(
    frames: NDArray[np.int64], times: NDArray[np.float64], xyz: NDArray[np.float64], step: int
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], str | None]:
    """Rows absent from the file (Frame# jumps: an exporter that skips frames with nothing
    seen, or rows deleted by hand) come back as frames with nothing seen, so that frame k
    of the take is ``k / rate`` after the first: the fit assumes evenly spaced frames.
    ``step`` is the Frame# advance of one sample (see :func:`_sample_step`)."""
    if frames.size < 2:
        return frames, times, xyz, None
    d = np.diff(frames)
    if not (d > 0).all() or (d == step).all():
        return frames, times, xyz, None
    span = int(frames[-1] - frames[0]) // step + 1
    if span > _MAX_FILL_RATIO * frames.size:
        # not a few skipped rows: a counter that jumped (two takes joined, a reset)
        big = int(np.argmax(d))
        return (
            frames,
            times,
            xyz,
            (
                f"frames: Frame# jumps by {int(d[big])} after row {big + 1} ({span - frames.size} "
                f"numbers without a row, more than {_MAX_FILL_RATIO} times the rows present): not "
                "filled, the rows are taken as they come; check the take was not two joined"
            ),
        )
    full = frames[0] + step * np.arange(span, dtype=np.int64)
    at = (frames - frames[0]) // step
    out = np.full((span, *xyz.shape[1:]), np.nan)
    out[at] = xyz
    t = np.full(span, np.nan)
    t[at] = times
    return (
        full,
        t,
        out,
        (
            f"frames: {span - frames.size} frame numbers have no row (Frame# jumps); "
            "filled as frames with nothing seen"
        ),
    )


_SPACES_AROUND_TABS = re.compile(rb"[ ]*\t[ ]*")
_LINE_EDGE_SPACES = re.compile(rb"(?m)^[ ]+|[ ]+$")
_RUN_OF_SPACES = re.compile(rb"[ ]+")
_MSVC_NAN = re.compile(rb"(?i)[-+]?(?:nan\(ind\)|1\.#(?:QNAN|SNAN|IND|INF)0*)")


def _normalised(block: bytes) -> tuple[bytes, bool]:
    """The data block with cells separated by single tabs and Microsoft NaNs spelled ``nan``,
    and whether the file separated its cells by spaces.

    Only ``bytes.replace`` and numpy touch every byte later (regular expressions are ten times
    slower and run only when the file has spaces to trim or odd NaNs).
    """
    spaced = b"\t" not in block and b" " in block.strip()
    if spaced:  # whitespace-separated rows: runs of spaces become tabs
        block = _RUN_OF_SPACES.sub(b"\t", _LINE_EDGE_SPACES.sub(b"", block))
    elif b" " in block:
        block = _LINE_EDGE_SPACES.sub(b"", _SPACES_AROUND_TABS.sub(b"\t", block))
    if b"#" in block or b"(ind)" in block.lower():
        # Microsoft C runtimes print NaN as -nan(ind), 1.#QNAN0, -1.#IND00 (and 1.#INF00)
        block = _MSVC_NAN.sub(b"nan", block)
    return block, spaced


def _parse_rows(
    path: Path, block: bytes, width: int, first_line: int, spaced: bool
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Rows of the normalised data block as ``(n_rows, width)`` floats (NaN = empty) and
    their line numbers.

    Raises :class:`ReaderError` on surplus cells, non-numeric cells or no rows at all.
    """
    if not block.endswith(b"\n"):
        block += b"\n"
    buf = np.frombuffer(block, dtype=np.uint8)
    ends = np.flatnonzero(buf == 0x0A)
    starts = np.r_[0, ends[:-1] + 1]
    tab_pos = np.flatnonzero(buf == 0x09)
    # Index in tab_pos of each line's first tab, and the number of tabs on each line.
    first_tab: NDArray[np.intp] = np.asarray(np.searchsorted(tab_pos, starts))
    tabs = np.searchsorted(tab_pos, ends) - first_tab
    blank = (ends - starts) == tabs  # nothing but tabs (spaces are trimmed above)
    keep = ~blank
    line_no = np.flatnonzero(keep) + first_line
    if spaced:
        # An empty cell cannot be written with spaces (two spaces are alignment, not a
        # gap), so every row must have all its cells: a short row would shift its
        # markers' coordinates silently.
        short = np.flatnonzero(keep & (tabs + 1 != width))
        if short.size:
            k = int(short[0])
            raise ReaderError(
                f"{path}: line {k + first_line}: {int(tabs[k]) + 1} cells separated by "
                f"spaces, expected {width}; a file separated by spaces cannot leave a cell "
                "empty for a gap (write NaN, or separate the cells by tabs)"
            )
    if line_no.size == 0:
        raise ReaderError(
            f"{path}: no data rows after the header (line {first_line} on); if the take has "
            "frames, the file was cut short: export or copy it again"
        )

    # Cells past the last coordinate must be empty (trailing tabs are common, values are not).
    over = np.flatnonzero(keep & (tabs >= width))
    if over.size:
        last_sep = tab_pos[first_tab[over] + width - 1]  # the tab closing the last coordinate
        surplus = (ends[over] - last_sep - 1) - (tabs[over] - width)  # non-tab bytes after it
        if (surplus > 0).any():
            k = int(over[np.flatnonzero(surplus > 0)[0]])
            raise ReaderError(
                f"{path}: line {k + first_line}: {int(tabs[k]) + 1} cells, expected at most "
                f"{width} (Frame#, Time and 3 x {(width - 2) // 3} coordinates)"
            )

    # Drop blank lines: one slice per run of non-blank lines (a handful: after the header and
    # at the end), not one per row.
    edges = np.flatnonzero(np.diff(np.r_[False, keep, False]))
    rows = b"".join(
        block[starts[a] : ends[b - 1] + 1] for a, b in zip(edges[::2], edges[1::2], strict=True)
    )
    # Empty cells become "nan". Two passes of "\t\t" fill any run of empty cells, since
    # ``replace`` does not see the overlapping second pair of "\t\t\t" on the first pass.
    rows = rows.replace(b"\t\t", b"\tnan\t").replace(b"\t\t", b"\tnan\t")
    rows = rows.replace(b"\t\n", b"\tnan\n").replace(b"\n\t", b"\nnan\t")
    if rows.startswith(b"\t"):
        rows = b"nan" + rows
    if (tabs[keep] < width - 1).any():
        # Rows that end early (their last markers missing) are padded to ``width`` cells;
        # padding past ``width`` is ignored through ``usecols``.
        rows = rows.replace(b"\n", b"\tnan" * width + b"\n")
    try:
        data = np.loadtxt(
            io.BytesIO(rows),
            delimiter="\t",
            usecols=range(width),
            dtype=np.float64,
            comments=None,
            ndmin=2,
            encoding="latin-1",
        )
    except ValueError as exc:
        raise _locate_bad_cell(path, block, width, first_line) from exc
    return data, line_no


def _locate_bad_cell(path: Path, block: bytes, width: int, first_line: int) -> ReaderError:
    """The error for the first cell numpy would not parse (cold path: a loop is fine)."""
    for i, line in enumerate(block.decode("latin-1").split("\n")):
        for j, cell in enumerate(line.split("\t")[:width]):
            if not cell:
                continue
            try:
                float(cell)
            except ValueError:
                column = ["Frame#", "Time"][j] if j < 2 else f"coordinate {j - 1}"
                hint = " (cells must be separated by tabs)" if " " in cell.strip() else ""
                return ReaderError(
                    f"{path}: line {i + first_line}, cell {j + 1} ({column}): "
                    f"{cell[:30]!r} is not a number{hint}"
                )
    return ReaderError(f"{path}: the data rows (line {first_line} on) cannot be parsed")


def write_trc(
    path: str | os.PathLike[str],
    markers: ArrayLike,
    labels: Sequence[str],
    rate: float,
    first_frame: int = 1,
    units: str = "mm",
) -> None:
    """Write marker trajectories as a standard tab-separated TRC file.

    Parameters
    ----------
    path : destination; written to a temporary file beside it and renamed.
    markers : (T, M, 3) metres, NaN where not seen (written as empty cells).
    labels : M unique labels without tabs.
    rate : frame rate, Hz (DataRate, CameraRate and OrigDataRate).
    first_frame : number of the first row (TRC counts from 1).
    units : "mm", "cm" or "m".

    ``read_trc`` gives the same arrays back to about 10 nm, and the same samples seen and
    missing, except that a marker never seen is dropped. A seen sample that would print as
    (0, 0, 0), which the reader takes for a gap, is written one last digit (10 nm) along X.

    Raises
    ------
    ValueError
        Inconsistent shapes or labels, infinite values, bad rate, frame or units.
    """
    p = Path(path)
    xyz = np.asarray(markers, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.shape[0] == 0 or xyz.shape[1] == 0:
        raise ValueError(f"markers must be (T>0, M>0, 3), got {xyz.shape}")
    n_frames, n_markers = xyz.shape[:2]
    names = [str(s) for s in labels]
    if len(names) != n_markers:
        raise ValueError(f"{n_markers} marker columns but {len(names)} labels")
    if any(not s.strip() or s != s.strip() or "\t" in s or "\n" in s for s in names):
        raise ValueError(f"labels must be non-empty, without tabs or surrounding spaces: {names}")
    if len(set(names)) != len(names):
        raise ValueError(f"labels repeat: {sorted({s for s in names if names.count(s) > 1})}")
    if units not in _WRITE_UNITS:
        raise ValueError(f"units must be one of {sorted(_WRITE_UNITS)}, got {units!r}")
    if np.isinf(xyz).any():
        raise ValueError("positions must be finite or NaN (missing); got infinities")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be positive, got {rate}")
    if int(first_frame) != first_frame:
        raise ValueError(f"first_frame must be an integer, got {first_frame}")

    decimals = _WRITE_DECIMALS[units]
    scaled = xyz / _WRITE_UNITS[units]
    at_origin = (np.abs(scaled) < 0.5 * 10.0**-decimals).all(axis=2)  # NaN compares False
    scaled[at_origin, 0] = 10.0**-decimals  # seen at the origin: not a gap
    steps = np.arange(n_frames)
    table = np.column_stack([first_frame + steps, steps / rate, scaled.reshape(n_frames, -1)])
    body = io.StringIO()
    np.savetxt(
        body, table, fmt=["%d", "%.8f"] + [f"%.{decimals}f"] * (3 * n_markers), delimiter="\t"
    )
    rows = body.getvalue().replace("nan", "")  # only NaN cells spell "nan": they become empty

    label_line = "\t".join(["Frame#", "Time"] + [f"{s}\t\t" for s in names])
    coord_line = "\t".join(["", ""] + [f"X{i}\tY{i}\tZ{i}" for i in range(1, n_markers + 1)])
    rate_s = f"{rate:.12g}"
    header = "\n".join(
        [
            f"PathFileType\t4\t(X/Y/Z)\t{p.name}",
            "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
            "OrigDataStartFrame\tOrigNumFrames",
            f"{rate_s}\t{rate_s}\t{n_frames}\t{n_markers}\t{units}\t{rate_s}\t"
            f"{int(first_frame)}\t{n_frames}",
            label_line,
            coord_line,
            "",
            "",
        ]
    )
    atomic_write_bytes(p, (header + rows).encode("utf-8"))
