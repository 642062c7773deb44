"""The ``bonestream`` console script: a thin dispatcher over :mod:`service.commands`.

Sub-command modules are imported lazily so ``bonestream --help`` stays fast and a broken
optional dependency of one command cannot take the others down.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

# Our matrices are tiny (3x3 batches, a 57x57 IK system): BLAS threading only adds
# synchronisation and steals the second core from the event loop (measured in
# benchmarks/bench_ik.py). Set before numpy is first imported; a user's setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# (command name, module under service.commands) in the order --help lists them.
COMMANDS: tuple[tuple[str, str], ...] = (
    ("synth", "synth"),
    ("fit", "fit"),
    ("solve", "solve"),
    ("export-bvh", "export_bvh"),
    ("replay", "replay"),
    ("record", "record"),
    ("convert", "convert"),
    ("serve", "serve"),
    ("demo", "demo"),
)


class CliError(Exception):
    """A user-facing command-line error: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bonestream",
        description="Self-calibrating skeleton solver for optical motion capture streams.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for _name, module in COMMANDS:
        try:
            mod = importlib.import_module(f"service.commands.{module}")
        except ModuleNotFoundError as exc:
            if exc.name == f"service.commands.{module}":
                continue  # command not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except CliError as exc:
        print(f"bonestream {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # known input/solver errors carry a message a person can act on
        from replay_tools.errors import ReaderError
        from solver.errors import SolverError

        if isinstance(exc, SolverError | ReaderError | OSError):
            print(f"bonestream {args.command}: error: {exc}", file=sys.stderr)
            return 1
        raise
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
