"""Record a live bonestream or capture stream (ZeroMQ or OSC) into a recording file.

:class:`Recorder` is the transport-free core: hand it what a socket delivered
(:meth:`Recorder.handle_zmq`, :meth:`Recorder.handle_osc`) and it validates, counts and
writes. :func:`record_zmq` and :func:`record_osc` are the socket loops around it, used by
``bonestream record``; they stop on a ``stop`` event (the command sets it on Ctrl-C and
SIGTERM), after ``duration_s`` or after ``max_frames``, and always finish the file.

Malformed input (not two frames, not one of our topics, a payload that does not decode,
a topic that does not match its payload) is counted and skipped, never fatal: a recorder
that dies on one bad sender loses the take. Payloads are stored exactly as received.

"Frames" means ``markers`` messages if any were recorded, else ``pose`` messages.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import zmq

from replay_tools.recording import RecordingWriter
from service import osc_codec
from service import protocol as P

__all__ = ["Recorder", "RecorderStats", "record_osc", "record_zmq"]


@dataclass
class RecorderStats:
    """Counters a recorder shows once a second and returns at the end."""

    messages: int = 0
    frames: int = 0
    malformed: int = 0
    ignored: int = 0
    rate_hz: float = 0.0
    elapsed_s: float = 0.0
    last_error: str = ""
    by_kind: dict[str, int] = field(default_factory=dict)


class Recorder:
    """Validate incoming messages and write them to a :class:`RecordingWriter`.

    ``kinds`` limits what is recorded (``None``: everything), ``stage`` the stage (``None``:
    all). ``osc_stage``/``osc_rate`` label OSC input, which carries neither.
    """

    def __init__(
        self,
        writer: RecordingWriter,
        *,
        kinds: Iterable[str] | None = None,
        stage: str | None = None,
        osc_stage: str = P.DEFAULT_STAGE,
        osc_rate: float | None = None,
    ) -> None:
        self.writer = writer
        self.kinds = None if kinds is None else frozenset(kinds)
        for k in self.kinds or ():
            P.topic(P.DEFAULT_STAGE, k)  # raises ValueError for an unknown kind
        self.stage = stage
        self.osc_stage = osc_stage
        self.osc_rate = osc_rate
        self.stats = RecorderStats()
        self._labels: dict[str, None] = {}
        self._last_ids: tuple[str, ...] | None = None
        self._rate: float | None = None
        self._osc_seq = 0
        self._t_start = time.monotonic()

    def _wanted(self, stage: str, kind: str) -> bool:
        return (self.kinds is None or kind in self.kinds) and (
            self.stage is None or stage == self.stage
        )

    def _bad(self, why: str) -> None:
        self.stats.malformed += 1
        self.stats.last_error = why

    def _note(self, msg: P.Message) -> None:
        st = self.stats
        st.messages += 1
        st.by_kind[msg.kind] = st.by_kind.get(msg.kind, 0) + 1
        if isinstance(msg, P.Markers):
            if msg.ids is not self._last_ids:  # decoded frames share one tuple: cheap
                self._last_ids = msg.ids
                for label in msg.ids:
                    self._labels.setdefault(label)
            if self._rate is None and msg.rate is not None:
                self._rate = msg.rate
        st.frames = st.by_kind.get("markers") or st.by_kind.get("pose", 0)

    def handle_zmq(self, parts: list[bytes], now_ns: int) -> None:
        """One multipart message ``[topic, payload]`` received at ``now_ns``."""
        if len(parts) != 2:
            self._bad(f"expected [topic, payload], got {len(parts)} frames")
            return
        topic_b, payload = parts
        try:
            stage, kind = P.parse_topic(topic_b)
        except P.ProtocolError as exc:
            self._bad(str(exc))
            return
        if not self._wanted(stage, kind):
            self.stats.ignored += 1
            return
        try:
            msg = P.decode(payload)
        except P.ProtocolError as exc:
            self._bad(str(exc))
            return
        if msg.kind != kind or msg.stage != stage:
            self._bad(f"topic {topic_b!r} carries a {msg.kind} message of stage {msg.stage!r}")
            return
        self.writer.write(P.topic(stage, kind), payload, now_ns, msg.t_pub)
        self._note(msg)

    def handle_osc(self, dgram: bytes, now_ns: int) -> None:
        """One UDP datagram received at ``now_ns``: its markers frames become PROTOCOL.md
        ``markers`` messages (``t_pub`` = receive time, ``stage``/``rate`` from settings)."""
        try:
            frames = osc_codec.decode_markers_packet(
                dgram, stage=self.osc_stage, seq=self._osc_seq, t_pub=now_ns
            )
        except P.ProtocolError as exc:
            self._bad(str(exc))
            return
        if not frames:
            self.stats.ignored += 1
        self._osc_seq += len(frames)
        topic = P.topic(self.osc_stage, "markers")
        for m in frames:
            if self.osc_rate is not None:
                m = replace(m, rate=self.osc_rate)
            self.writer.write(topic, P.encode(m), now_ns, now_ns)
            self._note(m)

    def summary(self) -> dict[str, Any]:
        """What the recording's ``bonestream.summary`` metadata says about the input."""
        return {
            "labels": list(self._labels),
            "rate": "" if self._rate is None else repr(self._rate),
            "frames": str(self.stats.frames),
            "malformed": str(self.stats.malformed),
            "ignored": str(self.stats.ignored),
        }


class _Loop:
    """Stop conditions, idle flushing and the once-a-second progress callback."""

    def __init__(
        self,
        rec: Recorder,
        stop: threading.Event | None,
        duration_s: float | None,
        max_frames: int | None,
        progress: Callable[[RecorderStats], None] | None,
    ) -> None:
        self.rec = rec
        self.stop = stop
        self.t0 = time.monotonic()
        self.deadline = None if duration_s is None else self.t0 + duration_s
        self.max_frames = max_frames
        self.progress = progress
        self.next_report = self.t0 + 1.0
        self.frames_at_report = 0

    def done(self) -> bool:
        now = time.monotonic()
        st = self.rec.stats
        st.elapsed_s = now - self.t0
        if now >= self.next_report:
            span = now - (self.next_report - 1.0)
            st.rate_hz = (st.frames - self.frames_at_report) / span
            self.frames_at_report = st.frames
            self.next_report = now + 1.0
            if self.progress is not None:
                self.progress(st)
        self.rec.writer.flush_if_due()
        return (
            (self.stop is not None and self.stop.is_set())
            or (self.deadline is not None and now >= self.deadline)
            or (self.max_frames is not None and st.frames >= self.max_frames)
        )


def record_zmq(
    address: str,
    writer: RecordingWriter,
    *,
    pull: bool = False,
    kinds: Iterable[str] | None = None,
    stage: str | None = None,
    duration_s: float | None = None,
    max_frames: int | None = None,
    stop: threading.Event | None = None,
    progress: Callable[[RecorderStats], None] | None = None,
    on_ready: Callable[[str], None] | None = None,
    context: zmq.Context[Any] | None = None,
) -> Recorder:
    """Record from a ZeroMQ SUB (connect to ``address``) or, with ``pull``, a bound PULL.

    The SUB subscribes to ``mocap/v1/{stage}/{kind}`` for each kind (or the stage's or the
    whole ``mocap/v1/`` prefix). Its receive high-water mark is unlimited: a recorder must
    rather use memory than drop a frame while the disk is slow. Returns the recorder; the
    caller closes ``writer`` (with ``recorder.summary()``).
    """
    kinds = None if kinds is None else list(kinds)
    rec = Recorder(writer, kinds=kinds, stage=stage)
    ctx = context or zmq.Context.instance()
    sock = ctx.socket(zmq.PULL if pull else zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, 0)
    sock.setsockopt(zmq.LINGER, 0)
    try:
        if pull:
            sock.bind(address)
            endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        else:
            if stage is not None and kinds is not None:
                prefixes = [P.topic(stage, k) for k in kinds]
            else:
                prefixes = [P.topic_prefix(stage)]
            for prefix in prefixes:
                sock.setsockopt(zmq.SUBSCRIBE, prefix.encode())
            sock.connect(address)
            endpoint = address
    except zmq.ZMQError as exc:
        sock.close()
        raise OSError(f"cannot {'bind' if pull else 'connect'} {address}: {exc}") from exc
    loop = _Loop(rec, stop, duration_s, max_frames, progress)
    if on_ready is not None:
        on_ready(endpoint)
    try:
        while not loop.done():
            if not sock.poll(50, zmq.POLLIN):
                continue
            # Drain what is queued before checking the clock again, but not forever: the
            # stop conditions (--frames) must be seen between messages.
            for _ in range(1000):
                try:
                    parts = sock.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                rec.handle_zmq(parts, time.time_ns())
                if max_frames is not None and rec.stats.frames >= max_frames:
                    break
    finally:
        sock.close()
    return rec


def record_osc(
    port: int,
    writer: RecordingWriter,
    *,
    host: str = "127.0.0.1",
    stage: str = P.DEFAULT_STAGE,
    rate: float | None = None,
    duration_s: float | None = None,
    max_frames: int | None = None,
    stop: threading.Event | None = None,
    progress: Callable[[RecorderStats], None] | None = None,
    on_ready: Callable[[str], None] | None = None,
) -> Recorder:
    """Record OSC ``/bonestream/markers`` datagrams received on UDP ``host:port``.

    ``port=0`` picks a free port (``on_ready`` gets the address). The socket's receive
    buffer is enlarged to 4 MiB so a burst does not overflow it while the recorder writes.
    """
    rec = Recorder(writer, kinds=["markers"], osc_stage=stage, osc_rate=rate)
    if not 0 <= port < 65536:
        raise OSError(f"cannot listen for OSC on {host}:{port}: a UDP port is 0-65535")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        sock.bind((host, port))
    except OSError as exc:  # in use, or a host that is not this machine's
        sock.close()
        why = exc.strerror or str(exc)
        raise OSError(f"cannot listen for OSC on {host}:{port}: {why}") from exc
    sock.setblocking(False)
    bound = sock.getsockname()
    loop = _Loop(rec, stop, duration_s, max_frames, progress)
    if on_ready is not None:
        on_ready(f"udp://{bound[0]}:{bound[1]}")
    try:
        while not loop.done():
            ready, _, _ = select.select([sock], [], [], 0.05)
            if not ready:
                continue
            for _ in range(1000):
                try:
                    dgram = sock.recv(65536)
                except BlockingIOError:
                    break
                rec.handle_osc(dgram, time.time_ns())
                if max_frames is not None and rec.stats.frames >= max_frames:
                    break
    finally:
        sock.close()
    return rec
