"""Replay and record end to end: real ZeroMQ sockets, real UDP, real processes, real files.

Every stream test checks the round trip frame for frame and bit for bit: float32 positions
(NaN where not seen), marker ids, original frame numbers and nanosecond source times.
"""

from __future__ import annotations

import asyncio
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from replay_tools import recording as R
from replay_tools.replayer import CallbackSender, OscSender, Replayer, ZmqPubSender
from replay_tools.take import Take
from service import cli
from service import protocol as P
from tests.replay_tools.test_recording import assert_same_take, random_walk_take

REPO = Path(__file__).resolve().parents[2]


class Proc:
    """A ``bonestream`` sub-command in its own process, its stderr collected line by line."""

    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *args],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self.lines.append(line)
            self._q.put(line)

    def wait_for(self, pattern: str, timeout: float = 30.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {pattern!r} in stderr: {''.join(self.lines)}")
            try:
                line = self._q.get(timeout=min(left, 0.2))
            except queue.Empty:
                if self.p.poll() is not None and self._q.empty():
                    self._t.join(1)
                    if self._q.empty():
                        raise AssertionError(
                            f"exited {self.p.returncode} before {pattern!r}: {''.join(self.lines)}"
                        ) from None
                continue
            m = re.search(pattern, line)
            if m:
                return m

    def wait(self, timeout: float = 30.0) -> int:
        rc = self.p.wait(timeout)
        self._t.join(2)
        return rc

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)
        self._t.join(5)
        if self.p.stderr is not None:
            self.p.stderr.close()

    @property
    def stderr(self) -> str:
        return "".join(self.lines)


def free_port() -> int:
    """A TCP port the OS just handed out and released: lets both processes start at once
    (their start-up dominates these tests) instead of one waiting for the other's address.
    ZeroMQ connects retry, so whichever side is up first simply waits for the other."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def procs():
    started: list[Proc] = []

    def start(*args: str) -> Proc:
        pr = Proc(*args)
        started.append(pr)
        return pr

    yield start
    for pr in started:
        pr.stop()


def check_recorded_messages(path: Path, take: Take, stage: str = "default") -> None:
    """Per message: topic, consecutive seq, frame, t_src, ids and float32 bits."""
    xyz32 = take.markers.astype(np.float32)
    t_ns = np.round(take.times * 1e9).astype(np.int64)
    msgs = list(R.read_messages(path, topics=["markers"]))
    assert len(msgs) == take.n_frames
    seq0 = None
    for i, (topic, log_time, payload) in enumerate(msgs):
        m = P.decode_markers(payload)
        assert topic == f"mocap/v1/{stage}/markers" and log_time > 0
        seq0 = m.seq if seq0 is None else seq0
        assert m.seq == seq0 + i and m.frame == take.frames[i] and m.t_src == t_ns[i]
        assert m.ids == take.labels and m.xyz.tobytes() == xyz32[i].tobytes()


# ------------------------------------------------------------------ ZeroMQ
@pytest.mark.timeout(90)
def test_zmq_120hz_60s_take_cli_replay_into_cli_record(tmp_path, procs) -> None:
    """A 60 s, 120 Hz, 50-marker take, replayed by ``bonestream replay --speed 20``
    (3 s of wall time) into ``bonestream record`` over ZeroMQ PUB/SUB on loopback."""
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    src, out = tmp_path / "take.mcap", tmp_path / "rec.mcap"
    record = procs(
        "record", "--zmq-sub", endpoint, "--out", str(out), "--frames", "7200",
        "--duration", "60", "--topics", "markers",
    )  # fmt: skip
    take = random_walk_take(60.0, 120.0)
    R.write_take(src, take)
    replay = procs(
        "replay", str(src), "--zmq-pub", endpoint, "--speed", "20", "--wait-subscribers", "30"
    )
    assert record.wait(60) == 0, record.stderr
    assert replay.wait(30) == 0, replay.stderr
    assert f"done, {take.n_frames} frames" in record.stderr
    assert re.search(r"record: \d+ frames written, [\d.]+ Hz", record.stderr)  # progress
    got = R.read_take(out)
    assert_same_take(got, take)
    check_recorded_messages(out, take)
    info = R.scan_recording(out)
    assert info.complete
    assert info.metadata["bonestream.summary"]["malformed"] == "0"


@pytest.mark.timeout(90)
def test_zmq_1000hz_take_python_replayer_into_cli_record(tmp_path, procs) -> None:
    """A 10 s, 1000 Hz take (10 000 frames) from the in-process :class:`Replayer` at
    speed 4 (2.5 s wall, 4 kHz on the wire) into ``bonestream record``."""
    take = random_walk_take(10.0, 1000.0, seed=3)
    out = tmp_path / "rec.mcap"
    sender = ZmqPubSender("tcp://127.0.0.1:*")
    try:
        record = procs(
            "record", "--zmq-sub", sender.endpoint, "--out", str(out), "--stage", "s2",
            "--frames", str(take.n_frames), "--duration", "60",
        )  # fmt: skip
        assert sender.wait_for_subscribers(30) == 1, record.stderr
        rep = Replayer(take, sender, speed=4.0, stage="s2")
        stats = rep.run()
        assert stats.frames_sent == take.n_frames
        assert record.wait(60) == 0, record.stderr
    finally:
        sender.close()
    assert_same_take(R.read_take(out), take)
    check_recorded_messages(out, take, stage="s2")


@pytest.mark.timeout(90)
def test_zmq_push_fast_into_record_pull(tmp_path, procs) -> None:
    """``--fast`` over PUSH/PULL: no pacing, no loss (PUSH blocks instead of dropping)."""
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    src, out = tmp_path / "take.mcap", tmp_path / "rec.mcap"
    record = procs(
        "record", "--zmq-pull", endpoint, "--out", str(out), "--frames", "10000",
        "--duration", "60",
    )  # fmt: skip
    take = random_walk_take(10.0, 1000.0, seed=4)
    R.write_take(src, take)
    replay = procs("replay", str(src), "--zmq-push", endpoint, "--fast")
    assert replay.wait(60) == 0, replay.stderr
    assert record.wait(60) == 0, record.stderr
    assert_same_take(R.read_take(out), take)


# ------------------------------------------------------------------ OSC
@pytest.mark.timeout(90)
def test_osc_120hz_60s_take_into_cli_record(tmp_path, procs) -> None:
    """A 60 s, 120 Hz take from the Python replayer's OSC sender at speed 20 (3 s wall)
    into ``bonestream record --osc-in`` over UDP loopback. OSC carries float32
    positions, float64 seconds and int32 frames, which is exact for this take. Loss is
    reported in the assertion message; none is expected on loopback."""
    out = tmp_path / "rec.mcap"
    record = procs(
        "record", "--osc-in", "0", "--out", str(out), "--rate", "120", "--frames", "7200",
        "--duration", "60",
    )  # fmt: skip
    take = random_walk_take(60.0, 120.0, seed=5)
    port = int(record.wait_for(r"listening on udp://127\.0\.0\.1:(\d+)").group(1))
    sender = OscSender("127.0.0.1", port)
    try:
        Replayer(take, sender, speed=20.0).run()
    finally:
        sender.close()
    try:
        record.wait(10)
    except subprocess.TimeoutExpired:
        record.p.send_signal(signal.SIGTERM)  # frames were lost: stop and report them
        record.wait(10)
    got = R.read_take(out)
    lost = take.n_frames - got.n_frames
    assert lost == 0, f"OSC over loopback lost {lost} of {take.n_frames} frames"
    assert_same_take(got, take)


# ------------------------------------------------------------------ crash safety
@pytest.mark.timeout(90)
def test_kill_9_mid_take_leaves_a_readable_file(tmp_path, procs) -> None:
    """``kill -9`` of a real recorder mid-way through a 60 s, 120 Hz take replayed at
    speed 12, once the file on disk (read while it is being written) holds 30 s of take:
    the unfinished file opens and holds every frame sent up to one second (wall clock)
    before the kill, and at least those 30 s."""
    take = random_walk_take(60.0, 120.0, seed=6)
    out = tmp_path / "killed.mcap"
    sender = ZmqPubSender("tcp://127.0.0.1:*")
    stop = threading.Event()
    try:
        record = procs("record", "--zmq-sub", sender.endpoint, "--out", str(out))
        assert sender.wait_for_subscribers(30) == 1, record.stderr
        rep = Replayer(take, sender, speed=12.0)
        th = threading.Thread(target=rep.run, args=(stop,))
        th.start()
        on_disk = 0
        while on_disk < 30 * 120 and th.is_alive():
            time.sleep(0.1)
            on_disk = sum(1 for _ in R.read_messages(out))  # the growing, unfinished file
        assert th.is_alive(), "the replay ended before the file held 30 s: not mid-take"
        t_kill = time.perf_counter()
        os.kill(record.p.pid, signal.SIGKILL)
        assert record.wait(10) == -signal.SIGKILL
        stop.set()
        th.join(10)
    finally:
        sender.close()
    sent = np.asarray(rep.stats.sent)
    must_have = int(np.sum(sent < t_kill - 1.0))
    info = R.scan_recording(out)
    assert not info.complete  # no footer: it really was killed mid-take
    got = R.read_take(out)
    assert got.n_frames >= max(must_have, on_disk), (got.n_frames, must_have, on_disk)
    assert got.times[-1] - got.times[0] >= 30.0 - 1.0 / 120
    assert got.n_frames < take.n_frames
    assert_same_take(got, take.slice(0, got.n_frames))
    assert any("not finished" in n for n in got.notes)


@pytest.mark.timeout(60)
def test_sigterm_finishes_the_file_and_malformed_input_is_counted(tmp_path, procs) -> None:
    """Garbage on the wire is counted, not fatal; SIGTERM ends with a complete file."""
    out = tmp_path / "rec.mcap"
    ctx = zmq.Context()
    pub = ctx.socket(zmq.XPUB)
    pub.setsockopt(zmq.LINGER, 1000)
    try:
        port = pub.bind_to_random_port("tcp://127.0.0.1")
        record = procs("record", "--zmq-sub", f"tcp://127.0.0.1:{port}", "--out", str(out))
        assert pub.poll(30_000), record.stderr  # the subscription arrived
        pub.recv()
        topic = P.topic_bytes("default", "markers")
        good = P.Markers(frame=1, t_src=2, ids=("a",), xyz=[[1, 2, 3]], rate=100.0)
        status = P.encode(P.Status(state="waiting"))
        bad = [
            [b"mocap/v1/default/nonsense", b"x"],  # not one of our topics
            [topic, b"\xc1\xc1"],  # not msgpack
            [topic, P.encode(good), b"extra"],  # three frames
            [topic, status],  # topic says markers, payload is a status
        ]
        for parts in bad:
            pub.send_multipart(parts)
        pub.send_multipart([topic, P.encode(good)])
        pub.send_multipart([P.topic_bytes("default", "status"), status])
        record.wait_for(r"frames written", timeout=30)  # a progress line: it is running
        record.p.send_signal(signal.SIGTERM)
        assert record.wait(30) == 0, record.stderr
    finally:
        pub.close()
        ctx.term()
    assert "4 malformed" in record.stderr
    info = R.scan_recording(out)
    assert info.complete
    assert info.topics == {"mocap/v1/default/markers": 1, "mocap/v1/default/status": 1}
    summary = info.metadata["bonestream.summary"]
    assert summary["malformed"] == "4" and summary["labels"] == '["a"]'
    assert summary["rate"] == "100.0"


# ------------------------------------------------------------------ replayer core
def _collect(take: Take, **kw) -> tuple[Replayer, list[P.Markers]]:
    got: list[P.Markers] = []
    return Replayer(take, CallbackSender(got.append), **kw), got


@pytest.mark.timeout(30)
def test_osc_replay_goes_on_while_no_receiver_listens() -> None:
    """UDP to a port nothing listens on: the host answers ICMP port unreachable, and the
    replay had ended on the next datagram with a bare "Connection refused", so a receiver
    restarted a second later got nothing (an outside audit). Refused datagrams are now
    counted and the replay goes on; a receiver that opens meanwhile gets the rest."""
    take = random_walk_take(1.0, 120.0, seed=2)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    sender = OscSender("127.0.0.1", port)  # nothing listens on ``port`` now
    try:
        Replayer(take.slice(0, 60), sender, fast=True).run()
        assert sender.refused > 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
            rx.bind(("127.0.0.1", port))
            rx.settimeout(2.0)
            Replayer(take.slice(60, 120), sender, fast=True).run()
            got = [rx.recv(65536) for _ in range(60)]
        assert len(got) == 60
    finally:
        sender.close()


def test_schedule_is_absolute_and_frames_keep_their_numbers_and_times() -> None:
    take = random_walk_take(1.0, 120.0)
    rep, got = _collect(take, speed=4.0, start_frame=1010, end_frame=1100)
    stats = rep.run()
    assert [m.frame for m in got] == list(range(1010, 1101))
    np.testing.assert_array_equal(
        [m.t_src for m in got], np.round(take.times[10:101] * 1e9).astype(np.int64)
    )
    assert [m.seq for m in got] == list(range(91)) and all(m.t_pub > 0 for m in got)
    d = np.asarray(stats.deadlines)
    rel = (np.round(take.times[10:101] * 1e9) - round(take.times[10] * 1e9)) / 1e9 / 4.0
    np.testing.assert_allclose(d - d[0], rel, atol=1e-9)  # deadlines from t0, not chained
    assert np.all(stats.lateness >= 0)
    assert rel[-1] <= stats.wall_s < rel[-1] + 2.0  # never ahead of the schedule


@pytest.mark.timeout(30)
def test_loop_continues_frame_numbers_and_time_and_stop_event_stops() -> None:
    take = random_walk_take(0.1, 100.0)  # 10 frames, 1000..1009
    stop = threading.Event()
    got: list[P.Markers] = []

    def on_frame(m: P.Markers) -> None:
        got.append(m)
        if len(got) == 25:
            stop.set()

    rep = Replayer(take, CallbackSender(on_frame), fast=True, loop=True)
    stats = rep.run(stop)
    assert stats.frames_sent == 25 and stats.passes >= 2
    assert [m.frame for m in got] == list(range(1000, 1025))
    t = np.array([m.t_src for m in got])
    np.testing.assert_array_equal(np.diff(t), 10_000_000)


@pytest.mark.timeout(30)
def test_run_async_and_bad_arguments() -> None:
    take = random_walk_take(0.2, 100.0)
    rep, got = _collect(take, speed=10.0)
    stats = asyncio.run(rep.run_async())
    assert stats.frames_sent == take.n_frames == len(got)
    with pytest.raises(ValueError, match="no frames"):
        _collect(take, start_frame=5000)
    with pytest.raises(ValueError, match="speed"):
        _collect(take, speed=0.0)
    with pytest.raises(ValueError, match="stage"):
        _collect(take, stage="a/b")


# ------------------------------------------------------------------ convert and CLI errors
@pytest.mark.timeout(60)
def test_convert_between_recording_c3d_and_trc(tmp_path, capsys) -> None:
    take = random_walk_take(2.0, 100.0)
    src = tmp_path / "take.mcap"
    R.write_take(src, take)
    for ext in ("c3d", "trc"):
        mid, back = tmp_path / f"take.{ext}", tmp_path / f"back_{ext}.mcap"
        assert cli.main(["convert", str(src), str(mid)]) == 0
        assert cli.main(["convert", str(mid), str(back)]) == 0
        got = R.read_take(back)
        assert got.labels == take.labels and got.rate == take.rate
        np.testing.assert_array_equal(got.frames, take.frames)
        np.testing.assert_allclose(got.markers, take.markers, atol=1e-5)  # file precision
    # A recording with lost frames: C3D/TRC need consecutive frames, gaps become NaN.
    gappy = Take(
        markers=take.markers[[0, 1, 5]], labels=take.labels, rate=take.rate,
        frames=take.frames[[0, 1, 5]], times=take.times[[0, 1, 5]],
    )  # fmt: skip
    R.write_take(tmp_path / "gappy.mcap", gappy)
    assert cli.main(["convert", str(tmp_path / "gappy.mcap"), str(tmp_path / "g.trc")]) == 0
    assert "3 missing frames filled" in capsys.readouterr().err
    assert cli.main(["convert", str(src), str(tmp_path / "x.bvh")]) == 2


@pytest.mark.timeout(60)
def test_convert_between_c3d_and_trc_keeps_the_capture_frame_numbers(tmp_path) -> None:
    """C3D header frame 261 is TRC ``Frame#`` 261: a take read from C3D counts from 0
    (ezc3d's count, frame 260) and one read from TRC from the ``Frame#`` column, so the
    conversion shifts by one each way (it wrote TRC frame 260 and C3D header frame 2 for
    TRC frame 1)."""
    from replay_tools.c3d import read_c3d, write_c3d
    from replay_tools.trc import read_trc

    take = random_walk_take(0.5, 100.0)
    c3d = tmp_path / "a.c3d"
    write_c3d(c3d, take.markers, take.labels, take.rate, first_frame=260)
    assert read_c3d(c3d).frames[0] == 260  # header frame 261
    trc = tmp_path / "a.trc"
    assert cli.main(["convert", str(c3d), str(trc)]) == 0
    assert read_trc(trc).frames[0] == 261
    back = tmp_path / "b.c3d"
    assert cli.main(["convert", str(trc), str(back)]) == 0
    assert read_c3d(back).frames[0] == 260
    # through recordings too: each one keeps the numbering of the file it came from (a
    # C3D -> .mcap -> .trc -> .c3d round trip had moved the take one frame earlier)
    for _ in range(2):
        rec, rec2, trc2 = tmp_path / "r.mcap", tmp_path / "r2.mcap", tmp_path / "r.trc"
        assert cli.main(["convert", str(back), str(rec)]) == 0
        assert cli.main(["convert", str(rec), str(rec2)]) == 0
        assert cli.main(["convert", str(rec2), str(trc2)]) == 0
        assert read_trc(trc2).frames[0] == 261
        assert cli.main(["convert", str(trc2), str(back)]) == 0
        assert read_c3d(back).frames[0] == 260
        assert cli.main(["convert", str(trc2), str(rec)]) == 0
        assert cli.main(["convert", str(rec), str(back)]) == 0
        assert read_c3d(back).frames[0] == 260
    # a recording's t_pub is a wall-clock time (PROTOCOL.md), not the frame's offset
    first = next(iter(R.read_messages(rec)))
    assert abs(P.decode_markers(first[2]).t_pub - time.time_ns()) < 600e9


@pytest.mark.timeout(60)
def test_cli_refuses_bad_flags(tmp_path, capsys) -> None:
    src = tmp_path / "take.mcap"
    R.write_take(src, random_walk_take(0.1))
    assert cli.main(["replay", str(src), "--osc", "nohostport"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
    out = str(tmp_path / "o.mcap")
    assert (
        cli.main(["record", "--zmq-sub", "tcp://127.0.0.1:1", "--out", out, "--topics", "x"]) == 2
    )
    assert "unknown kind" in capsys.readouterr().err
    assert cli.main(["replay", str(src), "--zmq-pub", "tcp://127.0.0.1:*", "--start", "99999"]) == 2


@pytest.mark.timeout(90)
def test_replay_push_to_nobody_gives_up_and_a_signal_stops_it_while_it_waits(
    tmp_path, capsys
) -> None:
    """``replay --zmq-push`` to an address where nothing pulls: it had queued 1000 frames,
    then blocked inside libzmq where neither Ctrl-C nor SIGTERM reached it (and a short
    take ended "sent 500 frames" with none delivered). Now the first frame is given up
    after ``--wait-receiver`` seconds with an error naming the address, and a signal ends
    the wait at once; a receiver that comes within the wait gets every frame."""
    src = tmp_path / "take.mcap"
    take = random_walk_take(1.0)
    R.write_take(src, take)
    nobody = f"tcp://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    args = ["replay", str(src), "--zmq-push", nobody, "--fast", "--wait-receiver", "1"]
    assert cli.main(args) == 1
    assert f"nothing is pulling at {nobody}" in capsys.readouterr().err
    assert time.monotonic() - t0 < 20
    waiting = Proc("replay", str(src), "--zmq-push", nobody, "--fast", "--wait-receiver", "300")
    try:
        waiting.wait_for(r"replay: .* frames")
        time.sleep(1.0)
        t0 = time.monotonic()
        waiting.p.send_signal(signal.SIGTERM)
        assert waiting.wait(20) == 0
        assert time.monotonic() - t0 < 10
    finally:
        waiting.stop()
    # a PULL bound after the replay started, within the wait: every frame arrives
    port = free_port()
    late = Proc("replay", str(src), "--zmq-push", f"tcp://127.0.0.1:{port}", "--fast")
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    try:
        time.sleep(1.0)
        pull.bind(f"tcp://127.0.0.1:{port}")
        got = []
        while len(got) < take.n_frames and pull.poll(10_000):
            got.append(P.decode_markers(pull.recv_multipart()[-1]).frame)
        assert got == list(take.frames)
        assert late.wait(30) == 0
    finally:
        late.stop()
        pull.close(0)
        ctx.term()


def test_a_recording_of_two_stages_is_replayed_one_stage_at_a_time(tmp_path, capsys) -> None:
    """A recording of two stages could not be replayed at all: "choose one", and replay
    had no way to (an outside audit). ``--stage`` names the stage replayed (and sent as);
    without it the error says so."""
    src = tmp_path / "two.mcap"
    with R.RecordingWriter(src, rate=120.0) as w:
        for i in range(40):
            for stage, x in (("a", 0.0), ("b", 5.0)):
                xyz = np.array([[x, 0.0, 1.0], [x, 0.1 * i, 1.0]], np.float32)
                m = P.Markers(stage=stage, frame=i, t_src=i * 8_333_333, ids=("p", "q"), xyz=xyz)
                w.write_message(m, i)
    assert cli.main(["replay", str(src), "--osc", "127.0.0.1:9", "--fast"]) == 2
    assert "with --stage NAME" in capsys.readouterr().err
    port = free_port()
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.bind(f"tcp://127.0.0.1:{port}")
    try:
        args = ["replay", str(src), "--zmq-push", f"tcp://127.0.0.1:{port}", "--fast"]
        assert cli.main([*args, "--stage", "b"]) == 0
        got = []
        while len(got) < 40 and pull.poll(5_000):
            got.append(P.decode_markers(pull.recv_multipart()[-1]))
    finally:
        pull.close(0)
        ctx.term()
    assert [m.frame for m in got] == list(range(40))
    assert {m.stage for m in got} == {"b"} and all(m.xyz[0, 0] == 5.0 for m in got)


def test_replay_and_convert_say_what_the_reader_noted(tmp_path, capsys) -> None:
    """A recording cut short (the recorder killed) is read up to its last complete chunk;
    replay and convert now say so, as fit did, instead of passing it off as whole."""
    src = tmp_path / "take.mcap"
    R.write_take(src, random_walk_take(20.0))
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    args = ["replay", str(cut), "--zmq-pub", "tcp://127.0.0.1:*", "--fast"]
    assert cli.main([*args, "--wait-subscribers", "0.01"]) == 0
    assert "not finished" in capsys.readouterr().err
    assert cli.main(["convert", str(cut), str(tmp_path / "cut.trc")]) == 0
    assert "not finished" in capsys.readouterr().err
    assert cli.main(["replay", str(src), "--osc", "127.0.0.1:99999"]) == 2
    assert "not a UDP port" in capsys.readouterr().err


def test_a_record_that_cannot_start_leaves_its_out_file_alone(tmp_path, capsys) -> None:
    """``record`` made its file before it bound its input: a PULL address or OSC port in
    use emptied the recording ``--out`` named (730 kB -> 724 bytes). Now the file is made
    once the input is bound, the error names the address, and an ``--out`` that is not
    an .mcap is refused before anything happens."""
    precious = tmp_path / "precious.mcap"
    R.write_take(precious, random_walk_take(0.5))
    before = precious.read_bytes()
    ctx = zmq.Context()
    busy = ctx.socket(zmq.PULL)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        busy.bind("tcp://127.0.0.1:*")
        address = busy.getsockopt_string(zmq.LAST_ENDPOINT)
        args = ["record", "--zmq-pull", address, "--out", str(precious), "--frames", "1"]
        assert cli.main(args) == 1
        assert f"cannot bind {address}" in capsys.readouterr().err
        udp.bind(("127.0.0.1", 0))
        port = udp.getsockname()[1]
        args = ["record", "--osc-in", str(port), "--out", str(precious), "--frames", "1"]
        assert cli.main(args) == 1
        assert f"cannot listen for OSC on 127.0.0.1:{port}" in capsys.readouterr().err
        assert precious.read_bytes() == before
        assert cli.main(["record", "--osc-in", "0", "--out", str(tmp_path / "r.txt")]) == 2
        assert "is an .mcap file" in capsys.readouterr().err
        assert not (tmp_path / "r.txt").exists()
    finally:
        busy.close(0)
        udp.close()
        ctx.term()
