"""``bonestream export-bvh RECORDING --skeleton skeleton.json --out take.bvh``.

Solves the recording (as ``bonestream solve`` does) and writes the skeleton and motion as
BVH (:mod:`replay_tools.bvh`): Y up right-handed and centimetres by default, because that
is what animation tools expect; ``--units m`` and ``--order`` change the unit and the
rotation channel order; ``--forest first`` writes only the first performer instead of
putting all of them under a ``world`` root. ``--poses poses.npz`` reuses poses written by
``bonestream solve`` (native axes) instead of solving again.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

from service.commands.files import check_output
from service.commands.progress import ProgressBar
from service.commands.solve import load_inputs, solve_take_file

if TYPE_CHECKING:
    from replay_tools.take import Take
    from solver.pose import Poses


def run(args: argparse.Namespace) -> int:
    import sys

    from replay_tools.bvh import write_bvh
    from service.cli import CliError

    out = check_output(args.out, (".bvh",), "--out")
    if args.poses and Path(args.poses).suffix.lower() != ".npz":
        raise CliError(
            f"--poses takes the .npz bonestream solve writes, got {args.poses!r} "
            "(its .csv is for other tools)"
        )
    take, skel = load_inputs(args.recording, args.skeleton)
    t0 = time.perf_counter()
    if args.poses:
        from replay_tools.poses_io import load_poses

        poses = load_poses(args.poses)
        if poses.axes != "native":
            raise CliError(
                f"{args.poses} holds {poses.axes!r} poses; export-bvh needs native ones "
                "(bonestream solve without --axes)"
            )
        _check_poses_match(args.poses, poses, take)
    else:
        poses = solve_take_file(take, skel, progress=ProgressBar("frames").frames, notes=sys.stderr)
    write_bvh(
        out,
        skel,
        poses,
        rate=take.rate,
        units=args.units,
        order=args.order,
        forest=args.forest,
    )
    written = len(skel.bodies)
    if args.forest == "first" and skel.roots:  # only the first performer's tree
        trees = skel.tree_index
        written = int((trees == trees[skel.body_index[skel.roots[0]]]).sum())
    print(
        f"{poses.n_frames} frames of {written} bodies written to {out} "
        f"(Y up, {args.units}, rotation order {args.order}) in {time.perf_counter() - t0:.2f} s"
    )
    return 0


def _check_poses_match(path: str, poses: Poses, take: Take) -> None:
    """Refuse poses solved from another take: the BVH's frame time is the recording's
    rate, so poses of a 100 Hz take exported with a 120 Hz recording had played 1.2
    times too fast, without a word."""
    from service.cli import CliError

    rate = poses.info.get("rate")
    source = poses.info.get("source", "another take")
    differs = []
    if isinstance(rate, int | float) and not math.isclose(rate, take.rate, rel_tol=1e-6):
        differs.append(f"{rate:g} Hz against the recording's {take.rate:g} Hz")
    if poses.n_frames != take.n_frames:
        differs.append(f"{poses.n_frames} frames against the recording's {take.n_frames}")
    if differs:
        raise CliError(
            f"{path} was solved from {source} ({'; '.join(differs)}): pass the recording "
            "the poses came from, or leave out --poses to solve this one"
        )


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "export-bvh",
        help="solve a recording and write it as BVH for animation tools",
        description="Solve every frame of a recording on a fitted skeleton and write the "
        "skeleton hierarchy and motion as a BVH file (Y up, centimetres by default).",
    )
    p.add_argument("recording", help="input take: .c3d, .trc or .mcap")
    p.add_argument("--skeleton", required=True, help="skeleton JSON (bonestream fit --out)")
    p.add_argument("--out", required=True, help="BVH file to write")
    p.add_argument("--units", choices=("cm", "m"), default="cm", help="length unit (default cm)")
    p.add_argument(
        "--order",
        default="ZXY",
        choices=("ZXY", "ZYX", "XYZ", "XZY", "YXZ", "YZX"),
        help="rotation channel order (default ZXY)",
    )
    p.add_argument(
        "--forest",
        choices=("virtual_root", "first"),
        default="virtual_root",
        help="several performers: all under a 'world' root (default) or the first only",
    )
    p.add_argument("--poses", help="poses .npz from bonestream solve to use instead of solving")
    p.set_defaults(func=run)
