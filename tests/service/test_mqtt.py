"""MQTT against a real mosquitto broker (started here on a free port; skipped without it)."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

from service import protocol as P

pytestmark = pytest.mark.mqtt


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    exe = shutil.which("mosquitto")
    if exe is None:
        pytest.skip("mosquitto binary not found: install it (apt-get install -y mosquitto)")
    port = _free_port()
    conf = tmp_path_factory.mktemp("mosquitto") / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    proc = subprocess.Popen(
        [exe, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    pytest.fail("mosquitto did not start")
                time.sleep(0.05)
        yield port
    finally:
        proc.terminate()
        proc.wait(10)


def _serve(stage: str, port: int) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--stage",
            stage,
            "--mqtt",
            f"mqtt://127.0.0.1:{port}",
            "--zmq-pub",
            "tcp://127.0.0.1:*",
            "--zmq-cmd",
            "tcp://127.0.0.1:*",
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, "serve exited before it was ready"
    return proc, json.loads(line)["ready"]


async def _next(client: aiomqtt.Client, topic: str, pred: Any, timeout: float = 15) -> Any:
    async def get() -> Any:
        async for m in client.messages:
            if m.topic.matches(topic):
                msg = P.decode(bytes(m.payload))  # type: ignore[arg-type]
                if pred(msg, m):
                    return msg

    return await asyncio.wait_for(get(), timeout)


@pytest.mark.timeout(90)
def test_retained_status_commands_and_last_will(broker: int) -> None:
    stage = f"t{uuid.uuid4().hex[:8]}"  # a unique topic tree per test
    st_topic, cmd_topic, reply_topic = (P.topic(stage, k) for k in ("status", "command", "reply"))
    proc, _ep = _serve(stage, broker)

    async def main() -> None:
        async with aiomqtt.Client("127.0.0.1", broker, identifier=f"test-{stage}") as c:
            # a client that connects later still sees the status: it is retained
            await asyncio.sleep(0.5)
            await c.subscribe(st_topic, qos=1)
            st = await _next(c, st_topic, lambda s, m: s.state == "waiting")
            assert st.counters["received"] == 0
            await c.subscribe(reply_topic, qos=1)
            cmd = P.Command(stage=stage, cmd="lock", id="a1")
            await c.publish(cmd_topic, P.encode(cmd), qos=1)
            r = await _next(c, reply_topic, lambda r, m: r.id == "a1")
            assert not r.ok and "no frames" in r.error
            await c.publish(
                cmd_topic, P.encode(P.Command(stage=stage, cmd="status", id="a2")), qos=1
            )
            r = await _next(c, reply_topic, lambda r, m: r.id == "a2")
            assert r.ok and r.result["state"] == "waiting"
            await c.publish(cmd_topic, b"garbage", qos=1)
            r = await _next(c, reply_topic, lambda r, m: r.id == "")
            assert not r.ok and "malformed" in r.error
            # a zero-length message (what clears a retained one) is nobody's command:
            # no reply to it, and the next reply is the next command's
            await c.publish(cmd_topic, b"", qos=1)
            await c.publish(
                cmd_topic, P.encode(P.Command(stage=stage, cmd="status", id="a4")), qos=1
            )
            r = await _next(c, reply_topic, lambda r, m: True)
            assert r.id == "a4" and r.ok
            # a path no file system takes once stopped the service; now it is one reply
            bad = P.Command(stage=stage, cmd="load", args={"path": "/tmp/a\x00b"}, id="a3")
            await c.publish(cmd_topic, P.encode(bad), qos=1)
            r = await _next(c, reply_topic, lambda r, m: r.id == "a3")
            assert not r.ok and "NUL" in r.error

            # seq is per publisher: ZeroMQ late joiners get status repeats on ZeroMQ
            # only, and the MQTT statuses still run +1 (live ones, not the retained copy)
            import zmq

            ctx = zmq.Context()
            subs = []
            seqs: list[int] = []
            try:
                for _ in range(3):
                    sub = ctx.socket(zmq.SUB)
                    sub.connect(_ep["zmq_pub"])
                    sub.setsockopt(zmq.SUBSCRIBE, b"")
                    subs.append(sub)
                    live = await _next(c, st_topic, lambda s, m: not m.retain)
                    seqs.append(live.seq)
            finally:
                for sub in subs:
                    sub.close(0)
                ctx.term()
            assert seqs == list(range(seqs[0], seqs[0] + 3)), seqs

            os.kill(proc.pid, signal.SIGKILL)  # no goodbye: the broker sends the last will
            proc.wait(10)
            gone = await _next(c, st_topic, lambda s, m: s.state == "offline", timeout=30)
            assert "went away" in gone.get("message")
            # its seq is no repeat of an earlier status's (it was 0, the first status's):
            # a consumer that drops seqs it has seen would have dropped the news
            assert gone.seq > max(seqs), (gone.seq, seqs)
            # a full status: a reader of counters/rates need not special-case it
            assert {"received", "dropped", "malformed"} <= set(gone.counters)
            assert set(gone.rates) >= {"in", "out"} and gone.rates["in"] == 0.0

        # and the will is retained for whoever asks next
        async with aiomqtt.Client("127.0.0.1", broker, identifier=f"test2-{stage}") as c2:
            await c2.subscribe(st_topic, qos=1)
            st = await _next(c2, st_topic, lambda s, m: True)
            assert st.state == "offline"

    try:
        asyncio.run(main())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()  # type: ignore[union-attr]


@pytest.mark.timeout(60)
def test_retained_skeleton_and_graceful_goodbye(broker: int, tmp_path: Path) -> None:
    from replay_tools.synth import make_case
    from solver.calibrate import fit_skeleton

    take = make_case("human", seed=0, duration=12).take
    skel_path = tmp_path / "s.json"
    fit_skeleton(take.markers, take.rate, take.labels).save(skel_path)
    stage = f"t{uuid.uuid4().hex[:8]}"
    proc, _ep = _serve(stage, broker)

    async def main() -> None:
        async with aiomqtt.Client("127.0.0.1", broker, identifier=f"t-{stage}") as c:
            await c.subscribe(P.topic(stage, "reply"), qos=1)
            await asyncio.sleep(0.5)
            load = P.Command(stage=stage, cmd="load", args={"path": str(skel_path)}, id="L")
            await c.publish(P.topic(stage, "command"), P.encode(load), qos=1)
            r = await _next(c, P.topic(stage, "reply"), lambda r, m: r.id == "L")
            assert r.ok, r.error
        await asyncio.sleep(0.5)
        async with aiomqtt.Client("127.0.0.1", broker, identifier=f"t2-{stage}") as c2:
            await c2.subscribe(P.topic(stage, "skeleton"), qos=1)
            sk = await _next(c2, P.topic(stage, "skeleton"), lambda s, m: m.retain)
            assert sk.sver == r.result["sver"]
            await c2.subscribe(P.topic(stage, "status"), qos=1)
            await _next(c2, P.topic(stage, "status"), lambda s, m: s.state == "tracking")
            proc.send_signal(signal.SIGTERM)
            bye = await _next(c2, P.topic(stage, "status"), lambda s, m: s.state == "offline")
            assert "stopped" in bye.get("message")
        assert await asyncio.to_thread(proc.wait, 15) == 0

    try:
        asyncio.run(main())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()  # type: ignore[union-attr]
