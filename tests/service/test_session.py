"""The sans-IO session core, without sockets: states, ingest rules, commands, persistence,
and a synthetic take fed frame by frame until it tracks."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from replay_tools.synth import make_case
from service import protocol as P
from service.session import RefitRequest, Session, SessionSettings
from service.states import TRANSITIONS, IllegalCommandError, State, next_state
from solver.calibrate import fit_skeleton
from solver.errors import TooFewFramesError
from solver.skeleton import Skeleton

# The solver's clustering/joint fit take NaN medians over occluded markers and numpy warns
# "All-NaN slice" / "Mean of empty slice"; NaN is the documented "not seen", so these are
# expected here (reported to the solver's owner).
pytestmark = [
    pytest.mark.filterwarnings("ignore:All-NaN slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning"),
]

NOW = 1_000_000_000


@pytest.fixture(scope="module")
def take():  # type: ignore[no-untyped-def]
    return make_case("human", seed=0, duration=20).take


@pytest.fixture(scope="module")
def skeleton(take) -> Skeleton:  # type: ignore[no-untyped-def]
    """A real fit of the whole take (the batch solver), to test tracking without waiting
    for the incremental calibration in every test."""
    return fit_skeleton(take.markers, take.rate, take.labels)


def frames(
    take, start: int = 0, n: int | None = None, first_number: int = 0
) -> Iterator[P.Markers]:  # type: ignore[no-untyped-def]
    xyz = take.markers.astype(np.float32)
    n = take.n_frames if n is None else n
    for k in range(n):
        i = (start + k) % take.n_frames
        yield P.Markers(
            frame=first_number + k,
            t_src=round((first_number + k) / take.rate * 1e9),
            ids=take.labels,
            xyz=xyz[i],
            rate=take.rate,
        )


def cmd(name: str, **args: object) -> P.Command:
    return P.Command(cmd=name, args=args, id=f"id-{name}")


def of(kind: type, items: list) -> list:  # type: ignore[type-arg]
    return [x for x in items if isinstance(x, kind)]


# ---------------------------------------------------------------------- states


def test_transition_table_rules() -> None:
    assert next_state(State.WAITING, "frame") is State.CALIBRATING
    assert next_state(State.CALIBRATING, "converged") is State.TRACKING
    assert next_state(State.CALIBRATING, "lock") is State.TRACKING
    for s in State:
        assert next_state(s, "recalibrate") is State.WAITING
        assert next_state(s, "load") is State.TRACKING
        assert next_state(s, "status") is s
    # a lock that arrives after the service locked by itself is no error
    assert next_state(State.TRACKING, "lock") is State.TRACKING
    with pytest.raises(IllegalCommandError, match="unknown command 'dance'"):
        next_state(State.WAITING, "dance")
    assert all(isinstance(v, State) for v in TRANSITIONS.values())


def test_illegal_commands_change_nothing() -> None:
    s = Session()
    before = s.status_message().to_dict()
    for name in ("lock", "save", "dance"):
        r = s.receive_command(cmd(name))
        assert r.ok is False and r.id == f"id-{name}"
        assert r.error
    assert "no frames have arrived" in (s.receive_command(cmd("lock")).error or "")
    assert s.state is State.WAITING
    after = s.status_message().to_dict()
    assert after["state"] == before["state"] == "waiting"
    assert s.counters["commands_failed"] == 4
    assert s.take_outgoing() == []


def test_malformed_command_bytes_get_an_error_reply() -> None:
    s = Session()
    r = s.receive_command(b"\x93garbage")
    assert not r.ok and "malformed command" in (r.error or "")
    r = s.receive_command(P.encode(cmd("status")))
    assert r.ok and r.result["state"] == "waiting"


# ---------------------------------------------------------------------- ingest


def test_first_frame_starts_calibrating_and_says_so(take) -> None:  # type: ignore[no-untyped-def]
    s = Session()
    out = s.receive_frame(next(frames(take)), NOW)
    assert s.state is State.CALIBRATING
    st = of(P.Status, out)
    assert st and st[-1].state == "calibrating"


def test_late_and_duplicate_frames_are_dropped_and_counted(take) -> None:  # type: ignore[no-untyped-def]
    s = Session()
    fs = list(frames(take, n=10))
    for m in fs[:5]:
        s.receive_frame(m, NOW)
    s.receive_frame(fs[4], NOW)  # duplicate
    s.receive_frame(fs[2], NOW)  # late
    s.receive_frame(fs[5], NOW)  # newer again: fine
    assert s.counters["received"] == 8
    assert s.counters["dropped"] == 2
    assert s.counters["accepted"] == 6
    assert s.status_message().counters["dropped"] == 2


def test_restarted_source_numbering_is_accepted_after_a_while(take) -> None:  # type: ignore[no-untyped-def]
    """Numbering restarted a little below the newest (within ``stale_restart_s`` of
    frames) looks like late frames until that many have come in a row."""
    s = Session(SessionSettings(stale_restart_s=0.1))  # 12 frames at 120 Hz
    for m in frames(take, n=100, first_number=1000):
        s.receive_frame(m, NOW)
    m = next(frames(take))
    events = []
    for k in [1099] * 30:  # a source repeating one number: 12 in a row are a restart
        msg = P.Markers(frame=k, t_src=k, ids=m.ids, xyz=m.xyz, rate=120.0)
        events += of(P.Event, s.receive_frame(msg, NOW))
    assert [e.event for e in events][:1] == ["source_restarted"]
    assert s.counters["dropped"] >= 11
    assert s.counters["accepted"] >= 101


def test_a_source_clock_running_backwards_is_counted_and_said(take) -> None:  # type: ignore[no-untyped-def]
    """Frame numbers rising while ``t_src`` goes back 50 ms (a capture PC's clock
    resynced): the frames are kept in number order, as PROTOCOL.md orders them, and
    poses carry ``t_src`` as sent, so a consumer syncing by it meets the jump; status now
    counts it and says so in ``last_error``. A steady stream and a restarted source
    (numbers and clock from zero again) count nothing."""
    s = Session()
    for m in frames(take, n=100, first_number=1000):
        s.receive_frame(m, NOW)
    assert s.counters["t_src_backwards"] == 0
    for m in frames(take, n=30, first_number=0):  # a take replayed from its start
        s.receive_frame(m, NOW)
    assert s.counters["t_src_backwards"] == 0
    back = next(frames(take, start=30, n=1, first_number=30))
    jumped = dataclasses.replace(back, t_src=round(29 / take.rate * 1e9) - 50_000_000)
    s.receive_frame(jumped, NOW)
    assert s.counters["accepted"] == 131 and s.counters["dropped"] == 0
    assert s.status_message().counters["t_src_backwards"] == 1
    assert "t_src went back" in s.status_message().extra["last_error"]


def test_numbering_restarted_far_back_is_accepted_at_once(take) -> None:  # type: ignore[no-untyped-def]
    """A take replayed from its start: its first frame is seconds older than the newest,
    which no late frame is. The session takes it at once, so no pose is lost."""
    s = Session(SessionSettings(stale_restart_s=2.0))
    for m in frames(take, n=100, first_number=1000):
        s.receive_frame(m, NOW)
    events = []
    for m in frames(take, n=30, first_number=0):
        events += of(P.Event, s.receive_frame(m, NOW))
    assert [e.event for e in events] == ["source_restarted"]
    assert s.counters["dropped"] == 0
    assert s.counters["accepted"] == 130
    # ... while a frame a few frames late is still dropped
    late = next(frames(take, n=1, first_number=20))
    s.receive_frame(late, NOW)
    assert s.counters["dropped"] == 1


def test_malformed_and_foreign_frames_are_counted(take) -> None:  # type: ignore[no-untyped-def]
    s = Session()
    s.receive_frame(b"not msgpack at all", NOW)
    s.receive_frame(P.encode(P.Status(state="x")), NOW)  # valid message, wrong kind
    m = next(frames(take))
    s.receive_frame(P.Markers(stage="other", frame=1, t_src=0, ids=m.ids, xyz=m.xyz), NOW)
    s.count_malformed("bad OSC")
    c = s.counters
    assert (c["received"], c["malformed"], c["wrong_stage"], c["accepted"]) == (4, 3, 1, 0)
    assert s.state is State.WAITING
    s.receive_frame(P.Markers(stage="other", frame=2, t_src=0, ids=m.ids, xyz=m.xyz), NOW)
    assert "'other'" in s.last_error and "'default'" in s.last_error, s.last_error
    s.receive_frame(P.encode(m), NOW)  # bytes are decoded by the core
    assert s.state is State.CALIBRATING


def test_labels_in_another_order_are_matched(take) -> None:  # type: ignore[no-untyped-def]
    s = Session()
    fs = list(frames(take, n=2))
    s.receive_frame(fs[0], NOW)
    m = fs[1]
    perm = np.arange(m.n)[::-1]
    shuffled = P.Markers(
        frame=m.frame,
        t_src=m.t_src,
        ids=(*(m.ids[i] for i in perm), "EXTRA"),
        xyz=np.vstack([m.xyz[perm], [[0, 0, 0]]]),
    )
    got = s._to_cal_order(shuffled)
    np.testing.assert_array_equal(got[:-1], m.xyz.astype(np.float64))
    np.testing.assert_array_equal(got[-1], [0.0, 0.0, 0.0])  # a new label: a new column


def test_a_source_naming_only_what_it_sees_gets_every_marker_calibrated(take) -> None:  # type: ignore[no-untyped-def]
    """PROTOCOL.md: a marker absent from ``ids`` is not seen. A source that leaves out
    what it does not see (here the left arm for the first 2 s, and every NaN sample)
    still gets every marker into the skeleton."""
    arm = {
        lab
        for lab in take.labels
        if lab[:1] == "L" and any(k in lab for k in ("UPA", "ELB", "FRA", "WR", "FIN", "MC5"))
    }
    assert len(arm) >= 6
    s = Session(SessionSettings(window_s=20, min_seconds=19.9))  # requests are not run
    xyz = take.markers.astype(np.float32)
    for k in range(take.n_frames):
        seen = np.isfinite(xyz[k]).all(axis=1)
        keep = [j for j, lab in enumerate(take.labels) if seen[j] and (k >= 240 or lab not in arm)]
        s.receive_frame(
            P.Markers(
                frame=k,
                t_src=round(k / take.rate * 1e9),
                ids=tuple(take.labels[j] for j in keep),
                xyz=xyz[k, keep],
                rate=take.rate,
            ),
            NOW,
        )
    s._flush()
    cal = s._cal
    assert cal is not None and set(cal.labels) == set(take.labels)
    # unlabelled fragments named later (ghosts, numbered anew) get no column
    m = P.Markers(frame=10**6, t_src=0, ids=("*901", "*902"), xyz=np.zeros((2, 3), np.float32))
    s.receive_frame(m, NOW)
    assert "*901" not in s._cal_labels and "*902" not in s._cal_labels
    skel = cal.refit()
    assert set(skel.marker_labels) == set(take.labels)
    body_of = {lab: skel.marker_map[lab].body for lab in arm}
    assert len(set(body_of.values())) >= 3, body_of  # upper arm, forearm, hand


def _lossy(n_frames: int, seed: int = 2) -> np.ndarray:
    """Which frames survive a lossy link: gaps of 1-30 frames, one per 60 frames on
    average (about a quarter lost)."""
    rng = np.random.default_rng(seed)
    keep = np.ones(n_frames, bool)
    for start in rng.integers(0, n_frames, n_frames // 60):
        keep[start : start + rng.integers(1, 31)] = False
    return keep


def _calibrate_lossy(xyz: np.ndarray, labels, rate: float, keep, stride: int = 1):  # type: ignore[no-untyped-def]
    # a refit is asked for, never run: the frames wait in pending and are flushed below
    s = Session(SessionSettings(window_s=60, min_seconds=40))
    for k in np.flatnonzero(keep):
        s.receive_frame(
            P.Markers(
                frame=int(k) * stride + 7,
                t_src=round(k / rate * 1e9),
                ids=labels,
                xyz=xyz[k],
                rate=rate,
            ),
            NOW,
        )
    s._flush()
    assert s._cal is not None
    return s


@pytest.mark.parametrize("stride", [1, 10])
def test_frames_lost_on_the_way_are_gaps_on_the_calibration_timeline(take, stride: int) -> None:  # type: ignore[no-untyped-def]
    """The fit counts time in frames: a frame the source numbered but that never arrived
    is a row of NaN (not seen), not a jump. A source numbering in steps of 10 loses no
    more than one that counts in ones."""
    keep = _lossy(take.n_frames)
    assert 0.15 < 1 - keep.mean() < 0.4
    xyz = take.markers.astype(np.float32)
    s = _calibrate_lossy(xyz, take.labels, take.rate, keep, stride)
    got = s._cal.window_frames()
    first, last = np.flatnonzero(keep)[[0, -1]]
    span = keep[first : last + 1]
    assert got.shape[0] == span.size  # every numbered frame has its row
    assert s.counters["missing_frames"] == (~span).sum()
    assert np.isnan(got[~span]).all()
    np.testing.assert_array_equal(got[span], xyz[first : last + 1][span].astype(np.float64))


def test_a_fast_decimated_source_keeps_its_gaps_too(take) -> None:  # type: ignore[no-untyped-def]
    """A 2 kHz source is calibrated on every fourth frame; 40 frames lost (100-139) are
    ten rows of the calibration's timeline, filled as for a source at the usual rate."""
    m = next(frames(take))
    s = Session()
    for k in (k for k in range(400) if not 100 <= k < 140):
        s.receive_frame(P.Markers(frame=k, t_src=k, ids=m.ids, xyz=m.xyz, rate=2000.0), NOW)
    s._flush()
    assert s._cal is not None and s._cal.rate == pytest.approx(500.0)
    got = s._cal.window_frames()
    assert got.shape[0] == 100  # 400 frames at every fourth
    assert s.counters["missing_frames"] == 10
    assert np.isnan(got[25:35]).all() and np.isfinite(got[:25]).any(axis=(1, 2)).all()


def test_a_source_numbering_by_a_jittery_clock_is_not_taken_for_a_lossy_one(take) -> None:  # type: ignore[no-untyped-def]
    """Frame numbers that are milliseconds (8 or 9 apart at 120 Hz, and once only 1)
    lose nothing: filling every step as if 7 frames were missing would leave no marker
    seen for 0.5 s in a row."""
    ms = np.round(np.arange(take.n_frames) * 1000 / take.rate).astype(int)
    ms[100:] += 1  # a clock that stepped (now one step of 9 is 1 after the previous ms)
    ms[101] = ms[100] + 1
    ms[102:] += 1
    s = Session(SessionSettings(window_s=60, min_seconds=40))
    xyz = take.markers.astype(np.float32)
    for k, number in enumerate(ms):
        s.receive_frame(
            P.Markers(frame=int(number), t_src=0, ids=take.labels, xyz=xyz[k], rate=take.rate),
            NOW,
        )
    s._flush()
    assert s._cal is not None
    assert s._cal.window_frames().shape[0] == take.n_frames
    assert s.counters["missing_frames"] == 0


def test_a_lossy_stream_calibrates_as_well_as_a_whole_one() -> None:
    """Measured against the truth: the human's 60 s take with 22 % of its frames lost in
    gaps of 1-30 frames. Closed up, the markers jumped at every gap (ARI 0.56, two edges
    missing); on the frame-numbered timeline the bodies and tree are exact, joints 2.7 mm
    median."""
    from tests.solver.truth_match import match

    synth = make_case("human", seed=0)
    take = synth.take
    keep = _lossy(take.n_frames)
    assert keep[0]  # the window starts at the take's first frame, where the truth does
    s = _calibrate_lossy(take.markers.astype(np.float32), take.labels, take.rate, keep)
    skel = s._cal.refit()
    m = match(skel, synth)
    assert m.ari == 1.0 and not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) < 5.0


def test_a_fit_failing_on_a_stream_that_lost_most_frames_says_so(take) -> None:  # type: ignore[no-untyped-def]
    """Six frames in seven lost (a flat-out UDP replay): the fit's own reason (no marker
    seen for 0.5 s in a row) names the symptom; the message adds the cause and the cure."""
    keep = np.random.default_rng(3).random(take.n_frames) < 1 / 7
    keep[0] = True
    s = _calibrate_lossy(take.markers.astype(np.float32), take.labels, take.rate, keep)
    req = RefitRequest(99, s._cal)  # a refit of this calibration came back failed
    out = s.refit_done(TooFewFramesError("fewer than two markers are seen long enough"), req)
    (event,) = of(P.Event, out)
    assert event.event == "fit_failed"
    assert "never arrived" in event.message and "PUSH" in event.message, event.message
    assert event.message.index("never arrived") < event.message.index("seen long enough")
    whole = _calibrate_lossy(take.markers.astype(np.float32), take.labels, take.rate, keep | True)
    out = whole.refit_done(TooFewFramesError("x"), RefitRequest(99, whole._cal))
    assert "never arrived" not in of(P.Event, out)[0].message  # nothing lost, nothing said


def test_a_frame_with_fewer_than_two_markers_does_not_start_calibrating(take) -> None:  # type: ignore[no-untyped-def]
    s = Session()
    m = next(frames(take))
    for n in (0, 1):
        s.receive_frame(P.Markers(frame=n, t_src=n, ids=m.ids[:n], xyz=m.xyz[:n]), NOW)
        assert s.state is State.WAITING
    assert "two markers" in s.status_message().extra["message"]
    s.receive_frame(P.Markers(frame=5, t_src=5, ids=m.ids, xyz=m.xyz), NOW)
    assert s.state is State.CALIBRATING


def test_an_absurd_rate_is_not_believed_and_a_fast_one_is_decimated(take) -> None:  # type: ignore[no-untyped-def]
    """A frame claiming 1 GHz would have the calibration allocate terabytes; a real
    2 kHz source is calibrated on every fourth frame."""
    m = next(frames(take))
    s = Session()
    s.receive_frame(P.Markers(frame=0, t_src=0, ids=m.ids, xyz=m.xyz, rate=1e9), NOW)
    assert s.state is State.CALIBRATING and s._cal is not None
    assert s._cal.rate == pytest.approx(120.0)  # the session's own rate
    fast = Session()
    for k in range(40):
        fast.receive_frame(P.Markers(frame=k, t_src=k, ids=m.ids, xyz=m.xyz, rate=2000.0), NOW)
    assert fast._cal is not None and fast._cal.rate == pytest.approx(500.0)
    fast._flush()
    assert fast._cal.frames_seen_ == 10


def test_negative_residual_means_not_seen(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """PROTOCOL.md: ``res`` negative = not seen. A marker sent at a bogus position with
    ``res = -1`` must give the pose the frame gives with that marker NaN."""
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    m = next(frames(take, start=700, n=1, first_number=700))
    hidden = [0, 5, 9]
    xyz_nan = m.xyz.copy()
    xyz_nan[hidden] = np.nan
    xyz_junk = m.xyz.copy()
    xyz_junk[hidden] = 0.0  # what some systems send for an unseen marker
    res = np.full(m.n, 0.0005, np.float32)
    res[hidden] = -1.0
    poses = []
    for xyz, r in ((xyz_nan, None), (xyz_junk, res), (xyz_junk, None)):
        s = Session()
        assert s.receive_command(cmd("load", path=str(src))).ok
        msg = P.Markers(frame=m.frame, t_src=m.t_src, ids=m.ids, xyz=xyz, res=r)
        poses += of(P.Pose, s.receive_frame(msg, NOW))
    assert len(poses) == 3
    np.testing.assert_array_equal(poses[1].joints, poses[0].joints)
    # without the flag the zeros are taken as positions: the check above can fail
    assert np.nanmax(np.abs(poses[2].joints - poses[0].joints)) > 1e-4


def test_command_for_another_stage_is_refused_with_its_id() -> None:
    s = Session()
    r = s.receive_command(P.Command(cmd="lock", args={}, id="q1", stage="hall-b"))
    assert not r.ok and r.id == "q1" and "'hall-b'" in r.error and "'default'" in r.error
    assert s.state is State.WAITING


# ---------------------------------------------------------------------- refits, lock


def feed_until_refit(s: Session, take, n: int) -> RefitRequest:  # type: ignore[no-untyped-def]
    reqs: list[RefitRequest] = []
    for m in frames(take, n=n):
        reqs += of(RefitRequest, s.receive_frame(m, NOW))
    assert len(reqs) == 1, "exactly one refit is asked for while none is done"
    return reqs[0]


def test_refit_is_requested_once_and_failure_keeps_calibrating(take) -> None:  # type: ignore[no-untyped-def]
    s = Session(SessionSettings(min_seconds=1.0, refit_every_s=0.5))
    req = feed_until_refit(s, take, 240)
    out = s.refit_done(TooFewFramesError("need more"), req)
    assert s.state is State.CALIBRATING
    assert [e.event for e in of(P.Event, out)] == ["fit_failed"]
    assert s.counters["refit_failures"] == 1
    # frames held back during the refit were flushed, and the next one is requested at once
    assert len(of(RefitRequest, out)) == 1
    assert s.status_message().extra["refit_running"] is True


def test_a_backlog_drains_on_ticks_when_the_stream_has_stopped(take) -> None:  # type: ignore[no-untyped-def]
    """A take pushed flat out is all in before the first refit is back. The backlog held
    back meanwhile drained only as new frames came, so once the stream had ended it sat
    there for good: an outside audit saw 1 refit and the calibration waiting for a
    minute. The periodic tick now drains it, one bounded flush at a time, and then asks
    for the next refit."""
    s = Session(SessionSettings(min_seconds=1.0, refit_every_s=0.5))
    req = feed_until_refit(s, take, 240)
    for m in frames(take, start=240, n=2160, first_number=240):  # the rest, flat out
        assert not of(RefitRequest, s.receive_frame(m, NOW))
    out = s.refit_done(TooFewFramesError("need more"), req)
    assert not of(RefitRequest, out), "a 53-marker backlog of 2160 rows takes 4 flushes"
    asked = []
    for k in range(1, 20):  # no frame comes any more: only the shell's ticks
        asked += of(RefitRequest, s.tick(NOW + k * 200_000_000))
        if asked:
            break
    assert len(asked) == 1 and k <= 6, k
    assert not s._pending  # every frame reached the calibrator
    assert s.counters["pending_dropped"] == 0


def test_frames_that_show_nothing_are_not_motion_and_ask_for_no_refit(take) -> None:  # type: ignore[no-untyped-def]
    """Frames with no marker seen (``n`` 0, or every marker NaN) in the middle of a
    calibration: not seconds of motion, no refit. An outside audit sent them after 15 s of
    motion; seconds_seen kept rising, the refits of the same frames agreed with each other
    and a skeleton locked that no new motion had confirmed. Motion afterwards asks again."""
    s = Session(SessionSettings(min_seconds=1.0, refit_every_s=0.5))
    reqs = [feed_until_refit(s, take, 240)]
    while reqs:  # the frames held back during a refit ask for the next one at once
        reqs = of(RefitRequest, s.refit_done(TooFewFramesError("need more"), reqs[0]))
    seen = s.status_message().extra["seconds_seen"]
    assert seen == pytest.approx(2.0, abs=0.01)
    nan = np.full((len(take.labels), 3), np.nan, np.float32)
    asked = []
    for k in range(2400):  # 10 s with nothing sent, then 10 s of NaN
        number = 240 + k
        empty = k < 1200
        m = P.Markers(
            frame=number,
            t_src=round(number / take.rate * 1e9),
            ids=() if empty else take.labels,
            xyz=np.zeros((0, 3), np.float32) if empty else nan,
            rate=take.rate,
        )
        asked += of(RefitRequest, s.receive_frame(m, NOW))
    assert not asked, "a refit of the same motion was asked for"
    assert s.status_message().extra["seconds_seen"] == pytest.approx(seen, abs=0.01)
    assert s.state is State.CALIBRATING
    for m in frames(take, start=240, n=120, first_number=2640):  # one more second of motion
        asked += of(RefitRequest, s.receive_frame(m, NOW))
    assert len(asked) == 1
    assert s.status_message().extra["seconds_seen"] == pytest.approx(seen + 1.0, abs=0.01)


def test_a_backlog_of_wide_frames_drains_in_bounded_steps(take) -> None:  # type: ignore[no-untyped-def]
    """500-marker frames (the body and 447 labelled static extras) while a refit ran: the
    whole backlog had gone into the calibrator at once when the refit came back, and held
    the event loop 12 s (an outside audit). Each flush now does at most FLUSH_PAIR_ROWS of
    work, the rest drains with the next frames, and the next refit waits for the drain
    (else the backlog would wait for that refit too)."""
    from service.session import FLUSH_PAIR_ROWS

    s = Session(SessionSettings(min_seconds=1.0, refit_every_s=0.5))
    req = feed_until_refit(s, take, 240)
    extras = tuple(f"G{k:03d}" for k in range(447))
    still = np.random.default_rng(0).uniform(-2, 2, (447, 3)).astype(np.float32)
    xyz = take.markers.astype(np.float32)

    def wide(number: int) -> P.Markers:
        return P.Markers(
            frame=number,
            t_src=round(number / take.rate * 1e9),
            ids=take.labels + extras,
            xyz=np.concatenate([xyz[number % take.n_frames], still]),
            rate=take.rate,
        )

    number = 240
    for _ in range(360):  # 3 s of wide frames while the refit runs
        assert not of(RefitRequest, s.receive_frame(wide(number), NOW))
        number += 1
    backlog = len(s._pending)
    assert backlog >= 360
    out = s.refit_done(TooFewFramesError("need more"), req)
    step = max(1, FLUSH_PAIR_ROWS // len(s._cal_labels) ** 2)
    assert len(s._cal_labels) == 500 and step < 24
    assert backlog - len(s._pending) == step
    assert not of(RefitRequest, out), "a refit was asked for before the backlog drained"
    frames_to_drain = 0
    asked: list[RefitRequest] = []
    while not asked:
        before = len(s._pending)
        asked = of(RefitRequest, s.receive_frame(wide(number), NOW))
        number += 1
        frames_to_drain += 1
        assert len(s._pending) >= before + 1 - step  # never more than one step a frame
        assert frames_to_drain < 200
    assert len(s._pending) < 24


def test_a_stream_that_is_not_z_up_is_warned_about(take) -> None:  # type: ignore[no-untyped-def]
    """A Y-up source (Motive streams Y up) fits well, but the skeleton, the --axes presets
    and VMC take Z as up: the status says so from the first fit, in words an integrator
    can act on, and a Z-up stream gets no such warning. The refits are real, in process."""
    y_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # (x, y, z) -> (x, z, -y)
    turned = dataclasses.replace(take, markers=take.markers @ y_up.T)
    for source, warned in ((turned, True), (take, False)):
        s = Session(SessionSettings(min_seconds=8.0))
        req = feed_until_refit(s, source, 8 * 120)
        s.refit_done(req.run(), req)
        warning = s.status_message().extra.get("axes_warning")
        if warned:
            assert warning is not None and "look +Y up (by the floor" in warning, warning
            assert "send Z-up positions" in warning and "--input-up y" in warning
        else:
            assert warning is None, warning


def test_a_y_up_source_turned_by_input_up_calibrates_z_up(take) -> None:  # type: ignore[no-untyped-def]
    """``input_up="y"`` (serve --input-up y) turns a Y-up source's frames Z up as they
    arrive: the calibration holds the Z-up positions, and no axes warning is given."""
    y_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    turned = dataclasses.replace(take, markers=take.markers @ y_up.T)
    s = Session(SessionSettings(min_seconds=8.0, input_up="y"))
    req = feed_until_refit(s, turned, 8 * 120)
    held = req.calibrator.window_frames()
    np.testing.assert_allclose(held, take.markers[: len(held)], atol=1e-5)  # float32 frames
    s.refit_done(req.run(), req)
    assert "axes_warning" not in s.status_message().extra
    with pytest.raises(ValueError, match="input_up must be one of"):
        Session(SessionSettings(input_up="up"))


def test_lock_takes_the_latest_fit(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    early = Session(SessionSettings(min_seconds=1.0))
    for m in frames(take, start=0, n=12):
        early.receive_frame(m, NOW)
    r = early.receive_command(cmd("lock"))  # no fit yet: says how much motion is missing
    assert not r.ok and "needs 1 s of motion (0.1 s so far)" in r.error
    s = Session(SessionSettings(min_seconds=1.0, state_dir=tmp_path))
    req = feed_until_refit(s, take, 200)
    r = s.receive_command(cmd("lock"))  # no fit yet: the first refit is running
    assert not r.ok and "first refit is running" in r.error
    s.refit_done(skeleton, req)  # a real fit of this subject stands in for the worker's
    assert s.state is State.CALIBRATING  # not converged: keep calibrating
    # a snapshot saved while calibrating carries the id the lock will publish and version
    # 0, so it is never taken for the published v1
    snap = s.receive_command(cmd("save", path=str(tmp_path / "snapshot.json")))
    assert snap.ok and (snap.result["skel"], snap.result["sver"]) == ("default", 0)
    saved = Skeleton.load(tmp_path / "snapshot.json")
    assert (saved.id, saved.skeleton_version, saved.bodies) == ("default", 0, skeleton.bodies)
    r = s.receive_command(cmd("lock"))
    assert r.ok, r.error
    assert s.state is State.TRACKING
    out = s.take_outgoing()
    sk = of(P.SkeletonMessage, out)
    assert sk and sk[0].skel == "default"
    first = sk[0].sver  # unique across runs: see test_versions_are_unique_across_runs
    assert first >= 1
    assert (tmp_path / "skeleton.json").exists()
    assert r.result["already_tracking"] is False
    # Locking again (a client racing the service's own lock on convergence) is answered
    # with the locked skeleton and changes nothing: no new version, no new document.
    again = s.receive_command(cmd("lock"))
    assert again.ok, again.error
    assert again.result == {"skel": "default", "sver": first, "already_tracking": True}
    assert s.state is State.TRACKING
    assert not of(P.SkeletonMessage, s.take_outgoing())


def test_versions_are_unique_across_runs(take, skeleton, tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Two runs of the service without a state dir, one after the other, each lock a fit
    (here of different performers): counting from 1 each run, an outside audit saw both
    published as "default" v1, the second replacing the first as the retained MQTT
    skeleton, and a consumer that takes a (skel, sver) it holds for a repeat keeps the
    wrong one. A run's first version is now the wall clock's seconds at its start, and
    within a run versions still go up by one; a loaded file gets a version of this run
    too."""
    import service.session as session_module

    versions = []
    for started in (1_800_000_000.0, 1_800_000_030.0):  # 30 s apart
        monkeypatch.setattr(session_module.time, "time", lambda t=started: t)
        s = Session(SessionSettings(min_seconds=1.0))
        req = feed_until_refit(s, take, 200)
        s.refit_done(skeleton, req)
        assert s.receive_command(cmd("lock")).ok
        versions.append(s.skeleton.skeleton_version)  # type: ignore[union-attr]
    assert versions == [1_800_000_000, 1_800_000_030], versions
    src = tmp_path / "v3.json"
    skeleton.with_version(3).save(src)
    assert s.receive_command(cmd("load", path=str(src))).ok
    assert s.skeleton.skeleton_version == 1_800_000_031  # type: ignore[union-attr]


def test_result_of_a_replaced_calibrator_is_ignored(take, skeleton) -> None:  # type: ignore[no-untyped-def]
    s = Session(SessionSettings(min_seconds=1.0))
    req = feed_until_refit(s, take, 200)
    assert s.receive_command(cmd("recalibrate")).ok
    assert s.state is State.WAITING
    s.refit_done(skeleton, req)
    assert s.state is State.WAITING and s.counters["refits"] == 0


# ---------------------------------------------------------------------- tracking, files


def test_save_into_a_missing_directory_says_so(skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The reply had said only "FileNotFoundError"."""
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    s = Session()
    assert s.receive_command(cmd("load", path=str(src))).ok
    reply = s.receive_command(cmd("save", path=str(tmp_path / "nodir" / "s.json")))
    assert not reply.ok and "does not exist" in (reply.error or ""), reply.error


def test_load_tracks_save_round_trips_and_state_dir_resumes(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    state = tmp_path / "state"
    s = Session(SessionSettings(state_dir=state))
    r = s.receive_command(cmd("load", path=str(src)))
    assert r.ok, r.error
    assert s.state is State.TRACKING
    sk = of(P.SkeletonMessage, s.take_outgoing())
    assert len(sk) == 1
    assert Skeleton.from_dict(sk[0].doc).bodies == skeleton.bodies
    # the document names a person's bodies by humanoid role, for a consumer's retargeting
    roles = sk[0].doc["humanoid"]
    thigh = skeleton.bodies[skeleton.body_index[roles["LeftUpperLeg"]]]
    assert len(roles) == 18 and "LTHI1" in thigh.markers

    poses = []
    for m in frames(take, start=600, n=60, first_number=600):
        poses += of(P.Pose, s.receive_frame(m, NOW))
    assert len(poses) == 60
    p = poses[-1]
    assert (p.frame, p.n, p.joints.shape) == (659, len(skeleton.bodies), (len(skeleton.joints), 3))
    assert np.nanmedian(p.err) < 0.01  # metres: the solver fits the markers
    assert p.sver == s.skeleton.skeleton_version  # type: ignore[union-attr]

    out = tmp_path / "saved.json"
    r = s.receive_command(cmd("save", path=str(out)))
    assert r.ok and r.result["path"] == str(out)
    assert Skeleton.load(out) == s.skeleton
    assert not list(tmp_path.glob("*.tmp"))  # atomic: no temp file left behind

    bad = s.receive_command(cmd("load", path=str(tmp_path / "missing.json")))
    assert not bad.ok and "cannot load" in (bad.error or "")
    assert s.state is State.TRACKING  # a failed load changed nothing

    # A new session on the same state dir tracks at once, with the same skeleton.
    s2 = Session(SessionSettings(state_dir=state))
    assert s2.state is State.TRACKING
    assert s2.skeleton == s.skeleton
    assert of(P.Pose, s2.receive_frame(next(frames(take, start=700)), NOW))

    # recalibrate, then load again: the version bumps so consumers see a new skeleton
    v = s.skeleton.skeleton_version  # type: ignore[union-attr]
    assert s.receive_command(cmd("recalibrate")).ok
    assert s.receive_command(cmd("load", path=str(out))).ok
    assert s.skeleton.skeleton_version == v + 1  # type: ignore[union-attr]
    # PROTOCOL.md: the skeleton document's "id, version" are what a pose's skel/sver name
    doc = of(P.SkeletonMessage, s.take_outgoing())[-1].doc
    p2 = of(P.Pose, s.receive_frame(next(frames(take, start=800, first_number=10**6)), NOW))[0]
    assert (doc["id"], doc["version"]) == (p2.skel, p2.sver) and p2.sver == v + 1
    assert doc["format_version"] == 1


def test_tick_sends_status_every_interval() -> None:
    s = Session(SessionSettings(status_interval_s=1.0))
    t = NOW
    sent = 0
    for _ in range(50):  # 5 s in 0.1 s ticks
        sent += len(of(P.Status, s.tick(t)))
        t += 100_000_000
    assert 5 <= sent <= 6


def test_status_sets_loosely_located_joints_apart_from_missing() -> None:
    """On the sparse subject (one or two markers a bone) the fit locates the hips and
    sternoclavicular joints only loosely: the status names them in
    ``loosely_located_joints`` and not in ``missing``, which asks the performer for
    motion that would not pin them."""
    sparse = make_case("sparse", seed=0).take
    s = Session(SessionSettings(window_s=60, min_seconds=59.0, refit_every_s=100))
    req = feed_until_refit(s, sparse, int(59.5 * sparse.rate))
    s.refit_done(req.run(), req)
    extra = s.status_message().extra
    loose = extra.get("loosely_located_joints")
    assert loose, extra
    assert not set(loose) & set(s.status_message().missing), s.status_message().missing


@pytest.mark.timeout(400)
def test_calibration_fed_frame_by_frame_reaches_tracking(take) -> None:  # type: ignore[no-untyped-def]
    """The whole live path without sockets: frames one at a time, refits run as a worker
    would (the request is served a little later while frames keep coming), until the fit
    converges and poses come out."""
    s = Session(SessionSettings(window_s=20, min_seconds=19.9, refit_every_s=3))
    pending: RefitRequest | None = None
    due = 0
    poses: list[P.Pose] = []
    events: list[str] = []
    for k, m in enumerate(frames(take, n=4 * take.n_frames)):
        out = s.receive_frame(m, NOW)
        if pending is not None and k >= due:
            req, pending = pending, None
            try:
                result: Skeleton | BaseException = req.run()
            except Exception as exc:
                result = exc
            out += s.refit_done(result, req)
        for o in out:
            if isinstance(o, RefitRequest):
                pending, due = o, k + 60
            elif isinstance(o, P.Event):
                events.append(o.event)
            elif isinstance(o, P.Pose):
                poses.append(o)
        if len(poses) >= 50:
            break
    assert s.state is State.TRACKING, (events, s.status_message().extra)
    assert "calibrated" in events
    assert s.counters["refits"] >= 2
    assert np.nanmedian(np.stack([p.err for p in poses])) < 0.01


def test_backlog_batch_gives_the_frame_by_frame_poses(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A backlog solved as one batch equals solving the frames one at a time, and late
    frames inside the batch are still dropped and counted."""
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    one, many = Session(), Session()
    for s in (one, many):
        assert s.receive_command(cmd("load", path=str(src))).ok
        s.take_outgoing()
    msgs = list(frames(take, start=300, n=40, first_number=300))
    ref = [p for m in msgs for p in of(P.Pose, one.receive_frame(m, NOW))]
    batch = [(m, NOW) for m in msgs[:20]] + [(msgs[5], NOW)] + [(m, NOW) for m in msgs[20:]]
    got = of(P.Pose, many.receive_frames(batch))
    assert [p.frame for p in got] == [p.frame for p in ref]
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a.joints, b.joints, atol=1e-5)
        np.testing.assert_allclose(a.wrot, b.wrot, atol=1e-5)
    assert many.counters["dropped"] == 1
    assert many.counters["received"] == 41 and many.counters["poses"] == 40


@pytest.mark.parametrize("preset", ["yup", "unity", "unreal"])
def test_poses_and_skeleton_go_out_in_the_consumers_axes(
    take, skeleton, tmp_path: Path, preset: str
) -> None:  # type: ignore[no-untyped-def]
    """``axes`` converts what goes out, and only that: the same frames give the native
    poses turned (and scaled) into the preset, one at a time and as a batch; and the
    skeleton document sent beside them is in the same frame, so a parent's position plus
    its rotated offset lands on the joint the pose reports (Unity's frame is
    left-handed: a reflection)."""
    from solver.axes import convert_positions, convert_quaternions, get_preset
    from solver.rotations import matrix_from_quat

    src = tmp_path / "fitted.json"
    skeleton.save(src)
    native, conv = Session(), Session(SessionSettings(axes=preset))
    docs = []
    for s in (native, conv):
        assert s.receive_command(cmd("load", path=str(src))).ok
        docs.append(of(P.SkeletonMessage, s.take_outgoing())[-1].doc)
    msgs = list(frames(take, start=600, n=12, first_number=600))
    ref = [p for m in msgs[:6] for p in of(P.Pose, native.receive_frame(m, NOW))]
    got = [p for m in msgs[:6] for p in of(P.Pose, conv.receive_frame(m, NOW))]
    ref += of(P.Pose, native.receive_frames([(m, NOW) for m in msgs[6:]]))
    got += of(P.Pose, conv.receive_frames([(m, NOW) for m in msgs[6:]]))
    assert len(got) == len(ref) == 12
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a.pos, convert_positions(b.pos, preset), atol=1e-4)
        np.testing.assert_allclose(a.joints, convert_positions(b.joints, preset), atol=1e-4)
        np.testing.assert_allclose(a.wrot, convert_quaternions(b.wrot, preset), atol=1e-6)
        np.testing.assert_allclose(a.rot, convert_quaternions(b.rot, preset), atol=1e-6)
        np.testing.assert_allclose(a.err, b.err, atol=1e-9)  # metres, as PROTOCOL.md says
    doc = docs[1]
    ps = get_preset(preset)
    assert doc["units"] == ps.units and doc["axes"] == ps.description
    assert docs[0]["axes"] != doc["axes"]
    names = [b["name"] for b in doc["bodies"]]
    p = got[-1]
    R = matrix_from_quat(p.wrot.astype(np.float64))
    tol = 2e-4 * ps.scale  # float32 poses
    for k, j in enumerate(doc["joints"]):
        b = names.index(j["parent"])
        expect = p.pos[b] + R[b] @ np.asarray(j["offset_in_parent"])
        np.testing.assert_allclose(expect, p.joints[k], atol=tol)
    for b, nb in zip(doc["bones"], docs[0]["bones"], strict=True):
        assert b["length"] == pytest.approx(nb["length"] * ps.scale)
    native_joints = docs[0]["joints"]
    assert any(j["uncertainty"] is not None for j in native_joints)
    for j, nj in zip(doc["joints"], native_joints, strict=True):  # lengths, in its units
        assert j["residual"] == pytest.approx(nj["residual"] * ps.scale)
        if nj["uncertainty"] is not None:
            assert j["uncertainty"] == pytest.approx(nj["uncertainty"] * ps.scale)


def test_a_faster_old_source_does_not_keep_a_restarted_one_out(take) -> None:  # type: ignore[no-untyped-def]
    """The restart window is counted at the rate the new frames declare: after a 2 kHz
    source, a 120 Hz one restarting 200 frames back is more than ``stale_restart_s`` of
    its own frames back and is taken at once, not after 2000 frames (17 s at 120 Hz)."""
    s = Session(SessionSettings(stale_restart_s=1.0))
    m = next(frames(take))
    for k in range(3000, 3100):
        s.receive_frame(P.Markers(frame=k, t_src=k, ids=m.ids, xyz=m.xyz, rate=2000.0), NOW)
    events = []
    for f in frames(take, n=200, first_number=2899):
        events += of(P.Event, s.receive_frame(f, NOW))
    assert [e.event for e in events] == ["source_restarted"]
    assert s.counters["dropped"] == 0


def test_a_restart_is_also_seen_on_the_clock(take) -> None:  # type: ignore[no-untyped-def]
    """A source declaring no rate after one that did: stale frames arriving over
    ``stale_restart_s`` of clock time are a restart even if fewer than the rate implies."""
    s = Session(SessionSettings(stale_restart_s=2.0))
    m = next(frames(take))
    for k in range(1000, 1010):
        s.receive_frame(P.Markers(frame=k, t_src=k, ids=m.ids, xyz=m.xyz, rate=2000.0), NOW)
    events = []
    for k in range(5):  # one frame every second, no rate
        msg = P.Markers(frame=k, t_src=k, ids=m.ids, xyz=m.xyz)
        events += of(P.Event, s.receive_frame(msg, NOW + k * 1_000_000_000))
    assert [e.event for e in events] == ["source_restarted"]
    assert s.counters["dropped"] == 2  # frames at 0 s and 1 s; the one at 2 s is taken


def test_a_frame_naming_no_known_marker_still_gets_a_pose(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """PROTOCOL.md: one pose per input frame, and a marker absent from ``ids`` is not
    seen. An empty frame, or one naming only labels the skeleton does not have, is a
    frame where nothing was seen: a held pose, not a solve error. Only foreign labels
    are counted, with a message that says what the skeleton expects."""
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    s = Session()
    assert s.receive_command(cmd("load", path=str(src))).ok
    s.take_outgoing()
    good = list(frames(take, start=600, n=4, first_number=600))
    poses = of(P.Pose, s.receive_frame(good[0], NOW))
    empty = P.Markers(frame=601, t_src=1, ids=(), xyz=np.zeros((0, 3), np.float32))
    poses += of(P.Pose, s.receive_frame(empty, NOW))
    foreign = P.Markers(frame=602, t_src=2, ids=("X1", "X2"), xyz=np.ones((2, 3), np.float32))
    poses += of(P.Pose, s.receive_frame(foreign, NOW))
    poses += of(P.Pose, s.receive_frame(good[3], NOW))
    assert [p.frame for p in poses] == [600, 601, 602, 603]
    assert s.counters["solve_errors"] == 0
    assert s.counters["unknown_markers_only"] == 1
    assert "X1" in (s.last_error or "") and "wrong skeleton" in (s.last_error or "")
    assert np.isfinite(poses[-1].joints).all()


def test_last_error_says_its_age_and_goes_with_the_skeleton_it_was_about(
    take, skeleton, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    """An outside audit loaded a skeleton of other labels, then the right one: 5 s later,
    good poses flowing, status still said "wrong skeleton for this source?". A new
    skeleton (load, lock) or a recalibration clears it, and status says how old it is."""
    clock = [10**12]
    s = Session(clock=lambda: clock[0])
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    assert s.receive_command(cmd("load", path=str(src))).ok
    s.take_outgoing()
    foreign = P.Markers(frame=1, t_src=1, ids=("X1", "X2"), xyz=np.ones((2, 3), np.float32))
    s.receive_frame(foreign, NOW)
    clock[0] += 3 * 10**9
    extra = s.status_message().extra
    assert "wrong skeleton" in extra["last_error"]
    assert extra["last_error_age_s"] == pytest.approx(3.0)
    assert s.receive_command(cmd("load", path=str(src))).ok  # the right one again
    for m in frames(take, start=600, n=3, first_number=600):
        s.receive_frame(m, NOW)
    extra = s.status_message().extra
    assert "last_error" not in extra and "last_error_age_s" not in extra, extra
    s.receive_frame(foreign, NOW)
    assert s.status_message().extra["last_error"]
    assert s.receive_command(cmd("recalibrate")).ok
    assert "last_error" not in s.status_message().extra


def test_a_performer_who_no_longer_fits_the_skeleton_is_said_to(
    take, skeleton, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    """Another performer in the same suit (1.55 m instead of 1.75 m) tracked with the
    locked skeleton: poses keep coming, worse, and an outside audit saw nothing said.
    Status now carries the recent median residual, and a ``fit_warning`` and one
    ``poor_fit`` event once it stays well above what it was after the skeleton came in;
    the right performer again clears it."""
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    s = Session()
    assert s.receive_command(cmd("load", path=str(src))).ok
    s.take_outgoing()
    events: list[str] = []
    for m in frames(take, start=0, n=720, first_number=0):
        events += [e.event for e in of(P.Event, s.receive_frame(m, NOW))]
    extra = s.status_message().extra
    good = extra["tracking_err_m"]
    assert good < 0.006 and "fit_warning" not in extra and "poor_fit" not in events
    other = make_case("human", seed=0, duration=6, height=1.55).take
    assert other.labels == take.labels
    for m in frames(other, n=720, first_number=720):
        events += [e.event for e in of(P.Event, s.receive_frame(m, NOW))]
    extra = s.status_message().extra
    assert events.count("poor_fit") == 1, events
    assert extra["tracking_err_m"] > 2.5 * good, (good, extra["tracking_err_m"])
    assert "fit the skeleton poorly" in extra["fit_warning"]
    for m in frames(take, start=720, n=720, first_number=1440):
        s.receive_frame(m, NOW)
    extra = s.status_message().extra
    assert "fit_warning" not in extra and extra["tracking_err_m"] < 0.006


def test_labels_swapped_for_good_are_named(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Two knee labels swapped for good while tracking: the pose solver rejects both
    markers and fits the rest, so the median residual barely moves (1.93 -> 1.90 mm
    measured) and ``fit_warning`` stays silent. Status now names the markers rejected in
    most of the last 2 s, and stops naming them once the labels are right again; the
    clean stream names none."""
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    s = Session()
    assert s.receive_command(cmd("load", path=str(src))).ok
    for m in frames(take, start=0, n=480, first_number=0):
        s.receive_frame(m, NOW)
    extra = s.status_message().extra
    assert "marker_warning" not in extra and "rejected_markers" not in extra, extra
    labels = list(take.labels)
    a, b = labels.index("LKNE"), labels.index("RKNE")
    labels[a], labels[b] = labels[b], labels[a]
    swapped = tuple(labels)
    for m in frames(take, start=480, n=480, first_number=480):
        s.receive_frame(dataclasses.replace(m, ids=swapped), NOW)
    extra = s.status_message().extra
    assert {"LKNE", "RKNE"} <= set(extra["rejected_markers"]), extra
    assert "LKNE" in extra["marker_warning"] and "swapped" in extra["marker_warning"]
    assert "fit_warning" not in extra  # the median residual did not tell
    for m in frames(take, start=960, n=480, first_number=960):
        s.receive_frame(m, NOW)
    extra = s.status_message().extra
    assert "marker_warning" not in extra and "rejected_markers" not in extra, extra


def test_bodies_no_pose_has_reached_go_out_at_rest_not_nan(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """PROTOCOL.md allows NaN only in ``err``: right after a ``load``, a frame that shows
    no marker has every body at the skeleton's rest pose (finite, unit quaternions,
    local rotations identity), its joints where the rest pose puts them, ``err`` NaN;
    the next frame that shows the markers is solved as usual."""
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    s = Session()
    assert s.receive_command(cmd("load", path=str(src))).ok
    s.take_outgoing()
    B, J = len(skeleton.bodies), len(skeleton.joints)
    ids = tuple(skeleton.marker_labels)
    blind = P.Markers(frame=1, t_src=1, ids=ids, xyz=np.full((len(ids), 3), np.nan, np.float32))
    (pose,) = of(P.Pose, s.receive_frame(blind, NOW))
    pos, rot = pose.pos.reshape(B, 3), pose.rot.reshape(B, 4)
    wrot, joints = pose.wrot.reshape(B, 4), pose.joints.reshape(J, 3)
    assert np.isnan(pose.err).all()
    for a in (pos, rot, wrot, joints):
        assert np.isfinite(a).all()
    np.testing.assert_allclose(np.linalg.norm(wrot, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(rot, np.tile([0.0, 0.0, 0.0, 1.0], (B, 1)), atol=1e-7)
    np.testing.assert_allclose(pos, skeleton.rest_positions, atol=1e-6)
    # a joint is its child body's origin (PROTOCOL.md: each body's origin is its
    # proximal joint), here as in every solved pose
    child = [skeleton.body_index[j.child] for j in skeleton.joints]
    np.testing.assert_allclose(joints, pos[child], atol=1e-6)
    (seen,) = of(P.Pose, s.receive_frame(next(frames(take, start=600, n=1, first_number=2)), NOW))
    assert np.isfinite(seen.err).any()
    assert np.abs(seen.pos - pose.pos).max() > 0.01  # solved, not the rest pose again


def test_a_failed_save_names_the_users_path(take, skeleton, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    src = tmp_path / "fitted.json"
    skeleton.save(src)
    s = Session()
    assert s.receive_command(cmd("load", path=str(src))).ok
    target = tmp_path / "no-such-dir" / "out.json"
    r = s.receive_command(cmd("save", path=str(target)))
    assert not r.ok
    assert str(target) in (r.error or "") and ".tmp" not in (r.error or "")
