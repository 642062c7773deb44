"""``bonestream demo``: the service and a synthetic subject, live, on this machine.

Starts the service in-process (ZeroMQ on loopback, OS-chosen ports), replays
``make_case("human")`` (or ``--recording FILE``, looped when shorter than ``--duration``)
into its PULL socket from a thread, and watches its output like any
consumer would: calibration progress first, then live figures once per second (frames in
and out per second, latency inside the service and end to end, marker residual).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import sys
import threading
import time
from typing import Any

import numpy as np

__all__ = ["register", "run"]

ANY = "tcp://127.0.0.1:*"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run the service on a synthetic subject and show calibration, then live figures",
        description=(
            "Start the live service in-process, replay a synthetic human subject (or a "
            "recording, --recording) into it over ZeroMQ on loopback, and show calibration "
            "progress and then live figures (frames in/out per second, latency, residual)."
        ),
    )
    p.add_argument(
        "--duration",
        type=float,
        default=90.0,
        metavar="SECONDS",
        help="seconds of take to replay (default 90)",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="replay speed factor, e.g. 4 for four times real time (default 1)",
    )
    p.add_argument(
        "--window",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="calibration window of the service (default 30)",
    )
    p.add_argument(
        "--refit-every",
        type=float,
        default=3.0,
        metavar="SECONDS",
        help="seconds of new motion between refits (default 3)",
    )
    p.add_argument(
        "--lock-after",
        type=float,
        default=45.0,
        metavar="SECONDS",
        help="if the fit has not converged after this much motion, send 'lock' as an "
        "operator would (default 45; 0 = never)",
    )
    p.add_argument("--seed", type=int, default=0, help="synthetic subject seed (default 0)")
    p.add_argument(
        "--recording",
        metavar="FILE",
        help="replay this C3D, TRC or MCAP take instead of the synthetic subject (looped, "
        "frame numbers running on, when shorter than --duration)",
    )
    p.set_defaults(func=run)


class _TimedSender:
    """Wrap a sender to remember when each frame number was sent (for end-to-end latency)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.sent: dict[int, int] = {}

    def send(self, m: Any, t_pub: int) -> None:
        self.sent[m.frame] = time.time_ns()
        self.inner.send(m, t_pub)
        if len(self.sent) > 100_000:
            self.sent.clear()

    def close(self) -> None:
        self.inner.close()


def run(args: argparse.Namespace) -> int:
    from service.cli import CliError

    if not (args.speed > 0 and args.duration > 0):
        raise CliError("--speed and --duration must be positive")
    return asyncio.run(_demo(args))


async def _demo(args: argparse.Namespace) -> int:
    import zmq
    import zmq.asyncio

    from replay_tools.replayer import Replayer, ZmqPushSender
    from replay_tools.synth import make_case
    from service import protocol as P
    from service.config import load_config
    from service.server import Server

    # The replayer spins in a thread for its deadlines; a shorter GIL switch interval keeps
    # that from adding milliseconds to the service's latency in this single process.
    sys.setswitchinterval(0.0005)
    out = sys.stdout
    if args.recording:
        from replay_tools.take import load_take

        take = load_take(args.recording)
        print(f"read {args.recording}: {take.n_frames / take.rate:.1f} s", file=out, flush=True)
    else:
        print(f"generating {args.duration:g} s of a synthetic human subject ...", file=out)
        take = make_case("human", seed=args.seed, duration=args.duration).take
    loop = take.n_frames / take.rate < args.duration
    cfg = load_config(
        None,
        {
            "zmq_pull": ANY,
            "zmq_pub": ANY,
            "zmq_cmd": ANY,
            "window": args.window,
            "refit_every": args.refit_every,
        },
    )
    server = Server(cfg)
    ep = await server.start()
    stop = asyncio.Event()
    serve_task = asyncio.create_task(server.run(stop))
    ctx = zmq.asyncio.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt_string(zmq.SUBSCRIBE, P.topic_prefix(cfg.stage))
    sub.connect(ep["zmq_pub"])
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(ep["zmq_cmd"])
    locked_by_us = False
    await asyncio.sleep(0.2)
    rstop = threading.Event()  # also ends a send the service is holding back
    sender = _TimedSender(ZmqPushSender(ep["zmq_pull"], linger_s=0, stop=rstop))
    replayer = Replayer(take, sender, speed=args.speed, loop=loop)
    wall_s = args.duration / args.speed if loop else replayer.duration_s
    print(
        f"service: pub {ep['zmq_pub']}  cmd {ep['zmq_cmd']}  pull {ep['zmq_pull']}\n"
        f"replaying {take.n_frames} frames, {take.n_markers} markers at {take.rate:g} Hz, "
        f"speed {args.speed:g} ({wall_s:.0f} s wall{', looped' if loop else ''})",
        file=out,
        flush=True,
    )
    t0 = time.monotonic()
    replay = asyncio.create_task(asyncio.to_thread(replayer.run, rstop))
    e2e: collections.deque[int] = collections.deque(maxlen=2000)
    core: collections.deque[int] = collections.deque(maxlen=2000)
    errs: collections.deque[float] = collections.deque(maxlen=500)
    t_skel: float | None = None
    take_skel: float | None = None
    n_pose = 0
    last_print = 0.0
    status: Any = None
    all_e2e: list[int] = []
    try:
        while not replay.done() or time.monotonic() - t0 < 0.5:
            if loop and time.monotonic() - t0 >= wall_s:
                break
            try:
                first = await asyncio.wait_for(sub.recv_multipart(), 0.25)
            except TimeoutError:
                if replay.done():
                    break
                continue
            # Drain to the newest message (a consumer that reads one message per wake-up
            # falls behind a fast publisher): count every pose, measure the newest one.
            batch = [first]
            while len(batch) < 5000:
                try:
                    batch.append(await sub.recv_multipart(zmq.NOBLOCK))
                except zmq.Again:
                    break
            now = time.time_ns()
            kinds = [P.parse_topic(t)[1] for t, _ in batch]
            n_pose += kinds.count("pose")
            newest = max((i for i, k in enumerate(kinds) if k == "pose"), default=-1)
            for i, ((_topic, payload), kind) in enumerate(zip(batch, kinds, strict=True)):
                if kind == "pose":
                    if i != newest:
                        continue
                    p = P.decode_pose(payload)
                    sent = sender.sent.get(p.frame)
                    if sent is not None:
                        e2e.append(now - sent)
                        all_e2e.append(now - sent)
                    core.append(p.lat_ns)
                    if np.isfinite(p.err).any():
                        errs.append(float(np.nanmean(p.err)))
                elif kind == "status":
                    status = P.decode_status(payload)
                    seen = float(status.extra.get("seconds_seen", 0.0))
                    if (
                        status.state == "calibrating"
                        and args.lock_after > 0
                        and seen >= args.lock_after
                        and status.counters.get("refits", 0) > 0
                        and not locked_by_us
                    ):
                        locked_by_us = True
                        await req.send(P.encode(P.Command(cmd="lock", id="demo-lock")))
                        reply = P.decode_reply(await asyncio.wait_for(req.recv(), 10))
                        print(
                            f"\n>>> not converged after {seen:.0f} s of motion: sent 'lock' -> "
                            f"{'ok' if reply.ok else reply.error}",
                            file=out,
                            flush=True,
                        )
                    if status.state == "tracking" and t_skel is None:
                        t_skel = time.monotonic() - t0
                        take_skel = t_skel * args.speed
                        print(
                            f"\n>>> skeleton locked after {take_skel:.1f} s of motion "
                            f"({t_skel:.1f} s wall)",
                            file=out,
                            flush=True,
                        )
                elif kind == "event":
                    ev = P.decode_event(payload)
                    if ev.event in ("fit", "fit_failed", "calibrated"):
                        print(f"  [{ev.event}] {ev.message}", file=out, flush=True)
            tnow = time.monotonic()
            if status is not None and tnow - last_print >= 1.0:
                last_print = tnow
                print(_line(status, e2e, core, errs, tnow - t0), file=out, flush=True)
    finally:
        rstop.set()
        await asyncio.gather(replay, return_exceptions=True)
        sender.close()
        sub.close(0)
        req.close(0)
        ctx.term()
        stop.set()
        await serve_task
    print("\nsummary", file=out)
    if t_skel is not None:
        how = "locked by the demo's 'lock'" if locked_by_us else "converged"
        print(
            f"  time to skeleton: {take_skel:.1f} s of motion, {t_skel:.1f} s wall ({how})",
            file=out,
        )
    else:
        print("  no skeleton locked: replay a longer take (--duration) or move more", file=out)
    if all_e2e:
        a = np.array(all_e2e) / 1e6
        print(
            f"  poses: {n_pose}; end-to-end latency p50 {np.percentile(a, 50):.2f} ms, "
            f"p99 {np.percentile(a, 99):.2f} ms (replay send -> pose received)",
            file=out,
        )
    if status is not None:
        print(f"  counters: {dict(status.counters)}", file=out)
    return 0 if t_skel is not None else 1


def _pct(d: collections.deque[int], q: float) -> float:
    return float(np.percentile(np.fromiter(d, np.float64), q)) / 1e6 if d else float("nan")


def _line(st: Any, e2e: Any, core: Any, errs: Any, t: float) -> str:
    rates = st.rates
    head = f"{t:6.1f} s  {st.state:<11}"
    if st.state == "calibrating":
        extra = st.extra
        missing = len(st.missing)
        seen = extra.get("seconds_seen", 0.0)
        return (
            f"{head} progress {100 * st.progress:5.1f}%  motion {seen:5.1f} s"
            f"  bodies {extra.get('bodies_found', 0):2d}  joints not yet covered {missing:2d}"
            f"  in {rates.get('in', 0):6.1f}/s  | {extra.get('message', '')[:60]}"
        )
    if st.state == "tracking":
        res = 1000 * float(np.median(errs)) if errs else float("nan")
        return (
            f"{head} in {rates.get('in', 0):6.1f}/s  out {rates.get('out', 0):6.1f}/s  "
            f"latency service p50 {_pct(core, 50):5.2f} ms, end-to-end p50 {_pct(e2e, 50):5.2f}"
            f" p99 {_pct(e2e, 99):6.2f} ms  residual {res:4.1f} mm"
        )
    return f"{head} {st.extra.get('message', '')}"
