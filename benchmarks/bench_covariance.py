"""Speed of the joints' covariances (``solver.bundle.joint_covariances``).

    .venv/bin/python benchmarks/bench_covariance.py [--repeats 5]

For the 60 s synthetic human and real-skin subject (seed 0), the bundle adjustment's
last run of the fit (200 frames) is captured and its joint covariances are timed the way
the fit computes them: from the last iteration's normal equations. The same call is timed
building its normal equations again (the baseline), and one bundle-adjustment iteration
is timed as the scale they are set against. All run in this process on the same inputs.
Printed: median wall times and ratios.
"""

from __future__ import annotations

import os
import sys
from unittest import mock

import solver.refine as rf
from replay_tools.synth import make_case
from solver.bundle import bundle_adjust, joint_covariances
from solver.calibrate import fit_with_report

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.timing import median_s, repeats_args


def main() -> None:
    args = repeats_args(__doc__)
    for case in ("human", "human_realskin"):
        synth = make_case(case, seed=0)
        # the fit's own last call, as it made it
        with mock.patch.object(rf, "joint_covariances", wraps=joint_covariances) as spy:
            fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
        state, problem, normal = spy.call_args.args
        reused = median_s(lambda: joint_covariances(state, problem, normal), args.repeats)  # noqa: B023
        rebuilt = median_s(lambda: joint_covariances(state, problem), args.repeats)  # noqa: B023
        one_iter = median_s(lambda: bundle_adjust(state, problem, n_iter=1), args.repeats)  # noqa: B023
        X, par = problem.X, problem.par
        print(
            f"{case}: {X.shape[0]} frames, {X.shape[1]} markers, {len(par)} bodies; "
            f"covariances {reused * 1e3:.0f} ms from the last iteration's normal equations, "
            f"{rebuilt * 1e3:.0f} ms building them again (x{reused / rebuilt:.2f}); "
            f"one bundle iteration {one_iter * 1e3:.0f} ms"
        )


if __name__ == "__main__":
    main()
