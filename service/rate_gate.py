"""Decimating a pose stream to a lower output rate (VMC, MQTT poses).

Why a schedule and not "at least a period since the last send": against a 120 Hz stream
and a 60 Hz output, every frame that arrived a hair early (a period minus a few
microseconds after the last one sent) was held back to the next, and an outside audit
measured 46.5 VMC poses a second for the 60 documented. Here each send moves the next due
time on by one period from the last due time, so the rate is the one asked for on
average, whatever the jitter.
"""

from __future__ import annotations

import math

__all__ = ["RateGate"]


class RateGate:
    """``due(now)`` is True for at most ``hz`` calls a second, on average; never for
    ``hz`` <= 0 (the output is off)."""

    def __init__(self, hz: float) -> None:
        self.period = 1.0 / hz if hz > 0 else math.inf
        self._due = -math.inf if hz > 0 else math.inf

    def due(self, now: float) -> bool:
        """Whether to send at ``now`` (seconds, a monotonic clock)."""
        if now < self._due:
            return False
        self._due = now + self.period if math.isinf(self._due) else self._due + self.period
        if self._due <= now:  # after a pause: no burst to catch up
            self._due = now + self.period
        return True
