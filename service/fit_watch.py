"""Watching, while tracking, whether the performer still fits the skeleton.

Why: a skeleton tracks whoever wears its labels. Another performer of another size in the
same suit, markers moved on the skin, or two labels swapped for good all keep poses
coming, only worse: an outside audit tracked a performer of another size with the old
skeleton and the median marker residual went from 1.9 to 6.9 mm, joints 14 mm off, with
nothing said. The residual per body is in every pose (``err``); this keeps its median over
the last seconds against what it was right after the skeleton was installed, and says so
in ``status`` (and once in an event) when it stays well above.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["FitWatch"]

BASELINE_S = 2.0
"""Seconds of tracking after a skeleton is installed whose residual is the reference."""
WINDOW_S = 2.0
"""Seconds over which the current residual is taken (a median: a few bad frames, a swap
of a second, do not count)."""
FACTOR = 2.5
EXCESS_M = 0.004
"""The residual counts as "well above" past both ``FACTOR`` times the reference and the
reference plus ``EXCESS_M``: real skin already gives 6-10 mm on the real 44-marker take,
with seconds at twice the median."""
ABSOLUTE_M = 0.02
"""A residual this large is poor whatever the reference (a wrong performer from the
start makes the reference poor too): optical markers on skin fit a rigid model to 2-10 mm."""


class FitWatch:
    """Median marker residual of the recent poses against the skeleton's first seconds.

    ``add(err)`` per pose (per-body RMS residuals, NaN where no marker was seen);
    ``warning`` is the message while the fit is poor, else ``""``; ``reset()`` on every
    new skeleton.
    """

    def __init__(self, rate: float) -> None:
        self._rate = rate
        self.reset()

    def reset(self, rate: float | None = None) -> None:
        if rate is not None and rate > 0:
            self._rate = rate
        n = max(8, int(WINDOW_S * self._rate))
        self._ring: NDArray[np.float64] = np.full(n, np.nan)
        self._at = 0
        self._baseline: list[float] = []
        self._baseline_n = max(8, int(BASELINE_S * self._rate))
        self.reference: float | None = None
        self.warning = ""

    @property
    def current(self) -> float | None:
        """Median residual of the recent poses that saw a marker, metres."""
        seen = self._ring[np.isfinite(self._ring)]
        return float(np.median(seen)) if seen.size >= self._ring.size // 2 else None

    def add(self, err: NDArray[np.float64]) -> bool:
        """Take one pose's residuals; True when the fit has just turned poor."""
        finite = err[np.isfinite(err)]
        if finite.size == 0:
            return False  # nothing seen: no evidence either way
        value = float(np.median(finite))
        if self.reference is None:
            self._baseline.append(value)
            if len(self._baseline) >= self._baseline_n:
                self.reference = float(np.median(self._baseline))
        self._ring[self._at] = value
        self._at = (self._at + 1) % self._ring.size
        if self._at % 8:  # judged every 8 poses (a median of the ring)
            return False
        now = self.current
        if now is None:
            return False
        ref = self.reference
        poor = now > ABSOLUTE_M or (ref is not None and now > max(FACTOR * ref, ref + EXCESS_M))
        was = bool(self.warning)
        if poor:
            since = f" ({ref * 1e3:.1f} mm when the skeleton was installed)" if ref else ""
            self.warning = (
                f"markers fit the skeleton poorly: median residual {now * 1e3:.1f} mm over "
                f"the last {WINDOW_S:g} s{since}; a different performer, markers moved on "
                "the skin, or labels swapped? recalibrate, or load this performer's skeleton"
            )
        elif was and ref is not None and now < max(FACTOR * ref, ref + EXCESS_M) * 0.8:
            self.warning = ""
        return poor and not was
