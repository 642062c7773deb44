"""``bonestream demo`` (the README's main command) end to end, on a recorded file."""

from __future__ import annotations

import re

import pytest

from service.cli import main


@pytest.mark.timeout(240)
def test_demo_replays_a_recording_into_the_live_service_until_it_tracks(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A 15 s take written to C3D, replayed looped at 4x for 120 s of motion: the service
    calibrates (or is locked by the demo as an operator would), tracks, and every frame
    sent is a pose received, none dropped or failed. (60 s of motion, 15 s of wall time,
    left the first refit, a few seconds on a core shared with the replay, little margin;
    80 s, 20 s of wall time, left 835 poses once on a loaded machine, the first refit
    having taken most of it: 30 s of wall time leave the lock 12 s more.)"""
    take = tmp_path / "human.c3d"
    assert main(["synth", "human", "--out", str(take), "--duration", "15"]) == 0
    capsys.readouterr()
    args = ["--recording", str(take), "--duration", "120", "--speed", "4", "--window", "15"]
    rc = main(["demo", *args, "--lock-after", "12"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "looped" in out and "time to skeleton" in out, out
    counters = dict(re.findall(r"'(\w+)': (\d+)", out.rsplit("counters:", 1)[1]))
    assert int(counters["poses"]) > 1000, counters
    assert counters["solve_errors"] == "0" and counters["dropped"] == "0", counters
