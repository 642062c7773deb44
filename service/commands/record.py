"""``bonestream record``: write a live ZeroMQ or OSC stream to a recording (.mcap).

Stops cleanly on Ctrl-C, SIGTERM, ``--duration`` or ``--frames`` and always finishes the
file (summary and footer). Even a ``kill -9`` leaves a readable file up to the last
closed chunk (at most half a second old, see :mod:`replay_tools.recording`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from service import protocol as P


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "record",
        help="record a ZeroMQ or OSC stream to a .mcap recording",
        description="Subscribe to a bonestream or capture stream and write a recording. "
        "Progress (frames written, rate) goes to stderr once a second.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--zmq-sub", metavar="ADDR", help="connect a SUB socket, e.g. tcp://127.0.0.1:5550"
    )
    src.add_argument("--zmq-pull", metavar="ADDR", help="bind a PULL socket (for PUSH senders)")
    src.add_argument(
        "--osc-in",
        metavar="PORT",
        type=int,
        help="listen for OSC on UDP 127.0.0.1:PORT (0: any free port)",
    )
    p.add_argument(
        "--out", required=True, metavar="FILE.mcap", help="recording to write (overwritten)"
    )
    p.add_argument(
        "--topics",
        metavar="KINDS",
        help=f"comma-separated kinds to record ({','.join(P.KINDS)}); default: all",
    )
    p.add_argument(
        "--stage",
        metavar="NAME",
        help="only this stage (ZeroMQ); the stage given to OSC input (default 'default')",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument(
        "--frames", type=int, metavar="N", help="stop after N frames (markers, else pose messages)"
    )
    p.add_argument(
        "--rate",
        type=float,
        metavar="HZ",
        help="nominal rate to stamp on OSC input (OSC does not carry it)",
    )
    p.add_argument(
        "--fsync",
        action="store_true",
        help="fsync each chunk (survive power loss, not just a crash)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def _kinds(text: str | None) -> list[str] | None:
    from service.cli import CliError

    if text is None:
        return None
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in P.KINDS]
    if bad or not kinds:
        got = ", ".join(bad) or "(none)"
        raise CliError(f"--topics: unknown kind(s) {got}; choose from {', '.join(P.KINDS)}")
    return kinds


def run(args: argparse.Namespace) -> int:
    from replay_tools.recorder import RecorderStats, record_osc, record_zmq
    from replay_tools.recording import RecordingWriter
    from service.cli import CliError

    kinds = _kinds(args.topics)
    if args.stage is not None:
        try:
            P.topic(args.stage, "markers")
        except ValueError as exc:
            raise CliError(f"--stage: {exc}") from None
    out = Path(args.out)
    if out.suffix.lower() != ".mcap":
        raise CliError(f"--out {out}: a recording is an .mcap file (use convert for C3D/TRC)")
    if out.is_dir() or not out.parent.is_dir():
        where = "is a directory" if out.is_dir() else f"is in {out.parent}, which does not exist"
        raise CliError(f"--out {out} {where}")
    if args.frames is not None and args.frames <= 0:
        raise CliError("--frames must be positive")
    if args.duration is not None and args.duration <= 0:
        raise CliError("--duration must be positive")
    source = (
        f"zmq-sub {args.zmq_sub}" if args.zmq_sub else
        f"zmq-pull {args.zmq_pull}" if args.zmq_pull else f"osc udp 127.0.0.1:{args.osc_in}"
    )  # fmt: skip
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = sys.stderr.isatty()

    seen_malformed = 0

    def progress(st: RecorderStats) -> None:
        nonlocal seen_malformed
        if st.malformed > seen_malformed:
            # At most one line a second, however fast a broken sender is: the reason is
            # what a person needs, the count is in the progress line and the summary.
            seen_malformed = st.malformed
            print(f"record: malformed input skipped: {st.last_error}", file=sys.stderr)
        if args.quiet:
            return
        line = (
            f"record: {st.frames} frames written, {st.rate_hz:.1f} Hz, "
            f"{st.malformed} malformed, {st.elapsed_s:.0f} s"
        )
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)

    # the file is made only once the input is bound: a bind that fails (address in use)
    # leaves whatever --out names as it was
    writer = RecordingWriter(
        args.out, source=source, rate=args.rate, stage=args.stage, fsync=args.fsync,
        open_now=False,
    )  # fmt: skip

    def ready(endpoint: str) -> None:
        writer.open()
        print(f"record: listening on {endpoint}, writing {args.out}", file=sys.stderr, flush=True)

    try:
        with writer:
            common: dict[str, Any] = dict(
                duration_s=args.duration, max_frames=args.frames, stop=stop,
                progress=progress, on_ready=ready,
            )  # fmt: skip
            if args.osc_in is not None:
                rec = record_osc(
                    args.osc_in,
                    writer,
                    stage=args.stage or P.DEFAULT_STAGE,
                    rate=args.rate,
                    **common,
                )
            else:
                rec = record_zmq(
                    args.zmq_sub or args.zmq_pull, writer, pull=args.zmq_pull is not None,
                    kinds=kinds, stage=args.stage, **common,
                )  # fmt: skip
            writer.close(rec.summary())
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    st = rec.stats
    if tty and not args.quiet:
        print(file=sys.stderr)
    print(
        f"record: done, {st.frames} frames ({st.messages} messages) in {st.elapsed_s:.1f} s "
        f"-> {args.out}; {st.malformed} malformed"
        + (f" (last: {st.last_error})" if st.malformed else ""),
        file=sys.stderr,
    )
    return 0
