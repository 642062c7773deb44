"""The sans-IO core of ``bonestream serve``: frames and commands in, messages out.

:class:`Session` owns everything the service *decides* and nothing it *does*: it never
touches a socket, an event loop or a thread (the websockets/h11 model). The asyncio shell
(:mod:`service.server`), ``bonestream demo`` and the tests all drive this same object:

* :meth:`Session.receive_frame` ``(markers, now_ns) -> [outgoing]`` for every markers
  payload (bytes or a decoded :class:`~service.protocol.Markers`);
* :meth:`Session.receive_command` ``(command) -> Reply``; messages the command caused
  (a new skeleton, a status) are collected with :meth:`Session.take_outgoing`;
* :meth:`Session.tick` ``(now_ns) -> [outgoing]`` about every 0.1-0.5 s: status at least
  once per ``status_interval_s``;
* :meth:`Session.refit_done` ``(skeleton | exception, request) -> [outgoing]``.

Outgoing items are protocol message dataclasses (``Pose``, ``SkeletonMessage``, ``Status``,
``Event``) to publish, plus :class:`RefitRequest` objects: the core asks, the shell runs
``request.run()`` in a worker (a refit takes seconds) and hands the result back. The shell
stamps ``seq`` and ``t_pub`` when it sends.

Ingest rules
------------
* Every payload counts as ``received``. Undecodable ones count as ``malformed``, frames of
  another stage as ``wrong_stage``; neither changes anything else.
* A frame whose number is not newer than the newest accepted one (late or duplicate) is
  dropped and counted as ``dropped``. Exceptions, where the source evidently restarted its
  numbering: a frame more than ``stale_restart_s`` seconds' worth of frames older than the
  newest (a take replayed from its start), or that many consecutive stale frames. The
  session then accepts the new numbering at once and emits a ``source_restarted`` event
  (otherwise a restarted capture system would be ignored forever).
* Markers are matched by label. Calibration starts on the first frame naming two markers
  or more; later frames may list labels in any order, omit some (not seen) or name new
  ones, which join the calibration (a source may send only what it sees, so the first
  frame need not name every marker; up to ``MAX_MARKERS``). While tracking, labels the
  skeleton does not know are ignored.
* A ``rate`` above ``MAX_RATE_HZ`` is not believed; frames faster than
  ``CALIBRATION_RATE_HZ`` are decimated for the calibration (the window is in memory).
* The calibration's timeline follows the frame numbers: frames the source numbered but
  that never arrived (UDP loss, a publisher's high-water mark) become rows of NaN, as
  occlusion, up to ``stale_restart_s`` seconds' worth per gap. The fit measures time in
  frames, so a stream that lost 26 % of its frames in gaps of 1-30 frames, closed up,
  showed the markers jumping at every gap: 177,000 samples removed as excursions, 9-10
  markers never seen for 0.5 s in a row, ARI 0.53-0.68; kept in place, the same frames
  fit exactly (2.7 / 6.0 mm median on the human and the real-skin human). The numbering's
  step is the smallest increment seen (a source may count in twos or tens), and gaps are
  filled only while that step is also the commonest: a counter, even a lossy one, steps
  by its stride most often, while a clock's jittery milliseconds (8, 9, once 1) are
  taken as they come, as before.

Calibration data flow
---------------------
Frames are batched (``chunk_frames``) into ``IncrementalCalibrator.partial_fit`` so the
calibrator sees vectorised chunks, not a Python call per frame. While a refit runs in the
worker, frames are held back in a pending buffer (bounded to one window, oldest dropped)
and flushed when the refit is done: ``partial_fit`` rewrites the buffer the worker is
reading, so the two must never overlap. ``recalibrate`` builds a *new* calibrator rather
than resetting the old one for the same reason; a result that comes back for a replaced
calibrator is ignored.

The only I/O here is writing/reading the small skeleton JSON (atomic, via
:meth:`Skeleton.save`) for ``save``/``load`` and the state directory; it is synchronous
and takes well under a millisecond.
"""

from __future__ import annotations

import collections
import itertools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import msgpack
import numpy as np
from numpy.typing import NDArray

from replay_tools.up_axis import judge_up, to_z_up
from service import protocol as P
from service.fit_watch import FitWatch, MarkerWatch
from service.states import IllegalCommandError, State, allowed, next_state
from solver.axes import convert_positions, convert_quaternions, convert_skeleton_doc, get_preset
from solver.calibrate import CalibrationStatus, FitSettings, IncrementalCalibrator
from solver.errors import BadInputError, SkeletonFileError, SolverError
from solver.humanoid import HumanoidMap, NotHumanoidError, map_humanoid
from solver.pose import PoseFrame
from solver.preprocess import MAX_RATE_HZ, UNLABELLED
from solver.rotations import matrix_from_quat
from solver.skeleton import Skeleton

__all__ = [
    "STATE_FILE",
    "CommandError",
    "Outgoing",
    "PoseSolverLike",
    "RefitOutcome",
    "RefitRequest",
    "RestPose",
    "Session",
    "SessionSettings",
    "make_pose_solver",
    "readable_id",
    "refit_job",
    "rest_pose",
]

#: Name of the locked skeleton inside the state directory.
STATE_FILE = "skeleton.json"
CALIBRATION_RATE_HZ = 500.0
"""Frames arriving faster than this are decimated for the calibration (see
``_start_calibrator``)."""
LOSSY_SHARE = 0.1
"""Share of a calibration's numbered frames that never arrived above which a failed fit's
message names the loss as the likely cause (a flat-out OSC replay lost 85 %, and every
marker was then "never seen for 0.5 s in a row")."""
MAX_STEP = 4096
"""Largest frame-number step counted when judging whether a source's numbering counts
frames (numbers that are nanosecond timestamps step by millions, every step new)."""
MOTION_MIN_SEEN = 3
"""Markers a frame must show to count as calibration motion. Frames with fewer (``n`` 0,
every marker NaN, a frame numbered but never received) stay on the calibration's timeline
as gaps, but are not seconds of motion and ask for no refit: an outside audit fed empty
frames after 15 s of motion, and the refits of the same frames agreed with themselves and
locked a skeleton no motion had confirmed (README: such refits prove nothing)."""
FLUSH_PAIR_ROWS = 2_000_000
"""Work one flush into the calibrator may do, in rows times markers squared (its pair
statistics cost that much): a whole backlog at once, after a refit, had held the event
loop for 12 s on 500-marker frames (an outside audit: no status for 12 s). 2e6 is the
whole of a 53-marker backlog of 700 rows, or 7 rows of 500 markers (27 ms here); the rest
waits for the next frames, and a source pushing over ZeroMQ is held back meanwhile."""
MAX_MARKERS = 512
"""Labels a calibration takes on; later new ones are ignored (a source inventing a label
per frame, as unlabelled-trajectory numbering can, must not grow the window forever)."""

Clock = Callable[[], int]


class PoseSolverLike(Protocol):
    """What the session needs from a pose solver (``solver.ik.PoseSolver`` fits)."""

    def order(self, labels: Any) -> Callable[[Any], NDArray[np.float64]]: ...

    def solve_frame(self, xyz: Any) -> PoseFrame: ...

    def solve_take(self, markers: Any) -> Any: ...


def make_pose_solver(skeleton: Skeleton) -> PoseSolverLike:
    """The pose solver for a locked skeleton.

    The one place that names the IK implementation, so switching solvers (or the API of
    ``solver.ik`` changing) touches one function. Imported lazily: ``solver.ik`` builds
    its model at construction, which only tracking needs.
    """
    from solver.ik import PoseSolver

    return PoseSolver(skeleton)


def _f32(a: NDArray[np.float64]) -> NDArray[np.float32]:
    """The wire dtype, read-only, so the frozen ``Pose`` keeps it without another copy."""
    out = a.astype(np.float32)
    out.flags.writeable = False
    return out


class CommandError(Exception):
    """A command that is legal in this state but cannot be carried out (bad args, no fit,
    unreadable file). Nothing was changed."""


@dataclass(frozen=True, eq=False)
class RefitOutcome:
    """What a refit produced, in a form that crosses a process boundary (picklable)."""

    skeleton: Skeleton
    converged: bool
    report: Any
    status: CalibrationStatus
    axes_warning: str | None = None


def axes_warning(frames: NDArray[np.float64]) -> str | None:
    """Why a stream does not look Z up, or None. PROTOCOL.md leaves the frame native, and
    bonestream takes Z as up: a Y-up source (Motive streams Y up) fits well, but the
    skeleton, the ``--axes`` presets and VMC then show the performer lying down. Judged
    from the motion as for a file without axes (:mod:`replay_tools.up_axis`), in the
    worker: percentiles over 2000 frames are no work for the event loop."""
    v = judge_up(frames)
    if v.kind != "turn":
        return None
    return (
        f"the markers look {v.name} up (by {v.why}), but bonestream takes Z as up: the "
        "skeleton, --axes presets and VMC will show the performer lying down; send Z-up "
        "positions (the capture system's streaming axes) or start the service with "
        f"--input-up {v.name.lstrip('+').lower()}"
    )


def refit_job(calibrator: IncrementalCalibrator) -> RefitOutcome:
    """The heavy part of calibration, for a worker thread or process: steps 1-4 of the fit
    on the buffered window, then the calibrator's status (it re-clusters the sampled
    statistics: seconds of work, which must not run on the event loop either).

    In a process ``calibrator`` is a pickled copy; :meth:`RefitRequest.apply` writes the
    results back into the session's calibrator."""
    skel = calibrator.refit()
    return RefitOutcome(
        skel,
        bool(calibrator.converged_),
        calibrator.report_,
        calibrator.status(),
        axes_warning(calibrator.window_frames()),
    )


@dataclass(eq=False)
class RefitRequest:
    """Ask the shell to run a refit and hand the result to :meth:`Session.refit_done`.

    Either ``request.run()`` (same process: a thread, or inline in tests) or
    ``refit_job(request.calibrator)`` in a process followed by ``request.apply(outcome)``.
    The calibrator is not touched by the session until ``refit_done``, so both are safe.
    """

    token: int
    calibrator: IncrementalCalibrator
    status: CalibrationStatus | None = None
    axes_warning: str | None = None

    def run(self) -> Skeleton:
        """Refit in this process (blocking: seconds)."""
        return self.apply(refit_job(self.calibrator))

    def apply(self, outcome: RefitOutcome) -> Skeleton:
        """Write a (possibly remote) outcome back into the calibrator: the next refit's
        convergence test compares with ``skeleton_``."""
        cal = self.calibrator
        cal.skeleton_ = outcome.skeleton
        cal.converged_ = outcome.converged
        cal.report_ = outcome.report
        self.status = outcome.status
        self.axes_warning = outcome.axes_warning
        return outcome.skeleton


Outgoing = P.Pose | P.SkeletonMessage | P.Status | P.Event | RefitRequest


@dataclass(frozen=True)
class SessionSettings:
    """Settings of the core (the shell's config maps onto these).

    ``window_s``: seconds of calibration data kept; ``refit_every_s``: seconds of *new*
    data between refits; ``min_seconds``: data needed before the first refit; ``rate``:
    frame rate used when frames carry none; ``state_dir``: where the locked skeleton is
    kept so a restarted service resumes tracking (``None`` = nowhere); ``axes``: the
    axis preset (:mod:`solver.axes`: ``native``, ``yup``, ``unity``, ``unreal``) every
    pose and skeleton document goes out in, for consumers that want their own frame
    (positions, rotations, offsets; ``err`` stays in metres as PROTOCOL.md says).
    """

    stage: str = P.DEFAULT_STAGE
    window_s: float = 60.0
    refit_every_s: float = 2.0
    min_seconds: float = 5.0
    rate: float = 120.0
    # well under a second: PROTOCOL.md asks for a status at least once a second, and the
    # longest gap is this plus one tick of the server (0.2 s) plus the loop's lag. At
    # 0.8 s an independent client measured gaps of up to 0.987 s during refits and locks
    # on this 2-core machine (loop lag up to 29 ms): 13 ms from the limit
    status_interval_s: float = 0.5
    state_dir: Path | None = None
    skeleton_id: str | None = None
    chunk_frames: int = 24
    stale_restart_s: float = 2.0
    fit_settings: FitSettings | None = None
    tolerance_m: float = 0.004
    axes: str = "native"  # preset of poses and skeleton sent (solver.axes); "native" = as fitted
    # which axis of the incoming positions is up (z, y, -y, x, -x, -z): a Y-up source
    # (Motive streams Y up) is turned Z up as frames arrive, so the fit, the skeleton and
    # every --axes preset see the performer standing
    input_up: str = "z"


@dataclass
class _Rates:
    last_ns: int | None = None
    last_in: int = 0
    last_out: int = 0
    rate_in: float = 0.0
    rate_out: float = 0.0


@dataclass
class _LabelMap:
    """Where a frame's markers go in the calibrator's label order."""

    src: NDArray[np.intp]
    dst: NDArray[np.intp]
    identity: bool


@dataclass
class _Latency:
    """Running latency figures of the last poses (ns), for status."""

    samples: collections.deque[int] = field(default_factory=lambda: collections.deque(maxlen=512))

    def figures(self) -> dict[str, float]:
        if not self.samples:
            return {}
        a = np.fromiter(self.samples, np.float64)
        p50, p99 = np.percentile(a, [50, 99])
        return {"p50_ms": float(p50) / 1e6, "p99_ms": float(p99) / 1e6}


class Session:
    """One capture volume's calibration and tracking state machine (see module docstring).

    Not thread-safe: one task drives it. ``clock`` must be the clock the caller's
    ``now_ns`` comes from (``lat_ns`` of a pose is ``clock() - now_ns`` when it is built).
    """

    def __init__(
        self,
        settings: SessionSettings | None = None,
        *,
        clock: Clock = time.monotonic_ns,
        solver_factory: Callable[[Skeleton], PoseSolverLike] = make_pose_solver,
    ) -> None:
        self.settings = settings or SessionSettings()
        P.topic(self.settings.stage, "status")  # validate the stage name now
        self._axes = get_preset(self.settings.axes)  # and the preset (BadInputError)
        self._input_rot = input_rotation(self.settings.input_up)  # None for Z up
        self._clock = clock
        self._solver_factory = solver_factory
        self.state = State.WAITING
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "received",
                "accepted",
                "dropped",
                "malformed",
                "wrong_stage",
                "poses",
                "solve_errors",
                "unknown_markers_only",
                "t_src_backwards",
                "refits",
                "refit_failures",
                "pending_dropped",
                "missing_frames",
                "commands",
                "commands_failed",
            ),
            0,
        )
        self._last_error_ns = 0
        self.last_error = ""
        self._last_t_src: int | None = None
        self._fit_watch = FitWatch(self.settings.rate)
        self._marker_watch = MarkerWatch(self.settings.rate)
        # set by the shell (it owns the event loop); reported in ``status``
        self.loop_lag_ms: dict[str, float] | None = None
        self._outbox: list[Outgoing] = []
        self._humanoid: HumanoidMap | None = None
        self._humanoid_for: tuple[str, int] | None = None
        self.humanoid_problem = ""  # why the current skeleton has no humanoid map
        self._newest: int | None = None
        self._stale_run = 0
        self._stale_since_ns = 0
        self._rate = self.settings.rate
        # calibration
        self._cal: IncrementalCalibrator | None = None
        self._cal_labels: dict[str, int] = {}  # label -> column; grows as sources name markers
        self._cal_step = 1  # calibrate on every _cal_step-th frame (very high frame rates)
        self._cal_frame: int | None = None  # number of the newest frame on its timeline
        self._frame_stride: int | None = None  # the source's numbering step (smallest seen)
        self._steps: collections.Counter[int] = collections.Counter()  # steps seen, <= MAX_STEP
        self._cal_rows = 0  # rows this calibration's timeline got, and how many were gaps
        self._cal_gaps = 0
        self._label_maps: dict[tuple[str, ...], _LabelMap] = {}
        # rows held back for the calibrator, each with whether it is motion (MOTION_MIN_SEEN)
        self._pending: collections.deque[tuple[NDArray[np.float64], bool]] = collections.deque()
        self._motion_rows = 0  # rows of motion in the calibrator
        self._flushed_since_refit = 0
        self._token = 0
        self._running: RefitRequest | None = None
        self._fit: Skeleton | None = None
        self._cal_status: CalibrationStatus | None = None
        # why the calibrating stream does not look Z up (axes_warning), kept while tracking
        self._axes_warning: str | None = None
        self._message = "waiting for markers frames"
        # tracking
        self.skeleton: Skeleton | None = None
        self._rest: RestPose | None = None  # the skeleton's rest pose (what unposed bodies get)
        self._solver: PoseSolverLike | None = None
        self._reorder: dict[tuple[str, ...], Callable[[Any], NDArray[np.float64]]] = {}
        self._sver = 0
        # The first version this run publishes for a fit of its own: the wall clock's
        # seconds at start, so that a restarted service (no state dir) never publishes a
        # different skeleton under a (skel, sver) an earlier run used. Counting from 1
        # each run, an outside audit saw two runs publish 18 and 3 bodies both as
        # "default" v1, the second replacing the first as the retained MQTT skeleton: a
        # consumer that takes a pair it holds for a repeat keeps the wrong document.
        self._first_sver = int(time.time())
        self._latency = _Latency()
        self._rates = _Rates()
        self._last_status_ns: int | None = None
        self._resume_from_state_dir()

    # ------------------------------------------------------------------ state dir
    @property
    def state_file(self) -> Path | None:
        d = self.settings.state_dir
        return None if d is None else Path(d) / STATE_FILE

    def _resume_from_state_dir(self) -> None:
        """Reload the locked skeleton so a restarted service tracks at once."""
        path = self.state_file
        if path is None or not path.exists():
            return
        try:
            skel = Skeleton.load(path)
        except SkeletonFileError as exc:
            # Do not crash on a bad state file: calibrate afresh, and say why.
            self.last_error = f"ignored state file {path}: {exc}"
            return
        self._sver = skel.skeleton_version
        self._install(skel)
        self.state = State.TRACKING
        self._message = f"resumed skeleton {skel.id!r} v{skel.skeleton_version} from {path}"
        self._outbox.append(self._event("resumed", self._message))

    def _persist(self, skel: Skeleton) -> None:
        path = self.state_file
        if path is None:
            return
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            skel.save(path)  # temp file + fsync + rename: a kill -9 never leaves half a file
        except OSError as exc:
            self.last_error = f"cannot write state file {path}: {exc}"
            self._outbox.append(self._event("warning", self.last_error))

    # ------------------------------------------------------------------ outputs
    def take_outgoing(self) -> list[Outgoing]:
        """Everything queued for publishing since the last call (and forget it)."""
        out, self._outbox = self._outbox, []
        return out

    def _event(
        self, name: str, message: str = "", data: Mapping[str, Any] | None = None
    ) -> P.Event:
        return P.Event(stage=self.settings.stage, event=name, message=message, data=data or {})

    def skeleton_message(self) -> P.SkeletonMessage | None:
        """The current (locked) skeleton as a message, for late joiners and retained MQTT."""
        if self.skeleton is None:
            return None
        doc = self.skeleton.to_dict()
        if self._axes.name != "native":
            doc = convert_skeleton_doc(doc, self._axes)
        hm = self.humanoid()
        if hm is not None:  # which body is the LeftUpperLeg: what a consumer's retargeting needs
            doc["humanoid"] = dict(hm.roles)
        return P.SkeletonMessage(stage=self.settings.stage, doc=doc)

    def humanoid(self) -> HumanoidMap | None:
        """The current skeleton's humanoid roles and T-pose turns (solver.humanoid), made
        once per skeleton for the skeleton document and the VMC output; None, with
        :attr:`humanoid_problem` saying why, when the tree is not a humanoid's."""
        skel = self.skeleton
        if skel is None:
            return None
        key = (skel.id, skel.skeleton_version)
        if self._humanoid_for != key:
            self._humanoid_for = key
            self._humanoid, self.humanoid_problem = None, ""
            try:
                self._humanoid = map_humanoid(skel)
            except NotHumanoidError as exc:
                self.humanoid_problem = str(exc)
            except Exception as exc:  # an annotation: never the reason a skeleton is not sent
                self.humanoid_problem = repr(exc)
                self.last_error = f"humanoid roles of skeleton {skel.id!r}: {exc!r}"
        return self._humanoid

    def status_message(self) -> P.Status:
        """The status right now (also the ``status`` command's result)."""
        st = self._cal_status
        missing: dict[str, float] = {}
        progress = 0.0
        extra: dict[str, Any] = {
            "message": self._message,
            "allowed": list(allowed(self.state)),
            "refit_running": self._running is not None,
        }
        if self.state is State.CALIBRATING and self._cal is not None:
            seen = self._seconds_seen()
            extra["seconds_seen"] = float(seen)
            # before the first fit: time towards the first refit, capped at 20 %
            progress = 0.2 * min(1.0, seen / max(self.settings.min_seconds, 1e-9))
        if self.state is State.TRACKING:
            progress = 1.0
            residual = self._fit_watch.current
            if residual is not None:
                extra["tracking_err_m"] = residual
            if self._fit_watch.warning:
                extra["fit_warning"] = self._fit_watch.warning
            if self._marker_watch.warning:
                extra["rejected_markers"] = dict(self._marker_watch.named)
                extra["marker_warning"] = self._marker_watch.warning
        elif self.state is State.CALIBRATING and st is not None:
            progress = float(min(max(st.progress, 0.0), 1.0))
            missing = {
                j.name: float(j.coverage)
                for j in st.joints
                if (not j.identified or j.coverage < 1.0)
                and not (j.marker_limited or j.loosely_located)
            }
            limited = [j.name for j in st.joints if j.marker_limited]
            if limited:  # no motion locates these: they are not "still missing"
                extra["unlocatable_joints"] = limited
            loose = [j.name for j in st.joints if j.loosely_located]
            if loose:  # moved, but the markers pin them only loosely: not missing either
                extra["loosely_located_joints"] = loose
            extra["bodies_found"] = int(st.bodies_found)
            extra["joints_found"] = len(st.joints)
        if self.skeleton is not None:
            extra["skel"] = self.skeleton.id
            extra["sver"] = self.skeleton.skeleton_version
        lat = self._latency.figures()
        if lat:
            extra["latency"] = lat
        if self.loop_lag_ms is not None:
            extra["loop_lag_ms"] = dict(self.loop_lag_ms)
        if self.last_error:
            extra["last_error"] = self.last_error
            extra["last_error_age_s"] = max(0.0, (self._clock() - self._last_error_ns) / 1e9)
        if self._axes_warning:
            extra["axes_warning"] = self._axes_warning
        return P.Status(
            stage=self.settings.stage,
            state=self.state.value,
            progress=progress,
            missing=missing,
            rates={"in": self._rates.rate_in, "out": self._rates.rate_out},
            counters=dict(self.counters),
            extra=extra,
        )

    def _queue_status(self, now_ns: int | None = None) -> None:
        self._last_status_ns = self._clock() if now_ns is None else now_ns
        self._outbox.append(self.status_message())

    def tick(self, now_ns: int) -> list[Outgoing]:
        """Periodic work: rates, calibration progress, and a status every interval."""
        r = self._rates
        interval = int(self.settings.status_interval_s * 1e9)
        if r.last_ns is None:
            r.last_ns, r.last_in, r.last_out = (
                now_ns,
                self.counters["accepted"],
                self.counters["poses"],
            )
        elif now_ns - r.last_ns >= interval // 2:
            dt = (now_ns - r.last_ns) / 1e9
            r.rate_in = (self.counters["accepted"] - r.last_in) / dt
            r.rate_out = (self.counters["poses"] - r.last_out) / dt
            r.last_ns, r.last_in, r.last_out = (
                now_ns,
                self.counters["accepted"],
                self.counters["poses"],
            )
        if self.state is State.CALIBRATING and self._running is None and self._pending:
            # A backlog held back during a refit drains here too, not only as new frames
            # come: a take pushed flat out is all in before the first refit is back, and
            # its rest had sat in the backlog for good, the calibration waiting at its
            # first refit's progress (an outside audit: 1 refit, 3000 frames pending, for
            # a minute). One bounded flush a tick (FLUSH_PAIR_ROWS), then the refit.
            self._flush()
            self._maybe_request_refit()
        if self._last_status_ns is None or now_ns - self._last_status_ns >= interval:
            # Never IncrementalCalibrator.status() here: it is seconds of work (see
            # RefitRequest.run); the figures of the last refit are shown instead.
            self._queue_status(now_ns)
        return self.take_outgoing()

    # ------------------------------------------------------------------ ingest
    def count(self, name: str, n: int = 1) -> None:
        """Add to a shell-side counter (``queue_dropped``, ``mqtt_dropped``...) so that it
        travels in ``status.counters`` with the core's own."""
        self.counters[name] = self.counters.get(name, 0) + n

    def count_malformed(self, reason: str) -> None:
        """A payload the shell could not even turn into a frame (e.g. a bad OSC datagram)."""
        self.counters["received"] += 1
        self.counters["malformed"] += 1
        self.last_error = reason

    def count_ignored(self, name: str, reason: str) -> None:
        """Input that is neither a frame nor malformed (an OSC datagram without a markers
        message: a capture tool may send other messages on the port) is counted under
        ``name``, and named in ``last_error`` while no frame has been accepted yet: a
        sender writing to a wrong address sees why nothing calibrates, and other traffic
        beside a working stream does not hide the errors that matter."""
        self.count(name)
        if not self.counters["accepted"]:
            self.last_error = reason

    def receive_frame(self, msg: P.Markers | bytes, now_ns: int) -> list[Outgoing]:
        """Take one markers payload received at ``now_ns`` (``clock`` time); see the
        ingest rules in the module docstring. Returns what to publish / run."""
        m = self._admit(msg, now_ns)
        if m is None:
            return self.take_outgoing()
        if self.state is State.WAITING:
            if len(m.ids) < 2:
                # nothing to calibrate on yet; a source naming only the markers it sees
                # may start with an almost empty frame
                self._message = "waiting for a frame naming at least two markers"
                return self.take_outgoing()
            self.state = next_state(self.state, "frame")
            self._start_calibrator(m)
            self._message = "collecting motion: move every joint"
            self._queue_status()
        if self.state is State.CALIBRATING:
            self._calibrate(m)
        elif self.state is State.TRACKING:
            self._track(m, now_ns)
        return self.take_outgoing()

    def receive_frames(self, items: list[tuple[P.Markers | bytes, int]]) -> list[Outgoing]:
        """Several queued frames at once (a backlog), same rules as :meth:`receive_frame`.

        While tracking, the frames are solved as one batch: the pose solver's batch path
        gives the frame-by-frame results (to rounding) at several times the throughput,
        which is what lets the service catch up after a stall instead of dropping frames.
        """
        if self.state is not State.TRACKING:
            out: list[Outgoing] = []
            for payload, now in items:
                out.extend(self.receive_frame(payload, now))
            return out
        batch = []
        for payload, now in items:
            m = self._admit(payload, now)
            if m is not None:
                batch.append((m, now))
        self._track_many(batch)
        return self.take_outgoing()

    def _admit(self, msg: P.Markers | bytes, now_ns: int) -> P.Markers | None:
        """Decode and apply the ingest rules (stage, late/duplicate); counts every case."""
        c = self.counters
        c["received"] += 1
        if not isinstance(msg, P.Markers):
            try:
                msg = P.decode_markers(msg)
            except P.ProtocolError as exc:
                c["malformed"] += 1
                self.last_error = f"malformed markers frame: {exc}"
                return None
        if msg.stage != self.settings.stage:
            c["wrong_stage"] += 1
            # the integrator's first question when nothing calibrates: say why
            self.last_error = (
                f"markers frame for stage {msg.stage!r} ignored: this service serves "
                f"stage {self.settings.stage!r} (--stage)"
            )
            return None
        if not self._accept_number(msg.frame, msg.rate, now_ns):
            c["dropped"] += 1
            return None
        c["accepted"] += 1
        self._check_clock(msg)
        if msg.rate is not None and self._cal is None and msg.rate <= MAX_RATE_HZ:
            self._rate = msg.rate
        return msg

    def _check_clock(self, msg: P.Markers) -> None:
        """Count and say when ``t_src`` runs backwards while the frame numbers rise.

        Why: PROTOCOL.md orders frames by number, and ``t_src`` is copied into each pose
        unchanged, so a source clock that jumped back (a capture PC's clock resynced, two
        sources on one stage) reaches every consumer that syncs by it without a word from
        here. The frames are kept: the numbering is the order.
        """
        last, self._last_t_src = self._last_t_src, msg.t_src
        if last is None or msg.t_src >= last:
            return
        self.counters["t_src_backwards"] += 1
        self.last_error = (
            f"frame {msg.frame}: t_src went back {(last - msg.t_src) / 1e6:.1f} ms while "
            "frame numbers rose: the source clock jumped? (frames kept, in number order; "
            "poses carry t_src as sent)"
        )

    def _accept_number(self, frame: int, rate: float | None, now_ns: int) -> bool:
        if self._newest is None or frame > self._newest:
            self._newest = frame
            self._stale_run = 0
            return True
        if self._stale_run == 0:
            self._stale_since_ns = now_ns
        self._stale_run += 1
        # ``stale_restart_s`` of stale frames, counted at the rate the stale frames declare
        # (a restarted source may run at another rate than the one it replaced: 2 s at an
        # old 2000 Hz kept a 120 Hz source out for 33 s) or measured on the clock
        r = rate if rate is not None and 0 < rate <= MAX_RATE_HZ else self._rate
        wait = self.settings.stale_restart_s
        window = max(1, int(wait * r))
        # A frame further back than that window is no late frame (no network holds one for
        # seconds): the source restarted (a take replayed from its start, a capture system
        # restarted), and waiting would only cost the consumers poses.
        if (
            self._newest - frame > window
            or self._stale_run >= window
            or (self._stale_run >= 2 and now_ns - self._stale_since_ns >= wait * 1e9)
        ):
            self._outbox.append(
                self._event(
                    "source_restarted",
                    f"{self._stale_run} consecutive frames were not newer than frame "
                    f"{self._newest}: accepting the new numbering from frame {frame}",
                    {"old_newest": self._newest, "frame": frame},
                )
            )
            self._newest = frame
            self._stale_run = 0
            self._reset_numbering()  # no gap to fill across a restart
            self._last_t_src = None  # a restarted source restarts its clock too
            return True
        return False

    # ------------------------------------------------------------------ calibrating
    def _start_calibrator(self, msg: P.Markers) -> None:
        s = self.settings
        # Above CALIBRATION_RATE_HZ frames are decimated for the calibration: the window
        # is held in memory (60 s of 100 markers at 10 kHz would be 1.4 GB) and the fit
        # samples frames anyway.
        self._cal_step = max(1, int(np.ceil(self._rate / CALIBRATION_RATE_HZ)))
        self._reset_numbering()
        self._cal_rows = self._cal_gaps = 0
        self._cal_labels = {lab: i for i, lab in enumerate(msg.ids)}
        self._cal = IncrementalCalibrator(
            msg.ids,
            self._rate / self._cal_step,
            window_s=s.window_s,
            settings=s.fit_settings,
            tolerance_m=s.tolerance_m,
            min_seconds=s.min_seconds,
        )
        self._label_maps.clear()
        self._pending.clear()
        self._motion_rows = 0
        self._flushed_since_refit = 0
        self._fit = None
        self._cal_status = None
        self._axes_warning = None

    def _to_cal_order(self, msg: P.Markers) -> NDArray[np.float64]:
        """The frame in the calibration's column order. A label never named before gets a
        new column (up to :data:`MAX_MARKERS`): PROTOCOL.md lets a source leave out what
        it does not see, so the first frame need not name every marker."""
        where = self._cal_labels
        lm = self._label_maps.get(msg.ids)
        if lm is None:
            if len(self._label_maps) > 64:  # a source that keeps changing its label set
                self._label_maps.clear()
            for lab in msg.ids:
                if lab not in where and len(where) < MAX_MARKERS and self._calibrates(lab):
                    where[lab] = len(where)
                    self._label_maps.clear()  # earlier maps ignored this label
            pairs = [(k, where[i]) for k, i in enumerate(msg.ids) if i in where]
            src = np.array([a for a, _ in pairs], np.intp)
            dst = np.array([b for _, b in pairs], np.intp)
            identity = len(where) == len(msg.ids) and all(
                where[lab] == k for k, lab in enumerate(msg.ids)
            )
            lm = self._label_maps[msg.ids] = _LabelMap(src, dst, identity)
        xyz = self._seen(msg)
        if lm.identity:
            return xyz.astype(np.float64)
        out = np.full((len(where), 3), np.nan)
        out[lm.dst] = xyz[lm.src]
        return out

    def _calibrates(self, label: str) -> bool:
        """Whether a label named after calibration started gets a column: not an unlabelled
        fragment (``*123``, numbered anew as ghosts come and go, and set aside by the fit
        anyway) unless the fit is told to use them."""
        fs = self.settings.fit_settings
        return bool(fs and fs.use_unlabelled) or not UNLABELLED.match(label)

    def _calibrate(self, msg: P.Markers) -> None:
        assert self._cal is not None
        missing = self._frames_missing(msg.frame)
        if missing < 0:
            return  # decimated out (a source faster than CALIBRATION_RATE_HZ)
        row = self._to_cal_order(msg)
        if missing:  # numbered but never received: not seen (module docstring)
            self._pending.extend(itertools.repeat((np.full(row.shape, np.nan), False), missing))
            self.counters["missing_frames"] += missing
            self._cal_gaps += missing
        self._cal_rows += missing + 1
        moving = int(np.count_nonzero(~np.isnan(row[:, 0]))) >= MOTION_MIN_SEEN
        self._pending.append((row, moving))
        cap = max(1, int(self.settings.window_s * self._cal.rate))
        while len(self._pending) > cap:  # only while a very long refit runs
            self._pending.popleft()
            self.counters["pending_dropped"] += 1
        if self._running is None and len(self._pending) >= self.settings.chunk_frames:
            self._flush()
            self._maybe_request_refit()

    def _loss_note(self) -> str:
        """What to say when a fit fails on a stream that lost frames on the way: the fit's
        own reason (markers never seen for long enough) names the symptom, not the cause."""
        if self._cal_rows == 0 or self._cal_gaps < LOSSY_SHARE * self._cal_rows:
            return ""
        share = self._cal_gaps / self._cal_rows
        return (
            f"{share:.0%} of the frames numbered since calibration began never arrived (the "
            "link loses frames or the source sends faster than the service reads): send at "
            "the capture rate, or push over ZeroMQ PUSH, which waits instead"
        )

    def _reset_numbering(self) -> None:
        """Forget the source's numbering (a new calibration, or the source restarted)."""
        self._cal_frame = self._frame_stride = None
        self._steps.clear()

    def _frames_missing(self, frame: int) -> int:
        """Rows of the calibration's timeline between its newest frame and ``frame``
        that no frame filled (module docstring), or -1 when ``frame`` is not to be
        calibrated on: too close to the newest one at a decimated rate."""
        last = self._cal_frame
        if last is None or frame <= last:
            self._cal_frame = frame
            return 0
        step = frame - last
        stride = self._frame_stride = (
            step if self._frame_stride is None else min(self._frame_stride, step)
        )
        rows = step // (stride * self._cal_step)
        if rows < 1:
            return -1
        self._cal_frame = frame
        if step <= MAX_STEP:
            self._steps[step] += 1
        # Fill only a numbering that counts frames: its commonest step between kept frames
        # is its smallest times the decimation (a lossy counter still steps by one most
        # often). A source numbering by a jittery clock (milliseconds: 8, 9, and once 1)
        # is taken as it comes, as before.
        typical = self._steps.most_common(1)[0][0] if self._steps else None
        if typical != stride * self._cal_step:
            return 0
        gap = rows - 1
        assert self._cal is not None
        return gap if gap <= self.settings.stale_restart_s * self._cal.rate else 0

    def _flush(self) -> None:
        """Move the oldest pending rows into the calibrator, at most ``FLUSH_PAIR_ROWS``
        worth of work (a backlog drains over the next frames)."""
        if not self._pending or self._cal is None:
            return
        width = len(self._cal_labels)
        known = len(self._cal.labels)
        if width > known:  # markers named for the first time (never while a refit runs)
            order = sorted(self._cal_labels, key=self._cal_labels.__getitem__)
            self._cal.add_labels(order[known:])
        n = min(len(self._pending), max(1, FLUSH_PAIR_ROWS // max(width * width, 1)))
        taken = [self._pending.popleft() for _ in range(n)]
        rows = [row for row, _ in taken]
        if all(len(row) == width for row in rows):
            chunk = np.stack(rows)
        else:  # rows from before a new label are narrower: pad them (rare, not per frame)
            chunk = np.full((n, width, 3), np.nan)
            for k, row in enumerate(rows):
                chunk[k, : len(row)] = row
        moving = sum(flag for _, flag in taken)
        self._cal.partial_fit(chunk)
        self._flushed_since_refit += moving
        self._motion_rows += moving

    def _maybe_request_refit(self) -> None:
        cal = self._cal
        if cal is None or self._running is not None:
            return
        s = self.settings
        if self._motion_rows < s.min_seconds * cal.rate:
            return
        if len(self._pending) >= s.chunk_frames:  # a backlog still draining: refit after it
            return
        if self._flushed_since_refit < s.refit_every_s * cal.rate and self._token > 0:
            return
        self._token += 1
        self._flushed_since_refit = 0
        self._running = RefitRequest(self._token, cal)
        self._outbox.append(self._running)

    def refit_done(self, result: Skeleton | BaseException, request: RefitRequest) -> list[Outgoing]:
        """The worker finished ``request`` with a skeleton or an exception."""
        if self._running is request:
            self._running = None
        if request.calibrator is not self._cal or self.state is not State.CALIBRATING:
            # recalibrated, locked or loaded meanwhile: this result is about old data.
            return self.take_outgoing()
        if isinstance(result, BaseException):
            self.counters["refit_failures"] += 1
            why = str(result) if isinstance(result, SolverError) else repr(result)
            # the loss first: the fit's own reason can list every marker it set aside
            loss = self._loss_note()
            self._message = f"fit not possible yet: {loss}{'; the fit: ' if loss else ''}{why}"
            self._outbox.append(self._event("fit_failed", self._message))
        else:
            self.counters["refits"] += 1
            self._fit = result
            self._cal_status = request.status or request.calibrator.status()
            self._axes_warning = request.axes_warning
            self._message = self._cal_status.message
            self._outbox.append(
                self._event(
                    "fit",
                    self._message,
                    {
                        "bodies": len(result.bodies),
                        "joints": len(result.joints),
                        "converged": bool(request.calibrator.converged_),
                        "progress": float(self._cal_status.progress),
                    },
                )
            )
            if request.calibrator.converged_:
                self._lock(result, "converged")
                return self.take_outgoing()
        self._flush()
        self._maybe_request_refit()
        self._queue_status()
        return self.take_outgoing()

    @property
    def last_error(self) -> str:
        """The last problem met, for ``status``; empty when none (or none since the last
        skeleton change or recalibration)."""
        return self._last_error

    @last_error.setter
    def last_error(self, text: str) -> None:
        # With the time it was met: status says how long ago (``last_error_age_s``), so
        # that a problem going on (met again frame after frame) is told from one that is
        # over. An outside audit read a "wrong skeleton for this source?" about a skeleton
        # replaced 5 s before, with good poses flowing.
        self._last_error = text
        self._last_error_ns = self._clock()

    # ------------------------------------------------------------------ tracking
    def _install(self, skel: Skeleton) -> None:
        self.skeleton = skel
        self._solver = self._solver_factory(skel)
        self._rest = rest_pose(skel)
        self._reorder.clear()
        self._fit_watch.reset(self._rate)
        self._marker_watch.reset(skel.marker_labels, self._rate)

    def _lock(self, fit: Skeleton, trigger: str, *, keep_version: bool = False) -> None:
        """Start tracking with ``fit``; the caller has checked ``trigger`` is legal."""
        new_state = next_state(self.state, trigger)
        if keep_version:
            self._sver = max(self._sver + 1, fit.skeleton_version, self._first_sver)
            skel = fit.with_version(self._sver)
        else:
            self._sver = max(self._sver + 1, self._first_sver)
            skel = fit.with_version(self._sver, self.settings.skeleton_id or self.settings.stage)
        self._install(skel)  # may raise (solver refuses the skeleton): state unchanged
        self.last_error = ""  # it was about the skeleton or calibration this one replaces
        self.state = new_state
        self._cal = None
        self._running = None
        self._pending.clear()
        self._cal_status = None
        self._persist(skel)
        self._message = f"tracking with skeleton {skel.id!r} v{skel.skeleton_version} ({trigger})"
        msg = self.skeleton_message()
        assert msg is not None
        self._outbox.append(msg)
        self._outbox.append(
            self._event(
                "calibrated" if trigger in ("converged", "lock") else "skeleton_changed",
                self._message,
                {"skel": skel.id, "sver": skel.skeleton_version, "trigger": trigger},
            )
        )
        self._queue_status()

    def _reorder_for(self, ids: tuple[str, ...]) -> Callable[[Any], NDArray[np.float64]]:
        assert self._solver is not None and self.skeleton is not None
        reorder = self._reorder.get(ids)
        if reorder is None:
            if len(self._reorder) > 64:
                self._reorder.clear()
            known = self.skeleton.marker_map
            if any(i in known for i in ids):
                reorder = self._solver.order(ids)
            else:
                reorder = self._nothing_seen(ids)
            self._reorder[ids] = reorder
        return reorder

    def _nothing_seen(self, ids: tuple[str, ...]) -> Callable[[Any], NDArray[np.float64]]:
        """A frame naming none of the skeleton's markers still gets its pose (PROTOCOL.md:
        one per input frame; an absent marker is a marker not seen), held like a frame of
        NaN. Named markers that are all unknown are counted and reported: a source sending
        another subject's or marker set's labels would otherwise look merely occluded."""
        assert self.skeleton is not None
        n = len(self.skeleton.markers)
        name = self.skeleton.id
        expects = list(self.skeleton.marker_labels[:4])

        def reorder(xyz: Any) -> NDArray[np.float64]:
            if ids:
                self.counters["unknown_markers_only"] += 1
                self.last_error = (
                    f"a frame named none of skeleton {name!r}'s markers (expects "
                    f"e.g. {expects}, got e.g. {list(ids[:4])}): pose held; wrong skeleton "
                    "for this source?"
                )
            return np.full((n, 3), np.nan)

        return reorder

    def _seen(self, msg: P.Markers) -> NDArray[np.float32]:
        """The frame's positions as the core works on them: not-seen markers NaN
        (:func:`seen_xyz`), turned Z up for a source whose up axis is another
        (``input_up``: one 3x3 product on a frame's few dozen markers)."""
        xyz = seen_xyz(msg)
        if self._input_rot is None:
            return xyz
        return xyz @ self._input_rot.T  # float32 by float32

    def _track(self, msg: P.Markers, now_ns: int) -> None:
        assert self._solver is not None and self.skeleton is not None
        try:
            x = self._reorder_for(msg.ids)(self._seen(msg))
            pf = self._solver.solve_frame(x)
        except SolverError as exc:
            self.counters["solve_errors"] += 1
            self.last_error = f"frame {msg.frame}: {exc}"
            return
        seen: NDArray[np.bool_] = np.asarray(np.isfinite(x).all(axis=1), bool)
        self._marker_watch.add(seen, np.asarray(pf.rejected, bool))
        self._emit_pose(
            msg,
            now_ns,
            pf.body_positions,
            pf.local_rotations,
            pf.body_rotations,
            pf.joint_positions,
            pf.err,
        )

    def _track_many(self, batch: list[tuple[P.Markers, int]]) -> None:
        """Solve a run of frames in one call of the batch solver."""
        if len(batch) <= 1:
            for m, now in batch:
                self._track(m, now)
            return
        assert self._solver is not None
        try:
            X = np.stack([self._reorder_for(m.ids)(self._seen(m)) for m, _ in batch])
            poses = self._solver.solve_take(X)
        except (SolverError, ValueError):
            for m, now in batch:  # isolate the bad frame: one at a time
                self._track(m, now)
            return
        seen: NDArray[np.bool_] = np.asarray(np.isfinite(X).all(axis=2), bool)
        rejected = np.asarray(poses.rejected, bool)
        for k, (m, now) in enumerate(batch):
            self._marker_watch.add(seen[k], rejected[k])
            self._emit_pose(
                m,
                now,
                poses.body_positions[k],
                poses.local_rotations[k],
                poses.body_rotations[k],
                poses.joint_positions[k],
                poses.err[k],
            )

    def _emit_pose(
        self,
        msg: P.Markers,
        now_ns: int,
        pos: NDArray[np.float64],
        rot: NDArray[np.float64],
        wrot: NDArray[np.float64],
        joints: NDArray[np.float64],
        err: NDArray[np.float64],
    ) -> None:
        skel = self.skeleton
        assert skel is not None and self._rest is not None
        pos, rot, wrot, joints = self._rest.fill(pos, rot, wrot, joints)
        if self._axes.name != "native":  # a few 3x3 products on ~20 rows
            ax = self._axes
            pos, joints = convert_positions(pos, ax), convert_positions(joints, ax)
            rot, wrot = convert_quaternions(rot, ax), convert_quaternions(wrot, ax)
        lat = self._clock() - now_ns
        self._latency.samples.append(lat)
        self.counters["poses"] += 1
        if self._fit_watch.add(err):
            self._outbox.append(self._event("poor_fit", self._fit_watch.warning))
        self._outbox.append(
            P.Pose(
                stage=msg.stage,
                frame=msg.frame,
                t_src=msg.t_src,
                skel=skel.id,
                sver=skel.skeleton_version,
                pos=_f32(pos),
                rot=_f32(rot),
                wrot=_f32(wrot),
                joints=_f32(joints),
                err=_f32(err),
                lat_ns=max(0, lat),
                rate=msg.rate,
                tc=msg.tc,
            )
        )

    # ------------------------------------------------------------------ commands
    def receive_command(self, cmd: P.Command | bytes) -> P.Reply:
        """Answer one command. Illegal or failing commands change nothing and get an
        ``ok: false`` reply whose ``error`` says what to do; messages the command caused
        are left for :meth:`take_outgoing`."""
        self.counters["commands"] += 1
        stage = self.settings.stage
        if not isinstance(cmd, P.Command):
            try:
                cmd = P.decode_command(cmd)
            except P.ProtocolError as exc:
                self.counters["commands_failed"] += 1
                return P.Reply(
                    stage=stage,
                    id=readable_id(cmd if isinstance(cmd, bytes) else b""),
                    ok=False,
                    error=f"malformed command: {exc}",
                )
        if cmd.stage != stage:
            self.counters["commands_failed"] += 1
            return P.Reply(
                stage=stage,
                id=cmd.id,
                ok=False,
                error=f"command for stage {cmd.stage!r}, but this service runs stage {stage!r}: "
                "send it to that stage's service or set the command's stage",
            )
        handler = getattr(self, f"_cmd_{cmd.cmd}", None)
        try:
            if handler is None:
                next_state(self.state, cmd.cmd)  # raises with the list of commands
                raise CommandError(f"unknown command {cmd.cmd!r}")  # pragma: no cover
            result = handler(cmd.args)
        except (IllegalCommandError, CommandError) as exc:
            self.counters["commands_failed"] += 1
            return P.Reply(stage=stage, id=cmd.id, ok=False, error=str(exc))
        except Exception as exc:  # a bug or an odd argument costs one reply, not the service
            self.counters["commands_failed"] += 1
            return P.Reply(
                stage=stage,
                id=cmd.id,
                ok=False,
                error=f"command {cmd.cmd!r} failed: {type(exc).__name__}: {exc}",
            )
        return P.Reply(stage=stage, id=cmd.id, ok=True, result=result)

    def _cmd_status(self, args: Mapping[str, Any]) -> Any:
        next_state(self.state, "status")
        return self.status_message().to_dict()

    def _cmd_lock(self, args: Mapping[str, Any]) -> Any:
        next_state(self.state, "lock")
        already = self.state is State.TRACKING  # locked by convergence or an earlier lock
        if not already:
            if self._fit is None:
                raise CommandError(self._no_fit_yet())
            self._lock(self._fit, "lock")
        assert self.skeleton is not None
        return {
            "skel": self.skeleton.id,
            "sver": self.skeleton.skeleton_version,
            "already_tracking": already,
        }

    def _cmd_recalibrate(self, args: Mapping[str, Any]) -> Any:
        self.state = next_state(self.state, "recalibrate")
        self._cal = None
        self._running = None
        self._pending.clear()
        self._fit = None
        self._cal_status = None
        self.skeleton = None
        self._rest = None
        self._solver = None
        self._reorder.clear()
        self.last_error = ""
        self._message = "recalibrating: waiting for markers frames"
        self._outbox.append(self._event("recalibrating", self._message))
        self._queue_status()
        return {"state": self.state.value}

    def _path_arg(self, args: Mapping[str, Any], *, required: bool) -> Path:
        p = args.get("path")
        if p is None and not required and self.state_file is not None:
            return self.state_file
        if not isinstance(p, str) or not p:
            raise CommandError("args.path must be the skeleton file's path (a non-empty string)")
        if "\x00" in p:
            raise CommandError("args.path contains a NUL character: no file can have that name")
        return Path(p)

    def _seconds_seen(self) -> float:
        """Seconds of calibration motion received (frames showing ``MOTION_MIN_SEEN``
        markers or more): in the calibrator and still pending."""
        cal = self._cal
        if cal is None:
            return 0.0
        return (self._motion_rows + sum(flag for _, flag in self._pending)) / cal.rate

    def _no_fit_yet(self) -> str:
        """Why there is no fit to lock, and what to do: the first refit still running
        (a lock then had been told the refit needed more motion, which it had), the last
        one failed (its reason), or not enough motion yet."""
        seen = self._seconds_seen()
        if self._running is not None:
            return (
                f"no fit yet: the first refit is running on {seen:.0f} s of motion; "
                "retry in a few seconds (status.refit_running says when it is done)"
            )
        if self.counters["refit_failures"] and self._message.startswith("fit not possible"):
            return f"no fit yet: {self._message}"
        return (
            f"no fit yet: the first refit needs {self.settings.min_seconds:g} s of motion "
            f"({seen:.1f} s so far); watch status.progress and retry"
        )

    def _cmd_save(self, args: Mapping[str, Any]) -> Any:
        next_state(self.state, "save")
        skel = self.skeleton if self.state is State.TRACKING else self._fit
        if skel is None:
            raise CommandError("no fit yet, nothing to save; watch status.progress and retry")
        if self.state is not State.TRACKING:
            # A snapshot of the running calibration: the id a lock would publish, and version
            # 0, which no published skeleton has (they count from 1). Saved as the solver
            # made it ("skeleton", 1), it shared a version with the different skeleton the
            # later lock published as v1.
            skel = skel.with_version(0, self.settings.skeleton_id or self.settings.stage)
        path = self._path_arg(args, required=False)
        if path.exists() and not path.is_file():
            raise CommandError(f"cannot save the skeleton to {path}: not a regular file")
        try:
            skel.save(path)
        except OSError as exc:
            # the message, not str(exc): that names the temporary file of the atomic write
            why = exc.strerror or str(exc) or type(exc).__name__
            raise CommandError(f"cannot save the skeleton to {path}: {why}") from exc
        return {"path": str(path), "skel": skel.id, "sver": skel.skeleton_version}

    def _cmd_load(self, args: Mapping[str, Any]) -> Any:
        next_state(self.state, "load")
        path = self._path_arg(args, required=True)
        if path.exists() and not path.is_file():
            # a FIFO or a device (/dev/zero) would block the event loop reading it
            raise CommandError(f"cannot load {path}: not a regular file")
        try:
            skel = Skeleton.load(path)
            self._lock(skel, "load", keep_version=True)
        except (SkeletonFileError, SolverError) as exc:
            raise CommandError(f"cannot load {path}: {exc}") from exc
        assert self.skeleton is not None
        return {"skel": self.skeleton.id, "sver": self.skeleton.skeleton_version}


INPUT_UP = ("z", "y", "-y", "x", "-x", "-z")


def input_rotation(up: str) -> NDArray[np.float32] | None:
    """world_from_source for a source whose ``up`` axis (:data:`INPUT_UP`) is up: the
    proper rotation taking it to +Z (as a reader turns a Y-up file,
    :mod:`replay_tools.up_axis`), None for Z up."""
    if up not in INPUT_UP:
        raise BadInputError(f"input_up must be one of {', '.join(INPUT_UP)}, got {up!r}")
    if up == "z":
        return None
    sign = -1 if up.startswith("-") else 1
    return to_z_up("xyz".index(up[-1]), sign).astype(np.float32)


@dataclass(frozen=True)
class RestPose:
    """A skeleton's rest pose as a pose's arrays (native axes): body origins ``pos``
    (B, 3), local rotations ``rot`` (B, 4, identity: PROTOCOL.md's ``rot`` is relative to
    the rest pose), world rotations ``wrot`` (B, 4) and joint positions ``joints`` (J, 3)."""

    pos: NDArray[np.float64]
    rot: NDArray[np.float64]
    wrot: NDArray[np.float64]
    joints: NDArray[np.float64]

    def fill(
        self,
        pos: NDArray[np.float64],
        rot: NDArray[np.float64],
        wrot: NDArray[np.float64],
        joints: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """A pose's arrays with every body no pose has reached yet (NaN: its performer
        not seen since the skeleton was locked or loaded) at its rest pose.

        Why: PROTOCOL.md allows NaN only in ``err`` (and in the input's ``xyz``); a
        consumer that normalises ``rot`` or drives a rig with ``wrot`` would spread NaN
        through it. ``err`` stays NaN there, which says no marker was seen."""
        unposed = np.asarray(
            ~(
                np.isfinite(pos).all(axis=1)
                & np.isfinite(rot).all(axis=1)
                & np.isfinite(wrot).all(axis=1)
            ),
            bool,
        )
        lost = np.asarray(~np.isfinite(joints).all(axis=1), bool)
        if not unposed.any() and not lost.any():
            return pos, rot, wrot, joints
        u, j = unposed[:, None], lost[:, None]
        return (
            np.where(u, self.pos, pos),
            np.where(u, self.rot, rot),
            np.where(u, self.wrot, wrot),
            np.where(j, self.joints, joints),
        )


def rest_pose(skel: Skeleton) -> RestPose:
    """The :class:`RestPose` of ``skel``: each joint where its parent's rest pose
    carries its ``offset_in_parent``."""
    pos = np.asarray(skel.rest_positions, np.float64)
    wrot = np.asarray(skel.rest_rotations, np.float64)
    rot = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (len(skel.bodies), 1))
    bi = skel.body_index
    par = np.array([bi[j.parent] for j in skel.joints], np.intp)
    off = np.array([j.offset_in_parent for j in skel.joints], np.float64).reshape(-1, 3)
    R = matrix_from_quat(wrot).reshape(-1, 3, 3)
    joints = pos[par] + np.einsum("jab,jb->ja", R[par], off) if par.size else np.zeros((0, 3))
    return RestPose(pos, rot, wrot, joints)


def seen_xyz(msg: P.Markers) -> NDArray[np.float32]:
    """The frame's positions with markers the source flagged as not seen (``res < 0``,
    PROTOCOL.md) set to NaN, like markers sent as NaN or left out of ``ids``."""
    if msg.res is None:
        return msg.xyz
    bad = msg.res < 0
    if not bad.any():
        return msg.xyz
    out = msg.xyz.copy()
    out[bad] = np.nan
    return out


def readable_id(payload: bytes) -> str:
    """The ``id`` of a command that failed to decode, when it can still be read, so the
    sender can match the error reply to its request (PROTOCOL.md: the same ``id``)."""
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # anything unreadable: no id to echo
        return ""
    ident = doc.get("id") if isinstance(doc, dict) else None
    return ident if isinstance(ident, str) else ""
