"""The asyncio shell over real ZeroMQ sockets on loopback (ports chosen by the OS)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
import zmq.asyncio

from replay_tools.c3d import write_c3d
from replay_tools.replayer import Replayer, ZmqPushSender
from replay_tools.synth import make_case
from service import protocol as P
from service.config import load_config
from service.server import Server
from solver.calibrate import fit_skeleton

pytestmark = [
    pytest.mark.filterwarnings("ignore:All-NaN slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning"),
]

ANY = "tcp://127.0.0.1:*"


@pytest.fixture(scope="module")
def take():  # type: ignore[no-untyped-def]
    return make_case("human", seed=0, duration=20).take


@pytest.fixture(scope="module")
def skeleton_file(take, tmp_path_factory: pytest.TempPathFactory) -> Path:  # type: ignore[no-untyped-def]
    path = tmp_path_factory.mktemp("skel") / "fitted.json"
    fit_skeleton(take.markers, take.rate, take.labels).save(path)
    return path


def config(**kw: Any):  # type: ignore[no-untyped-def]
    base = {"zmq_pull": ANY, "zmq_pub": ANY, "zmq_cmd": ANY}
    return load_config(None, base | kw)


@asynccontextmanager
async def running(cfg) -> AsyncIterator[Server]:  # type: ignore[no-untyped-def]
    server = Server(cfg)
    await server.start()
    stop = asyncio.Event()
    task = asyncio.create_task(server.run(stop))
    try:
        yield server
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
    assert server.closed


class Client:
    """A consumer: SUB on the service's output, REQ on its commands."""

    def __init__(self, server: Server) -> None:
        self.ctx = zmq.asyncio.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt_string(zmq.SUBSCRIBE, P.topic_prefix(server.config.stage))
        self.sub.connect(server.endpoints["zmq_pub"])
        self.req = self.ctx.socket(zmq.REQ)
        self.req.setsockopt(zmq.LINGER, 0)
        self.req.connect(server.endpoints["zmq_cmd"])
        self.n = 0

    async def command(self, name: str, **args: Any) -> P.Reply:
        self.n += 1
        await self.req.send(P.encode(P.Command(cmd=name, args=args, id=str(self.n))))
        reply = P.decode_reply(await asyncio.wait_for(self.req.recv(), 10))
        assert reply.id == str(self.n)
        return reply

    async def next(self, kind: str, timeout: float = 10) -> P.Message:
        async def get() -> P.Message:
            while True:
                topic, payload = await self.sub.recv_multipart()
                if P.parse_topic(topic)[1] == kind:
                    return P.decode(payload)

        return await asyncio.wait_for(get(), timeout)

    def close(self) -> None:
        self.sub.close(0)
        self.req.close(0)
        self.ctx.term()


def replay_thread(take, address: str, speed: float, loop: bool = True):  # type: ignore[no-untyped-def]
    stop = threading.Event()
    sender = ZmqPushSender(address, linger_s=0)
    rep = Replayer(take, sender, speed=speed, loop=loop)

    def run() -> None:
        try:
            rep.run(stop)
        finally:
            sender.close()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return stop, t


def test_commands_late_joiner_poses_and_a_stalled_subscriber(take, skeleton_file: Path) -> None:  # type: ignore[no-untyped-def]
    async def main() -> None:
        async with running(config()) as server:
            c = Client(server)
            # a subscriber that connects and never reads, with a tiny queue
            stalled = c.ctx.socket(zmq.SUB)
            stalled.setsockopt(zmq.LINGER, 0)
            stalled.setsockopt(zmq.RCVHWM, 5)
            stalled.setsockopt_string(zmq.SUBSCRIBE, "")
            stalled.connect(server.endpoints["zmq_pub"])
            try:
                st = await c.next("status")  # sent at once on subscribe
                assert st.state == "waiting"
                r = await c.command("lock")
                assert not r.ok and "no frames" in (r.error or "")
                r = await c.command("load", path=str(skeleton_file))
                assert r.ok, r.error
                sk = await c.next("skeleton")
                assert sk.sver == r.result["sver"]

                # a late joiner gets the skeleton and status without waiting
                late = Client(server)
                try:
                    assert (await late.next("skeleton", 5)).sver == sk.sver
                finally:
                    late.close()

                stop, t = replay_thread(take, server.endpoints["zmq_pull"], speed=2.0)
                try:
                    poses = []
                    lat = []
                    while len(poses) < 400:
                        p = await c.next("pose")
                        poses.append(p)
                        lat.append(p.lat_ns)
                finally:
                    stop.set()
                    await asyncio.to_thread(t.join, 10)
                frames = [p.frame for p in poses]
                assert frames == sorted(frames)
                assert np.nanmedian(np.stack([p.err for p in poses])) < 0.01
                r = await c.command("status")
                assert r.ok and r.result["state"] == "tracking"
                counters = r.result["counters"]
                # ingest kept up although one subscriber never read anything
                assert counters["accepted"] >= 400
                assert counters["poses"] == counters["accepted"]
                # nothing late or malformed; frames skipped by the tracking backlog policy
                # are received but never reach the core: counted as queue_dropped, and in
                # dropped (which counts every lost frame, PROTOCOL.md)
                queued_out = counters.get("queue_dropped", 0)
                assert counters["received"] == counters["accepted"] + queued_out
                assert counters["malformed"] == 0 and counters["dropped"] == queued_out
                print(
                    f"pose lat_ns p50 {np.percentile(lat, 50) / 1e6:.2f} ms, "
                    f"p99 {np.percentile(lat, 99) / 1e6:.2f} ms"
                )
            finally:
                stalled.close(0)
                c.close()

    asyncio.run(main())


@asynccontextmanager
async def pushing(server: Server) -> AsyncIterator[tuple[zmq.asyncio.Socket, Client]]:
    """A capture system pushing to the service's PULL socket, and a consumer."""
    ctx = zmq.asyncio.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(server.endpoints["zmq_pull"])
    c = Client(server)
    try:
        yield push, c
    finally:
        push.close(0)
        ctx.term()
        c.close()


async def status_once(c: Client, ready: Any, tries: int = 50) -> P.Reply:
    """The ``status`` reply once ``ready(result)`` holds (or the last one tried)."""
    for _ in range(tries):
        r = await c.command("status")
        if ready(r.result):
            break
        await asyncio.sleep(0.05)
    return r


def test_the_first_status_carries_every_counter_at_zero() -> None:
    """A consumer reads ``counters["queue_dropped"]`` before anything was ever dropped:
    the shell's counters must be there from the first status, not appear on the first
    failure (an independent PROTOCOL.md client met a KeyError)."""

    async def main() -> None:
        async with running(config()) as server:
            c = Client(server)
            try:
                st = await c.next("status")
                assert isinstance(st, P.Status)
                for name in ("received", "dropped", "malformed", "queue_dropped", "osc_ignored"):
                    assert st.counters.get(name) == 0, (name, dict(st.counters))
            finally:
                c.close()

    asyncio.run(main())


def test_the_default_status_interval_leaves_room_under_a_second() -> None:
    """PROTOCOL.md: a status at least once a second. The longest gap is the interval
    plus one tick of the loop plus its lag; at 0.8 s an independent client measured
    0.987 s during refits and locks. The config's and the core's defaults agree."""
    from service import server as S
    from service.config import ServeConfig
    from service.session import SessionSettings

    interval = ServeConfig().status_interval
    assert SessionSettings().status_interval_s == interval
    assert interval + S._TICK_S <= 0.75  # a quarter of a second left for the loop's lag


def test_malformed_input_is_counted_not_fatal() -> None:
    async def main() -> None:
        async with running(config()) as server, pushing(server) as (push, c):
            await push.send_multipart([b"mocap/v1/default/markers", b"\xc1junk"])
            await push.send(b"one part only")
            await push.send_multipart([b"a", b"b", b"c"])
            r = await status_once(c, lambda st: st["counters"]["malformed"] == 3)
            assert r.result["counters"]["malformed"] == 3
            assert r.result["state"] == "waiting"
            # a bare payload that is a markers frame is taken, as on the command socket
            xyz = np.array([[0.1, 0.2, 1.0], [0.3, 0.2, 1.1]], np.float32)
            await push.send(P.encode(P.Markers(frame=1, t_src=1, ids=("A", "B"), xyz=xyz)))
            r = await status_once(c, lambda st: st["state"] == "calibrating")
            assert r.result["state"] == "calibrating" and r.result["counters"]["accepted"] == 1

    asyncio.run(main())


@pytest.mark.timeout(120)
def test_a_publisher_sending_flat_out_does_not_starve_commands(take, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A SUB input fed by ``bonestream replay --fast --zmq-pub`` in another process, which
    sends faster than the service reads: a ZeroMQ recv that finds a message waiting
    returns without yielding, so the reader must yield itself, or commands, status and
    the core wait for as long as the flood lasts (the service answered no ``status`` for
    290 s of such a replay)."""
    rec = tmp_path / "take.c3d"
    write_c3d(rec, take.markers, take.labels, take.rate)
    with socket.socket() as probe:  # a free port for the replayer's PUB to bind
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    argv = ["replay", str(rec), "--zmq-pub", address, "--fast", "--loop"]
    replay = subprocess.Popen(
        [sys.executable, "-m", "service.cli", *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=Path(__file__).resolve().parents[2],
    )

    async def main() -> None:
        async with running(config(zmq_sub=[address])) as server:
            c = Client(server)
            try:
                r = await status_once(c, lambda st: st["counters"]["received"] > 5000, tries=400)
                assert r.result["counters"]["received"] > 5000  # the flood is coming in
                for _ in range(30):  # and every command is still answered (10 s each at most)
                    assert (await c.command("status")).ok
                    await asyncio.sleep(0.3)
                assert replay.poll() is None  # still sending
            finally:
                c.close()

    try:
        asyncio.run(main())
    finally:
        replay.kill()
        replay.wait(10)


def test_legal_but_odd_input_keeps_the_service_up() -> None:
    """Found by an audit against PROTOCOL.md, each of these once stopped the service:
    a first frame naming one marker (or none), a frame claiming a 1 GHz rate (the
    calibration window would have been terabytes) and a ``load`` whose path holds a NUL.
    Each now costs nothing but itself, and the service keeps answering."""

    async def main() -> None:
        async with running(config()) as server, pushing(server) as (push, c):
            topic = P.topic_bytes("default", "markers")
            xyz = np.array([[0.1, 0.2, 1.0], [0.3, 0.2, 1.1]], np.float32)
            for n in (0, 1):
                m = P.Markers(frame=n, t_src=n, ids=("A", "B")[:n], xyz=xyz[:n])
                await push.send_multipart([topic, P.encode(m)])
            m = P.Markers(frame=5, t_src=5, ids=("A", "B"), xyz=xyz, rate=1e9)
            await push.send_multipart([topic, P.encode(m)])
            r = await status_once(c, lambda st: st["counters"]["accepted"] == 3, tries=100)
            assert r.result["counters"]["accepted"] == 3
            assert r.result["state"] == "calibrating"
            r = await c.command("load", path="/tmp/x\x00y")
            assert not r.ok and "NUL" in r.error
            r = await c.command("load", path="/dev/zero")
            assert not r.ok and "regular file" in r.error
            assert (await c.command("status")).ok

    asyncio.run(main())


def test_commands_in_either_framing_and_bad_ones_keep_the_service_up() -> None:
    """PROTOCOL.md frames ZeroMQ messages as [topic, payload]: a command sent that way
    gets a [topic, payload] reply; a bare payload a bare reply. A malformed command, or
    one for another stage, gets an error reply with the sender's id, and the service
    keeps answering."""

    async def main() -> None:
        async with running(config()) as server:
            ctx = zmq.asyncio.Context()
            req = ctx.socket(zmq.REQ)
            req.setsockopt(zmq.LINGER, 0)
            req.connect(server.endpoints["zmq_cmd"])
            try:
                topic = P.topic_bytes("default", "command")
                cmd = P.encode(P.Command(cmd="status", args={}, id="framed"))
                await req.send_multipart([topic, cmd])
                frames = await asyncio.wait_for(req.recv_multipart(), 10)
                assert len(frames) == 2 and frames[0] == P.topic_bytes("default", "reply")
                r = P.decode_reply(frames[1])
                assert r.ok and r.id == "framed" and r.result["state"] == "waiting"
                # malformed (no cmd) but with a readable id: the id comes back
                bad = msgpack.packb({"v": 1, "k": "command", "id": "x7", "stage": "default"})
                await req.send(bad)
                r = P.decode_reply(await asyncio.wait_for(req.recv(), 10))
                assert not r.ok and r.id == "x7" and "malformed" in r.error
                other = P.encode(P.Command(cmd="lock", args={}, id="s", stage="other"))
                await req.send(other)
                r = P.decode_reply(await asyncio.wait_for(req.recv(), 10))
                assert not r.ok and r.id == "s" and "'other'" in r.error
                await req.send(P.encode(P.Command(cmd="status", args={}, id="after")))
                r = P.decode_reply(await asyncio.wait_for(req.recv(), 10))
                assert r.ok and r.id == "after"
            finally:
                req.close(0)
                ctx.term()

    asyncio.run(main())


def test_dealer_clients_with_or_without_the_delimiter_are_answered() -> None:
    """PROTOCOL.md: commands on "a bound REP (or ROUTER) socket". A DEALER written for a
    ROUTER endpoint sends no empty delimiter frame; on a REP socket one such message
    stopped the whole service (zmq.Again out of the command loop). Each framing a DEALER
    may use gets its reply, framed as it asked, pipelined requests too; a garbage frame
    gets an error; and a REQ client is still answered afterwards."""

    async def main() -> None:
        async with running(config()) as server:
            ctx = zmq.asyncio.Context()
            dealer = ctx.socket(zmq.DEALER)
            req = ctx.socket(zmq.REQ)
            for sock in (dealer, req):
                sock.setsockopt(zmq.LINGER, 0)
                sock.connect(server.endpoints["zmq_cmd"])
            topic = P.topic_bytes("default", "command")
            reply_topic = P.topic_bytes("default", "reply")

            def status(ident: str) -> bytes:
                return P.encode(P.Command(cmd="status", args={}, id=ident))

            try:
                sent = [
                    [status("bare")],
                    [topic, status("framed")],
                    [b"", status("delimited")],
                    [b"", topic, status("delimited-framed")],
                    [b"\x00garbage"],
                ]
                for frames in sent:  # pipelined: all sent before any reply is read
                    await dealer.send_multipart(frames)
                got = [await asyncio.wait_for(dealer.recv_multipart(), 10) for _ in sent]
                assert [len(g) for g in got] == [1, 2, 2, 3, 1]
                assert got[1][0] == reply_topic and got[2][0] == b"" and got[3][1] == reply_topic
                replies = [P.decode_reply(g[-1]) for g in got]
                assert [r.id for r in replies[:4]] == [
                    "bare",
                    "framed",
                    "delimited",
                    "delimited-framed",
                ]
                assert all(r.ok and r.result["state"] == "waiting" for r in replies[:4])
                assert not replies[4].ok and replies[4].error
                await req.send(status("req"))
                r = P.decode_reply(await asyncio.wait_for(req.recv(), 10))
                assert r.ok and r.id == "req"
            finally:
                dealer.close(0)
                req.close(0)
                ctx.term()

    asyncio.run(main())


@pytest.mark.timeout(500)
def test_live_replay_calibrates_then_publishes_poses(take) -> None:  # type: ignore[no-untyped-def]
    """The whole service: a synthetic subject replayed at 4x calibrates and tracks."""

    async def main() -> None:
        cfg = config(window=20.0, min_seconds=19.0, refit_every=3.0)
        async with running(cfg) as server:
            c = Client(server)
            t0 = time.monotonic()
            stop, t = replay_thread(take, server.endpoints["zmq_pull"], speed=4.0)
            try:
                st = await c.next("status")
                while True:
                    msg = await c.next("status", timeout=120)
                    if msg.state == "tracking":
                        break
                t_skel = time.monotonic() - t0
                p = await c.next("pose", timeout=10)
                assert p.sver >= 1 and p.n > 10
                print(f"time to skeleton {t_skel:.1f} s wall")
            finally:
                stop.set()
                await asyncio.to_thread(t.join, 10)
                c.close()
            assert st is not None

    asyncio.run(main())


@pytest.mark.timeout(300)
def test_a_take_pushed_flat_out_while_calibrating_loses_no_frame(take) -> None:  # type: ignore[no-untyped-def]
    """PUSH/PULL has flow control: while calibrating, a full ingest queue stops the PULL
    reader and the pusher waits, so a replay pushed as fast as it goes (``--fast``) reaches
    the calibrator whole. The queue is kept small so the core cannot keep up."""

    async def main() -> None:
        cfg = config(window=60.0, min_seconds=60.0, ingest_queue=32)  # no lock in 20 s
        async with running(cfg) as server:
            c = Client(server)
            sender = ZmqPushSender(server.endpoints["zmq_pull"], linger_s=10)
            done = threading.Event()

            def push() -> None:
                try:
                    Replayer(take, sender, fast=True).run(threading.Event())
                finally:
                    sender.close()
                    done.set()

            t = threading.Thread(target=push, daemon=True)
            t.start()
            try:
                n = take.markers.shape[0]
                r = await status_once(c, lambda st: st["counters"]["received"] >= n, tries=4000)
                counters = r.result["counters"]
                assert r.result["state"] == "calibrating"
                assert counters["accepted"] == n, counters
                assert counters["dropped"] == 0 and counters["queue_dropped"] == 0, counters
                assert done.wait(10)
            finally:
                await asyncio.to_thread(t.join, 10)
                c.close()

    asyncio.run(main())


def _start_serve(state_dir: Path) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--state-dir",
            str(state_dir),
            "--zmq-pull",
            ANY,
            "--zmq-pub",
            ANY,
            "--zmq-cmd",
            ANY,
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, "serve exited before it was ready"
    return proc, json.loads(line)["ready"]


@pytest.mark.timeout(120)
def test_kill_9_while_tracking_then_restart_resumes(
    take, skeleton_file: Path, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    state = tmp_path / "state"
    proc, ep = _start_serve(state)
    try:
        ctx = zmq.Context()
        req = ctx.socket(zmq.REQ)
        req.setsockopt(zmq.LINGER, 0)
        req.setsockopt(zmq.RCVTIMEO, 10_000)
        req.connect(ep["zmq_cmd"])
        req.send(P.encode(P.Command(cmd="load", args={"path": str(skeleton_file)}, id="1")))
        assert P.decode_reply(req.recv()).ok
        req.close(0)
        ctx.term()
        assert (state / "skeleton.json").exists()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()  # type: ignore[union-attr]

    proc, ep = _start_serve(state)
    try:
        assert ep["state"] == "tracking"
        ctx = zmq.Context()
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVTIMEO, 10_000)
        sub.setsockopt_string(zmq.SUBSCRIBE, "mocap/v1/default/pose")
        sub.connect(ep["zmq_pub"])
        time.sleep(0.3)
        sender = ZmqPushSender(ep["zmq_pull"], context=ctx, linger_s=0)
        xyz = take.markers.astype(np.float32)
        for k in range(30):
            m = P.Markers(frame=k, t_src=k, ids=take.labels, xyz=xyz[k], rate=take.rate)
            sender.send(m, time.time_ns())
        _topic, payload = sub.recv_multipart()
        assert P.decode_pose(payload).n > 10
        sender.close()
        sub.close(0)
        ctx.term()
        proc.send_signal(signal.SIGTERM)  # graceful shutdown
        assert proc.wait(15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()  # type: ignore[union-attr]


def test_osc_in_and_out(take, skeleton_file: Path) -> None:  # type: ignore[no-untyped-def]
    """Markers over OSC in, per-body bundles (each under 1400 bytes) over OSC out."""
    from service import osc_codec

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(10)
    target = f"127.0.0.1:{rx.getsockname()[1]}"

    async def main() -> None:
        async with running(config(osc_in=0, osc_out=[target])) as server:
            c = Client(server)
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                assert (await c.command("load", path=str(skeleton_file))).ok
                # a well-formed message to a wrong address: counted and named, not dropped
                # without a word (a capture tool may send other messages to the port)
                from pythonosc.osc_message_builder import OscMessageBuilder

                typo = OscMessageBuilder(address="/bonestream/marker")
                typo.add_arg(7)
                tx.sendto(typo.build().dgram, ("127.0.0.1", server.endpoints["osc_in"]))
                for _ in range(200):
                    if server.session.counters.get("osc_ignored"):
                        break
                    await asyncio.sleep(0.01)
                assert server.session.counters.get("osc_ignored") == 1
                assert "/bonestream/marker," in server.session.last_error
                xyz = take.markers.astype(np.float32)
                for k in range(5):
                    m = P.Markers(frame=k, t_src=k * 8_333_333, ids=take.labels, xyz=xyz[k])
                    tx.sendto(
                        osc_codec.encode_markers_message(m),
                        ("127.0.0.1", server.endpoints["osc_in"]),
                    )
                p = await c.next("pose")
                assert p.frame == 0
                tx.sendto(b"/junk\0\0\0", ("127.0.0.1", server.endpoints["osc_in"]))
                for _ in range(200):  # the junk is counted, and hides nothing once frames flow
                    if server.session.counters.get("osc_ignored", 0) >= 2:
                        break
                    await asyncio.sleep(0.01)
                assert server.session.counters.get("osc_ignored") == 2
                assert "/bonestream/marker," in server.session.last_error
                dgrams = []
                frame = None
                while frame != 4:
                    d = await asyncio.to_thread(rx.recv, 65536)
                    assert len(d) <= osc_codec.MAX_BUNDLE_BYTES
                    dgrams.append(d)
                    f, bodies = osc_codec.decode_pose_packets([d])
                    frame = f if f is not None else frame
                _f, bodies = osc_codec.decode_pose_packets(dgrams[-4:])
                names = {
                    osc_codec.body_address(n)[len(osc_codec.BODY_PREFIX) :]
                    for n in server.session.skeleton.body_names
                }  # type: ignore[union-attr]
                assert set(bodies) <= names and bodies
            finally:
                tx.close()
                c.close()

    try:
        asyncio.run(main())
    finally:
        rx.close()


def test_config_file_then_flags_and_loopback_defaults(tmp_path: Path) -> None:
    from service.config import ConfigError, ServeConfig

    d = ServeConfig()
    assert "127.0.0.1" in d.zmq_pub and "127.0.0.1" in d.zmq_cmd and d.osc_in_host == "127.0.0.1"
    f = tmp_path / "serve.toml"
    f.write_text(
        'stage = "a"\nwindow = 30\nosc_out = ["127.0.0.1:9001"]\n'
        '[serve]\nmqtt = "mqtt://127.0.0.1:1884"\nzmq_sub = ["tcp://127.0.0.1:5550"]\n'
    )
    cfg = load_config(f, {"window": 12.0, "stage": None})
    assert (cfg.stage, cfg.window, cfg.osc_out) == ("a", 12.0, (("127.0.0.1", 9001),))
    assert cfg.mqtt is not None and cfg.mqtt.port == 1884
    assert cfg.zmq_sub == ("tcp://127.0.0.1:5550",)
    assert cfg.session_settings().window_s == 12.0
    f.write_text("windw = 3\n")
    with pytest.raises(ConfigError, match="unknown setting"):
        load_config(f)
    with pytest.raises(ConfigError, match="HOST:PORT"):
        load_config(None, {"osc_out": ["nohost"]})
    with pytest.raises(ConfigError, match="stage"):
        load_config(None, {"stage": "a/b"})
    f.write_text('axes = "unity"\n')
    assert load_config(f).session_settings().axes == "unity"
    assert load_config(f, {"axes": "yup"}).axes == "yup"
    with pytest.raises(ConfigError, match="axes must be one of"):
        load_config(None, {"axes": "z-up-ish"})
    f.write_text('input_up = "y"\n')
    assert load_config(f).session_settings().input_up == "y"
    with pytest.raises(ConfigError, match="input_up must be one of"):
        load_config(None, {"input_up": "up"})
    f.write_text("max_backlog_ms = 250\n")  # every setting has its TOML twin
    assert load_config(f).max_backlog_ms == 250.0
    with pytest.raises(ConfigError, match="max_backlog_ms must be > 0"):
        load_config(None, {"max_backlog_ms": -5})


def test_every_setting_takes_its_own_default_as_a_value() -> None:
    """A field the TOML table accepts but the value check did not know (``max_backlog_ms``
    was one) would refuse every value, its default included."""
    from dataclasses import fields

    from service.config import ServeConfig

    d = ServeConfig()
    for f in fields(ServeConfig):
        v = getattr(d, f.name)
        if f.name == "extra" or v is None:
            continue
        if f.name in ("osc_out", "vmc_out"):
            v = [f"{h}:{p}" for h, p in v]
        assert getattr(load_config(None, {f.name: v}), f.name) == getattr(d, f.name), f.name


_ORPHAN_PARENT = """
import concurrent.futures, multiprocessing, os, sys, time
from service.server import _lower_priority
if __name__ == "__main__":
    pool = concurrent.futures.ProcessPoolExecutor(
        1, mp_context=multiprocessing.get_context("spawn"), initializer=_lower_priority
    )
    print(pool.submit(os.getpid).result(), flush=True)
    pool.submit(time.sleep, 120)  # a long refit in progress
    time.sleep(120)
"""


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie waiting for its new parent to reap it."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in status


@pytest.mark.timeout(60)
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to watch the worker")
def test_refit_worker_ends_when_the_service_is_killed(tmp_path: Path) -> None:
    """A service killed outright (SIGKILL, the OOM killer) cannot shut its pool down; its
    refit worker must not live on as an orphan burning a core for nobody."""
    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    try:
        assert proc.stdout is not None
        worker = int(proc.stdout.readline())
        assert _alive(worker)
        time.sleep(0.5)  # the sleep task is running in the worker
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 15
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(worker), "the refit worker outlived its service"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()  # type: ignore[union-attr]
