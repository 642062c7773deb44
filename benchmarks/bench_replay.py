"""Replay send-time jitter and codec speed.

Run: ``.venv/bin/python benchmarks/bench_replay.py [--seconds S]``

Jitter: a synthetic 50-marker take is replayed in real time through a real ZeroMQ XPUB on
loopback, drained by a SUB in a *separate process* (a drain thread in this process would
compete for the GIL and measure itself). Lateness is the replayer's send time minus the
frame's absolute deadline; the target is a 99th percentile under 1 ms at 120 Hz.

Codecs: median time per call of the PROTOCOL.md codecs (50-marker frame, 16-body pose) and
of the OSC codecs, over repeated batches.

Timing on a shared machine is at the mercy of its load: the load average is printed with
the results so a bad run can be told from a regression.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from replay_tools.replayer import Replayer, ZmqPubSender
from replay_tools.take import Take
from service import osc_codec
from service import protocol as P

_DRAIN = """
import sys, zmq
ctx = zmq.Context(); s = ctx.socket(zmq.SUB); s.setsockopt(zmq.RCVHWM, 0)
s.setsockopt(zmq.SUBSCRIBE, b"mocap/v1/"); s.connect(sys.argv[1])
n, want = 0, int(sys.argv[2])
while n < want and s.poll(3000):
    s.recv_multipart(); n += 1
print(n)
"""


def synthetic_take(seconds: float, rate: float, n_markers: int = 50) -> Take:
    rng = np.random.default_rng(0)
    n = round(seconds * rate)
    xyz = np.cumsum(rng.normal(scale=1e-3, size=(n, n_markers, 3)), axis=0) + 1.0
    frames = np.arange(n, dtype=np.int64)
    return Take(
        markers=xyz,
        labels=tuple(f"M{i:02d}" for i in range(n_markers)),
        rate=rate,
        frames=frames,
        times=frames / rate,
    )


def jitter(rate: float, seconds: float) -> dict[str, float]:
    take = synthetic_take(seconds, rate)
    sender = ZmqPubSender("tcp://127.0.0.1:*")
    drain = subprocess.Popen(
        [sys.executable, "-c", _DRAIN, sender.endpoint, str(take.n_frames)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        if sender.wait_for_subscribers(30) < 1:
            raise RuntimeError("the draining subscriber never subscribed")
        stats = Replayer(take, sender).run()
        received = int(drain.communicate(timeout=30)[0].strip() or 0)
    finally:
        sender.close()
        if drain.poll() is None:
            drain.kill()
            drain.wait()
    late = stats.lateness * 1e3
    return {
        "rate": rate,
        "frames": stats.frames_sent,
        "received": received,
        "p50_ms": float(np.percentile(late, 50)),
        "p99_ms": float(np.percentile(late, 99)),
        "max_ms": float(late.max()),
        "over_1ms": int((late > 1.0).sum()),
    }


def baseline(rate: float, seconds: float, spin_s: float = 3e-4) -> dict[str, float]:
    """The same sleep-then-spin schedule with nothing to send: what the OS alone gives.

    Comparing with :func:`jitter` separates the replayer's own cost from wake-up latency
    of a busy machine.
    """
    n = round(seconds * rate)
    late = np.empty(n)
    t0 = time.perf_counter()
    for i in range(n):
        deadline = t0 + i / rate
        left = deadline - time.perf_counter()
        if left > spin_s:
            time.sleep(left - spin_s)
        while time.perf_counter() < deadline:
            pass
        late[i] = time.perf_counter() - deadline
    late *= 1e3
    return {
        "rate": rate,
        "frames": n,
        "received": 0,
        "p50_ms": float(np.percentile(late, 50)),
        "p99_ms": float(np.percentile(late, 99)),
        "max_ms": float(late.max()),
        "over_1ms": int((late > 1.0).sum()),
    }


def median_us(fn, number: int = 2000, repeat: int = 7) -> float:
    return statistics.median(
        t / number * 1e6 for t in timeit.repeat(fn, number=number, repeat=repeat)
    )


def codecs() -> list[tuple[str, float]]:
    rng = np.random.default_rng(1)
    markers = P.Markers(
        frame=1,
        t_src=123_456_789,
        t_pub=1,
        ids=tuple(f"M{i:02d}" for i in range(50)),
        xyz=rng.normal(size=(50, 3)),
        rate=120.0,
    )
    q = rng.normal(size=(16, 4))
    pose = P.Pose(
        frame=1, t_src=2, t_pub=3, skel="subject", sver=1, pos=rng.normal(size=(16, 3)),
        rot=q, wrot=q, joints=rng.normal(size=(15, 3)), err=rng.random(16), lat_ns=100,
    )  # fmt: skip
    mb, pb = P.encode(markers), P.encode(pose)
    osc_m = osc_codec.encode_markers_message(markers)
    names = [f"body{i}" for i in range(16)]
    return [
        ("encode markers (50)", median_us(lambda: P.encode(markers))),
        ("decode markers (50)", median_us(lambda: P.decode_markers(mb))),
        ("encode pose (16 bodies)", median_us(lambda: P.encode(pose))),
        ("decode pose (16 bodies)", median_us(lambda: P.decode_pose(pb))),
        ("OSC encode markers (50)", median_us(lambda: osc_codec.encode_markers_message(markers))),
        (
            "OSC decode markers (50)",
            median_us(lambda: osc_codec.decode_markers_packet(osc_m), number=200),
        ),
        ("OSC encode pose (16)", median_us(lambda: osc_codec.encode_pose_packets(pose, names))),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="replay length per rate")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs\n")
    print("replay send-time lateness vs absolute schedule (ZeroMQ XPUB, loopback, SUB draining)")
    print(f"{'':>9} {'rate Hz':>8} {'frames':>7} {'recv':>7} {'p50 ms':>8} {'p99 ms':>8} "
          f"{'max ms':>8} {'>1 ms':>6}")  # fmt: skip
    for rate in (120.0, 1000.0):
        for what, fn in (("replay", jitter), ("baseline", baseline)):
            r = fn(rate, args.seconds)
            print(
                f"{what:>9} {r['rate']:8.0f} {r['frames']:7d} {r['received']:7d} "
                f"{r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {r['max_ms']:8.3f} {r['over_1ms']:6d}"
            )
    print("(baseline: the same sleep+spin schedule sending nothing: the machine's own jitter)")
    print("\ncodec, median us per call")
    for name, us in codecs():
        print(f"  {name:<26} {us:8.2f}")


if __name__ == "__main__":
    main()
