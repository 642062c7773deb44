"""``bonestream demo`` (the README's main command) end to end, on a recorded file."""

from __future__ import annotations

import re

import pytest

from service.cli import main


@pytest.mark.timeout(300)
def test_demo_replays_a_recording_into_the_live_service_until_it_tracks(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A 15 s take written to C3D, replayed looped at 4x for 160 s of motion: the service
    calibrates (or is locked by the demo as an operator would), tracks, and every frame
    sent is a pose received, none dropped or failed, none lost between the service's PUB
    and the demo's SUB.

    The wall time (40 s) is for the first refit: the demo locks only once a fit exists,
    and the first refit runs on the first 5 s of motion, the slowest fit of a calibration
    (measured 2026-12-24: 12.7 s of one core on this take against 3.4 s for a 15 s window,
    its clustering leaving singletons that the reassignment rounds merge, each round a
    full refinement), in a niced worker beside the replay. On a loaded machine it once
    took 26 s and left 904 poses of a 30 s run."""
    take = tmp_path / "human.c3d"
    assert main(["synth", "human", "--out", str(take), "--duration", "15"]) == 0
    capsys.readouterr()
    args = ["--recording", str(take), "--duration", "160", "--speed", "4", "--window", "15"]
    rc = main(["demo", *args, "--lock-after", "12"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "looped" in out and "time to skeleton" in out, out
    counters = dict(re.findall(r"'(\w+)': (\d+)", out.rsplit("counters:", 1)[1]))
    assert int(counters["poses"]) > 1000, counters
    assert counters["solve_errors"] == "0" and counters["dropped"] == "0", counters
    received = re.search(r"poses: (\d+);", out)
    assert received is not None, out
    # the demo's SUB counts on after the last status it read: never fewer than it counted
    assert int(received.group(1)) >= int(counters["poses"]), (received.group(0), counters)
