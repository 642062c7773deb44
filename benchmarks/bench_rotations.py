"""Speed of the batched rotation fits (``solver.rotations.absolute_rotations``).

    .venv/bin/python benchmarks/bench_rotations.py [--repeats 5]

Three figures, each against the batched 3x3 SVD that the fits used before, in this
process on the same inputs: the fit alone on batches of noisy four-point sets (18, the
bodies of one live frame, up to 20,000); the batch pose solver on 3,000 frames of the
synthetic human; and a whole 60 s fit, with the time spent inside the rotation fits. The
baseline is the same code with the quaternion fit switched off (``FAST_MIN_BATCH``), so
the two runs differ in that alone. Printed: medians and ratios.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from functools import partial

import numpy as np
from scipy.spatial.transform import Rotation

import solver.rigid_frames as rigid_frames
import solver.rotations as rotations
from replay_tools.synth import make_case
from solver.calibrate import fit_with_report
from solver.ik import PoseSolver, to_skeleton_order

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks.timing import median_s, repeats_args

FAST = rotations.FAST_MIN_BATCH
OFF = 10**12  # no batch is this large: every set goes to the SVD


def _sets(rng: np.random.Generator, n: int) -> np.ndarray:
    """Covariances of n four-point sets (10 cm spread) seen with 5 mm of noise."""
    a = rng.normal(scale=0.1, size=(n, 4, 3))
    a -= a.mean(axis=1, keepdims=True)
    y = np.einsum("nij,nsj->nsi", Rotation.random(n, random_state=rng).as_matrix(), a)
    y += rng.normal(scale=0.005, size=y.shape)
    y -= y.mean(axis=1, keepdims=True)
    return a.swapaxes(1, 2) @ y


def _median_s(mode: int, fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn`` with ``FAST_MIN_BATCH`` set to ``mode``."""
    rotations.FAST_MIN_BATCH = mode
    try:
        return median_s(fn, repeats)
    finally:
        rotations.FAST_MIN_BATCH = FAST


def main() -> None:
    args = repeats_args(__doc__)
    rng = np.random.default_rng(0)
    print("rotation fits of n four-point sets (median ms)")
    for n in (18, 300, 1000, 5000, 20000):
        fit = partial(rotations.absolute_rotations, _sets(rng, n))
        fast, svd = (_median_s(mode, fit, args.repeats) for mode in (FAST, OFF))
        print(f"  n {n:6d}: fast {fast * 1e3:7.2f}  svd {svd * 1e3:7.2f}  x{svd / fast:.2f}")

    synth = make_case("human", seed=0, duration=26.0)
    skel = synth.truth.to_skeleton()
    x = to_skeleton_order(skel, synth.take.markers, synth.take.labels)[:3000]
    walls: dict[int, list[float]] = {FAST: [], OFF: []}
    for i in range(args.repeats):
        for mode in (FAST, OFF) if i % 2 == 0 else (OFF, FAST):
            walls[mode].append(_median_s(mode, partial(PoseSolver(skel).solve_take, x), 1))
    fast, svd = (float(np.median(walls[m])) for m in (FAST, OFF))
    print(
        f"batch pose solver, {len(x)} frames: {len(x) / fast:.0f} frames/s against "
        f"{len(x) / svd:.0f} with the SVD (x{svd / fast:.2f} throughput)"
    )

    tk = make_case("human", seed=0, duration=60.0).take
    inside = [0.0]
    plain = rotations.absolute_rotations

    def counted(H: np.ndarray, bound: np.ndarray | None = None):  # type: ignore[no-untyped-def]
        t = time.perf_counter()
        out = plain(H, bound)
        inside[0] += time.perf_counter() - t
        return out

    rotations.absolute_rotations = counted  # type: ignore[assignment]
    rigid_frames.absolute_rotations = counted  # type: ignore[assignment]
    rows: dict[int, list[tuple[float, float]]] = {FAST: [], OFF: []}
    fit_take = partial(fit_with_report, tk.markers, tk.rate, tk.labels)
    try:
        for i in range(args.repeats):
            for mode in (FAST, OFF) if i % 2 == 0 else (OFF, FAST):
                inside[0] = 0.0
                rows[mode].append((_median_s(mode, fit_take, 1), inside[0]))
    finally:
        rotations.absolute_rotations = plain  # type: ignore[assignment]
        rigid_frames.absolute_rotations = plain  # type: ignore[assignment]
    (fw, fi), (sw, si) = (np.median(np.array(rows[m]), axis=0) for m in (FAST, OFF))
    print(
        f"60 s human fit: {fw:.2f} s against {sw:.2f} s with the SVD (x{fw / sw:.2f}); "
        f"inside the rotation fits {fi:.2f} s against {si:.2f} s (x{fi / si:.2f})"
    )


if __name__ == "__main__":
    main()
