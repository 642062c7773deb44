"""Benchmark the calibration solver: per-stage times for the human case at 10/30/60 s.

Run: ``python benchmarks/bench_fit.py [--repeats N] [--case NAME --seed S]``. Prints the
median over repeats of each stage and the total, the growth ratio against the 10 s take,
and the cost of one ``partial_fit`` of one second of frames. ``--case human_realskin``
times a take whose markers change body, so that the fit runs two or three passes.
Figures depend on the machine's load: quote medians and ratios from one run.
"""

from __future__ import annotations

import argparse
import statistics
import time

from replay_tools.synth import make_case
from solver.calibrate import IncrementalCalibrator, fit_with_report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--durations", default="10,30,60")
    ap.add_argument("--case", default="human", help="synthetic case (replay_tools.synth)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    durations = [float(d) for d in args.durations.split(",")]
    rows = []
    for dur in durations:
        synth = make_case(args.case, seed=args.seed, duration=dur)
        tk = synth.take
        stages: dict[str, list[float]] = {}
        totals = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            _, rep = fit_with_report(tk.markers, tk.rate, tk.labels)
            totals.append(time.perf_counter() - t0)
            for k, v in rep.stage_seconds.items():
                stages.setdefault(k, []).append(v)
        rows.append(
            (dur, {k: statistics.median(v) for k, v in stages.items()}, statistics.median(totals))
        )
    names = list(rows[0][1])
    print(f"{'take':>6} " + " ".join(f"{n:>14}" for n in names) + f" {'total':>8} {'x10s':>6}")
    base = rows[0][2]
    for dur, st, tot in rows:
        print(
            f"{dur:5.0f}s "
            + " ".join(f"{st[n]:13.3f}s" for n in names)
            + f" {tot:7.3f}s {tot / base:6.2f}"
        )
    # partial_fit of one second of frames
    synth = make_case("human", seed=0, duration=30.0)
    tk = synth.take
    cal = IncrementalCalibrator(tk.labels, tk.rate, window_s=60.0)
    sec = int(tk.rate)
    times = []
    for s in range(0, tk.n_frames - sec, sec):
        t0 = time.perf_counter()
        cal.partial_fit(tk.markers[s : s + sec])
        times.append(time.perf_counter() - t0)
    times.sort()
    print(
        f"partial_fit of 1 s ({sec} frames, {tk.n_markers} markers): "
        f"median {1e3 * statistics.median(times):.2f} ms, "
        f"max {1e3 * times[-1]:.2f} ms over {len(times)} chunks"
    )

    # the service's case: 24-frame chunks into a full 60 s window (the ring writes the
    # chunk only; the shifting window it replaced moved the whole window per chunk, which
    # the baseline below does on the same array)
    synth = make_case("human", seed=0, duration=70.0)
    tk = synth.take
    cal = IncrementalCalibrator(tk.labels, tk.rate, window_s=60.0)
    cal.partial_fit(tk.markers[: int(60 * tk.rate)])
    chunk = 24
    ring, shift = [], []
    buf = cal.window_frames().copy()
    for s in range(int(60 * tk.rate), tk.n_frames - chunk, chunk):
        c = tk.markers[s : s + chunk]
        t0 = time.perf_counter()
        cal.partial_fit(c)
        ring.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        buf[:-chunk] = buf[chunk:]
        buf[-chunk:] = c
        shift.append(time.perf_counter() - t0)
    print(
        f"partial_fit of {chunk}-frame chunks into a full 60 s window: median "
        f"{1e3 * statistics.median(ring):.3f} ms; shifting the whole window, as before the "
        f"ring, adds {1e3 * statistics.median(shift):.3f} ms per chunk "
        f"(x{(statistics.median(shift) + statistics.median(ring)) / statistics.median(ring):.1f})"
    )


if __name__ == "__main__":
    main()
