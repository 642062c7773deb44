"""``bonestream solve RECORDING --skeleton skeleton.json --out poses.npz|.csv [--axes PRESET]``.

Reads a take (C3D, TRC or .mcap), maps its marker labels onto the skeleton's, solves every
frame (:class:`solver.ik.PoseSolver`, the same solver the live service runs) and writes
the poses with :mod:`replay_tools.poses_io`. A progress bar goes to stderr; the summary to
stdout. Errors a person can act on (unreadable file, wrong skeleton for this take,
skeleton file from another version) come out as one line and exit code 1 or 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from service.commands.progress import ProgressBar

if TYPE_CHECKING:
    from replay_tools.take import Take
    from solver.pose import Poses
    from solver.skeleton import Skeleton

AXES = ("native", "yup", "unity", "unreal")


def load_inputs(recording: str | Path, skeleton: str | Path) -> tuple[Take, Skeleton]:
    """Read the take and the skeleton (errors: ReaderError, SkeletonFileError)."""
    from replay_tools.take import load_take
    from solver.skeleton import Skeleton

    skel = Skeleton.load(skeleton)
    take = load_take(recording)
    return take, skel


def solve_take_file(
    take: Take,
    skel: Skeleton,
    progress: Any = None,
    notes: TextIO | None = None,
) -> Poses:
    """Solve every frame of ``take`` on ``skel`` (native frame); report unmatched labels."""
    from solver.ik import PoseSolver, marker_order

    idx = marker_order(skel, take.labels)  # raises when no label matches
    missing = [skel.marker_labels[i] for i in range(len(idx)) if idx[i] < 0]
    if missing and notes is not None:
        more = f" (+{len(missing) - 8} more)" if len(missing) > 8 else ""
        # a few absent markers are a note; a quarter or more leave bodies to the prior
        kind = "warning" if len(missing) >= 0.25 * len(idx) else "note"
        notes.write(
            f"{kind}: {len(missing)} of the skeleton's {len(idx)} markers are not in the "
            f"recording (or never seen in it: readers drop those) and count as not seen: "
            f"{', '.join(missing[:8])}{more}\n"
        )
    solver = PoseSolver(skel)
    x = solver.order(take.labels)(take.markers)
    return solver.solve_take(
        x, frame=take.frames, time=take.times, rate=take.rate, progress=progress
    )


def solve_to_file(
    take: Take, skel: Skeleton, out: Path, axes: str = "native", progress: Any = None
) -> Poses:
    """Solve ``take`` and write the poses to ``out`` (.npz or .csv) in the ``axes`` preset.

    Used by ``bonestream solve`` and ``bonestream fit --solve``. Returns the native poses.
    """
    from replay_tools.poses_io import save_poses
    from solver.axes import convert_poses

    poses = solve_take_file(take, skel, progress=progress, notes=sys.stderr)
    shown = poses if axes == "native" else convert_poses(poses, axes)
    save_poses(
        out,
        shown,
        info={
            "source": take.source,
            "rate": take.rate,
            "skeleton_id": skel.id,
            "skeleton_version": skel.skeleton_version,
        },
    )
    return poses


def summary(poses: Poses, seconds: float) -> str:
    """What came out: frames, speed, how many bodies needed the prior or lost markers."""
    import numpy as np

    from solver.pose import FROM_PRIOR, HELD, OUTLIER_REJECTED

    T = poses.n_frames
    f = poses.flags
    held = int(np.all(f & HELD, axis=1).sum()) if T else 0
    lines = [
        f"{T} frames solved in {seconds:.2f} s ({T / max(seconds, 1e-9):.0f} frames/s), "
        f"{len(poses.body_names)} bodies, {len(poses.joint_names)} joints",
        f"  body-frames from neighbours/prior: {np.mean(f & FROM_PRIOR > 0) * 100 if T else 0:.1f}%"
        f"; with a rejected marker: {np.mean(f & OUTLIER_REJECTED > 0) * 100 if T else 0:.2f}%"
        f"; frames without any marker: {held}",
    ]
    if T and np.isfinite(poses.err).any():
        lines.append(f"  median marker residual: {np.nanmedian(poses.err) * 1e3:.2f} mm")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from service.commands.files import check_output

    out = check_output(args.out, (".npz", ".csv"), "--out")
    take, skel = load_inputs(args.recording, args.skeleton)
    t0 = time.perf_counter()
    poses = solve_to_file(take, skel, out, axes=args.axes, progress=ProgressBar("frames").frames)
    print(summary(poses, time.perf_counter() - t0))
    print(f"poses ({args.axes} axes) written to {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "solve",
        help="solve joint positions and rotations for every frame of a recording",
        description="Solve the pose (root position, body rotations, joint positions) of "
        "every frame of a recording on a fitted skeleton, and write them as .npz or .csv.",
    )
    p.add_argument("recording", help="input take: .c3d, .trc or .mcap")
    p.add_argument("--skeleton", required=True, help="skeleton JSON (bonestream fit --out)")
    p.add_argument("--out", required=True, help="poses file to write: .npz or .csv")
    p.add_argument(
        "--axes",
        choices=AXES,
        default="native",
        help="output axes: native (right-handed Z up, m), yup (right-handed Y up, m), "
        "unity (left-handed Y up, m), unreal (left-handed Z up, cm); default native",
    )
    p.set_defaults(func=run)
