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
import time
from pathlib import Path

from service.commands.progress import ProgressBar
from service.commands.solve import load_inputs, solve_take_file


def run(args: argparse.Namespace) -> int:
    import sys

    from replay_tools.bvh import write_bvh
    from service.cli import CliError

    out = Path(args.out)
    if out.suffix.lower() != ".bvh":
        raise CliError(f"--out must end in .bvh, got {str(out)!r}")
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
    print(
        f"{poses.n_frames} frames of {len(skel.bodies)} bodies written to {out} "
        f"(Y up, {args.units}, rotation order {args.order}) in {time.perf_counter() - t0:.2f} s"
    )
    return 0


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
