"""The live service end to end: latency, sustained rate, event-loop lag during a refit.

Run: ``.venv/bin/python benchmarks/bench_service.py [--quick] [--blas-threads N]``

A real ``bonestream serve`` is started as a subprocess on loopback (``tcp://127.0.0.1:*``
ports, a temporary state directory holding the ground-truth skeleton of the synthetic
``human`` case, so it starts in ``tracking``). Then:

1. **Latency.** This process PUSHes ``markers`` frames (53 markers) on an absolute schedule
   (sleep to 0.3 ms before each deadline, then spin, like :class:`Replayer`); a receiver in a
   *separate process* SUBscribes to ``pose`` and stamps each arrival. Both use
   ``time.perf_counter_ns`` (CLOCK_MONOTONIC, shared by the processes on Linux), matched by
   frame number: latency = pose received - markers sent. The service's own ``lat_ns`` (frame
   read from its socket -> pose built) is reported beside it.
2. **Sustained rate.** The rate is stepped up; a rate is sustained when every frame sent
   produced a pose that reached the receiver. Drops are counted both at the receiver
   (missing poses) and by the service (``queue_dropped``, ``dropped`` counters).
3. **Event-loop lag during refits.** ``recalibrate``, then the human take is fed at 120 Hz so
   the service refits (in its worker process). Lag is measured from outside too:
   ``status`` commands on the command socket at 20 Hz, reply round-trip time recorded,
   compared with the same measurement while idle tracking at 120 Hz. The server's own
   ``loop_lag_ms`` from status (the overshoot of its 0.2 s ticker sleep) is printed too.

The markers are the synthetic human take's frames in order (cycled); at rates above its
120 Hz the same per-frame motion is simply played faster. Frame numbers increase across the
whole run so the service never sees a stale frame.

Timing on a shared 2-core machine is at the mercy of its load: the load average is printed
with the results, and the sender's own lateness is shown so a late sender can be told from a
slow service. Everything started here is stopped on exit (also on error and Ctrl-C).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import multiprocessing as mp
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# The service gets the environment as it was (it is measured as deployed); this process
# and the receiver only shuffle bytes and need no BLAS threads.
_SERVICE_ENV = dict(os.environ)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import msgpack  # noqa: E402
import numpy as np  # noqa: E402
import zmq  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import protocol as P  # noqa: E402

ANY = "tcp://127.0.0.1:*"
STAGE = P.DEFAULT_STAGE
SPIN_NS = 300_000
MIN_SECONDS = 3.0  # service --min-seconds: first refit after 3 s of motion (default 5)
REFIT_EVERY = 2.0

TARGET_P50_MS = 1.0
TARGET_P99_MS = 3.0
TARGET_RATE_HZ = 1000.0
TARGET_LAG_MS = 5.0
FIT_EVENTS = ("fit", "fit_failed", "calibrated")
AFTER_FIT_NS = 150_000_000


# --------------------------------------------------------------------------- receiver


def _echo_main(conn: Any) -> None:
    """The control: PULL markers, PUB a minimal "pose" with the same frame number at once.

    The same sockets, processes and machine as the service, without the service's work,
    so the table can show how much of the latency is loopback transport and scheduling."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pub = ctx.socket(zmq.PUB)
    for s in (pull, pub):
        s.setsockopt(zmq.LINGER, 0)
        s.bind(ANY)
    conn.send((pull.getsockopt_string(zmq.LAST_ENDPOINT), pub.getsockopt_string(zmq.LAST_ENDPOINT)))
    pose_topic = P.topic_bytes(STAGE, "pose")
    poller = zmq.Poller()
    poller.register(pull, zmq.POLLIN)
    poller.register(conn.fileno(), zmq.POLLIN)
    try:
        while True:
            events = dict(poller.poll(1000))
            if pull in events:
                while True:
                    try:
                        parts = pull.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    frame = msgpack.unpackb(parts[1])["frame"]
                    pub.send_multipart((pose_topic, msgpack.packb({"frame": frame, "lat_ns": 0})))
            if conn.fileno() in events and conn.recv() == "stop":
                return
            if os.getppid() != parent:
                return
    finally:
        pull.close(0)
        pub.close(0)
        ctx.term()


def _receiver_main(pub_addrs: list[str], conn: Any) -> None:
    """SUB to pose/status/event; stamp every arrival; hand the records over on "dump"."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when we stop
    parent = os.getppid()
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RCVHWM, 0)
    for kind in ("pose", "status", "event"):
        sub.setsockopt_string(zmq.SUBSCRIBE, P.topic(STAGE, kind))
    for addr in pub_addrs:
        sub.connect(addr)
    pose_topic = P.topic_bytes(STAGE, "pose")
    poller = zmq.Poller()
    poller.register(sub, zmq.POLLIN)
    poller.register(conn.fileno(), zmq.POLLIN)
    frames, t_recv, lat = array("q"), array("q"), array("q")
    others: list[tuple[int, str, Any]] = []
    ready = False
    clock = time.perf_counter_ns
    try:
        while True:
            events = dict(poller.poll(1000))
            if sub in events:
                while True:
                    try:
                        topic, payload = sub.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    t = clock()
                    if topic == pose_topic:
                        d = msgpack.unpackb(payload)
                        frames.append(d["frame"])
                        t_recv.append(t)
                        lat.append(d["lat_ns"])
                        continue
                    msg = P.decode(payload)
                    if isinstance(msg, P.Status):
                        others.append((t, "status", (msg.state, msg.extra)))
                        if not ready:
                            conn.send(("ready",))
                            ready = True
                    elif isinstance(msg, P.Event):
                        others.append((t, "event", (msg.event, msg.message)))
            if conn.fileno() in events:
                cmd = conn.recv()
                if cmd == "dump":
                    conn.send((frames.tobytes(), t_recv.tobytes(), lat.tobytes(), others))
                    frames, t_recv, lat, others = array("q"), array("q"), array("q"), []
                elif cmd == "stop":
                    return
            if os.getppid() != parent:  # the benchmark died without stopping us
                return
    finally:
        sub.close(0)
        ctx.term()


# --------------------------------------------------------------------------- service


def _pdeathsig() -> None:
    """In the child before exec: SIGTERM it if this benchmark dies (Linux)."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _children(pid: int) -> list[int]:
    out: list[int] = []
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(x) for x in f.read().split()]
    return out


class Service:
    """``bonestream serve`` in a subprocess; :meth:`stop` ends it and its refit worker."""

    def __init__(self, state_dir: Path, log_path: Path, blas_threads: int) -> None:
        env = dict(_SERVICE_ENV)
        if blas_threads > 0:
            for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                env[var] = str(blas_threads)
        self.blas = env.get("OPENBLAS_NUM_THREADS", "unset (library default)")
        self.log_path = log_path
        self._log = open(log_path, "w")
        cmd = [sys.executable, "-m", "service.cli", "serve", "-v"]
        cmd += ["--state-dir", str(state_dir)]
        cmd += ["--zmq-pull", ANY, "--zmq-pub", ANY, "--zmq-cmd", ANY]
        cmd += ["--min-seconds", str(MIN_SECONDS), "--refit-every", str(REFIT_EVERY)]
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            cwd=ROOT,
            env=env,
            preexec_fn=_pdeathsig,
        )
        self._known_children: set[int] = set()
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 60)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self.stop()
            raise RuntimeError(f"serve did not become ready; see its log:\n{self.log_text()}")
        self.endpoints: dict[str, Any] = json.loads(line)["ready"]

    def note_children(self) -> None:
        """Remember the service's children (the refit worker) so stop can reap them."""
        self._known_children.update(_children(self.proc.pid))

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int | None:
        self.note_children()
        rc = self.proc.poll()
        if rc is None:
            self.proc.send_signal(signal.SIGTERM)  # graceful: the server ends its worker
            try:
                rc = self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                rc = self.proc.wait(10)
        for pid in self._known_children:  # only processes this service started
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log.close()
        return rc


# --------------------------------------------------------------------------- sender


@dataclass
class Run:
    rate: float
    frames: np.ndarray  # frame numbers sent
    send_ns: np.ndarray  # perf_counter_ns at send
    late_ns: np.ndarray  # send - deadline
    rtt: list[tuple[int, float, str, bool, Any]] = field(default_factory=list)
    t0: int = 0  # perf_counter_ns of the schedule's start
    status_skipped: int = 0  # 20 Hz ticks skipped because a reply was still outstanding
    counters_before: dict[str, int] = field(default_factory=dict)
    counters_after: dict[str, int] = field(default_factory=dict)
    # filled from the receiver
    recv_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    recv_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    svc_lat_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    others: list[tuple[int, str, Any]] = field(default_factory=list)

    @property
    def n(self) -> int:
        return int(self.frames.size)

    def matched(self) -> tuple[np.ndarray, np.ndarray]:
        """(end-to-end latency ns, service lat_ns) of the poses of this run's frames."""
        if self.recv_frames.size == 0:
            return np.zeros(0), np.zeros(0)
        idx = self.recv_frames - self.frames[0]
        ok = (idx >= 0) & (idx < self.n)
        idx = idx[ok]
        return self.recv_ns[ok] - self.send_ns[idx], self.svc_lat_ns[ok]

    def poses(self) -> int:
        return int(np.unique(self.matched_frames()).size)

    def matched_frames(self) -> np.ndarray:
        f = self.recv_frames
        return f[(f >= self.frames[0]) & (f <= self.frames[-1])]

    def delta(self, key: str) -> int:
        return self.counters_after.get(key, 0) - self.counters_before.get(key, 0)

    def achieved_hz(self) -> float:
        span = (self.send_ns[-1] - self.send_ns[0]) / 1e9 if self.n > 1 else 0.0
        return (self.n - 1) / span if span > 0 else float("nan")


def _moving(c: dict[str, int]) -> dict[str, int]:
    """The counters frames move (``commands`` moves with every status we ask for)."""
    return {k: v for k, v in c.items() if k not in ("commands", "commands_failed")}


class Bench:
    def __init__(self, service: Service, take: Any) -> None:
        self.service = service
        ep = service.endpoints
        self.ctx = zmq.Context()
        self.push = self.ctx.socket(zmq.PUSH)
        self.push.setsockopt(zmq.LINGER, 0)
        self.push.connect(ep["zmq_pull"])
        self.req = self._req()
        self.labels = tuple(take.labels)
        self.xyz = np.ascontiguousarray(take.markers, dtype=np.float32)
        self.next_frame = 0
        self.src = 0
        self.n_cmd = 0
        self.topic = P.topic_bytes(STAGE, "markers")
        spawn = mp.get_context("spawn")
        self.echo_conn, child = spawn.Pipe()
        self.echo = spawn.Process(target=_echo_main, args=(child,), daemon=True)
        self.echo.start()
        if not self.echo_conn.poll(30):
            raise RuntimeError("echo process did not start")
        echo_pull, echo_pub = self.echo_conn.recv()
        self.push_echo = self.ctx.socket(zmq.PUSH)
        self.push_echo.setsockopt(zmq.LINGER, 0)
        self.push_echo.connect(echo_pull)
        parent, child = spawn.Pipe()
        self.conn = parent
        self.receiver = spawn.Process(
            target=_receiver_main, args=([ep["zmq_pub"], echo_pub], child), daemon=True
        )
        self.receiver.start()
        if not parent.poll(30):
            raise RuntimeError("receiver got no status from the service within 30 s")
        parent.recv()

    def _req(self) -> zmq.Socket[Any]:
        s = self.ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.REQ_RELAXED, 1)
        s.setsockopt(zmq.REQ_CORRELATE, 1)
        s.connect(self.service.endpoints["zmq_cmd"])
        return s

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.send("stop")
        with contextlib.suppress(Exception):
            self.echo_conn.send("stop")
        for proc in (self.receiver, self.echo):
            proc.join(3)
            if proc.is_alive():
                proc.terminate()
                proc.join(3)
        self.push.close(0)
        self.push_echo.close(0)
        self.req.close(0)
        self.ctx.term()

    # ---------------------------------------------------------------- commands
    def _send_cmd(self, name: str, **args: Any) -> str:
        self.n_cmd += 1
        cid = str(self.n_cmd)
        cmd = P.Command(cmd=name, args=args, id=cid)
        self.req.send(P.encode(cmd, seq=self.n_cmd, t_pub=time.time_ns()))
        return cid

    def _read_reply(self, cid: str) -> P.Reply:
        reply = P.decode_reply(self.req.recv())
        if reply.id != cid:
            raise RuntimeError(f"reply id {reply.id!r} for command {cid!r}")
        return reply

    def command(self, name: str, timeout_s: float = 15.0, **args: Any) -> P.Reply:
        cid = self._send_cmd(name, **args)
        if not self.req.poll(int(timeout_s * 1000)):
            raise RuntimeError(f"no reply to {name!r} within {timeout_s} s")
        return self._read_reply(cid)

    def counters(self) -> dict[str, int]:
        r = self.command("status")
        assert r.ok, r.error
        return dict(r.result["counters"])

    def dump(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Any]]:
        self.conn.send("dump")
        if not self.conn.poll(30):
            raise RuntimeError("receiver did not answer")
        f, t, lat, others = self.conn.recv()
        return (
            np.frombuffer(f, np.int64),
            np.frombuffer(t, np.int64),
            np.frombuffer(lat, np.int64),
            others,
        )

    # ---------------------------------------------------------------- streaming
    def _markers(self, frame: int, t_src: int, rate: float) -> P.Markers:
        xyz = self.xyz[self.src % self.xyz.shape[0]]
        self.src += 1
        return P.Markers(frame=frame, t_src=t_src, ids=self.labels, xyz=xyz, rate=rate)

    def stream(
        self, rate: float, seconds: float, status_hz: float = 0.0, echo: bool = False
    ) -> Run:
        """Send ``rate`` Hz for ``seconds`` on an absolute schedule; optionally ``status``
        commands at ``status_hz`` with their round-trip times. Then wait until the service
        has taken every frame and collect the receiver's records. ``echo``: send to the
        echo control process instead of the service."""
        before = {} if echo else self.counters()
        self.dump()  # forget anything received between runs
        n = max(2, round(rate * seconds))
        period = 1e9 / rate
        frames = np.arange(self.next_frame, self.next_frame + n, dtype=np.int64)
        self.next_frame += n
        send_ns = np.zeros(n, np.int64)
        late_ns = np.zeros(n, np.int64)
        run = Run(rate, frames, send_ns, late_ns, counters_before=before)
        clock = time.perf_counter_ns
        push, req, topic = (self.push_echo if echo else self.push), self.req, self.topic
        st_period = int(1e9 / status_hz) if status_hz > 0 else 0
        outstanding: tuple[str, int] | None = None
        t0 = clock() + 5_000_000
        run.t0 = t0
        st_next = t0 + int(period / 2)  # between two frames, not behind one's solve
        msg = self._markers(int(frames[0]), t0, rate)

        def take_reply(t: int) -> None:
            nonlocal outstanding
            assert outstanding is not None
            cid, t_sent = outstanding
            r = self._read_reply(cid)
            res = r.result or {}
            lag = res.get("loop_lag_ms", res.get("loop_lag"))
            if isinstance(lag, dict):  # the server reports {"last", "max_5s"} in ms
                lag = lag.get("last")
            run.rtt.append(
                (t_sent - t0, (t - t_sent) / 1e6, res.get("state", "?"),
                 bool(res.get("refit_running")), lag)
            )  # fmt: skip
            outstanding = None

        for i in range(n):
            deadline = t0 + int(i * period)
            while True:
                now = clock()
                if outstanding is not None and req.poll(0):
                    take_reply(clock())
                if st_period and now >= st_next:
                    if outstanding is None:
                        outstanding = (self._send_cmd("status"), clock())
                    else:
                        run.status_skipped += 1
                    while st_next <= now:
                        st_next += st_period
                left = deadline - clock()
                if left <= 0:
                    break
                if left > SPIN_NS:
                    wait = left - SPIN_NS
                    if st_period:
                        wait = min(wait, max(0, st_next - clock()))
                    if outstanding is not None:
                        # poll returns the moment the reply arrives (ms timeouts)
                        if req.poll(wait // 1_000_000):
                            take_reply(clock())
                    elif wait > 0:
                        time.sleep(wait / 1e9)
                # else spin to the deadline
            s = clock()
            push.send_multipart((topic, P.encode(msg, seq=i, t_pub=time.time_ns())))
            send_ns[i] = s
            late_ns[i] = s - deadline
            if i + 1 < n:
                msg = self._markers(int(frames[i + 1]), t0 + int((i + 1) * period), rate)
        if outstanding is not None:
            if req.poll(5000):
                take_reply(clock())
            else:  # REQ_RELAXED lets the next command go out anyway
                outstanding = None

        # settle: the service has taken every frame and its counters stopped moving
        # frames skipped by the tracking backlog policy never reach the core's "received"
        def taken(c: dict[str, int]) -> int:
            return c.get("received", 0) + c.get("queue_dropped", 0)

        want = taken(before) + n
        deadline_s = time.monotonic() + (0.2 if echo else 5.0)
        after = {} if echo else self.counters()
        while not echo and time.monotonic() < deadline_s:
            time.sleep(0.1)
            again = self.counters()
            if taken(again) >= want and _moving(again) == _moving(after):
                break
            after = again
        time.sleep(0.1)  # the last poses in flight to the receiver
        run.counters_after = after
        run.recv_frames, run.recv_ns, run.svc_lat_ns, run.others = self.dump()
        self.service.note_children()
        return run


# --------------------------------------------------------------------------- report


def pct(a: Any, q: float) -> float:
    a = np.asarray(a, np.float64)
    return float(np.percentile(a, q)) if a.size else float("nan")


def fmt(x: float, nd: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{nd}f}"


def table(headers: list[str], rows: list[list[str]]) -> str:
    w = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    lines = ["  ".join(h.rjust(w[i]) for i, h in enumerate(headers))]
    lines.append("  ".join("-" * x for x in w))
    lines += ["  ".join(c.rjust(w[i]) for i, c in enumerate(r)) for r in rows]
    return "\n".join(lines)


def latency_row(r: Run, who: str = "service") -> list[str]:
    e2e, svc = r.matched()
    e2e_ms, svc_ms = e2e / 1e6, svc / 1e6
    if who != "service":
        svc_ms = np.zeros(0)
    return [
        who,
        f"{r.rate:g}",
        fmt(r.achieved_hz(), 0),
        str(r.n),
        str(r.poses()),
        str(r.n - r.poses()),
        fmt(pct(e2e_ms, 50), 3),
        fmt(pct(e2e_ms, 99), 3),
        fmt(float(np.max(e2e_ms)) if e2e_ms.size else float("nan"), 2),
        fmt(pct(svc_ms, 50), 3),
        fmt(pct(svc_ms, 99), 3),
        fmt(pct(r.late_ns / 1e6, 99), 3),
    ]


LAT_HEADERS = [
    "through",
    "rate Hz",
    "sent Hz",
    "frames",
    "poses",
    "missing",
    "e2e p50",
    "e2e p99",
    "e2e max",
    "lat_ns p50",
    "lat_ns p99",
    "send-late p99",
]


def rtt_row(name: str, samples: list[float], skipped: int | None = None) -> list[str]:
    over = sum(x > TARGET_LAG_MS for x in samples)
    return [
        name,
        str(len(samples)),
        fmt(pct(samples, 50), 3),
        fmt(pct(samples, 99), 2),
        fmt(max(samples) if samples else float("nan"), 2),
        f"{over} ({100 * over / len(samples):.1f}%)" if samples else "-",
        "-" if skipped is None else str(skipped),
    ]


def verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs (under a minute)")
    ap.add_argument(
        "--blas-threads",
        type=int,
        default=0,
        help="set OPENBLAS/OMP/MKL_NUM_THREADS for the service (0 = leave its environment)",
    )
    args = ap.parse_args(argv)
    quick = args.quick
    lat_s = 2.0 if quick else 5.0
    step_s = 2.0 if quick else 4.0
    base_s = 2.0 if quick else 4.0
    echo_s = 2.0 if quick else 3.0
    refit_s = 16.0 if quick else 45.0
    lat_rates = (120.0, 480.0, 1000.0)
    step_rates = (120.0, 240.0, 480.0, 1000.0, 1500.0, 2000.0)

    load0 = os.getloadavg()
    t_start = time.monotonic()
    print(f"bonestream service benchmark ({'quick' if quick else 'full'})")
    print(
        f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} "
        f"on {os.cpu_count()} CPUs (shared machine: figures move with the load)"
    )

    from replay_tools.synth import make_case

    case = make_case("human", seed=0, duration=max(refit_s, 20.0))
    take = case.take
    skel = case.truth.to_skeleton()

    tmp = Path(tempfile.mkdtemp(prefix="bench_service_"))
    service: Service | None = None
    bench: Bench | None = None

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    try:
        state_dir = tmp / "state"
        state_dir.mkdir()
        skel.save(state_dir / "skeleton.json")  # the service resumes tracking with it
        service = Service(state_dir, tmp / "serve.log", args.blas_threads)
        if service.endpoints.get("state") != "tracking":
            raise RuntimeError(f"service is not tracking at start: {service.endpoints}")
        bench = Bench(service, take)
        print(
            f"service pid {service.proc.pid}, state {service.endpoints['state']}, "
            f"skeleton {skel.id!r}: {len(skel.bodies)} bodies, {len(take.labels)} markers; "
            f"service OPENBLAS_NUM_THREADS: {service.blas}"
        )
        print(
            f"endpoints: pull {service.endpoints['zmq_pull']}, pub {service.endpoints['zmq_pub']}"
        )
        print()

        bench.stream(120.0, 1.0)  # warm up (solver caches, first-frame paths)

        # 1. latency
        lat_runs = [bench.stream(r, lat_s) for r in lat_rates]
        echo_runs = [bench.stream(r, echo_s, echo=True) for r in (480.0, 1000.0)]
        # 2. sustained rate
        step_runs = [bench.stream(r, step_s) for r in step_rates]
        # 3. loop lag: idle baseline, then calibrating with refits
        base = bench.stream(120.0, base_s, status_hz=20.0)
        rc = bench.command("recalibrate")
        if not rc.ok:
            raise RuntimeError(f"recalibrate refused: {rc.error}")
        bench.src = 0  # the take from its start: the motion the calibrator needs
        cal = bench.stream(120.0, refit_s, status_hz=20.0)
        log = service.log_text()
    finally:
        if bench is not None:
            bench.close()
        rc_svc = service.stop() if service is not None else None
        shutil.rmtree(tmp, ignore_errors=True)

    # ------------------------------------------------------------------ tables
    print("1. End-to-end latency, markers PUSH -> pose SUB (ms; lat_ns = the service's own)")
    print(f"   {lat_s:g} s per rate; frames whose pose never arrived are excluded from figures")
    rows = [latency_row(r) for r in lat_runs]
    rows += [latency_row(r, "echo control") for r in echo_runs]
    print(table(LAT_HEADERS, rows))
    print(
        "   echo control: the same sender, receiver and loopback sockets, but a trivial process"
        "\n   that republishes each frame number at once: the floor this machine allows."
        "\n   send-late: the sender's own lateness against its schedule (machine stalls)."
    )
    print()

    print(f"2. Sustained rate, stepped up ({step_s:g} s each): every frame -> a pose?")
    rows = []
    for r in step_runs:
        e2e, _ = r.matched()
        rows.append(
            [
                f"{r.rate:g}",
                fmt(r.achieved_hz(), 0),
                str(r.n),
                str(r.poses()),
                str(r.n - r.poses()),
                str(r.delta("queue_dropped")),
                str(r.delta("dropped")),
                str(r.delta("solve_errors")),
                fmt(pct(e2e / 1e6, 50), 3),
                fmt(pct(e2e / 1e6, 99), 2),
                "yes" if r.poses() == r.n else "NO",
            ]
        )
    print(
        table(
            [
                "rate Hz",
                "sent Hz",
                "frames",
                "poses",
                "missing",
                "svc queue_dropped",
                "svc dropped",
                "solve_errors",
                "e2e p50",
                "e2e p99",
                "no drops",
            ],
            rows,
        )
    )
    best = 0.0
    for r in step_runs:
        if r.poses() != r.n:
            break
        best = r.rate
    best_any = max((r.rate for r in step_runs if r.poses() == r.n), default=0.0)
    print(
        "   highest rate sustained without drops (all lower rates too): "
        + (f"{best:g} Hz" if best else f"none (even {step_rates[0]:g} Hz lost frames)")
    )
    if best_any != best:
        print(f"   (a higher rate, {best_any:g} Hz, also had no drops: the ceiling is noisy)")
    print()

    print("3. Event-loop lag while refits run (ms)")
    lags = [x[4] for x in cal.rtt if x[4] is not None]
    if lags:
        method = "the server's own loop-lag figure from status"
    else:
        method = (
            "no loop-lag metric in status: measured from outside as the round-trip time of "
            "'status' commands on the command socket at 20 Hz, while markers stream at 120 Hz"
        )
    print(f"   method: {method}")
    print(
        f"   (sender lateness meanwhile: p99 {fmt(pct(cal.late_ns / 1e6, 99))} ms, "
        f"max {fmt(float(cal.late_ns.max()) / 1e6)} ms: stalls of this process inflate rtt too)"
    )
    base_rtt = [x[1] for x in base.rtt]
    cal_rtt = [x[1] for x in cal.rtt if x[2] != "tracking"]
    refit_rtt = [x[1] for x in cal.rtt if x[3]]
    norefit_rtt = [x[1] for x in cal.rtt if not x[3] and x[2] != "tracking"]
    # replies asked for just after a refit result came back: the loop then applies it,
    # flushes the frames held back meanwhile and hands the next refit to the worker
    fit_t = np.array([e[0] for e in cal.others if e[1] == "event" and e[2][0] in FIT_EVENTS])
    after_fit = [
        x[1]
        for x in cal.rtt
        if x[2] != "tracking" and np.any(np.abs(cal.t0 + x[0] - fit_t) <= AFTER_FIT_NS)
    ]
    idle = pct(base_rtt, 50)
    print(
        table(
            [
                "condition",
                "replies",
                "rtt p50",
                "rtt p99",
                "rtt max",
                f"> {TARGET_LAG_MS:g} ms",
                "20 Hz ticks skipped",
            ],
            [
                rtt_row("tracking 120 Hz, no refit (baseline)", base_rtt, base.status_skipped),
                rtt_row("calibrating, all", cal_rtt, cal.status_skipped),
                rtt_row("calibrating, refit not running", norefit_rtt),
                rtt_row("calibrating, refit running", refit_rtt),
                rtt_row(
                    f"calibrating, within {AFTER_FIT_NS / 1e6:g} ms of a refit result", after_fit
                ),
            ],
        )
    )
    if lags:
        print(f"   server loop lag: p50 {pct(lags, 50):.2f}, p99 {pct(lags, 99):.2f} ms")
    refit_log = [float(m) for m in re.findall(r"refit \d+ took ([\d.]+) s", log)]
    events = [e[2][0] for e in cal.others if e[1] == "event"]
    ev_counts = {k: events.count(k) for k in dict.fromkeys(events)}
    states = [x[2] for x in cal.rtt]
    print(
        f"   refits finished (service log): {len(refit_log)}, durations "
        f"{', '.join(f'{d:.1f}' for d in refit_log) or '-'} s; events: {ev_counts or '-'}; "
        f"status replies with refit_running: {len(refit_rtt)} of {len(cal.rtt)}; "
        f"state at the end: {states[-1] if states else '?'}"
    )
    lag_refit = [x - idle for x in refit_rtt]
    print(
        f"   loop lag estimate = rtt - baseline median ({idle:.3f} ms): during refits p99 "
        f"{fmt(pct(lag_refit, 99))}, max {fmt(max(lag_refit) if lag_refit else float('nan'))}"
    )
    print()

    # ------------------------------------------------------------------ targets
    r480 = next(r for r in lat_runs if r.rate == 480.0)
    e480, _ = r480.matched()
    p50_480, p99_480 = pct(e480 / 1e6, 50), pct(e480 / 1e6, 99)
    lag_p99 = pct(lag_refit, 99) if lag_refit else float("nan")
    lag_max = max(lag_refit) if lag_refit else float("nan")
    print("Targets (from the issue)")
    print(
        table(
            ["target", "measured", "verdict"],
            [
                ["e2e median < 1 ms at 480 Hz", f"{fmt(p50_480, 3)} ms", verdict(p50_480 < 1)],
                ["e2e p99 < 3 ms at 480 Hz", f"{fmt(p99_480, 3)} ms", verdict(p99_480 < 3)],
                [
                    "1000 Hz sustained (no drops)",
                    f"highest clean step {best:g} Hz" if best else "no clean step",
                    verdict(best >= TARGET_RATE_HZ),
                ],
                [
                    "loop lag < 5 ms during refit (p99)",
                    f"{fmt(lag_p99)} ms" if lag_refit else "no refit observed",
                    verdict(lag_p99 < TARGET_LAG_MS) if lag_refit else "not measured",
                ],
                [
                    "loop lag < 5 ms during refit (max)",
                    f"{fmt(lag_max)} ms" if lag_refit else "no refit observed",
                    verdict(lag_max < TARGET_LAG_MS) if lag_refit else "not measured",
                ],
            ],
        )
    )
    load1 = os.getloadavg()
    print()
    print(
        f"load average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; "
        f"wall {time.monotonic() - t_start:.0f} s; service exit code {rc_svc}"
    )
    warnings = [ln for ln in log.splitlines() if " WARNING " in ln or " ERROR " in ln]
    if warnings:
        print(f"service warnings/errors ({len(warnings)}), first few:")
        for ln in warnings[:5]:
            print(f"   {ln[:200]}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("interrupted; everything started was stopped", file=sys.stderr)
        sys.exit(130)
