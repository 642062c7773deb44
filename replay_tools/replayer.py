"""Replay a take as a live ``markers`` stream (ZeroMQ PUB/PUSH, OSC, or a Python callback).

The core is :class:`Replayer`: a take, a sender, a speed. ``run(stop_event)`` blocks (run it
in a thread; the service tests and ``bonestream demo`` do), ``run_async`` is the asyncio
flavour. Frames keep their original frame numbers and ``t_src`` (the take's times); only
``t_pub`` is the wall clock at sending.

Schedule
--------
The schedule is absolute: frame ``i`` is due at ``t0 + (t_i - t_first) / speed`` where
``t0`` is the start of the run. Sleeping "one period" per frame would accumulate every
oversleep into drift; with an absolute deadline a late frame is sent at once and the next
one is on time again. The thread sleeps until ``spin_s`` (0.3 ms) before the deadline, then
spins: ``time.sleep`` on Linux overshoots by 50-100 us, which alone would be a large part
of a 1 kHz period. Frames are never dropped to catch up; a replay that falls behind sends
as fast as it can until it is on time. ``fast=True`` sends without waiting at all.

Each frame's deadline and actual send time (``time.perf_counter``) are kept (the last
million) for jitter statistics: :meth:`ReplayStats.lateness_percentiles`.

Looping
-------
With ``loop=True`` every pass after the first shifts frame numbers by the take's frame
span and ``t_src`` by its duration plus one period, so a live consumer sees time and frame
numbers keep increasing instead of jumping back.
"""

from __future__ import annotations

import asyncio
import collections
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import zmq

from replay_tools.take import Take
from service import osc_codec
from service import protocol as P

__all__ = [
    "CallbackSender",
    "OscSender",
    "ReplayStats",
    "Replayer",
    "SendInterrupted",
    "Sender",
    "ZmqPubSender",
    "ZmqPushSender",
]


class SendInterrupted(Exception):
    """A send given up because the replay was told to stop while it waited for its peer;
    :meth:`Replayer.run` ends there, as it does between frames."""


class Sender(Protocol):
    """Where a replayer's frames go. ``t_pub`` is stamped by the replayer just before."""

    def send(self, m: P.Markers, t_pub: int) -> None: ...

    def close(self) -> None: ...


class _ZmqSender:
    """What the ZeroMQ senders share: a socket of ``kind`` with a linger, the topic
    framing of ``send`` and ``close`` (the context too when we made it)."""

    def __init__(self, kind: int, context: zmq.Context[Any] | None, linger_s: float) -> None:
        self._own_ctx = context is None
        self._ctx = context or zmq.Context()
        self.socket = self._ctx.socket(kind)
        # On close, give queued frames this long to reach the peer, then drop them.
        self.socket.setsockopt(zmq.LINGER, int(linger_s * 1000))

    def send(self, m: P.Markers, t_pub: int) -> None:
        self.socket.send_multipart(self._frames(m, t_pub))

    @staticmethod
    def _frames(m: P.Markers, t_pub: int) -> tuple[bytes, bytes]:
        """PROTOCOL.md's ``[topic, payload]`` of one markers frame."""
        return P.topic_bytes(m.stage, "markers"), P.encode(m, t_pub=t_pub)

    def close(self) -> None:
        self.socket.close()
        if self._own_ctx:
            self._ctx.term()


class ZmqPubSender(_ZmqSender):
    """Bind an XPUB socket and publish ``[topic, payload]`` multipart messages.

    XPUB rather than PUB so :meth:`wait_for_subscribers` can see a subscription arrive:
    that is the cure for the slow-joiner problem (a PUB drops everything sent before the
    subscriber's subscription has reached it). The send high-water mark is raised to
    ``sndhwm`` messages because a replay exists to deliver every frame; a subscriber that
    falls further behind than that loses frames (PUB never blocks).
    """

    def __init__(
        self,
        address: str,
        *,
        context: zmq.Context[Any] | None = None,
        sndhwm: int = 100_000,
        linger_s: float = 5.0,
    ) -> None:
        super().__init__(zmq.XPUB, context, linger_s)
        self.socket.setsockopt(zmq.SNDHWM, sndhwm)
        try:
            self.socket.bind(address)
        except zmq.ZMQError as exc:
            self.socket.close(0)
            raise OSError(f"cannot bind {address}: {exc}") from exc
        self.endpoint: str = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.subscriptions = 0

    def wait_for_subscribers(
        self, timeout_s: float, n: int = 1, stop: threading.Event | None = None
    ) -> int:
        """Block until ``n`` subscriptions arrived or ``timeout_s`` passed; return the count."""
        deadline = time.monotonic() + timeout_s
        while self.subscriptions < n:
            left = deadline - time.monotonic()
            if left <= 0 or (stop is not None and stop.is_set()):
                break
            if self.socket.poll(int(min(left, 0.1) * 1000) + 1, zmq.POLLIN):
                self._drain()
        return self.subscriptions

    def _drain(self) -> None:
        while True:
            try:
                msg = self.socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            if msg[:1] == b"\x01":
                self.subscriptions += 1
            elif msg[:1] == b"\x00":
                self.subscriptions = max(0, self.subscriptions - 1)


class ZmqPushSender(_ZmqSender):
    """Connect a PUSH socket (to a bound PULL). Waits instead of dropping when the peer
    is slow, so ``--fast`` replays are lossless this way.

    Frames are queued only on a completed connection (``ZMQ_IMMEDIATE``), and a send
    waits in steps of 0.1 s, checking ``stop`` between them: with nothing pulling at the
    address the PUSH had queued 1000 frames for a peer that never came, then blocked
    inside libzmq where neither Ctrl-C nor SIGTERM reached it, and a short take ended
    "sent 500 frames" with none delivered. Until a first frame has gone through, a send
    gives up after ``connect_timeout_s`` with an ``OSError`` naming the address; after
    that it waits as long as the peer holds it back (the service holds a flat-out
    calibration take back on purpose), and ``on_wait`` is told every 10 s of waiting.
    """

    def __init__(
        self,
        address: str,
        *,
        context: zmq.Context[Any] | None = None,
        linger_s: float = 5.0,
        stop: threading.Event | None = None,
        connect_timeout_s: float = 10.0,
        on_wait: Callable[[float], object] | None = None,
    ) -> None:
        super().__init__(zmq.PUSH, context, linger_s)
        self.socket.setsockopt(zmq.IMMEDIATE, 1)
        try:
            self.socket.connect(address)
        except zmq.ZMQError as exc:
            self.socket.close(0)
            raise OSError(f"cannot connect {address}: {exc}") from exc
        self.endpoint = address
        self._stop = stop
        self._connect_timeout_s = connect_timeout_s
        self._on_wait = on_wait
        self._delivered = False

    def send(self, m: P.Markers, t_pub: int) -> None:
        frames = self._frames(m, t_pub)
        started = time.monotonic()
        told = 0
        while True:
            try:
                self.socket.send_multipart(frames, flags=zmq.NOBLOCK)
                self._delivered = True
                return
            except zmq.Again:
                pass
            if self._stop is not None and self._stop.is_set():
                raise SendInterrupted(f"stopped while waiting for {self.endpoint}")
            waited = time.monotonic() - started
            if not self._delivered and waited >= self._connect_timeout_s:
                raise OSError(
                    f"nothing is pulling at {self.endpoint}: no connection after "
                    f"{waited:.0f} s (is a PULL bound there, e.g. bonestream serve --zmq-pull?)"
                )
            if self._on_wait is not None and waited >= 10.0 * (told + 1):
                told += 1
                self._on_wait(waited)
            self.socket.poll(100, zmq.POLLOUT)


class OscSender:
    """Send ``/bonestream/markers`` datagrams over UDP (one message per frame).

    OSC carries neither ``stage``, ``seq``, ``t_pub`` nor ``rate``; positions are float32
    like on every bonestream wire.
    """

    def __init__(self, host: str, port: int) -> None:
        if not 0 < port < 65536:
            raise OSError(f"cannot send OSC to {host}:{port}: a UDP port is 1-65535")
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
        try:
            self.socket.connect((host, port))
        except OSError as exc:  # a host name that does not resolve, an unreachable net
            self.socket.close()
            why = exc.strerror or str(exc)
            raise OSError(f"cannot send OSC to {host}:{port}: {why}") from exc
        self.endpoint = f"udp://{host}:{port}"
        self.refused = 0  # datagrams the host said no one was listening for

    def send(self, m: P.Markers, t_pub: int) -> None:
        """Send one frame. A datagram refused (ICMP port unreachable: no receiver is
        listening yet, or it restarted) is counted and the replay goes on, as UDP does: it
        had ended the replay with a bare "Connection refused" when the receiver was closed
        for a second (an outside audit), and the receiver back got nothing."""
        try:
            self.socket.send(osc_codec.encode_markers_message(m))
        except ConnectionRefusedError:
            self.refused += 1

    def close(self) -> None:
        self.socket.close()


class CallbackSender:
    """Hand each frame to a Python function (drive a service core without sockets)."""

    def __init__(self, fn: Callable[[P.Markers], object]) -> None:
        self._fn = fn
        self.endpoint = "callback"

    def send(self, m: P.Markers, t_pub: int) -> None:
        self._fn(m if m.t_pub == t_pub else _with_t_pub(m, t_pub))

    def close(self) -> None:
        pass


def _with_t_pub(m: P.Markers, t_pub: int) -> P.Markers:
    from dataclasses import replace

    return replace(m, t_pub=t_pub)


@dataclass
class ReplayStats:
    """What a run did. ``deadlines``/``sent`` are ``perf_counter`` seconds, one per frame
    (the most recent ``keep`` of them)."""

    frames_sent: int = 0
    passes: int = 0
    wall_s: float = 0.0
    deadlines: collections.deque[float] = field(default_factory=collections.deque)
    sent: collections.deque[float] = field(default_factory=collections.deque)

    @property
    def lateness(self) -> np.ndarray:
        """Send time minus deadline per frame, seconds (>= 0 but for clock granularity)."""
        return np.asarray(self.sent) - np.asarray(self.deadlines)

    def lateness_percentiles(self, q: tuple[float, ...] = (50, 99)) -> tuple[float, ...]:
        late = self.lateness
        if late.size == 0:
            return tuple(float("nan") for _ in q)
        return tuple(float(v) for v in np.percentile(late, q))


class Replayer:
    """Send a take's frames on schedule through a :class:`Sender`.

    Parameters
    ----------
    take : the frames to send; every frame carries all labels (NaN where not seen).
    sender : a :class:`Sender`.
    speed : playback speed (2 = twice real time). Ignored with ``fast``.
    fast : send as fast as the sender takes them.
    loop : start over at the end until stopped.
    start_frame, end_frame : capture frame numbers to start and end at (inclusive).
    stage : the ``stage`` of the messages.
    spin_s : how long before a deadline to stop sleeping and spin.
    keep : how many per-frame timestamps to keep for statistics.
    """

    def __init__(
        self,
        take: Take,
        sender: Sender,
        *,
        speed: float = 1.0,
        fast: bool = False,
        loop: bool = False,
        start_frame: int | None = None,
        end_frame: int | None = None,
        stage: str = P.DEFAULT_STAGE,
        spin_s: float = 3e-4,
        keep: int = 1_000_000,
    ) -> None:
        if not (fast or (np.isfinite(speed) and speed > 0)):
            raise ValueError(f"speed must be positive, got {speed}")
        sel = np.ones(take.n_frames, bool)
        if start_frame is not None:
            sel &= take.frames >= start_frame
        if end_frame is not None:
            sel &= take.frames <= end_frame
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            raise ValueError(
                f"no frames between {start_frame} and {end_frame} "
                f"(the take has frames {take.frames[0]}..{take.frames[-1]})"
                if take.n_frames
                else "the take has no frames"
            )
        P.topic(stage, "markers")  # validates the stage name now, not at the first frame
        self.take = take
        self.sender = sender
        self.speed = float(speed)
        self.fast = fast
        self.loop = loop
        self.stage = stage
        self.spin_s = spin_s
        self.labels = tuple(take.labels)
        xyz = np.ascontiguousarray(take.markers[idx], dtype=np.float32)
        xyz.flags.writeable = False
        self._xyz = xyz
        self._frames = take.frames[idx].astype(np.int64)
        self._t_src = take.source_ns()[idx]
        rel = (self._t_src - self._t_src[0]) / 1e9
        self._rel_s = rel
        period_ns = round(1e9 / take.rate)
        self._loop_t_ns = int(self._t_src[-1] - self._t_src[0]) + period_ns
        self._loop_frames = int(self._frames[-1] - self._frames[0]) + 1
        self.stats = ReplayStats(
            deadlines=collections.deque(maxlen=keep), sent=collections.deque(maxlen=keep)
        )
        self._seq = 0

    @property
    def n_frames(self) -> int:
        """Frames per pass."""
        return int(self._frames.shape[0])

    @property
    def duration_s(self) -> float:
        """Wall-clock seconds one pass takes at this speed (0 with ``fast``)."""
        return 0.0 if self.fast else self._loop_t_ns / 1e9 / self.speed

    def _schedule(self) -> Iterator[tuple[float, P.Markers]]:
        """``(seconds after t0, frame)`` for every frame of every pass."""
        rate = float(self.take.rate)
        k = 0
        while True:
            t_shift = k * self._loop_t_ns
            f_shift = k * self._loop_frames
            offset_s = t_shift / 1e9
            for i in range(self.n_frames):
                m = P.Markers(
                    stage=self.stage,
                    seq=self._seq,
                    frame=int(self._frames[i]) + f_shift,
                    t_src=int(self._t_src[i]) + t_shift,
                    ids=self.labels,
                    xyz=self._xyz[i],
                    rate=rate,
                )
                self._seq += 1
                yield (0.0 if self.fast else (self._rel_s[i] + offset_s) / self.speed), m
            k += 1
            self.stats.passes = k
            if not self.loop:
                return

    def run(self, stop: threading.Event | None = None) -> ReplayStats:
        """Send every frame on schedule; return when done or when ``stop`` is set."""
        clock = time.perf_counter
        spin = self.spin_s
        stats = self.stats
        sleep = time.sleep if stop is None else stop.wait
        t0 = clock()
        for due_s, m in self._schedule():
            if stop is not None and stop.is_set():
                break
            deadline = t0 + due_s
            if not self.fast:
                left = deadline - clock()
                if left > spin:
                    sleep(left - spin)
                    if stop is not None and stop.is_set():
                        break
                while clock() < deadline:
                    pass
            try:
                self._send(m, deadline, clock)
            except SendInterrupted:
                break
        stats.wall_s = clock() - t0
        return stats

    def _send(self, m: Any, deadline: float, clock: Callable[[], float]) -> None:
        """Send one frame now and record when, against its deadline (both run loops)."""
        now = clock()
        self.sender.send(m, time.time_ns())
        self.stats.deadlines.append(deadline if not self.fast else now)
        self.stats.sent.append(now)
        self.stats.frames_sent += 1

    async def run_async(self, stop: asyncio.Event | None = None) -> ReplayStats:
        """:meth:`run` on an event loop: ``asyncio.sleep`` to each deadline, no spinning
        (that would block the loop), so expect about a millisecond of jitter. For precise
        timing run :meth:`run` in a thread (``asyncio.to_thread``)."""
        clock = time.perf_counter
        stats = self.stats
        t0 = clock()
        for due_s, m in self._schedule():
            if stop is not None and stop.is_set():
                break
            deadline = t0 + due_s
            left = deadline - clock()
            # Yield to the loop every frame even when late, so a fast replay cannot
            # starve the tasks it is feeding.
            await asyncio.sleep(max(left, 0.0))
            try:
                self._send(m, deadline, clock)
            except SendInterrupted:
                break
        stats.wall_s = clock() - t0
        return stats
