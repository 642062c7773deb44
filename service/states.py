"""The session's states and the one table of what may change them.

Rules
-----
1. ``waiting``: no usable frame has arrived since start or since ``recalibrate``. The first
   valid markers frame moves to ``calibrating`` (nothing to calibrate from before that).
2. ``calibrating``: frames fill the calibration window; refits run in a worker. A refit that
   *converged* (two consecutive fits agree, every joint identified) moves to ``tracking``;
   so does ``lock``, which takes the latest fit as it is. ``lock`` before any fit exists is
   refused (there is nothing to lock).
3. ``tracking``: every frame is solved into a pose. The skeleton is fixed: no refit runs.
   ``lock`` here changes nothing and answers with the locked skeleton: the service may
   have locked a converged fit by itself just before a client's ``lock`` arrived, and
   that client must not read a refusal.
4. ``recalibrate`` is allowed everywhere and goes back to ``waiting`` with a fresh
   calibrator (the old fit is forgotten; the saved skeleton file stays until a new lock, so
   a crash during recalibration still restarts into a usable skeleton).
5. ``load`` is allowed everywhere and goes to ``tracking`` with the loaded skeleton.
6. ``save`` needs a skeleton: allowed in ``calibrating`` (the latest fit, if there is one)
   and ``tracking``; it never changes the state.
7. ``status`` is allowed everywhere and never changes the state.
8. Anything not in :data:`TRANSITIONS` is illegal: :func:`next_state` raises
   :class:`IllegalCommandError` naming the state and what is allowed there, and the caller
   must change nothing (the session checks before it acts).

Triggers that are not commands (``frame``, ``converged``) live in the same table so the
whole life cycle can be read in one place.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = [
    "COMMANDS",
    "TRANSITIONS",
    "IllegalCommandError",
    "State",
    "allowed",
    "next_state",
]


class State(StrEnum):
    """Session states; the value is what ``status.state`` carries on the wire."""

    WAITING = "waiting"
    CALIBRATING = "calibrating"
    TRACKING = "tracking"


#: Commands PROTOCOL.md names; the session answers each of them.
COMMANDS: tuple[str, ...] = ("recalibrate", "lock", "save", "load", "status")

_W, _C, _T = State.WAITING, State.CALIBRATING, State.TRACKING

#: ``(state, trigger) -> new state``. Triggers are commands plus the internal events
#: ``frame`` (a valid markers frame arrived) and ``converged`` (a refit converged).
TRANSITIONS: dict[tuple[State, str], State] = {
    (_W, "frame"): _C,
    (_C, "frame"): _C,
    (_T, "frame"): _T,
    (_C, "converged"): _T,
    (_C, "lock"): _T,
    (_T, "lock"): _T,
    (_W, "recalibrate"): _W,
    (_C, "recalibrate"): _W,
    (_T, "recalibrate"): _W,
    (_W, "load"): _T,
    (_C, "load"): _T,
    (_T, "load"): _T,
    (_C, "save"): _C,
    (_T, "save"): _T,
    (_W, "status"): _W,
    (_C, "status"): _C,
    (_T, "status"): _T,
}

_WHY: dict[tuple[State, str], str] = {
    (_W, "lock"): "no frames have arrived yet, so there is no fit to lock; "
    "stream markers and wait for the first fit (status.progress), or 'load' a skeleton",
    (_W, "save"): "there is no skeleton to save yet; stream markers until a fit exists",
    (_W, "converged"): "a refit result arrived while waiting",
    (_T, "converged"): "a refit result arrived while tracking",
}


class IllegalCommandError(Exception):
    """A command (or trigger) that the current state does not allow. Nothing was changed."""

    def __init__(self, state: State, trigger: str, message: str) -> None:
        super().__init__(message)
        self.state = state
        self.trigger = trigger


def allowed(state: State) -> tuple[str, ...]:
    """The commands the state accepts, in :data:`COMMANDS` order."""
    return tuple(c for c in COMMANDS if (state, c) in TRANSITIONS)


def next_state(state: State, trigger: str) -> State:
    """The state after ``trigger`` in ``state``; raises :class:`IllegalCommandError`."""
    try:
        return TRANSITIONS[(state, trigger)]
    except KeyError:
        pass
    if trigger not in COMMANDS and trigger not in ("frame", "converged"):
        raise IllegalCommandError(
            state,
            trigger,
            f"unknown command {trigger!r}; commands are: {', '.join(COMMANDS)}",
        )
    why = _WHY.get((state, trigger), "not allowed")
    raise IllegalCommandError(
        state,
        trigger,
        f"{trigger!r} is not allowed while {state.value}: {why} "
        f"(allowed now: {', '.join(allowed(state))})",
    )
