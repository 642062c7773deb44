"""Speed of the pose solver: live per-frame latency and batch throughput (method step 5).

    .venv/bin/python benchmarks/bench_ik.py [--frames 3000] [--case human] [--blas-threads 1]

Targets (human: 18 bodies, 53 markers, on the 2-core dev machine): live median <= 0.5 ms,
p99 <= 2 ms per frame; batch >= 5,000 frames/s. The take is the synthetic human as
generated (1 mm noise, 2 mm wobble, 3% occlusion); also printed: batch speed with 20% of
the samples dropped and with 1% wrong markers (more Kabsch passes, more steps).

BLAS threads: the solver's matrices are tiny (57 x 57 at most), where OpenBLAS threading
only adds synchronisation; the benchmark pins one thread (``--blas-threads 0`` leaves the
library default) and so should a live service (``OPENBLAS_NUM_THREADS=1``). Numbers are
wall-clock medians of repeated runs; CPU time is printed beside them because the machine
is shared (other processes inflate wall time, not CPU time).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=3000, help="frames per measurement")
    ap.add_argument("--case", default="human", help="synthetic case (replay_tools.synth)")
    ap.add_argument("--repeats", type=int, default=3, help="batch repeats (best is kept)")
    ap.add_argument("--blas-threads", type=int, default=1, help="0 = library default")
    args = ap.parse_args(argv)
    if args.blas_threads > 0:
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(args.blas_threads)

    import numpy as np

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from replay_tools.synth import make_case
    from solver.ik import PoseSolver, to_skeleton_order

    dur = args.frames / 120.0 + 1.0
    synth = make_case(args.case, seed=0, duration=dur)
    skel = synth.truth.to_skeleton()
    x = to_skeleton_order(skel, synth.take.markers, synth.take.labels)[: args.frames]
    T = len(x)
    print(
        f"case {args.case!r}: {len(skel.bodies)} bodies, {len(skel.markers)} markers, "
        f"{len(skel.roots)} root(s), {T} frames; numpy {np.__version__}, "
        f"BLAS threads {'default' if args.blas_threads <= 0 else args.blas_threads}"
    )

    # Live: one frame at a time, as the service calls it (repeated; the machine is shared,
    # so every run is printed and the best one summarised).
    ms = 1e3
    runs = []
    for _ in range(args.repeats):
        solver = PoseSolver(skel)
        for t in range(min(200, T)):
            solver.solve_frame(x[t])
        solver.reset()
        wall = np.empty(T)
        cpu = np.empty(T)
        for t in range(T):
            c0 = time.thread_time()
            w0 = time.perf_counter()
            solver.solve_frame(x[t])
            wall[t] = time.perf_counter() - w0
            cpu[t] = time.thread_time() - c0
        runs.append((np.median(wall), np.percentile(wall, 99), wall.max(), np.median(cpu)))
        print(
            f"live  : median {runs[-1][0] * ms:.3f} ms, p99 {runs[-1][1] * ms:.3f} ms, "
            f"max {runs[-1][2] * ms:.2f} ms (cpu median {runs[-1][3] * ms:.3f} ms)"
        )
    best = min(runs)
    print(
        f"live  : best run median {best[0] * ms:.3f} ms, p99 {best[1] * ms:.3f} ms"
        "   target <= 0.5 / 2 ms"
    )

    def batch(xx: np.ndarray, label: str, target: str = "") -> None:
        best_w = best_c = np.inf
        for _ in range(args.repeats):
            s = PoseSolver(skel)
            c0 = time.process_time()
            w0 = time.perf_counter()
            s.solve_take(xx)
            best_w = min(best_w, time.perf_counter() - w0)
            best_c = min(best_c, time.process_time() - c0)
        print(
            f"batch : {label:<26} {len(xx) / best_w:8.0f} frames/s "
            f"(cpu {len(xx) / best_c:8.0f} frames/s) {target}"
        )

    batch(x, "as generated", "  target >= 5000")
    clean = synth.truth.markers_world() if hasattr(synth.truth, "markers_world") else None
    if clean is not None:
        batch(to_skeleton_order(skel, clean, synth.truth.marker_labels)[:T], "no occlusion")
    rng = np.random.default_rng(1)
    y = x.copy()
    y[rng.random(y.shape[:2]) < 0.2] = np.nan
    batch(y, "20% of samples dropped")
    z = x.copy()
    bad = rng.random(z.shape[:2]) < 0.01
    z[bad] += rng.normal(0, 0.1, (int(bad.sum()), 3))
    batch(z, "1% wrong markers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
