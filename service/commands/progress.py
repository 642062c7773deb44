"""The command line's progress bar on stderr, shared by ``fit``, ``solve`` and ``export-bvh``.

Redrawn in place on a terminal; one line per update (at most every ``every`` seconds)
otherwise, so logs and CI stay readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """``[#####-----]  42.0% text  3.1 s``; call :meth:`stage` or :meth:`frames`."""

    def __init__(
        self, label: str = "", stream: TextIO | None = None, width: int = 30, every: float = 0.2
    ) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.width = width
        self.every = every
        self.t0 = time.perf_counter()
        self.last = -1.0

    def update(self, fraction: float, text: str, force: bool = False) -> None:
        now = time.perf_counter() - self.t0
        done = fraction >= 1.0
        if not (force or done) and now - self.last < self.every:
            return
        self.last = now
        bar = "#" * round(self.width * min(max(fraction, 0.0), 1.0))
        line = f"[{bar:-<{self.width}}] {fraction * 100:5.1f}% {text} {now:6.1f} s"
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def stage(self, name: str, fraction: float) -> None:
        """Callback for the fitter: ``progress(stage, fraction)``; every stage is shown."""
        self.update(fraction, f"{name:<16}", force=True)

    def frames(self, done: int, total: int) -> None:
        """Callback for the pose solver: ``progress(done, total)``."""
        self.update(done / total if total else 1.0, f"{done}/{total} {self.label}")
