"""Watching, while tracking, whether the performer still fits the skeleton.

Why: a skeleton tracks whoever wears its labels. Another performer of another size in the
same suit, markers moved on the skin, or two labels swapped for good all keep poses
coming, only worse: an outside audit tracked a performer of another size with the old
skeleton and the median marker residual went from 1.9 to 6.9 mm, joints 14 mm off, with
nothing said. The residual per body is in every pose (``err``); this keeps its median over
the last seconds against what it was right after the skeleton was installed, and says so
in ``status`` (and once in an event) when it stays well above.

A label swap hides from that median: the pose solver rejects the two swapped markers in
most frames and fits the rest (measured on the synthetic human with its knee labels
swapped for good: the median residual 1.93 -> 1.90 mm, and both knee markers rejected in
every frame). :class:`MarkerWatch` counts, per marker, the frames it was seen in and
rejected in over the last seconds.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["FitWatch", "MarkerWatch"]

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


REJECTED_SHARE = 0.6
"""A marker rejected in more than this share of the recent frames it was seen in is
named. Measured on fits of 30 s takes solved again (worst 2 s window of any marker): the
synthetic real-skin and occluded humans 0.04-0.09, the real 44-marker take 0.35, the
Plug-in Gait walk 0.04; a label swapped for good 0.7-1.0. The real numediart take's
``LL_FME`` (the medial epicondyle, while the performer rolls) is rejected in every frame
of some seconds, and 22 % of the take: named then, which is what it does."""
CLEAR_SHARE = 0.3
"""A named marker is no longer named once its share falls below this."""
MIN_SEEN_SHARE = 0.25
"""A marker seen in fewer of the window's frames than this share is not judged."""


class MarkerWatch:
    """Which markers the pose solver has been rejecting as misfitting, recently.

    ``add(seen, rejected)`` per pose, both (M,) in the skeleton's marker order;
    ``named`` maps each marker rejected in most of the recent frames it was seen in to
    that share; ``warning`` says so in words (``""`` when none is). ``reset(labels)`` on
    every new skeleton. Running sums over a ring: O(M) per pose, no Python loop over
    markers.
    """

    def __init__(self, rate: float, labels: tuple[str, ...] = ()) -> None:
        self._rate = rate
        self.reset(labels)

    def reset(self, labels: tuple[str, ...] | list[str], rate: float | None = None) -> None:
        if rate is not None and rate > 0:
            self._rate = rate
        self._labels = tuple(labels)
        n, M = max(8, int(WINDOW_S * self._rate)), len(self._labels)
        self._seen = np.zeros((n, M), np.bool_)
        self._rej = np.zeros((n, M), np.bool_)
        self._n_seen = np.zeros(M, np.int64)
        self._n_rej = np.zeros(M, np.int64)
        self._at = 0
        self._filled = 0
        self._flag = np.zeros(M, np.bool_)
        self.named: dict[str, float] = {}
        self.warning = ""

    def add(self, seen: NDArray[np.bool_], rejected: NDArray[np.bool_]) -> None:
        """Take one pose's seen and rejected markers; re-judged every 8 poses."""
        if seen.shape != self._n_seen.shape or rejected.shape != self._n_seen.shape:
            return  # not this skeleton's markers (a reset is due): nothing to count
        rej = rejected & seen
        i = self._at
        self._n_seen += seen.astype(np.int64) - self._seen[i]
        self._n_rej += rej.astype(np.int64) - self._rej[i]
        self._seen[i], self._rej[i] = seen, rej
        self._at = (i + 1) % len(self._seen)
        self._filled = min(self._filled + 1, len(self._seen))
        if self._at % 8 or self._filled < len(self._seen):
            return
        judged = self._n_seen >= MIN_SEEN_SHARE * len(self._seen)
        share = np.where(judged, self._n_rej / np.maximum(self._n_seen, 1), 0.0)
        self._flag = np.where(self._flag, share >= CLEAR_SHARE, share > REJECTED_SHARE)
        self.named = {self._labels[k]: float(share[k]) for k in np.flatnonzero(self._flag)}
        if not self.named:
            self.warning = ""
            return
        worst = sorted(self.named.items(), key=lambda kv: -kv[1])
        listed = ", ".join(f"{lab} {sh:.0%}" for lab, sh in worst[:6])
        more = f" and {len(worst) - 6} more" if len(worst) > 6 else ""
        self.warning = (
            f"markers rejected as misfitting in most frames of the last {WINDOW_S:g} s: "
            f"{listed}{more}; labels swapped, or a marker moved or knocked off? "
            "recalibrate if they stay"
        )
