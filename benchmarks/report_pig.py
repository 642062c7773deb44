"""How far our joint centres land from Vicon Plug-in Gait's on the uqam takes.

Fits a skeleton on ``uqam_pig_static.c3d`` followed by ``uqam_pig_gait.c3d`` (the
markers both files share), solves the gait take, and for each PiG joint centre
(hip ``LFEP``/``RFEP``, knee ``LFEO``/``RFEO``, ankle ``LTIO``/``RTIO``, elbow
``LHUO``/``RHUO``) reports the fitted joint whose trajectory stays closest to it and the
median distance. PiG is a model of its own (regression hip centres, marker-defined knee
and ankle), not ground truth, and a walk plus a static pose is little range of motion for
a functional method: read the figures as a reference.

    python benchmarks/report_pig.py [DATA_DIR]
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from replay_tools.c3d import read_c3d
from solver.calibrate import fit_with_report
from solver.ik import solve_take
from solver.skeleton import Skeleton

Array = NDArray[np.float64]

PIG_POINTS = ("LFEP", "RFEP", "LFEO", "RFEO", "LTIO", "RTIO", "LHUO", "RHUO")


def compare(data_dir: Path) -> dict[str, tuple[str, float]]:
    """PiG point -> (nearest fitted joint, median distance in metres) over the gait take."""
    gait = read_c3d(data_dir / "uqam_pig_gait.c3d")
    static = read_c3d(data_dir / "uqam_pig_static.c3d")
    labels = [lab for lab in gait.labels if lab in static.labels]
    gi = [gait.labels.index(lab) for lab in labels]
    si = [static.labels.index(lab) for lab in labels]
    X = np.concatenate([static.markers[:, si], gait.markers[:, gi]], axis=0)
    skel, _ = fit_with_report(X, gait.rate, labels)
    joints = solve_take(skel, gait.markers[:, gi], labels).joint_positions
    out = {}
    for ref in PIG_POINTS:
        P = gait.extra_points.get(ref)
        if P is not None:
            out[ref] = nearest_joint(skel, joints, P)
    return out


def nearest_joint(skel: Skeleton, joints: Array, point: Array) -> tuple[str, float]:
    """The joint whose trajectory ``joints`` (T, J, 3) stays closest to ``point`` (T, 3),
    by the median distance over the frames where both are seen: (name, metres)."""
    with np.errstate(all="ignore"):
        med = np.nanmedian(np.linalg.norm(joints - point[:, None], axis=2), axis=0)
    k = int(np.nanargmin(med))
    return skel.joints[k].name, float(med[k])


def print_report(title: str, compare_fn: Callable[[Path], dict[str, tuple[str, float]]]) -> None:
    """Run ``compare_fn`` on the data folder given on the command line (default: the
    shared real data beside the repository) and print its rows."""
    here = Path(__file__).resolve().parents[1]
    data = Path(sys.argv[1]) if len(sys.argv) > 1 else here.parent / "shared" / "data" / "real"
    print(f"{title:<10} {'our joint':<10} {'median distance':>16}")
    for ref, (name, d) in compare_fn(data).items():
        print(f"{ref:<10} {name:<10} {d * 1e3:13.1f} mm")


if __name__ == "__main__":
    print_report("PiG point", compare)
