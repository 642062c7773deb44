"""The asyncio shell of ``bonestream serve``: sockets around the sans-IO :class:`Session`.

The shell only reads, decodes, calls the core, encodes and writes; every decision is in
:mod:`service.session`. One event loop, one thread, plus one worker process for refits.

Inputs
    ZeroMQ SUB (connect, topic ``mocap/v1/{stage}/markers``), ZeroMQ PULL (bind), OSC UDP
    (``asyncio.DatagramProtocol`` + :mod:`service.osc_codec`), ZeroMQ ROUTER commands, MQTT
    commands.
Outputs
    One ZeroMQ XPUB (bind) for ``pose``/``skeleton``/``status``/``event``; OSC datagrams to
    each target; MQTT (retained status and skeleton, replies, optionally decimated poses).

Queues and drop policies (all bounded)
    * ingest: one deque of ``ingest_queue`` frames between the socket readers and the core.
      When full the *oldest* frame is dropped (counted as ``queue_dropped``, and in
      ``dropped`` with every other lost frame): for live tracking the newest frame is the
      one worth solving, and calibration loses nothing by missing a frame. While
      tracking, frames that waited longer than ``max_backlog_ms`` are skipped too
      (oldest first, counted): a pose that is late by more than a few frames is worth
      less than none. The limit is a time, not a count,
      so it means the same at 120 Hz and at 1000 Hz. Skipped frames still count as
      ``received``. Below that, each socket has ZeroMQ's own RCVHWM.
      A PULL input is the exception while not tracking: when the deque is full its reader
      stops reading, so ZeroMQ's own flow control holds the pusher back (PUSH blocks at
      its high-water mark) and a calibration take pushed faster than the core takes it
      (``bonestream replay --fast``) loses no frame. Dropping there had cost 5,149 of
      7,200 frames, and the calibrator, which counts time in frames, had seen the take
      run 3.5 times too fast. A SUB input cannot hold its publisher back (PUB drops at
      its own mark), so it is read as before; while tracking a PULL is too, freshness
      being what counts there.
    * ZeroMQ out: XPUB with ``SNDHWM`` per subscriber; a subscriber that stops reading
      loses messages once its queue is full (PUB semantics: never blocks), so it cannot
      stall ingest or other subscribers.
    * MQTT out: an ``asyncio.Queue`` of 256; when full the oldest item is dropped.
      Status and skeleton are re-published (retained) on every (re)connect, so a dropped
      one is repaired.
    * OSC out: UDP ``sendto`` never blocks; the kernel drops when its buffer is full.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import ipaddress
import logging
import multiprocessing
import os
import random
import threading
import time
from collections.abc import Callable
from typing import Any

import zmq
import zmq.asyncio

from service import osc_codec
from service import protocol as P
from service.config import ServeConfig
from service.rate_gate import RateGate
from service.session import Outgoing, RefitRequest, Session, readable_id, refit_job
from service.states import State
from service.vmc import VmcEncoder
from solver.skeleton import Skeleton

__all__ = ["Server", "run_server"]

log = logging.getLogger("bonestream.serve")

WILL_SEQ = 2**53 - 1
"""The MQTT last will's ``seq``. The broker sends the will when the service is gone, with
the payload it was given at connect time, so no count of the messages sent before it can
be in it. With 0 (until 2026-12-25) it repeated the first status's ``seq``, and a consumer
that drops a ``seq`` it has already seen dropped the news that the service went away.
This is above any ``seq`` a run reaches, and an exact integer in JavaScript too."""

_MQTT_BACKOFF_START_S = 0.5
_MQTT_BACKOFF_CAP_S = 10.0
_TICK_S = 0.2
_MAX_BATCH = 64  # frames solved in one call when a backlog built up
_YIELD_EVERY = 8  # frames a reader or the ingest takes before it lets the other tasks run


def _lower_priority() -> None:
    """Refit worker initialiser: nice the process (best effort), and end it when the
    service is gone. A service killed outright (SIGKILL, OOM killer) cannot shut its pool
    down, and the worker would live on, orphaned, finishing a refit for nobody."""
    try:
        os.nice(10)
    except OSError:
        pass
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


class _RateLimitedLog:
    """Log a recurring problem at most once per ``every_s``, with how many were skipped."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.every_s = every_s
        self._last = -1e18
        self._skipped = 0

    def __call__(self, msg: str) -> None:
        now = time.monotonic()
        if now - self._last >= self.every_s:
            extra = f" ({self._skipped} more since the last report)" if self._skipped else ""
            log.warning("%s%s", msg, extra)
            self._last, self._skipped = now, 0
        else:
            self._skipped += 1


class _OscIn(asyncio.DatagramProtocol):
    """OSC markers in: decode each datagram and hand the frames to the ingest queue."""

    def __init__(self, server: Server) -> None:
        self.server = server
        self._seq = 0

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        now = time.monotonic_ns()
        try:
            frames, skipped = osc_codec.decode_markers_packet_with_skipped(
                data, stage=self.server.config.stage, seq=self._seq, t_pub=time.time_ns()
            )
        except P.ProtocolError as exc:
            self.server.session.count_malformed(f"malformed OSC datagram from {addr}: {exc}")
            self.server.bad_input(f"malformed OSC datagram from {addr}: {exc}")
            return
        if not frames:  # other traffic on the port is allowed, but a typo must show
            shown = ", ".join(sorted(set(skipped))[:3]) or "an empty bundle"
            self.server.session.count_ignored(
                "osc_ignored",
                f"OSC datagram from {addr} ignored: {shown}, no {osc_codec.MARKERS_ADDRESS}",
            )
        self._seq += len(frames)
        for m in frames:
            self.server.enqueue(m, now)


SHELL_COUNTERS = ("queue_dropped", "osc_ignored", "mqtt_dropped", "internal_errors")
"""Counters the asyncio shell adds to the session's (``Session.count``)."""


class Server:
    """Bind/connect everything in :meth:`start`, run until ``stop`` in :meth:`run`.

    ``endpoints`` holds the actually bound addresses after :meth:`start` (ports chosen
    by the OS when the config asked for ``*``/``0``).
    """

    def __init__(self, config: ServeConfig, session: Session | None = None) -> None:
        self.config = config
        self.session = session or Session(config.session_settings())
        # the shell's own counters are in every status from the first one, at 0: a reader
        # of status.counters must not meet a key that appears only once something failed
        for name in SHELL_COUNTERS:
            self.session.counters.setdefault(name, 0)
        self.endpoints: dict[str, Any] = {}
        self._ctx = zmq.asyncio.Context()
        self._sockets: list[zmq.asyncio.Socket] = []
        self._pub: zmq.asyncio.Socket | None = None
        self._inputs: list[zmq.asyncio.Socket] = []
        self._cmd: zmq.asyncio.Socket | None = None
        self._pull: zmq.asyncio.Socket | None = None
        self._queue: collections.deque[tuple[P.Markers | bytes, int]] = collections.deque(
            maxlen=config.ingest_queue
        )
        self._wake = asyncio.Event()
        self._room = asyncio.Event()  # set whenever the core takes frames off the deque
        self._seq = P.Sequencer()  # the ZeroMQ publisher's (PUB and command replies)
        # MQTT is a publisher of its own: PROTOCOL.md's seq is per publisher and kind, and
        # not every message goes out on both (late-joiner repeats are ZeroMQ only, poses
        # are decimated on MQTT), so one shared counter would show gaps on each.
        self._mqtt_seq = P.Sequencer()
        self._transports: list[asyncio.DatagramTransport] = []
        self._osc_out: asyncio.DatagramTransport | None = None
        self._vmc: VmcEncoder | None = None
        self._vmc_for: tuple[str, int] | None = None  # (skeleton id, version) it was built for
        self._vmc_gate = RateGate(config.vmc_hz)
        self._mqtt_q: asyncio.Queue[tuple[str, bytes, int, bool]] = asyncio.Queue(256)
        self._mqtt_connected = False
        self._mqtt_pose_gate = RateGate(config.mqtt_pose_hz)
        self._tasks: list[asyncio.Task[Any]] = []
        self._refits: set[asyncio.Future[Any]] = set()
        # Refits run in one worker *process*, never on the event loop: a refit takes
        # seconds and would freeze ingest, commands and status. Not a thread either: the
        # fit is mostly short numpy calls and Python, so a refit thread holds the GIL for
        # stretches of 100+ ms and live latency went from milliseconds to seconds (measured
        # in `bonestream demo`). A process costs one pickle of the calibration window
        # (~5 MB, a few ms) per refit; the session holds frames back meanwhile so the
        # calibrator it sent is the one the result is written into (RefitRequest.apply).
        # "spawn": forking a process that holds a ZeroMQ context and threads is unsafe.
        # One worker: the session never asks for two refits at once.
        self._executor: concurrent.futures.ProcessPoolExecutor | None = None
        self.bad_input = _RateLimitedLog()
        self.closed = False

    # ------------------------------------------------------------------ setup
    def _socket(self, kind: int) -> zmq.asyncio.Socket:
        s = self._ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        self._sockets.append(s)
        return s

    @staticmethod
    def _bind(sock: zmq.asyncio.Socket, addr: str, what: str) -> str:
        try:
            sock.bind(addr)
        except zmq.ZMQError as exc:
            raise OSError(f"cannot bind {what} to {addr}: {exc}") from exc
        return sock.getsockopt_string(zmq.LAST_ENDPOINT)

    async def start(self) -> dict[str, Any]:
        """Open every socket; returns :attr:`endpoints`. Raises ``OSError`` on a bad address."""
        cfg = self.config
        loop = asyncio.get_running_loop()
        try:
            pub = self._pub = self._socket(zmq.XPUB)
            pub.setsockopt(zmq.SNDHWM, cfg.sndhwm)
            # Every subscribe reaches us (even a repeated one), so each late joiner
            # triggers a fresh skeleton + status.
            pub.setsockopt(zmq.XPUB_VERBOSE, 1)
            self.endpoints["zmq_pub"] = self._bind(pub, cfg.zmq_pub, "zmq_pub")
            cmd = self._cmd = self._socket(zmq.ROUTER)
            self.endpoints["zmq_cmd"] = self._bind(cmd, cfg.zmq_cmd, "zmq_cmd")
            if cfg.zmq_pull:
                pull = self._pull = self._socket(zmq.PULL)
                pull.setsockopt(zmq.RCVHWM, cfg.ingest_queue)
                self.endpoints["zmq_pull"] = self._bind(pull, cfg.zmq_pull, "zmq_pull")
                self._inputs.append(pull)
            subs = []
            for addr in cfg.zmq_sub:
                sub = self._socket(zmq.SUB)
                sub.setsockopt(zmq.RCVHWM, cfg.ingest_queue)
                sub.setsockopt_string(zmq.SUBSCRIBE, P.topic(cfg.stage, "markers"))
                try:
                    sub.connect(addr)
                except zmq.ZMQError as exc:
                    raise OSError(f"cannot connect zmq_sub to {addr}: {exc}") from exc
                subs.append(addr)
                self._inputs.append(sub)
            self.endpoints["zmq_sub"] = subs
            if cfg.osc_in is not None:
                tr, _ = await loop.create_datagram_endpoint(
                    lambda: _OscIn(self), local_addr=(cfg.osc_in_host, cfg.osc_in)
                )
                self._transports.append(tr)
                self.endpoints["osc_in"] = tr.get_extra_info("sockname")[1]
            if cfg.osc_out or cfg.vmc_out:
                # send-only; bound to loopback unless a destination is on another host,
                # so the default set-up has nothing on a public interface
                local = all(_is_loopback(h) for h, _ in (*cfg.osc_out, *cfg.vmc_out))
                tr, _ = await loop.create_datagram_endpoint(
                    asyncio.DatagramProtocol, local_addr=("127.0.0.1" if local else "0.0.0.0", 0)
                )
                self._transports.append(tr)
                self._osc_out = tr
                if cfg.osc_out:
                    self.endpoints["osc_out"] = [f"{h}:{p}" for h, p in cfg.osc_out]
                if cfg.vmc_out:
                    self.endpoints["vmc_out"] = [f"{h}:{p}" for h, p in cfg.vmc_out]
            if cfg.mqtt:
                self.endpoints["mqtt"] = f"mqtt://{cfg.mqtt.host}:{cfg.mqtt.port}"
        except BaseException:
            await self.close()
            raise
        self.endpoints["state"] = self.session.state.value
        return self.endpoints

    # ------------------------------------------------------------------ run
    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop`` is set, then shut down cleanly."""
        t = self._tasks
        t.append(asyncio.create_task(self._ingest(), name="ingest"))
        for s in self._inputs:
            t.append(asyncio.create_task(self._reader(s), name="reader"))
        t.append(asyncio.create_task(self._xpub_watch(), name="xpub"))
        t.append(asyncio.create_task(self._commands(), name="commands"))
        t.append(asyncio.create_task(self._ticker(), name="tick"))
        if self.config.mqtt:
            t.append(asyncio.create_task(self._mqtt_loop(), name="mqtt"))
        self.dispatch(self.session.take_outgoing())  # e.g. 'resumed' from the state dir
        self.dispatch(self.session.tick(time.monotonic_ns()))
        try:
            waiter = asyncio.create_task(stop.wait())
            done, _ = await asyncio.wait([waiter, *t], return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            for task in done:
                if task is not waiter and task.exception() is not None:
                    raise task.exception()  # type: ignore[misc]
        finally:
            await self._shutdown()

    async def _shutdown(self) -> None:
        log.info("shutting down")
        if self._mqtt_connected:
            # A clean disconnect does not fire the last will: say goodbye ourselves.
            self._mqtt_put(
                P.topic(self.config.stage, "status"),
                self._offline_payload("stopped", self._mqtt_seq.next("status")),
                1,
                True,
            )
            try:
                await asyncio.wait_for(self._mqtt_q.join(), 2.0)
            except TimeoutError:
                pass
        self._stop_refits()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        await self.close()

    async def close(self) -> None:
        """Close sockets and the context, and end the refit worker (a running refit's
        result would be discarded anyway)."""
        if self.closed:
            return
        self.closed = True
        for tr in self._transports:
            tr.close()
        for s in self._sockets:
            s.close(0)
        self._ctx.term()
        self._stop_refits()

    # ------------------------------------------------------------------ ingest
    def enqueue(self, payload: P.Markers | bytes, now_ns: int) -> None:
        """Queue one frame for the core; drops the oldest when full (module docstring)."""
        if len(self._queue) == self._queue.maxlen:
            self.session.count("queue_dropped")
            self.session.count("received")
            self.session.count("dropped")  # status.counters.dropped counts every lost frame
        self._queue.append((payload, now_ns))
        self._wake.set()

    async def _reader(self, sock: zmq.asyncio.Socket) -> None:
        q = self._queue
        held_back = sock is self._pull  # flow control on PUSH/PULL (module docstring)
        n = 0
        while True:
            while held_back and len(q) == q.maxlen and self.session.state is not State.TRACKING:
                self._room.clear()
                await self._room.wait()
            parts = await sock.recv_multipart()
            now = time.monotonic_ns()
            n += 1
            if n % _YIELD_EVERY == 0:
                # a recv that finds a message waiting returns without yielding to the loop:
                # a publisher sending flat out would otherwise starve the core, commands
                # and status for as long as it sends
                await asyncio.sleep(0)
            if len(parts) not in (1, 2):
                self.session.count_malformed(f"expected [topic, payload], got {len(parts)} parts")
                self.bad_input(f"markers message with {len(parts)} parts (expected 2)")
                continue
            # PROTOCOL.md frames messages as [topic, payload]; a bare payload is taken too,
            # as on the command socket (the payload says what it is)
            self.enqueue(parts[-1], now)

    async def _ingest(self) -> None:
        q = self._queue
        session = self.session
        while True:
            await self._wake.wait()
            self._wake.clear()
            n = 0
            while q:
                if session.state is State.TRACKING:
                    # Tracking: only fresh frames are worth solving; skip the stale ones
                    # rather than fall further and further behind.
                    oldest_ok = time.monotonic_ns() - int(self.config.max_backlog_ms * 1e6)
                    skip = 0
                    while len(q) > 1 and q[0][1] < oldest_ok:
                        q.popleft()
                        skip += 1
                    if skip:
                        session.count("queue_dropped", skip)
                        session.count("received", skip)
                        session.count("dropped", skip)
                before = session.counters["malformed"]
                try:
                    if session.state is State.TRACKING and len(q) > 1:
                        # a backlog: solve it as one batch (several times the throughput)
                        items = [q.popleft() for _ in range(min(len(q), _MAX_BATCH))]
                        out = session.receive_frames(items)
                    else:
                        payload, now = q.popleft()
                        out = session.receive_frame(payload, now)
                except Exception as exc:  # a bug must cost the frame, never the service
                    log.exception("handling a markers frame failed")
                    session.count("internal_errors")
                    session.last_error = f"internal error on a markers frame: {exc}"
                    out = session.take_outgoing()
                if session.counters["malformed"] != before:
                    self.bad_input(session.last_error)
                self._room.set()
                self.dispatch(out)
                n += 1
                if n % _YIELD_EVERY == 0:
                    await asyncio.sleep(0)  # let commands and status through under load

    # ------------------------------------------------------------------ outputs
    def dispatch(self, items: list[Outgoing]) -> None:
        """Publish what the core produced; start refits it asked for."""
        if self._refits and self.session.state is not State.CALIBRATING:
            self._stop_refits()
        for item in items:
            if isinstance(item, RefitRequest):
                self._start_refit(item)
            elif isinstance(item, P.Pose):
                self._publish_pose(item)
            else:
                self._publish(item)

    def _send_zmq(self, msg: P.Message, kind: str) -> bytes:
        payload = P.encode(msg, seq=self._seq.next(kind), t_pub=time.time_ns())
        if self._pub is not None and not self.closed:
            try:
                self._pub.send_multipart(
                    (P.topic_bytes(self.config.stage, kind), payload), flags=zmq.NOBLOCK
                )
            except zmq.Again:
                pass  # XPUB drops at SNDHWM rather than blocking; Again only if it cannot
        return payload

    def _publish(self, msg: P.SkeletonMessage | P.Status | P.Event) -> None:
        kind = msg.kind
        self._send_zmq(msg, kind)
        if self.config.mqtt and kind in ("status", "skeleton"):
            self._mqtt_put(P.topic(self.config.stage, kind), self._mqtt_encode(msg), 1, True)
        elif self.config.mqtt and kind == "event":
            self._mqtt_put(P.topic(self.config.stage, kind), self._mqtt_encode(msg), 1, False)

    def _mqtt_encode(self, msg: P.Message) -> bytes:
        """Encode for MQTT with MQTT's own ``seq`` (only once connected, so a message
        that is not sent does not use a number)."""
        if not self._mqtt_connected:
            return b""
        return P.encode(msg, seq=self._mqtt_seq.next(msg.kind), t_pub=time.time_ns())

    def _publish_pose(self, pose: P.Pose) -> None:
        self._send_zmq(pose, "pose")
        skel = self.session.skeleton
        if self._osc_out is not None and skel is not None and self.config.vmc_out:
            self._send_vmc(pose, skel)
        if self._osc_out is not None and skel is not None and self.config.osc_out:
            try:
                packets = osc_codec.encode_pose_packets(pose, skel.body_names)
            except ValueError as exc:  # frame beyond int32 etc.
                self.bad_input(f"cannot send pose over OSC: {exc}")
                packets = []
            for host, port in self.config.osc_out:
                for pkt in packets:
                    self._osc_out.sendto(pkt, (host, port))
        hz = self.config.mqtt_pose_hz
        if self.config.mqtt and hz > 0:
            if self._mqtt_pose_gate.due(time.monotonic()):
                self._mqtt_put(
                    P.topic(self.config.stage, "pose"), self._mqtt_encode(pose), 0, False
                )

    def _send_vmc(self, pose: P.Pose, skel: Skeleton) -> None:
        """The pose as VMC bundles (service.vmc), at ``vmc_hz``. The humanoid mapping is
        made once per skeleton; a skeleton that is not a humanoid's is said once, as a
        warning event, and sends nothing."""
        if not self._vmc_gate.due(time.monotonic()):
            return
        key = (skel.id, skel.skeleton_version)
        if self._vmc_for != key:
            self._vmc_for = key
            hm = self.session.humanoid()
            why = self.session.humanoid_problem
            try:
                self._vmc = None if hm is None else VmcEncoder(skel, hm, self.config.axes)
            except Exception as exc:  # a bug, logged: never the end of the other outputs
                self._vmc, why = None, repr(exc)
            if self._vmc is None:
                msg = f"no VMC output for skeleton {skel.id!r}: {why}"
                log.warning(msg)
                self._publish(P.Event(stage=self.config.stage, event="warning", message=msg))
        if self._vmc is None or self._osc_out is None:
            return
        try:
            packets = self._vmc.encode(pose)
        except Exception as exc:  # one pose's output, never the service
            self.bad_input(f"cannot send pose over VMC: {exc}")
            return
        for host, port in self.config.vmc_out:
            for pkt in packets:
                self._osc_out.sendto(pkt, (host, port))

    async def _xpub_watch(self) -> None:
        """A new subscriber gets the current skeleton and status at once (sent to all
        subscribers: PUB cannot address one; a consumer must accept repeats anyway)."""
        assert self._pub is not None
        while True:
            msg = await self._pub.recv()
            if msg[:1] == b"\x01":
                sk = self.session.skeleton_message()
                if sk is not None:
                    self._send_zmq(sk, "skeleton")
                self._send_zmq(self.session.status_message(), "status")

    async def _ticker(self) -> None:
        """Periodic status; also measures event-loop lag as the overshoot of this task's
        own sleep (the worst over the last few seconds goes into ``status``)."""
        recent: collections.deque[float] = collections.deque(maxlen=int(5 / _TICK_S))
        while True:
            self.dispatch(self.session.tick(time.monotonic_ns()))
            t0 = time.monotonic()
            await asyncio.sleep(_TICK_S)
            recent.append(max(0.0, time.monotonic() - t0 - _TICK_S) * 1e3)
            self.session.loop_lag_ms = {
                "last": round(recent[-1], 3),
                "max_5s": round(max(recent), 3),
            }

    # ------------------------------------------------------------------ refits
    def _pool(self) -> concurrent.futures.ProcessPoolExecutor:
        if self._executor is None:
            # The worker runs at a lower priority: on a small machine a refit must take
            # the CPU the event loop does not need, never the other way round.
            self._executor = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=multiprocessing.get_context("spawn"), initializer=_lower_priority
            )
        return self._executor

    def _stop_refits(self) -> None:
        """End the refit worker (a running refit cannot be cancelled otherwise); a new
        one is started for the next refit. Used on shutdown and when the session stops
        calibrating (lock, load, recalibrate) so a stale refit does not keep a core busy
        while tracking. (``_processes`` is private; ``terminate_workers`` only arrives in
        Python 3.14.)"""
        for fut in self._refits:
            # Cancelling the asyncio wrapper makes the result be dropped quietly.
            fut.cancel()
        self._refits.clear()
        pool, self._executor = self._executor, None
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            if proc.is_alive():
                proc.terminate()

    def _start_refit(self, req: RefitRequest) -> None:
        loop = asyncio.get_running_loop()
        t0 = time.monotonic()
        fut = loop.run_in_executor(self._pool(), refit_job, req.calibrator)
        self._refits.add(fut)

        def done(f: asyncio.Future[Any]) -> None:
            self._refits.discard(f)
            if self.closed or f.cancelled():
                return
            exc = f.exception()
            log.info(
                "refit %d took %.1f s%s",
                req.token,
                time.monotonic() - t0,
                f" ({exc})" if exc else "",
            )
            result = exc if exc is not None else req.apply(f.result())
            self.dispatch(self.session.refit_done(result, req))

        fut.add_done_callback(done)

    # ------------------------------------------------------------------ commands
    async def _commands(self) -> None:
        assert self._cmd is not None
        while True:
            # A ROUTER, so that every client PROTOCOL.md's "REP (or ROUTER)" allows is
            # answered: REQ, and DEALER with or without the empty delimiter frame. A REP
            # socket drops a DEALER's message that lacks the delimiter after its poller
            # has reported it, and the read then raised zmq.Again out of this loop, which
            # stopped the service (found by an independent client written from
            # PROTOCOL.md). Nothing raised while handling one request may end this loop.
            try:
                frames = await self._cmd.recv_multipart()
            except zmq.Again:  # nothing to read after all: wait for the next request
                continue
            head, body = split_request(frames)
            payload_in = body[-1] if body else b""
            try:
                reply = self.session.receive_command(payload_in)
            except Exception as exc:  # a bug must cost one reply, never the service
                log.exception("command handling failed")
                reply = P.Reply(
                    stage=self.config.stage,
                    id=readable_id(payload_in),
                    ok=False,
                    error=f"internal error: {exc}",
                )
            payload = P.encode(reply, seq=self._seq.next("reply"), t_pub=time.time_ns())
            topic = P.topic_bytes(self.config.stage, "reply")
            # the peer may have gone: a ROUTER drops what it cannot route, never blocks
            await self._cmd.send_multipart([*head, *reply_body(body, topic, payload)])
            self.dispatch(self.session.take_outgoing())

    # ------------------------------------------------------------------ MQTT
    def _offline_payload(self, why: str, seq: int = WILL_SEQ) -> bytes:
        """The ``offline`` status: every field a status carries (rates zero, the counters
        as they stand), so a reader of ``counters``/``rates`` need not special-case it.
        The last will is registered at connect time, so its counters and ``t_pub`` are
        those of the connection, not of the moment it fires, and its ``seq`` is
        :data:`WILL_SEQ`."""
        now = self.session.status_message()
        st = P.Status(
            stage=self.config.stage,
            state="offline",
            rates={k: 0.0 for k in now.rates},
            counters=now.counters,
            extra={"message": f"bonestream service {why}", "pid": os.getpid()},
        )
        return P.encode(st, seq=seq, t_pub=time.time_ns())

    def _mqtt_put(self, topic: str, payload: bytes, qos: int, retain: bool) -> None:
        if not self._mqtt_connected:
            return  # re-published on connect (status, skeleton); poses/events are live only
        q = self._mqtt_q
        if q.full():
            q.get_nowait()
            q.task_done()
            self.session.count("mqtt_dropped")
        q.put_nowait((topic, payload, qos, retain))

    async def _mqtt_loop(self) -> None:
        """Connect, serve, and on any failure reconnect with capped, jittered back-off
        (aiomqtt 2.x does not reconnect by itself)."""
        import aiomqtt

        cfg = self.config
        assert cfg.mqtt is not None
        stage = cfg.stage
        backoff = _MQTT_BACKOFF_START_S
        while True:
            will = aiomqtt.Will(
                P.topic(stage, "status"), self._offline_payload("went away"), qos=1, retain=True
            )
            try:
                async with aiomqtt.Client(
                    cfg.mqtt.host,
                    cfg.mqtt.port,
                    identifier=f"bonestream-{stage}-{os.getpid()}",
                    will=will,
                    keepalive=5,
                ) as client:
                    log.info("MQTT connected to %s:%d", cfg.mqtt.host, cfg.mqtt.port)
                    backoff = _MQTT_BACKOFF_START_S
                    await client.subscribe(P.topic(stage, "command"), qos=1)
                    self._mqtt_connected = True
                    sk = self.session.skeleton_message()
                    if sk is not None:
                        self._mqtt_put(
                            P.topic(stage, "skeleton"),
                            self._mqtt_encode(sk),
                            1,
                            True,
                        )
                    st = self.session.status_message()
                    self._mqtt_put(
                        P.topic(stage, "status"),
                        self._mqtt_encode(st),
                        1,
                        True,
                    )
                    writer = asyncio.create_task(self._mqtt_writer(client))
                    try:
                        async for message in client.messages:
                            if message.retain:
                                # a command someone left retained would re-run on every
                                # (re)connect: commands are acted on live only
                                log.warning("ignoring a retained MQTT command")
                                continue
                            payload = message.payload
                            if not isinstance(payload, bytes | bytearray):
                                payload = str(payload).encode()
                            if not payload:
                                # a zero-length message clears a retained one: nobody's
                                # command
                                continue
                            try:
                                reply = self.session.receive_command(bytes(payload))
                            except Exception as exc:  # never the end of the service
                                log.exception("MQTT command handling failed")
                                reply = P.Reply(
                                    stage=stage,
                                    id=readable_id(bytes(payload)),
                                    ok=False,
                                    error=f"internal error: {exc}",
                                )
                            await client.publish(
                                P.topic(stage, "reply"),
                                self._mqtt_encode(reply),
                                qos=1,
                            )
                            self.dispatch(self.session.take_outgoing())
                    except aiomqtt.MqttError:
                        raise
                    except Exception:
                        # leaving the client's context disconnects cleanly, and a clean
                        # disconnect does not fire the last will: say it ourselves
                        with contextlib.suppress(Exception):
                            await asyncio.wait_for(
                                client.publish(
                                    P.topic(stage, "status"),
                                    self._offline_payload("failed", self._mqtt_seq.next("status")),
                                    qos=1,
                                    retain=True,
                                ),
                                2.0,
                            )
                        raise
                    finally:
                        self._mqtt_connected = False
                        writer.cancel()
                        await asyncio.gather(writer, return_exceptions=True)
            except aiomqtt.MqttError as exc:
                self._mqtt_connected = False
                log.warning(
                    "MQTT %s:%d: %s; retrying in about %.1f s",
                    cfg.mqtt.host,
                    cfg.mqtt.port,
                    exc,
                    backoff,
                )
            # drop what was queued for the old connection
            while not self._mqtt_q.empty():
                self._mqtt_q.get_nowait()
                self._mqtt_q.task_done()
            await asyncio.sleep(backoff * random.uniform(0.5, 1.0))
            backoff = min(backoff * 2, _MQTT_BACKOFF_CAP_S)

    async def _mqtt_writer(self, client: Any) -> None:
        q = self._mqtt_q
        while True:
            topic, payload, qos, retain = await q.get()
            try:
                await client.publish(topic, payload, qos=qos, retain=retain)
            finally:
                q.task_done()


async def run_server(
    config: ServeConfig,
    stop: asyncio.Event | None = None,
    ready: Callable[[dict[str, Any]], None] | None = None,
    session: Session | None = None,
) -> None:
    """Start a :class:`Server`, report its endpoints to ``ready``, serve until ``stop``
    (or SIGINT/SIGTERM when running in the main thread)."""
    import signal
    import threading

    stop = stop or asyncio.Event()
    server = Server(config, session)
    endpoints = await server.start()
    loop = asyncio.get_running_loop()
    installed = []
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
    try:
        if ready is not None:
            ready(endpoints)
        await server.run(stop)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def _is_loopback(host: str) -> bool:
    """True for a loopback destination (``localhost``, ``127.x``, ``::1``)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # another host name
        return False


def split_request(frames: list[bytes]) -> tuple[list[bytes], list[bytes]]:
    """A request read from the ROUTER command socket as (routing head, body).

    The head is the peer's identity, and the empty delimiter frame when the peer sent one
    (REQ always does; a DEALER may); the body is what the client sent after it: PROTOCOL.md's
    ``[topic, payload]``, or a bare payload. A DEALER's bare empty payload reads as a
    delimiter with no body, which :meth:`Session.receive_command` refuses like any
    payload that does not decode."""
    if len(frames) >= 2 and frames[1] == b"":
        return frames[:2], frames[2:]
    return frames[:1], frames[1:]


def reply_body(request: list[bytes], topic: bytes, payload: bytes) -> list[bytes]:
    """The reply's frames after the routing head: framed as the request was
    (``[topic, payload]`` for a request of two frames or more, else the bare payload)."""
    return [topic, payload] if len(request) > 1 else [payload]
