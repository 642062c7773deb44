"""``bonestream replay FILE``: send a take (recording, C3D, TRC) as a live markers stream."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType
from typing import Any

from service import protocol as P


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "replay",
        help="send a recording, C3D or TRC as a live markers stream",
        description="Replay a take's markers frames over ZeroMQ or OSC on an absolute "
        "schedule, keeping the original frame numbers and times.",
    )
    p.add_argument("file", metavar="FILE", help=".mcap recording, .c3d or .trc")
    dst = p.add_mutually_exclusive_group(required=True)
    dst.add_argument(
        "--zmq-pub",
        metavar="ADDR",
        help="bind a (X)PUB socket, e.g. tcp://127.0.0.1:5550 (port * = any)",
    )
    dst.add_argument("--zmq-push", metavar="ADDR", help="connect a PUSH socket to a bound PULL")
    dst.add_argument("--osc", metavar="HOST:PORT", help="send OSC /bonestream/markers over UDP")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="playback speed (default 1: real time)",
    )
    pace.add_argument(
        "--fast", action="store_true", help="as fast as possible (PUB may drop; prefer --zmq-push)"
    )
    p.add_argument("--loop", action="store_true", help="start over at the end until interrupted")
    p.add_argument("--start", type=int, metavar="FRAME", help="first capture frame number to send")
    p.add_argument(
        "--end", type=int, metavar="FRAME", help="last capture frame number to send (inclusive)"
    )
    p.add_argument(
        "--stage",
        default=None,
        metavar="NAME",
        help="stage of the messages sent (default 'default'); for a recording of several "
        "stages also the one replayed",
    )
    p.add_argument(
        "--wait-subscribers",
        type=float,
        default=2.0,
        metavar="S",
        help="with --zmq-pub, wait up to S seconds for a subscriber before sending, "
        "so the first frames are not lost to the slow-joiner problem (default 2)",
    )
    p.add_argument(
        "--wait-receiver",
        type=float,
        default=10.0,
        metavar="S",
        help="with --zmq-push, give up when nothing has pulled the first frame after S "
        "seconds (default 10); once frames flow, a receiver that holds them back is waited for",
    )
    p.add_argument("--quiet", action="store_true", help="only errors")
    p.set_defaults(func=run)


def _host_port(text: str) -> tuple[str, int]:
    from service.cli import CliError

    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise CliError(f"--osc: expected HOST:PORT, got {text!r}")
    if not 0 < int(port) < 65536:
        raise CliError(f"--osc: port {port} is not a UDP port (1-65535)")
    return host, int(port)


def _load(path: str, stage: str | None) -> Any:
    """The take to replay. A recording of several stages is replayed one stage at a time:
    ``--stage`` names it (and is the stage sent as); it had been refused with "choose one"
    and no way to (an outside audit)."""
    from replay_tools.errors import SeveralStagesError
    from replay_tools.recording import read_take
    from replay_tools.take import load_take
    from service.cli import CliError

    try:
        return load_take(path)
    except SeveralStagesError as exc:
        if stage is None:
            raise CliError(f"{exc} with --stage NAME (also the stage sent as)") from None
        return read_take(path, stage=stage)


def run(args: argparse.Namespace) -> int:
    from replay_tools.replayer import OscSender, Replayer, ZmqPubSender, ZmqPushSender
    from service.cli import CliError
    from service.commands.files import say_notes

    if not args.fast and not args.speed > 0:
        raise CliError("--speed must be positive")
    stage = args.stage or P.DEFAULT_STAGE
    try:
        P.topic(stage, "markers")
    except ValueError as exc:
        raise CliError(f"--stage: {exc}") from None
    if not args.wait_receiver > 0:
        raise CliError("--wait-receiver must be positive")
    take = _load(args.file, args.stage)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    stop = threading.Event()
    if args.zmq_pub:
        sender: Any = ZmqPubSender(args.zmq_pub)
    elif args.zmq_push:
        sender = ZmqPushSender(
            args.zmq_push,
            stop=stop,
            connect_timeout_s=args.wait_receiver,
            on_wait=lambda s: say(f"replay: {args.zmq_push} has taken no frame for {s:.0f} s"),
        )
    else:
        sender = OscSender(*_host_port(args.osc))

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            replayer = Replayer(
                take, sender, speed=args.speed, fast=args.fast, loop=args.loop,
                start_frame=args.start, end_frame=args.end, stage=stage,
            )  # fmt: skip
        except ValueError as exc:
            raise CliError(str(exc)) from None
        say(
            f"replay: {args.file}: {replayer.n_frames} frames, {len(take.labels)} markers at "
            f"{take.rate:g} Hz -> {sender.endpoint}"
        )
        say_notes(take.notes, say)  # what the reader inferred or fixed (an unfinished recording)
        if isinstance(sender, ZmqPubSender) and args.wait_subscribers > 0:
            if sender.wait_for_subscribers(args.wait_subscribers, stop=stop) == 0:
                say(f"replay: no subscriber after {args.wait_subscribers:g} s; sending anyway")
        stats = replayer.run(stop)
    finally:
        sender.close()
        for s, h in previous.items():
            signal.signal(s, h)
    p50, p99 = stats.lateness_percentiles()
    say(
        f"replay: sent {stats.frames_sent} frames in {stats.wall_s:.2f} s; "
        f"lateness p50 {p50 * 1e3:.3f} ms, p99 {p99 * 1e3:.3f} ms"
    )
    refused = getattr(sender, "refused", 0)
    if refused:
        say(
            f"replay: {refused} of them refused by {sender.endpoint}: nothing was listening "
            "there at the time (UDP: they are lost)"
        )
    return 0
