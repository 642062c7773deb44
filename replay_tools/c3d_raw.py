"""The C3D file itself, below ezc3d: header, parameter section and data block.

Why a layer of our own: ezc3d reads most files well but not all that real labs write. On
some it crashes the process (analog channels without their scales, numeric parameters stored
with no value), on some it reads the frames at the wrong stride without a word (an analog
layout its parameters and the header disagree on), some it refuses (MIPS big-endian files,
a float ``POINT:FRAMES``), and it stops at the 16-bit header frame counter (65535 frames).
So the header and every parameter record are checked here before ezc3d sees the file
(:func:`check_header`), :func:`ezc3d_unsafe` says when ezc3d must not read it at all, and
:func:`read_point_block` reads the points from the data block for those files and for the
frames ezc3d does not reach. :mod:`replay_tools.c3d` decides which to use.

Layout (c3d.org): 512-byte blocks; the header block; the parameter section (a 4-byte
header, then group and parameter records); the data block, frame after frame of
``4 * n_points`` words (x, y, z and a residual word) and the frame's analog samples, in
int16 (times ``POINT:SCALE``) or float32, in the processor's byte order (Intel, DEC's VAX
floats, MIPS big-endian).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from replay_tools.errors import ReaderError

__all__ = [
    "MAX_HEADER_FRAME",
    "PADDED",
    "FrameCount",
    "RawHeader",
    "check_header",
    "ezc3d_like",
    "ezc3d_unsafe",
    "frame_count",
    "read_point_block",
]


BLOCK = 512
_C3D_KEY = 0x50
# Parameter-section processor byte: 84 Intel, 85 DEC (both little-endian words), 86 MIPS.
_PROCESSOR_ENDIAN = {84: "<", 85: "<", 86: ">"}
MAX_HEADER_FRAME = 65535  # header frame numbers are uint16: longer takes saturate


@dataclass(frozen=True)
class RawHeader:
    """The header's words and every parameter record, decoded and checked against the
    file before ezc3d may see it."""

    n_points: int
    n_analog_words: int  # analog samples per 3D frame (channels x subframes)
    first_frame: int  # 1-based, as stored
    last_frame: int
    is_float: bool
    data_start_block: int
    # TRIAL:ACTUAL_START_FIELD/END_FIELD (Vicon, 1-based, 32 bits), when the file has them
    trial_start: int | None = None
    trial_end: int | None = None
    rate: float | None = None  # the header's own frame rate (words 11-12), when readable
    processor: int = 84  # 84 Intel, 85 DEC, 86 MIPS: how the data section's words are stored
    scale: float = -1.0  # the header's scale word: negative for float data, else int16's scale
    size: int = 0  # the file's size in bytes
    # every parameter record, (group, name) -> record, decoded
    params: Mapping[tuple[str, str], ParamRecord] = field(
        default_factory=dict, compare=False, repr=False
    )

    @property
    def trial_range(self) -> tuple[int, int] | None:
        """The TRIAL range when the take starts past what the 16-bit header words can hold:
        the header's frame range is then meaningless."""
        first, last = self.trial_start, self.trial_end
        if first is None or last is None or first <= MAX_HEADER_FRAME or last < first:
            return None
        return first, last

    @property
    def n_frames(self) -> int:
        if self.trial_range is not None:
            return self.trial_range[1] - self.trial_range[0] + 1
        return self.last_frame - self.first_frame + 1

    @property
    def frame_bytes(self) -> int:
        word = 4 if self.is_float else 2
        return (4 * self.n_points + self.n_analog_words) * word

    @property
    def data_offset(self) -> int:
        return (self.data_start_block - 1) * BLOCK

    @property
    def held_frames(self) -> int:
        """Whole frames the data block holds, to the end of the file (padding included)."""
        return max(0, self.size - self.data_offset) // max(self.frame_bytes, 1)

    @property
    def fewest_frames(self) -> int:
        """Fewest frames the data block can hold: the last block's padding is at most one
        block (ezc3d writes a whole block of it after a take that ends on a block's edge),
        so frames beyond this many may be only that padding."""
        data = max(0, self.size - self.data_offset)
        return max(0, -(-(data - BLOCK) // max(self.frame_bytes, 1)))


def _stored_float(raw: bytes, processor: int) -> float:
    """A stored 4-byte float in the processor's format: IEEE for Intel (little-endian) and
    MIPS (big-endian); DEC's VAX F is IEEE with its 16-bit words swapped and the exponent
    biased by 2 more (a factor 4), exact for every normal number."""
    if processor == 86:
        return float(struct.unpack(">f", raw)[0])
    if processor == 85:
        return float(struct.unpack("<f", raw[2:4] + raw[0:2])[0]) / 4.0
    return float(struct.unpack("<f", raw)[0])


def _float_is_negative(raw: bytes, processor: int) -> bool:
    """Sign of a stored 4-byte float, whatever the processor's float format (the C3D
    header's scale factor is only needed for its sign: negative = float data). The sign
    bit, of -0.0 too, as :func:`_stored_float` decodes it."""
    return math.copysign(1.0, _stored_float(raw, processor)) < 0


def check_header(path: Path) -> RawHeader:
    """Validate the header against the file, raising :class:`ReaderError` with the reason."""
    size = path.stat().st_size
    if size == 0:
        raise ReaderError(f"{path}: empty file (0 bytes); expected a C3D file")
    with path.open("rb") as f:
        head = f.read(BLOCK)
        if len(head) < 2 or head[1] != _C3D_KEY:
            text = head[:64].decode("ascii", errors="replace")
            looks_text = bool(head) and all(b in b"\t\r\n" or 32 <= b < 127 for b in head[:64])
            hint = f" (it looks like text: {text.splitlines()[0][:40]!r})" if looks_text else ""
            raise ReaderError(
                f"{path}: not a C3D file: byte 2 is "
                f"{f'0x{head[1]:02x}' if len(head) > 1 else 'missing'}, a C3D has 0x50{hint}"
            )
        if len(head) < BLOCK:
            raise ReaderError(
                f"{path}: truncated C3D: {size} bytes, shorter than the 512-byte header"
            )
        param_block = head[0]
        if param_block < 2 or size < param_block * BLOCK:
            raise ReaderError(
                f"{path}: truncated or corrupt C3D: the parameter section should start at "
                f"block {param_block} but the file has {size} bytes"
            )
        f.seek((param_block - 1) * BLOCK)
        # The section's block count is one byte, so it never exceeds 255 blocks.
        section = f.read(255 * BLOCK)
    processor = section[3] if len(section) >= 4 else -1
    endian = _PROCESSOR_ENDIAN.get(processor)
    if endian is None:
        raise ReaderError(
            f"{path}: corrupt C3D: unknown processor type {processor} in the parameter section "
            "(expected 84 Intel, 85 DEC or 86 MIPS)"
        )
    n_points, n_analog, first, last = struct.unpack(endian + "4H", head[2:10])
    data_start = struct.unpack(endian + "H", head[16:18])[0]
    hdr = RawHeader(
        n_points=n_points,
        n_analog_words=n_analog,
        first_frame=first,
        last_frame=last,
        is_float=_float_is_negative(head[12:16], processor),
        data_start_block=data_start,
        rate=_stored_float(head[20:24], processor),
        processor=processor,
        scale=_stored_float(head[12:16], processor),
        size=size,
    )
    if n_points == 0:
        raise ReaderError(f"{path}: the C3D holds no 3D points (header says 0 points)")
    if data_start <= param_block:
        raise ReaderError(
            f"{path}: corrupt C3D: data section at block {data_start} does not follow the "
            f"parameter section at block {param_block}"
        )
    section = section[: (data_start - param_block) * BLOCK]
    params = parameter_records(path, section, processor)
    hdr = replace(
        hdr,
        trial_start=_trial_frame(params, "ACTUAL_START_FIELD"),
        trial_end=_trial_frame(params, "ACTUAL_END_FIELD"),
        params=params,
    )
    if hdr.n_frames <= 0:
        raise ReaderError(
            f"{path}: the C3D holds no frames (header frames {first}..{last}); "
            "expected at least one"
        )
    used = params.get(("POINT", "USED"))
    if used is not None and used.kind == 2 and used.first_int != n_points:
        raise ReaderError(
            f"{path}: corrupt C3D: the header says {n_points} points, "
            f"POINT:USED says {used.first_int}"
        )
    rot_used, rot_start = params.get(("ROTATION", "USED")), params.get(("ROTATION", "DATA_START"))
    if rot_used and rot_used.first_int and rot_start and rot_start.first_int is not None:
        if not 0 < (rot_start.first_int - 1) * BLOCK < size:
            raise ReaderError(
                f"{path}: corrupt C3D: ROTATION:DATA_START block {rot_start.first_int} lies "
                f"outside the file ({size} bytes)"
            )
    need = (data_start - 1) * BLOCK + hdr.n_frames * hdr.frame_bytes
    if size < need:
        held = max(0, size - (data_start - 1) * BLOCK) // hdr.frame_bytes
        raise ReaderError(
            f"{path}: truncated C3D: the header declares {hdr.n_frames} frames of "
            f"{n_points} points ({need} bytes) but the file has {size} bytes "
            f"(about {held} whole frames)"
        )
    return hdr


def _trial_frame(params: Mapping[tuple[str, str], ParamRecord], name: str) -> int | None:
    """A ``TRIAL`` frame number (Vicon): up to two unsigned 16-bit words, the low one first."""
    rec = params.get(("TRIAL", name))
    if rec is None or not rec.words:
        return None
    return rec.words[0] + (rec.words[1] << 16 if len(rec.words) > 1 else 0)


_PARAM_SIZES = {-1: 1, 1: 1, 2: 2, 4: 4}  # C3D parameter types: char, byte, int16, float
_MAX_RECORDS = 50_000
_MAX_DIMS = 7
# Parameters ezc3d interprets, by the kind of value it expects: a text where it wants a number
# (or the reverse) made it crash in fuzzing, so such files are refused first.
NUMERIC_PARAMS = {
    "POINT": {"USED", "SCALE", "RATE", "FRAMES", "DATA_START"},
    "ANALOG": {"USED", "RATE", "GEN_SCALE", "SCALE", "OFFSET", "BITS"},
    "ROTATION": {"USED", "DATA_START", "RATE", "RATIO"},
    "TRIAL": {"ACTUAL_START_FIELD", "ACTUAL_END_FIELD"},
    "EVENT": {"USED", "TIMES"},
}
_TEXT_PARAMS = {
    "POINT": {"LABELS", "DESCRIPTIONS", "UNITS"},
    "ANALOG": {"LABELS", "DESCRIPTIONS", "UNITS", "FORMAT"},
    "ROTATION": {"LABELS", "DESCRIPTIONS"},
    "EVENT": {"LABELS", "CONTEXTS", "DESCRIPTIONS"},
}
_INDEX_PARAMS = {"USED", "DATA_START", "RATIO"}  # read as one integer: must hold one


@dataclass(frozen=True)
class ParamRecord:
    kind: int  # -1 char, 1 byte, 2 int16, 4 float
    count: int
    first_int: int | None  # the first value of an int16 parameter
    words: tuple[int, ...] = ()  # its first two values as unsigned 16-bit words
    # the values as ezc3d gives them: strings for text (one per column of a 2-D array),
    # else a flat array (int for byte and int16, float)
    value: Any = None


def parameter_records(
    path: Path, section: bytes, processor: int
) -> dict[tuple[str, str], ParamRecord]:
    """Walk the parameter records, checking each lies inside the section: (group, name) -> record.

    Why: on random bytes behind a plausible header, ezc3d follows whatever lengths and
    dimensions it finds and tries to allocate gigabytes (``std::bad_alloc`` at best, a
    swapping machine at worst), or crashes. Every record is checked to lie inside the
    parameter section, and to end before the next one starts, before ezc3d may read it.
    """
    end = len(section)
    endian = _PROCESSOR_ENDIAN[processor]

    def corrupt(pos: int, what: str) -> ReaderError:
        return ReaderError(
            f"{path}: corrupt C3D parameter section: {what} (record at byte {pos} of "
            f"{end}); the file is damaged or not a C3D"
        )

    pos = 4  # after the section's own 4-byte header
    groups: dict[int, str] = {}
    params: list[tuple[int, str, ParamRecord]] = []
    for _ in range(_MAX_RECORDS):
        if pos + 2 > end:
            break
        n_name = abs(struct.unpack("b", section[pos : pos + 1])[0])
        if n_name == 0:
            break
        group_id = struct.unpack("b", section[pos + 1 : pos + 2])[0]
        name_end = pos + 2 + n_name
        if name_end + 3 > end:
            raise corrupt(pos, "a record runs past the end of the section")
        name = section[pos + 2 : name_end].decode("ascii", errors="replace").upper()
        label = repr(name[:20])
        (offset,) = struct.unpack(endian + "h", section[name_end : name_end + 2])
        body = name_end + 2
        if group_id < 0:
            desc_end = body + 1 + section[body]
            groups[-group_id] = name
        else:
            if body + 2 > end:
                raise corrupt(pos, f"parameter {label} runs past the section's end")
            kind = struct.unpack("b", section[body : body + 1])[0]
            if kind not in _PARAM_SIZES:
                raise corrupt(pos, f"parameter {label} has unknown data type {kind}")
            n_dims = section[body + 1]
            if n_dims > _MAX_DIMS:
                raise corrupt(pos, f"parameter {label} has {n_dims} dimensions (at most 7)")
            dims = section[body + 2 : body + 2 + n_dims]
            data_at = body + 2 + n_dims
            count = int(np.prod(list(dims))) if n_dims else 1
            data_end = data_at + count * _PARAM_SIZES[kind]
            if data_end + 1 > end or len(dims) != n_dims:
                raise corrupt(pos, f"parameter {label} claims {count} values, past the end")
            desc_end = data_end + 1 + section[data_end]
            first = None
            words: tuple[int, ...] = ()
            if kind == 2 and count >= 1:
                n_words = min(count, 2)
                words = struct.unpack(
                    f"{endian}{n_words}H", section[data_at : data_at + 2 * n_words]
                )
                first = words[0]
            value = _decoded_values(section[data_at:data_end], kind, list(dims), count, processor)
            params.append((group_id, name, ParamRecord(kind, count, first, words, value)))
        if desc_end > end:
            raise corrupt(pos, f"the description of {label} runs past the section's end")
        if offset == 0:
            break
        nxt = name_end + offset
        if offset < 0 or nxt < desc_end or nxt > end:
            raise corrupt(pos, f"the offset after {label} does not point to the next record")
        pos = nxt
    out = {(groups.get(g, f"#{g}"), n): r for g, n, r in params}
    for (group, name), rec in out.items():
        wants_text = name in _TEXT_PARAMS.get(group, ())
        wants_number = name in NUMERIC_PARAMS.get(group, ())
        if (wants_text and rec.kind != -1) or (wants_number and rec.kind == -1):
            kind = "text" if wants_text else "a number"
            raise ReaderError(
                f"{path}: corrupt C3D: parameter {group}:{name} should be {kind}, "
                f"has type {rec.kind}"
            )
        if wants_number and name in _INDEX_PARAMS and rec.count < 1:
            raise ReaderError(f"{path}: corrupt C3D: parameter {group}:{name} has no value")
    return out


def _decoded_values(raw: bytes, kind: int, dims: list[int], count: int, processor: int) -> Any:
    """A parameter's values as ezc3d gives them: text as a list of strings (a 2-D char array
    is one string per column, trailing blanks stripped), numbers as a flat array."""
    if kind == -1:
        width = dims[0] if dims else 1
        n = int(np.prod(dims[1:])) if len(dims) > 1 else 1
        cols = [raw[i * width : (i + 1) * width] for i in range(n)]
        return [c.decode("utf-8", errors="surrogateescape").rstrip(" \x00") for c in cols]
    if kind == 4:
        flat: NDArray[Any] = _floats(raw, processor).astype(np.float64)
    else:
        endian = _PROCESSOR_ENDIAN[processor]
        flat = np.frombuffer(raw, dtype=endian + ("i2" if kind == 2 else "i1")).astype(np.int64)
    # stored first dimension fastest; ezc3d's arrays are shaped by the dimensions
    return flat.reshape(dims, order="F") if len(dims) > 1 and flat.size else flat


def _floats(raw: bytes, processor: int) -> NDArray[np.float32]:
    """Stored 4-byte floats in the processor's format, vectorised :func:`_stored_float`."""
    if processor == 86:
        return np.frombuffer(raw, dtype=">f4").astype(np.float32)
    if processor == 85:  # DEC (VAX F): 16-bit words swapped, exponent biased by 2 more
        halves = np.frombuffer(raw, dtype="<u2").reshape(-1, 2)[:, ::-1].copy()
        return halves.view("<f4").ravel() / np.float32(4.0)
    return np.frombuffer(raw, dtype="<f4")


def ezc3d_like(header: RawHeader) -> dict[str, dict[str, dict[str, Any]]]:
    """The parameters in the shape of ezc3d's ``c3d["parameters"]``: group -> name ->
    ``{"type", "value"}``, for files ezc3d must not read."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for (group, name), rec in header.params.items():
        out.setdefault(group, {})[name] = {"type": rec.kind, "value": rec.value}
    return out


def _first_number(header: RawHeader, group: str, name: str) -> float | None:
    rec = header.params.get((group, name))
    if rec is None or rec.kind == -1 or rec.count < 1:
        return None
    v = float(np.ravel(rec.value)[0])
    return v if math.isfinite(v) else None


# Numeric parameters ezc3d reads a first value of (others, like ANALOG:BITS, ezc3d itself
# writes with no value when there is no analog data).
_NEEDS_A_VALUE = (("POINT", "RATE"), ("POINT", "SCALE"), ("POINT", "FRAMES"), ("ANALOG", "RATE"))


def ezc3d_unsafe(header: RawHeader) -> str | None:
    """Why ezc3d must not read this file, or None when it may.

    Each reason was met in files like real labs write (an outside audit, 2026-12-25):
    ezc3d crashed the process on analog channels without their scales or offsets and on
    numeric parameters stored with no value; read frames at the wrong stride, markers
    1-2 m off and no word said, when the analog layout of the parameters disagreed with
    the header's samples per frame; refused MIPS files and a float ``POINT:FRAMES``; and
    read integer data as floats without ``POINT:SCALE``. The data block itself says how
    it is laid out (the header), so those files are read here instead.
    """
    if header.processor == 86:
        return "does not read MIPS (big-endian) files"
    frames = header.params.get(("POINT", "FRAMES"))
    if frames is not None and frames.kind == 4:
        return "refuses POINT:FRAMES stored as a float"
    for group, name in _NEEDS_A_VALUE:
        rec = header.params.get((group, name))
        if rec is not None and rec.count < 1:
            return f"crashes on {group}:{name} stored with no value"
    for group in ("POINT", "ANALOG"):
        rec = header.params.get((group, "RATE"))
        if rec is not None and rec.kind == 4 and not np.isfinite(np.ravel(rec.value)).all():
            return f"fails on a {group}:RATE that is not a number"
    if not header.is_float and header.params.get(("POINT", "SCALE")) is None:
        return "reads integer data as floats when POINT:SCALE is missing"
    used = _first_number(header, "ANALOG", "USED")
    if header.n_analog_words == 0 and not used:
        return None
    if not used:
        return (
            f"ignores the header's {header.n_analog_words} analog samples per frame "
            "without ANALOG:USED, and reads the frames at the wrong stride"
        )
    for name in ("SCALE", "OFFSET"):
        rec = header.params.get(("ANALOG", name))
        if rec is None or rec.count < used:
            return f"crashes on {int(used)} analog channels without ANALOG:{name} for each"
    a_rate = _first_number(header, "ANALOG", "RATE")
    p_rate = _first_number(header, "POINT", "RATE") or header.rate
    if a_rate is None or not p_rate or a_rate <= 0:
        return "reads analog channels at the wrong stride without ANALOG:RATE"
    if round(used * a_rate / p_rate) != header.n_analog_words:
        return (
            f"reads the frames at the wrong stride: the header has {header.n_analog_words} "
            f"analog samples per frame, ANALOG:USED {int(used)} at ANALOG:RATE {a_rate:g} Hz "
            f"(points at {p_rate:g} Hz) make {used * a_rate / p_rate:g}"
        )
    return None


PADDED = "no parameter gives the count: the whole frames the data block holds"


@dataclass(frozen=True)
class FrameCount:
    """How many frames a take holds (``n``), and how that was found."""

    n: int
    listed: int  # what the header's frame range (or an int16 POINT:FRAMES) says
    how: str | None = None  # where ``n`` came from when it is more than ``listed``
    sure: int = 0  # frames that are surely frames: trailing all-zero frames past these are
    # only the last block's padding (with ``how`` PADDED; else ``n``)

    @property
    def padded(self) -> bool:
        return self.how == PADDED


def frame_count(path: Path, header: RawHeader) -> FrameCount:
    """How many frames the take holds, and where the count came from.

    A take longer than 65535 frames has no room in the header: C3D.org's advice to writers
    is ``POINT:FRAMES`` as a float (or ``POINT:LONG_FRAMES``), Vicon writes
    ``TRIAL:ACTUAL_START_FIELD``/``ACTUAL_END_FIELD``, ezc3d (and :func:`write_c3d` before it
    added the TRIAL words) none of them, and some writers let the header's last frame wrap
    past 65535. A declared count larger than the header's is used when the data block
    holds it (a TRIAL range the block does not hold is stale: a tool cropped the take and
    rewrote only the header); with a saturated header (last frame 65535) and no count, the
    whole frames in the data block are the take, less trailing all-zero frames that are
    only the last block's padding (:func:`read_point_block`).
    """
    counted = header.n_frames
    held = header.held_frames
    listed = header.params.get(("POINT", "FRAMES"))
    if listed is not None and listed.kind != 4 and listed.first_int is not None:
        # the standard count, ezc3d's too (a take starting at header frame 65535 has no
        # room for its range in the header): taken where the data block holds it
        if counted < listed.first_int <= held:
            counted = listed.first_int
    declared: list[tuple[int, str]] = []
    for name in ("FRAMES", "LONG_FRAMES"):
        v = _first_number(header, "POINT", name)
        rec = header.params.get(("POINT", name))
        if v is not None and rec is not None and (rec.kind == 4 or name == "LONG_FRAMES"):
            declared.append((int(v), f"POINT:{name}"))
    first, last = header.trial_start, header.trial_end
    if first is not None and last is not None and last >= first:
        declared.append((last - first + 1, "TRIAL:ACTUAL_START_FIELD/ACTUAL_END_FIELD"))
    saturated = header.last_frame >= MAX_HEADER_FRAME
    for count, source in declared:
        if count <= counted:
            continue
        if count <= held:
            return FrameCount(count, counted, f"{source} says {count}", count)
        if saturated:
            raise ReaderError(
                f"{path}: truncated C3D: {source} declares {count} frames but the data "
                f"block holds only {held} whole frames"
            )
    if saturated and held > counted:  # perhaps only the padding: read_point_block trims it
        return FrameCount(held, counted, PADDED, max(counted, header.fewest_frames))
    return FrameCount(counted, counted, None, counted)


def point_scale(header: RawHeader) -> float:
    """What an integer coordinate is multiplied by: ``POINT:SCALE``'s size, else the
    header's scale word."""
    v = _first_number(header, "POINT", "SCALE")
    scale = abs(v) if v is not None else abs(header.scale)
    return scale if math.isfinite(scale) and scale > 0 else 1.0


def read_point_block(
    path: Path, header: RawHeader, count: int, *, sure: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The first ``count`` frames of points straight from the data block, laid out as ezc3d
    gives them: points ``(4, n_points, count)`` in file units and residuals ``(1, n_points,
    count)``, -1 where the sample is flagged invalid and 0 elsewhere (the reader only needs
    the flag, and ezc3d's residual sizes do not follow the standard on every file).

    Each frame is ``4 * n_points`` words (x, y, z and a residual word, negative for an
    invalid sample, whose coordinates become NaN as ezc3d makes them) followed by the
    frame's analog samples, skipped. Float words are already in file units; integer words
    are multiplied by :func:`point_scale`. With ``sure`` (a frame count taken from the
    file's size: :class:`FrameCount`) trailing all-zero frames past the first ``sure`` are
    dropped as the last block's padding.
    """
    per_frame = 4 * header.n_points + header.n_analog_words
    word = 4 if header.is_float else 2
    n_words = count * per_frame
    with path.open("rb") as f:
        f.seek(header.data_offset)
        raw = f.read(n_words * word)
    if len(raw) < n_words * word:
        raise ReaderError(
            f"{path}: truncated C3D: {count} frames expected, the data block ends after "
            f"{len(raw) // max(per_frame * word, 1)}"
        )
    if header.is_float:
        words: NDArray[Any] = _floats(raw, header.processor)
    else:
        words = np.frombuffer(raw, dtype=_PROCESSOR_ENDIAN[header.processor] + "i2")
    frames = words.reshape(count, per_frame)
    if sure is not None and count > sure:
        tail = frames[sure:].any(axis=1)
        count = max(sure + (int(np.flatnonzero(tail)[-1]) + 1 if tail.any() else 0), 1)
        frames = frames[:count]
    pts = frames[:, : 4 * header.n_points].reshape(count, header.n_points, 4)
    xyz = pts[..., :3].astype(np.float64) * (1.0 if header.is_float else point_scale(header))
    invalid = pts[..., 3] < 0  # float files store the word as a float
    xyz[invalid] = np.nan
    residual = np.where(invalid, -1.0, 0.0)
    points = np.concatenate([xyz, residual[..., None]], axis=2).transpose(2, 1, 0)
    return np.ascontiguousarray(points), np.ascontiguousarray(residual.T[None])
