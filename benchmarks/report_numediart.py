"""How far our joint centres land from the anatomical landmarks of the rolling take.

``numediart_03_rolling.c3d`` carries ISB landmark pairs on each limb: the femoral
epicondyles (``FLE``/``FME``), the malleoli (``FAL``/``TAM``), the humeral epicondyles
(``HLE``/``HME``) and the styloids (``RSP``/``USP``). The midpoint of each pair is a
textbook estimate of the knee, ankle, elbow and wrist centre. Fits the take, solves it,
and for each midpoint reports the fitted joint whose trajectory stays closest and the
median distance (frames where both landmarks are seen). A landmark midpoint is itself an
estimate and the skin moves under it, so read the figures as a reference, not truth.

    python benchmarks/report_numediart.py [DATA_DIR]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from replay_tools.c3d import read_c3d
from solver.calibrate import fit_with_report
from solver.ik import solve_take

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.report_pig import nearest_joint, print_report

PAIRS = {
    "knee": ("FLE", "FME"),
    "ankle": ("FAL", "TAM"),
    "elbow": ("HLE", "HME"),
    "wrist": ("RSP", "USP"),
}
"""Landmark pairs whose midpoint estimates each joint centre (labels ``L<side>_<name>``:
the take's subject prefix ``L``, then the side)."""


def compare(data_dir: Path) -> dict[str, tuple[str, float]]:
    """``"knee L"`` etc. -> (nearest fitted joint, median distance in metres)."""
    take = read_c3d(data_dir / "numediart_03_rolling.c3d")
    skel, _ = fit_with_report(take.markers, take.rate, take.labels)
    joints = solve_take(skel, take.markers, take.labels).joint_positions
    labels = list(take.labels)
    out = {}
    for side in "LR":
        for name, (a, b) in PAIRS.items():
            la, lb = f"L{side}_{a}", f"L{side}_{b}"
            if la not in labels or lb not in labels:
                continue
            mid = 0.5 * (take.markers[:, labels.index(la)] + take.markers[:, labels.index(lb)])
            out[f"{name} {side}"] = nearest_joint(skel, joints, mid)
    return out


if __name__ == "__main__":
    print_report("landmarks", compare)
