"""service.rate_gate: the decimated outputs' rate (VMC, MQTT poses)."""

from __future__ import annotations

import numpy as np

from service.rate_gate import RateGate


def test_a_jittery_120_hz_stream_gives_the_rate_asked_for() -> None:
    """Frames at 120 Hz with 0.2 ms of jitter, decimated to 60 and 50 Hz. "At least a
    period since the last send" gave 46.5 Hz of 60 (an outside audit, VMC): a frame a
    hair early waited for the next."""
    rng = np.random.default_rng(0)
    t = np.arange(1200) / 120.0 + rng.normal(scale=2e-4, size=1200)
    for hz in (60.0, 50.0, 30.0):
        gate = RateGate(hz)
        sent = sum(gate.due(float(x)) for x in np.sort(t))
        assert abs(sent / (t[-1] - t[0]) - hz) < 0.02 * hz + 0.2, (hz, sent)


def test_no_burst_after_a_pause_and_everything_from_a_slower_stream() -> None:
    gate = RateGate(60.0)
    assert gate.due(0.0) and not gate.due(0.001)
    # 2 s without frames: the next frame goes out, and the one right after does not
    assert gate.due(2.0) and not gate.due(2.001)
    slow = RateGate(60.0)  # a 30 Hz stream: every frame goes out
    assert all(slow.due(k / 30.0) for k in range(90))
    off = RateGate(0.0)  # the output is off
    assert not off.due(0.0) and not off.due(1e9)
