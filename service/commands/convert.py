"""``bonestream convert IN OUT``: between recordings (.mcap), C3D and TRC, by extension.

C3D and TRC number frames consecutively, a recording does not have to (a live stream can
lose frames). Writing a recording with gaps to C3D/TRC therefore fills the missing frame
numbers with unseen (NaN) frames, so every sample keeps its frame number and time; the
command says how many it filled. Between C3D and TRC a capture frame keeps its number
(C3D header frame 261 is TRC ``Frame#`` 261, see :func:`_numbering_shift`). Recordings
carry no model outputs (``extra_points``): converting C3D -> .mcap drops them, with a
warning.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from service import protocol as P

_EXTS = (".mcap", ".c3d", ".trc")
# A gap filler must not turn a frame-number glitch into gigabytes of NaN.
_MAX_FILL_FACTOR = 10


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "convert",
        help="convert between .mcap recordings, .c3d and .trc",
        description="Convert a take between a bonestream recording (.mcap), C3D and TRC, "
        "by the file extensions.",
    )
    p.add_argument("input", metavar="IN", help=".mcap, .c3d or .trc")
    p.add_argument("output", metavar="OUT", help=".mcap, .c3d or .trc (overwritten)")
    p.add_argument(
        "--stage",
        metavar="NAME",
        help="stage to read from (if the recording holds "
        "several) and to write to a recording (default 'default')",
    )
    p.add_argument("--units", default="mm", choices=("mm", "cm", "m"), help="TRC output units")
    p.set_defaults(func=run)


def _numbering_shift(src_ext: str, out_ext: str) -> int:
    """What to add to a take's frame numbers to write them in the other file's numbering.

    A take read from C3D counts frames from 0 as ezc3d does (the header's first frame, 1
    in C3D's own count, is frame 0), one read from TRC as its ``Frame#`` column does
    (usually from 1), so the same capture frame differs by one between them: TRC frame 1
    is C3D header frame 1. A recording's frame numbers are what the stream sent and are
    written as they are (replay sends a take's numbers unchanged)."""
    if src_ext == ".c3d" and out_ext == ".trc":
        return 1
    if src_ext == ".trc" and out_ext == ".c3d":
        return -1
    return 0


def _origin(src: Path) -> tuple[str, str]:
    """Whose frame numbering a take read from ``src`` carries (a file type) and the source
    a recording written from it names: ``src``'s own, or for a recording that ``convert``
    wrote from a C3D or TRC, that file's (its metadata names it). Without this a C3D ->
    .mcap -> .trc -> .c3d round trip moved the take one frame earlier each time (header
    frame 261 came back as 260): the recording kept the C3D's count from 0 and was then
    written as a TRC's count from 1. A live recording's numbers are what the stream sent,
    written as they are."""
    ext = src.suffix.lower()
    if ext != ".mcap":
        return ext, str(src)
    from replay_tools.recording import read_metadata

    named = read_metadata(src).get("bonestream", {}).get("source", "")
    origin = Path(named).suffix.lower()
    return (origin, named) if origin in (".c3d", ".trc") else (ext, str(src))


def contiguous(take: Any) -> tuple[Any, int]:
    """``take`` with every frame number from first to last (NaN frames filled in).

    Returns the take and the number of frames added. Raises ``ValueError`` if frame numbers
    repeat or go backwards, or if filling would grow the take more than tenfold.
    """
    from replay_tools.take import Take

    frames = take.frames
    if take.n_frames < 2:
        return take, 0
    step = np.diff(frames)
    if (step <= 0).any():
        i = int(np.flatnonzero(step <= 0)[0])
        raise ValueError(
            f"frame numbers must increase: frame {frames[i + 1]} follows {frames[i]} "
            "(a looped replay?); cut the take with replay --start/--end first"
        )
    if (step == 1).all():
        return take, 0
    n = int(frames[-1] - frames[0]) + 1
    if n > _MAX_FILL_FACTOR * take.n_frames:
        raise ValueError(
            f"frame numbers span {n} frames but only {take.n_frames} are present; "
            "refusing to fill that many gaps"
        )
    rows = frames - frames[0]
    markers = np.full((n, take.n_markers, 3), np.nan)
    markers[rows] = take.markers
    all_frames = np.arange(frames[0], frames[-1] + 1, dtype=np.int64)
    # Times of filled frames follow the frame numbers, anchored at the first frame.
    times = take.times[0] + (all_frames - frames[0]) / take.rate
    times[rows] = take.times
    ns = None
    if take.t_src_ns is not None:  # the recorded nanoseconds, exact where they exist
        ns = take.t_src_ns[0] + np.round((all_frames - frames[0]) * 1e9 / take.rate).astype(
            np.int64
        )
        ns[rows] = take.t_src_ns
    extra = {}
    for k, v in take.extra_points.items():
        e = np.full((n, 3), np.nan)
        e[rows] = v
        extra[k] = e
    added = n - take.n_frames
    filled = Take(
        markers=markers, labels=take.labels, rate=take.rate, frames=all_frames, times=times,
        extra_points=extra, notes=(*take.notes, f"{added} missing frames filled with NaN"),
        source=take.source, t_src_ns=ns,
    )  # fmt: skip
    return filled, added


def run(args: argparse.Namespace) -> int:
    from replay_tools.recording import read_take, write_take
    from replay_tools.take import load_take
    from service.cli import CliError
    from service.commands.files import say_notes

    src, dst = Path(args.input), Path(args.output)
    for path in (src, dst):
        if path.suffix.lower() not in _EXTS:
            raise CliError(f"{path}: unknown file type; expected one of {', '.join(_EXTS)}")
    if src.resolve() == dst.resolve():
        raise CliError("input and output are the same file")
    if args.stage is not None:
        try:
            P.topic(args.stage, "markers")
        except ValueError as exc:
            raise CliError(f"--stage: {exc}") from None
    if src.suffix.lower() == ".mcap" and src.exists():
        take = read_take(src, stage=args.stage)
    else:
        take = load_take(src)
    numbering, origin_source = _origin(src)
    if take.notes:  # what the reader inferred or fixed (units, an unfinished recording)
        print(f"convert: read {src}:", file=sys.stderr)
        say_notes(take.notes, lambda line: print(line, file=sys.stderr))
    out_ext = dst.suffix.lower()
    if out_ext == ".mcap":
        if take.extra_points:
            print(
                f"convert: warning: {len(take.extra_points)} model output points "
                f"({', '.join(list(take.extra_points)[:5])}...) are not carried by recordings",
                file=sys.stderr,
            )
        # a recording made from a recording keeps the file its numbering came from
        write_take(dst, take, stage=args.stage or P.DEFAULT_STAGE, source=origin_source)
        added = 0
    else:
        try:
            take, added = contiguous(take)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        first = int(take.frames[0]) + _numbering_shift(numbering, out_ext)
        if first < 0:  # a TRC counted from 0: C3D counts from 1
            print("convert: the TRC counts frames from 0, the C3D from 1", file=sys.stderr)
            first = 0
        try:
            if out_ext == ".c3d":
                from replay_tools.c3d import write_c3d

                write_c3d(
                    dst, take.markers, take.labels, take.rate, first_frame=first,
                    extra_points=dict(take.extra_points) or None,
                )  # fmt: skip
            else:
                from replay_tools.trc import write_trc

                write_trc(dst, take.markers, take.labels, take.rate, first_frame=first,
                          units=args.units)  # fmt: skip
        except ValueError as exc:  # e.g. a frame number the format cannot hold
            raise CliError(f"{dst}: {exc}") from None
    print(
        f"convert: {src} -> {dst}: {take.n_frames} frames, {take.n_markers} markers at "
        f"{take.rate:g} Hz" + (f" ({added} missing frames filled with NaN)" if added else ""),
        file=sys.stderr,
    )
    return 0
