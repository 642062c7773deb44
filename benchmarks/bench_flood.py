"""A calibrating service under a source sending flat out, over each input transport.

Run: ``.venv/bin/python benchmarks/bench_flood.py [--seconds S] [--transports push,pub,osc]``

For each transport a real ``bonestream serve`` (calibrating, empty state directory) is fed
by ``bonestream replay --fast --loop`` of the synthetic human take, and this process polls
``status`` on the command socket every 0.5 s for ``--seconds``. Printed per transport: frames
accepted per second, frames the service dropped (``dropped``, ``queue_dropped``), rows the
calibration filled for frames that never arrived (``missing_frames``: UDP loss, PUB's
high-water mark), refits done and failed, and the ``status`` round trip (median / max).

What it shows: a PUSH source is held back by ZeroMQ flow control and loses nothing; PUB and
OSC cannot be held back and lose frames on the way, which the calibration keeps as gaps;
and however fast the source, ``status`` is answered (each reader yields to the loop every
few messages; before that, a flat-out PUB replay left ``status`` unanswered for 290 s).
Timing on a shared 2-core machine depends on its load, printed with the results.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

import msgpack
import zmq

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "service.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _status(req: zmq.Socket, n: int) -> tuple[dict, float]:  # type: ignore[type-arg]
    t = time.perf_counter()
    cmd = {"v": 1, "k": "command", "stage": "default", "seq": n, "t_pub": time.time_ns()}
    req.send(msgpack.packb({**cmd, "cmd": "status", "args": {}, "id": str(n)}))
    if not req.poll(30_000):
        raise TimeoutError("no reply to status within 30 s")
    reply = msgpack.unpackb(req.recv())
    return reply.get("result", {}), time.perf_counter() - t


def run(transport: str, take: Path, seconds: float) -> dict[str, float | str]:
    """One flooded calibration; returns the figures printed for it."""
    port_in, port_cmd = _free_port(), _free_port()
    serve_in = {
        "push": ["--zmq-pull", f"tcp://127.0.0.1:{port_in}"],
        "pub": ["--zmq-sub", f"tcp://127.0.0.1:{port_in}"],
        "osc": ["--osc-in", str(port_in)],
    }[transport]
    replay_out = {
        "push": ["--zmq-push", f"tcp://127.0.0.1:{port_in}"],
        "pub": ["--zmq-pub", f"tcp://127.0.0.1:{port_in}"],
        "osc": ["--osc", f"127.0.0.1:{port_in}"],
    }[transport]
    with tempfile.TemporaryDirectory() as state:
        out = ["--zmq-pub", f"tcp://127.0.0.1:{_free_port()}"]
        out += ["--zmq-cmd", f"tcp://127.0.0.1:{port_cmd}"]
        serve = subprocess.Popen(
            [*CLI, "serve", "--state-dir", state, *serve_in, *out],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        replay = None
        ctx = zmq.Context()
        req = ctx.socket(zmq.REQ)
        req.setsockopt(zmq.LINGER, 0)
        try:
            assert serve.stdout is not None and serve.stdout.readline(), "serve did not start"
            req.connect(f"tcp://127.0.0.1:{port_cmd}")
            replay = subprocess.Popen(
                [*CLI, "replay", str(take), *replay_out, "--fast", "--loop"],
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            rtt: list[float] = []
            first: tuple[float, int] | None = None
            st: dict = {}  # type: ignore[type-arg]
            t_end = time.perf_counter() + seconds
            n = 0
            while time.perf_counter() < t_end:
                n += 1
                st, dt = _status(req, n)
                rtt.append(dt)
                c = st.get("counters", {})
                if first is None and c.get("accepted", 0) > 0:
                    first = (time.perf_counter(), int(c["accepted"]))
                time.sleep(0.5)
            c = st.get("counters", {})
            rate = 0.0
            if first is not None:
                rate = (int(c.get("accepted", 0)) - first[1]) / (time.perf_counter() - first[0])
            return {
                "transport": transport,
                "state": str(st.get("state")),
                "accepted_per_s": rate,
                "dropped": float(c.get("dropped", 0)),
                "queue_dropped": float(c.get("queue_dropped", 0)),
                "missing_frames": float(c.get("missing_frames", 0)),
                "refits": float(c.get("refits", 0)),
                "refit_failures": float(c.get("refit_failures", 0)),
                "status_ms_median": 1e3 * median(rtt),
                "status_ms_max": 1e3 * max(rtt),
            }
        finally:
            if replay is not None:
                replay.kill()
                replay.wait(10)
            serve.terminate()
            try:
                serve.wait(10)
            except subprocess.TimeoutExpired:
                serve.kill()
            req.close(0)
            ctx.term()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="flood per transport (s)")
    ap.add_argument("--transports", default="push,pub,osc")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        take = Path(tmp) / "human.c3d"
        subprocess.run(
            [*CLI, "synth", "human", "--out", str(take), "--duration", "90"],
            cwd=ROOT,
            check=True,
            stdout=subprocess.DEVNULL,
        )
        print(f"load average {os.getloadavg()[0]:.2f}; {args.seconds:g} s per transport")
        for transport in args.transports.split(","):
            r = run(transport, take, args.seconds)
            print(
                f"{r['transport']:>4}: {r['state']}, {r['accepted_per_s']:,.0f} frames/s "
                f"accepted, dropped {r['dropped']:.0f} (queue {r['queue_dropped']:.0f}), "
                f"missing {r['missing_frames']:.0f}, refits {r['refits']:.0f} "
                f"(failed {r['refit_failures']:.0f}), status "
                f"{r['status_ms_median']:.1f} / {r['status_ms_max']:.1f} ms median / max",
                flush=True,
            )


if __name__ == "__main__":
    main()
