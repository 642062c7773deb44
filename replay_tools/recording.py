"""The bonestream recording format: PROTOCOL.md messages in an MCAP file.

Layout
------
* One MCAP channel per topic ``mocap/v1/{stage}/{kind}``; message encoding ``msgpack``, no
  schema (the payload is self-describing and specified by PROTOCOL.md). Channel metadata
  names the ``stage``, ``kind`` and ``protocol`` version.
* Each MCAP message is one PROTOCOL.md payload, byte for byte as it was received (a
  recording is evidence: it must not be re-encoded). ``log_time`` is the receive time
  (ns, recorder's wall clock), ``publish_time`` the message's ``t_pub``.
* A ``bonestream`` metadata record at the start (format, protocol, source, rate, labels,
  stage, start time) and a ``bonestream.summary`` one at the end (message counts, labels and
  rate seen, malformed inputs). Values are strings (MCAP's rule); lists are JSON.

Crash safety
------------
Messages go into small zstd chunks (by default closed every 0.5 s of wall clock or 256 KiB,
whichever comes first) and every closed chunk is written through to the OS at once, so a
recorder killed with ``kill -9`` loses at most the chunk in progress. Such a file has no
summary or footer. :func:`read_messages` therefore never uses the summary: it reads records
sequentially from the start and stops cleanly at the first incomplete record; a complete
chunk that fails its CRC is skipped (and reported by :func:`scan_recording`) rather than
abandoning the rest of the take. ``fsync=True`` also survives a power cut, at the cost of a
disk flush per chunk.
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import time
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from replay_tools.errors import RecordingError, SeveralStagesError
from replay_tools.take import Take
from service import protocol as P

__all__ = [
    "FORMAT",
    "MESSAGE_ENCODING",
    "RecordingInfo",
    "RecordingWriter",
    "read_messages",
    "read_metadata",
    "read_take",
    "scan_recording",
    "write_take",
]

FORMAT = "bonestream.recording"
FORMAT_VERSION = 1
MESSAGE_ENCODING = "msgpack"
PROFILE = "bonestream"
_MAGIC = b"\x89MCAP0\r\n"
# A record longer than this is taken as a corrupt length field, not a real record.
_RECORD_LIMIT = 1 << 30


def _jsonable(x: Any) -> str:
    return x if isinstance(x, str) else json.dumps(x)


class RecordingWriter:
    """Write PROTOCOL.md messages to a crash-safe MCAP recording.

    Use as a context manager; leaving the block (also by an exception) finishes the file
    with its summary and footer. Not thread-safe: one recorder owns one writer.

    Parameters
    ----------
    path : output file (overwritten).
    source : where the messages come from (an address, a file), for the metadata.
    rate, labels, stage : what is known up front (the summary records what was seen).
    metadata : extra string key/values for the ``bonestream`` metadata record.
    chunk_seconds, chunk_bytes : close the chunk in progress after this much wall-clock
        time since its first message or this many payload bytes; each closed chunk is
        written through to the OS. They bound what a crash can lose.
    fsync : also ``os.fsync`` after each chunk (survives power loss, not only a killed
        process).
    compress : zstd-compress chunks (marker streams shrink roughly 2x).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        source: str = "",
        rate: float | None = None,
        labels: Iterable[str] = (),
        stage: str | None = None,
        metadata: Mapping[str, Any] | None = None,
        chunk_seconds: float = 0.5,
        chunk_bytes: int = 256 * 1024,
        fsync: bool = False,
        compress: bool = True,
        open_now: bool = True,
    ) -> None:
        self.path = Path(path)
        self._chunk_seconds = chunk_seconds
        self._chunk_bytes = chunk_bytes
        self._fsync = fsync
        self._compress = compress
        self._meta: dict[str, str] = {
            "format": FORMAT,
            "format_version": str(FORMAT_VERSION),
            "protocol": str(P.PROTOCOL_VERSION),
            "source": source,
            "rate": "" if rate is None else repr(float(rate)),
            "labels": json.dumps(list(labels)),
            "stage": stage or "",
        }
        for k, v in (metadata or {}).items():
            self._meta[str(k)] = _jsonable(v)
        self._f: IO[bytes] | None = None
        self._w: Writer | None = None
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self._pending = 0
        self._chunk_t0: float | None = None
        self._closed = False
        if open_now:
            self.open()

    def open(self) -> None:
        """Create the file (overwriting ``path``) and write the header and metadata; the
        first :meth:`write` does it when nobody did.

        Why not always in the constructor: ``bonestream record`` makes its writer before it
        binds its input, and a bind that failed (address in use) had already emptied the
        file ``--out`` named, a recording someone may have wanted. It opens the file once
        the input is bound (``open_now=False``).
        """
        if self._w is not None:
            return
        if self._closed:
            raise RecordingError(f"{self.path}: recording already closed")
        try:
            self._f = open(self.path, "wb")
        except OSError as exc:  # a directory, or one we may not write in
            raise OSError(f"cannot write {self.path}: {exc.strerror or exc}") from exc
        # mcap's own size trigger only closes a chunk into a buffer; ours also writes it
        # through, so give mcap a limit it will never reach first.
        self._w = Writer(
            self._f,
            chunk_size=max(4 * self._chunk_bytes, 1 << 20),
            compression=CompressionType.ZSTD if self._compress else CompressionType.NONE,
        )
        self._w.start(profile=PROFILE, library=f"bonestream ({LIBRARY_IDENTIFIER})")
        self._w.add_metadata("bonestream", {**self._meta, "started_ns": str(time.time_ns())})
        self._sync()

    def _writer(self) -> Writer:
        self.open()
        assert self._w is not None
        return self._w

    # -------------------------------------------------------------- writing
    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            stage, kind = P.parse_topic(topic)  # a recording holds only our topics
            ch = self._writer().register_channel(
                topic=topic,
                message_encoding=MESSAGE_ENCODING,
                schema_id=0,
                metadata={"stage": stage, "kind": kind, "protocol": str(P.PROTOCOL_VERSION)},
            )
            self._channels[topic] = ch
            self._seq[ch] = 0
        return ch

    def write(
        self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one payload on ``topic`` (``mocap/v1/{stage}/{kind}``).

        ``log_time_ns`` is when it was received; ``publish_time_ns`` (default: the log time)
        the sender's ``t_pub``. Negative times are stored as 0 (MCAP times are unsigned).
        Raises :class:`service.protocol.ProtocolError` for a topic that is not ours.
        """
        if self._closed:
            raise RecordingError(f"{self.path}: recording already closed")
        ch = self._channel(topic)
        seq = self._seq[ch]
        self._seq[ch] = seq + 1
        log_time = max(0, log_time_ns)
        pub = log_time if publish_time_ns is None else max(0, publish_time_ns)
        self._writer().add_message(ch, log_time, bytes(payload), pub, seq & 0xFFFFFFFF)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self._pending += len(payload) + 31
        if self._chunk_t0 is None:
            self._chunk_t0 = time.monotonic()
        if self._pending >= self._chunk_bytes:
            self.flush()
        else:
            self.flush_if_due()

    def write_message(self, msg: P.Message, log_time_ns: int, payload: bytes | None = None) -> None:
        """Append a decoded message; ``payload`` is its received bytes (encoded if None)."""
        data = P.encode(msg) if payload is None else payload
        self.write(P.topic(msg.stage, msg.kind), data, log_time_ns, msg.t_pub)

    def flush_if_due(self) -> None:
        """Close the chunk in progress if it is older than ``chunk_seconds``.

        A recorder calls this while idle too, so the last messages before a quiet spell
        reach the disk without waiting for the next message.
        """
        t0 = self._chunk_t0
        if t0 is not None and time.monotonic() - t0 >= self._chunk_seconds:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and write it through to the OS (and disk if fsync)."""
        if self._chunk_t0 is None or self._w is None:
            return
        self._w.flush()
        self._pending = 0
        self._chunk_t0 = None
        self._sync()

    def _sync(self) -> None:
        if self._f is None:
            return
        self._f.flush()
        if self._fsync:
            os.fsync(self._f.fileno())

    @property
    def messages_written(self) -> int:
        return sum(self.counts.values())

    def count(self, kind: str) -> int:
        """Messages written of one kind, over all stages."""
        return sum(n for t, n in self.counts.items() if t.rsplit("/", 1)[-1] == kind)

    # -------------------------------------------------------------- closing
    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Write the summary metadata, the MCAP summary and footer, and close the file."""
        if self._closed:
            return
        w = self._writer()  # a recording of nothing is still a whole file
        self._closed = True
        try:
            meta = {"counts": json.dumps(self.counts), "finished_ns": str(time.time_ns())}
            for k, v in (summary or {}).items():
                meta[str(k)] = _jsonable(v)
            w.add_metadata("bonestream.summary", meta)
            w.finish()
            self._sync()
        finally:
            assert self._f is not None
            self._f.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None and self._w is None:
            self._closed = True  # failed before anything was written: ``path`` untouched
            return
        self.close()


# ------------------------------------------------------------------ reading


@dataclass
class RecordingInfo:
    """What a sequential scan of a recording found.

    ``complete`` is True when the footer was reached (the writer finished the file);
    ``stopped_at`` is the byte offset of the first incomplete record otherwise.
    ``skipped`` lists complete-looking records that could not be read (bad CRC, garbage).
    ``damaged`` is True when the scan stopped early in a file that ends with MCAP's closing
    magic: a finished file damaged at ``stopped_at``, not one whose recorder was killed.
    """

    path: str
    complete: bool = False
    stopped_at: int | None = None
    damaged: bool = False
    topics: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)


def _stream(body: bytes) -> ReadDataStream:
    """mcap's record parsers read from a ReadDataStream; a complete record is in memory."""
    return ReadDataStream(io.BytesIO(body))


_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_PRIVATE_OPCODES = 0x80  # MCAP leaves 0x80-0xFF to private records


def _scan(path: Path, info: RecordingInfo) -> Iterator[tuple[str, int, bytes]]:
    """Yield ``(topic, log_time, payload)`` in file order, filling ``info`` as it goes."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open recording: {exc}") from exc
    channels: dict[int, str] = {}
    try:
        magic = f.read(len(_MAGIC))
        if magic != _MAGIC:
            if len(magic) < len(_MAGIC) and _MAGIC.startswith(magic):
                raise RecordingError(f"{path}: recording is empty (the recorder wrote nothing)")
            raise RecordingError(f"{path}: not an MCAP file (bad magic bytes)")
        size = os.fstat(f.fileno()).st_size
        f.seek(max(size - len(_MAGIC), 0))
        closed = size >= 2 * len(_MAGIC) and f.read(len(_MAGIC)) == _MAGIC
        f.seek(len(_MAGIC))

        def stop(offset: int) -> None:
            info.stopped_at = offset
            info.damaged = closed  # it has its end: finished, then damaged here

        while True:
            offset = f.tell()
            head = f.read(9)
            if len(head) < 9:
                stop(offset)
                return
            opcode, length = struct.unpack("<BQ", head)
            if length > _RECORD_LIMIT:
                stop(offset)
                info.skipped.append(f"record at byte {offset} claims {length} bytes: stopped")
                return
            body = f.read(length)
            if len(body) < length:
                stop(offset)
                return
            if opcode == Opcode.FOOTER:
                info.complete = True
                return
            try:
                records: list[Any]
                if opcode == Opcode.CHUNK:
                    records = breakup_chunk(Chunk.read(_stream(body)), validate_crc=True)
                elif opcode == Opcode.MESSAGE:
                    records = [Message.read(_stream(body), length)]
                elif opcode == Opcode.CHANNEL:
                    records = [Channel.read(_stream(body))]
                elif opcode == Opcode.METADATA:
                    records = [Metadata.read(_stream(body))]
                else:
                    if opcode < _PRIVATE_OPCODES and opcode not in _KNOWN_OPCODES:
                        # no writer makes these: a damaged byte (a chunk had vanished so)
                        info.skipped.append(
                            f"record at byte {offset} has opcode 0x{opcode:02x}, which MCAP "
                            f"does not define: {length} bytes skipped (a damaged file?)"
                        )
                    continue
            except (McapError, ValueError, struct.error, zlib.error, UnicodeDecodeError) as exc:
                # zstandard raises its own ZstdError (a subclass of Exception only).
                info.skipped.append(f"record at byte {offset}: {type(exc).__name__}: {exc}")
                continue
            except Exception as exc:
                if type(exc).__name__ != "ZstdError":
                    raise
                info.skipped.append(f"chunk at byte {offset}: {exc}")
                continue
            for rec in records:
                if isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic is None:
                        info.skipped.append(f"message on unknown channel {rec.channel_id}")
                        continue
                    info.topics[topic] = info.topics.get(topic, 0) + 1
                    yield topic, rec.log_time, rec.data
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Metadata):
                    info.metadata.setdefault(rec.name, {}).update(rec.metadata)
    finally:
        f.close()


def _topic_filter(topics: Iterable[str] | None) -> Any:
    if topics is None:
        return None
    full = {t for t in topics if "/" in t}
    kinds = {t for t in topics if "/" not in t}

    def keep(topic: str) -> bool:
        return topic in full or topic.rsplit("/", 1)[-1] in kinds

    return keep


def read_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, bytes]]:
    """``(topic, log_time_ns, payload)`` for every message, in file order.

    ``topics`` keeps only those topics; an entry without a slash is a kind (``"markers"``
    keeps the markers of every stage). Works on unfinished (truncated) recordings: reading
    stops cleanly at the first incomplete record.
    """
    keep = _topic_filter(topics)
    for topic, log_time, data in _scan(Path(path), RecordingInfo(str(path))):
        if keep is None or keep(topic):
            yield topic, log_time, data


def scan_recording(path: str | os.PathLike[str]) -> RecordingInfo:
    """Read the whole file once and report its topics, metadata and completeness."""
    info = RecordingInfo(str(path))
    for _ in _scan(Path(path), info):
        pass
    return info


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """The metadata records by name (``bonestream``, ``bonestream.summary`` if finished)."""
    return scan_recording(path).metadata


# ------------------------------------------------------------------ takes


def read_take(path: str | os.PathLike[str], stage: str | None = None) -> Take:
    """The ``markers`` channel of a recording as a :class:`Take`.

    Labels are the union of all marker ids in first-seen order; a marker absent from a
    frame (or sent with any coordinate NaN) is NaN in all three. Frame numbers are the
    original ones and ``times`` is ``t_src / 1e9``. ``stage`` picks the stage when the
    recording holds several. The rate is the messages' ``rate`` field, else the metadata's,
    else estimated from the times. Malformed payloads are skipped and counted in ``notes``.
    """
    p = Path(path)
    info = RecordingInfo(str(p))
    msgs: list[P.Markers] = []
    bad = 0
    stages: list[str] = []
    for topic, _log, data in _scan(p, info):
        if not topic.endswith("/markers"):
            continue
        try:
            m = P.decode_markers(data)
        except P.ProtocolError:
            bad += 1
            continue
        if m.stage not in stages:
            stages.append(m.stage)
        if stage is None or m.stage == stage:
            msgs.append(m)
    if stage is None and len(stages) > 1:
        raise SeveralStagesError(
            f"{p}: recording holds markers of stages {', '.join(stages)}; choose one"
        )
    if not msgs:
        what = f"stage {stage!r}" if stage is not None else "any stage"
        raise RecordingError(f"{p}: no markers messages for {what} in the recording")

    # Column per label, first-seen order. Frames of one source usually share one ids tuple
    # (the decoder caches it), so the lookup below is per distinct id list, not per frame.
    col: dict[str, int] = {}
    cols_of: dict[tuple[str, ...], np.ndarray] = {}
    for m in msgs:
        if m.ids not in cols_of:
            for label in m.ids:
                if label not in col:
                    col[label] = len(col)
            cols_of[m.ids] = np.array([col[label] for label in m.ids], np.intp)
    n_frames, n_labels = len(msgs), len(col)
    markers = np.full((n_frames, n_labels, 3), np.nan)
    rows_of: dict[tuple[str, ...], list[int]] = {}
    for i, m in enumerate(msgs):
        rows_of.setdefault(m.ids, []).append(i)
    for ids, rows in rows_of.items():  # one fancy-indexed copy per distinct id list
        markers[np.ix_(np.asarray(rows, np.intp), cols_of[ids])] = np.stack(
            [_seen_xyz(msgs[i]) for i in rows]
        )
    # A marker with any NaN coordinate was not seen: the take convention is all-NaN.
    markers[np.isnan(markers).any(axis=2)] = np.nan
    frames = np.fromiter((m.frame for m in msgs), np.int64, n_frames)
    t_src = np.fromiter((m.t_src for m in msgs), np.int64, n_frames)
    times = t_src / 1e9

    notes: list[str] = []
    rate = next((m.rate for m in msgs if m.rate is not None), None)
    if rate is None:
        meta_rate = info.metadata.get("bonestream", {}).get("rate", "")
        rate = float(meta_rate) if meta_rate else None
    if rate is None:
        rate = _estimate_rate(frames, t_src)
        notes.append(f"frame rate not recorded; estimated {rate:g} Hz from the frame times")
    if info.damaged:
        notes.append(
            f"recording is damaged at byte {info.stopped_at}: it was finished (it ends as "
            "a finished recording does) but cannot be read past there; read up to it"
        )
    elif not info.complete:
        notes.append(
            "recording was not finished (no footer, e.g. the recorder was killed); "
            f"read up to the last complete chunk (byte {info.stopped_at})"
        )
    if bad:
        notes.append(f"{bad} malformed markers messages skipped")
    notes.extend(info.skipped)
    if any(m.res is not None for m in msgs):
        notes.append(
            "marker residuals (res) are not part of a take and were dropped (markers sent "
            "with a negative residual read as not seen)"
        )
    return Take(
        markers=markers,
        labels=tuple(col),
        rate=float(rate),
        frames=frames,
        times=times,
        t_src_ns=t_src,
        notes=tuple(notes),
        source=str(p),
    )


def _seen_xyz(m: P.Markers) -> np.ndarray:
    """A frame's positions with the markers its source flagged as not seen (a negative
    ``res``, PROTOCOL.md) NaN: as the service reads them. Kept as sent, a marker frozen
    at its last position under ``res = -1`` had come back seen from ``convert`` and
    ``replay`` (an outside audit)."""
    if m.res is None or not (m.res < 0).any():
        return m.xyz
    out = np.array(m.xyz, np.float64)
    out[m.res < 0] = np.nan
    return out


def _estimate_rate(frames: np.ndarray, t_src: np.ndarray) -> float:
    """Median seconds per frame number step, snapped to a whole Hz when within 0.01 %.

    Snapping matters for OSC input, where the rate is not on the wire and ns-rounded times
    of a 120 Hz source give 119.99999 Hz.
    """
    df = np.diff(frames)
    dt = np.diff(t_src)
    ok = df > 0
    if not ok.any():
        return 120.0  # a single frame: nothing to estimate from; any positive rate will do
    period = float(np.median(dt[ok] / df[ok])) / 1e9
    if not (math.isfinite(period) and period > 0):
        return 120.0
    rate = 1.0 / period
    snapped = round(rate)
    return float(snapped) if snapped > 0 and abs(rate - snapped) < 1e-4 * rate else rate


def write_take(
    path: str | os.PathLike[str],
    take: Take,
    stage: str = P.DEFAULT_STAGE,
    *,
    source: str | None = None,
) -> None:
    """Write a take as a recording of ``markers`` messages, one per frame.

    Every frame carries all labels (NaN where not seen), the original frame numbers, and
    ``t_src`` (:meth:`Take.source_ns`: the recorded nanoseconds, exact, or ``round(times *
    1e9)``). Positions become float32, as on the wire (about 0.1 um
    resolution at 1 m). Nothing was sent or received, so ``t_pub``, ``log_time`` and
    ``publish_time`` are the wall clock at writing plus each frame's time after the
    earliest: PROTOCOL.md's ``t_pub`` is a wall-clock time, and MCAP viewers show the date
    (the frame times alone had read as January 1970). ``extra_points`` are not carried.
    """
    xyz = np.ascontiguousarray(take.markers, dtype=np.float32)
    xyz.flags.writeable = False
    t_src = take.source_ns()
    rel = t_src - (int(t_src.min()) if len(t_src) else 0) + time.time_ns()
    labels = tuple(take.labels)
    topic = P.topic(stage, "markers")
    with RecordingWriter(
        path,
        source=source if source is not None else take.source,
        rate=take.rate,
        labels=labels,
        stage=stage,
        metadata={"notes": list(take.notes)},
        chunk_seconds=math.inf,  # offline: chunk by size only
    ) as w:
        for i in range(take.n_frames):
            m = P.Markers(
                stage=stage,
                seq=i,
                frame=int(take.frames[i]),
                t_src=int(t_src[i]),
                t_pub=int(rel[i]),
                ids=labels,
                xyz=xyz[i],
                rate=take.rate,
            )
            w.write(topic, P.encode(m), int(rel[i]), int(rel[i]))
