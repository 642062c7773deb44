"""Speed of the second look at the markers (``solver.reassign.joint_line_moves``).

    .venv/bin/python benchmarks/bench_reassign.py [--repeats 5]

For the 60 s synthetic human and real-skin subject (seed 0) the fitted skeleton's second
look is timed as a fit runs it (one IK over 600 frames shared by the short-body test and
the IK-frame rules). The same look is also timed with the short-body test left out, so
the ratio is its cost. Its NaN median over the markers' (frames, markers, bodies, 3)
positions in every body's frame is timed against ``np.nanmedian``, which goes slice by
slice once NaNs are present (the form it had until 2026-12-23). Both baselines run in
this process on the same inputs. Printed: median wall times and ratios.
"""

from __future__ import annotations

import os
import sys
from unittest import mock

import numpy as np

import solver.reassign as ra
from replay_tools.synth import make_case
from solver.calibrate import fit_with_report
from solver.ik import PoseSolver, to_skeleton_order
from solver.preprocess import nanmedian0
from solver.rotations import matrix_from_quat
from solver.subsample import evenly_spaced

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.timing import median_s, repeats_args


def main() -> None:
    args = repeats_args(__doc__)
    for case in ("human", "human_realskin"):
        synth = make_case(case, seed=0)
        skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
        X = to_skeleton_order(skel, synth.take.markers, synth.take.labels)
        full = median_s(lambda: ra.joint_line_moves(skel, X), args.repeats)  # noqa: B023
        with mock.patch.object(ra, "_group_moves", lambda *a: ([], set())):
            plain = median_s(lambda: ra.joint_line_moves(skel, X), args.repeats)  # noqa: B023
        # the look's (t, M, B, 3) marker positions in every body's IK frame
        sub = X[evenly_spaced(len(X), ra.FRAMES)]
        poses = PoseSolver(skel).solve_take(sub)
        R = matrix_from_quat(poses.body_rotations)
        org = np.asarray(poses.body_positions)
        loc = np.einsum("tbji,tmbj->tmbi", R, sub[:, :, None, :] - org[:, None, :, :])
        one_sort = median_s(lambda: nanmedian0(loc), args.repeats)  # noqa: B023
        numpy_nm = median_s(lambda: np.nanmedian(loc, axis=0), args.repeats)  # noqa: B023
        nan_share = float(np.isnan(loc).mean())
        print(
            f"{case}: second look {full * 1e3:.0f} ms, without the short-body test "
            f"{plain * 1e3:.0f} ms (x{full / plain:.2f}); NaN median over {loc.shape} "
            f"({100 * nan_share:.1f} % NaN) {one_sort * 1e3:.1f} ms by one sort against "
            f"{numpy_nm * 1e3:.1f} ms np.nanmedian (x{one_sort / numpy_nm:.2f})"
        )


if __name__ == "__main__":
    main()
