"""What the benchmark scripts share: a median of repeated wall times, and the set-up that
lets a script run as ``python benchmarks/bench_x.py`` (the ``benchmarks`` folder is not an
installed package, so its scripts put the project root on ``sys.path`` to import this)."""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable


def median_s(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time (s) of ``repeats`` calls of ``fn``: the median, not the mean, because
    these machines are shared and one slow run should not move the figure."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def repeats_args(doc: str | None, default: int = 5) -> argparse.Namespace:
    """Parse the one option the in-process timing scripts take, ``--repeats``."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=default, help="timed calls per figure")
    return ap.parse_args()
