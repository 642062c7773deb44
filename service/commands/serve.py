"""``bonestream serve``: run the live service (see :mod:`service.server`).

Prints one JSON line ``{"ready": {...}}`` on stdout once every socket is bound, with the
actual addresses, so scripts and tests can start it with ``*`` ports and find it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from typing import Any

__all__ = ["register", "run"]

# flag dest -> TOML key (same name; listed so the twin rule is visible in one place)
_FLAGS = (
    "stage",
    "state_dir",
    "zmq_sub",
    "zmq_pull",
    "osc_in",
    "zmq_pub",
    "zmq_cmd",
    "osc_out",
    "vmc_out",
    "vmc_hz",
    "mqtt",
    "mqtt_pose_hz",
    "window",
    "refit_every",
    "min_seconds",
    "rate",
    "axes",
    "input_up",
)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the live service: ingest markers, self-calibrate, stream poses",
        description=(
            "Ingest live marker frames (ZeroMQ SUB/PULL, OSC), calibrate a skeleton from the "
            "motion, then publish a pose per frame (ZeroMQ XPUB, OSC, MQTT). Every flag but "
            "--config and -v has a TOML twin of the same name with underscores; flags "
            "override the file. All "
            "defaults bind 127.0.0.1 only. Use port '*' (ZeroMQ) or 0 (OSC) for a free port; "
            "the bound addresses are printed as a JSON 'ready' line."
        ),
    )
    a = p.add_argument
    a("--config", metavar="FILE.toml", help="TOML file with any of the settings below")
    a("--stage", help="capture volume name, part of every topic (default 'default')")
    a(
        "--state-dir",
        metavar="DIR",
        help="keep the locked skeleton here (atomically) and resume tracking from it on start",
    )
    a(
        "--zmq-sub",
        metavar="ADDR",
        action="append",
        help="connect a SUB socket to a capture publisher (repeatable), e.g. tcp://127.0.0.1:5550",
    )
    a("--zmq-pull", metavar="ADDR", help="bind a PULL socket for pushing senders")
    a(
        "--osc-in",
        metavar="PORT",
        type=int,
        help="listen for OSC /bonestream/markers on this UDP port (127.0.0.1)",
    )
    a(
        "--zmq-pub",
        metavar="ADDR",
        help="bind the XPUB output socket (default tcp://127.0.0.1:5560)",
    )
    a(
        "--zmq-cmd",
        metavar="ADDR",
        help="bind the command socket, a ROUTER that answers REQ and DEALER clients "
        "(default tcp://127.0.0.1:5561)",
    )
    a(
        "--osc-out",
        metavar="HOST:PORT",
        action="append",
        help="send per-body OSC bundles to this target (repeatable)",
    )
    a(
        "--vmc-out",
        metavar="HOST:PORT",
        action="append",
        help="send the pose as VMC protocol (humanoid bones, Unity axes) to this target "
        "(repeatable; VMC receivers listen on 39539)",
    )
    a(
        "--vmc-hz",
        metavar="HZ",
        type=float,
        help="VMC output rate (default 60; poses in between are not sent)",
    )
    a(
        "--mqtt",
        metavar="mqtt://HOST:PORT",
        help="MQTT broker for retained status/skeleton, commands/replies and the last will",
    )
    a(
        "--mqtt-pose-hz",
        metavar="HZ",
        type=float,
        help="also publish poses on MQTT at this decimated rate (default 0 = off)",
    )
    a(
        "--axes",
        choices=["native", "yup", "unity", "unreal"],
        help="axis preset of the poses and skeleton sent (default native: right-handed, "
        "Z up, metres; yup; unity: left-handed Y up; unreal: left-handed Z up, cm)",
    )
    a(
        "--input-up",
        choices=["z", "y", "-y", "x", "-x", "-z"],
        help="the incoming markers' up axis (default z); y for a Y-up source such as "
        "Motive's stream: its frames are turned Z up as they arrive, so the fit, the "
        "skeleton and every --axes preset see the performer standing (not for files sent "
        "by bonestream replay: its readers already turn a Y-up take Z up)",
    )
    a(
        "--window",
        metavar="SECONDS",
        type=float,
        help="seconds of motion kept for calibration (default 60)",
    )
    a(
        "--refit-every",
        metavar="SECONDS",
        type=float,
        help="seconds of new motion between refits while calibrating (default 2)",
    )
    a(
        "--min-seconds",
        metavar="SECONDS",
        type=float,
        help="motion needed before the first refit (default 5)",
    )
    a(
        "--rate",
        metavar="HZ",
        type=float,
        help="frame rate to assume when frames carry none (default 120)",
    )
    a("-v", "--verbose", action="store_true", help="log more (refits, connections)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.cli import CliError
    from service.config import ConfigError, load_config
    from service.server import run_server

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    overrides = {k: getattr(args, k, None) for k in _FLAGS}
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        raise CliError(str(exc)) from exc

    def ready(endpoints: dict[str, Any]) -> None:
        print(json.dumps({"ready": endpoints}), flush=True)

    asyncio.run(run_server(cfg, ready=ready))
    return 0
