"""Which way is up in a take whose file does not say (TRC always; C3D without ``POINT:Y_SCREEN``).

Everything downstream takes Z as up: the skeleton file says ``z-up``, ``--axes`` presets and
the VMC output convert from it, and a BVH export turns it into Y up. Motive and OpenSim write
their TRC files Y up, and a C3D re-written by another tool may lose its screen parameters, so
a Y-up take kept as stored puts the performer on their back in every one of those outputs,
without a word. The fit itself does not care; the consumers do.

Two cues from the motion, judged on the 5th and 95th percentile of each frame's markers (not
the extremes: one stray marker 8 m away would decide):

* **The floor.** Feet stay near the floor whatever else moves, so the low side of the up axis
  is the steadiest edge of the marker cloud: over synthetic and real takes (walking, range of
  motion, rolling on the floor, two subjects) its interquartile range over the take is
  17-84 mm, against 97 mm (a straight walk's side) to 1.4 m for the steadiest edge along
  the other axes. It is taken when it is at most a quarter of the steadiest other axis'
  edge, and that edge moves at least 5 cm (a static trial moves no edge and shows no floor).
* **Height**, for takes without a floor cue (a static trial): the axis along which the
  markers spread most, when it spreads 1.4 times as far as any other and as far as a
  standing performer's markers do (0.8-2.5 m). Only used when there is no floor cue: two
  subjects side by side spread furthest across the room, and a performer rolling on the
  floor spreads along it.

Neither decisive (a single arm, a mechanical rod): the axes are kept as stored. Which way
the vertical points comes from the floor edge and from the markers crowding towards the top
(:func:`_which_way`); where those disagree nothing is turned, and a Z-up take is turned upside
down only when both say so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["UpVerdict", "infer_up", "judge_up", "to_z_up"]

FLOOR_RATIO = 0.25  # the floor edge's spread over the steadiest other axis' edge, at most
MIN_EDGE_MOTION_M = 0.05  # the other axes' edges must move this much for a floor to show
HEIGHT_RATIO = 1.4  # the tallest axis' spread over the next, at least (no floor cue)
MAX_FRAMES = 2000  # frames looked at, evenly spread: the cues are medians and quartiles
MIN_MARKERS = 6  # markers seen in a frame for its percentiles to mean anything
MIN_FRAMES = 20  # frames with that many markers, for quartiles over the take
MIN_LYING_M = 0.25  # a floor cue's vertical spread, at least (a performer lying: 0.35 m)
# the height cue's spread (5th to 95th percentile of the markers): a performer standing,
# a child of 1.1 m to a tall adult with arms raised; other objects are not judged by it
HUMAN_SPREAD_M = (0.8, 2.5)
SIGN_RATIO = 0.67  # the floor edge's spread over the opposite edge's, at most, to tell up
CROWD_RATIO = 1.2  # median marker's distance from the low edge over that from the high one

_AXES = "XYZ"


def to_z_up(axis: int, sign: int) -> NDArray[np.float64]:
    """The proper rotation taking the file's ``sign``·``axis`` to +Z (world_from_file)."""
    if axis == 2:
        return np.eye(3) if sign > 0 else np.diag([1.0, -1.0, -1.0])  # 180 deg about X
    if axis == 1:  # +-90 deg about X, as for a C3D whose POINT:Y_SCREEN is +-Y
        return np.array([[1.0, 0, 0], [0, 0, -sign], [0, sign, 0]], dtype=np.float64)
    return np.array([[0, 0, -sign], [0, 1.0, 0], [sign, 0, 0]], dtype=np.float64)  # about Y


@dataclass(frozen=True)
class UpVerdict:
    """What the motion says about up: ``kind`` is ``"z"`` (Z up, or too little to judge),
    ``"none"`` (no vertical shows), ``"which_way"`` (a vertical, but not which way it
    points) or ``"turn"`` (``sign``·``axis`` is up, ``why`` says by what)."""

    kind: str
    axis: int = 2
    sign: int = 1
    why: str = ""

    @property
    def name(self) -> str:
        return f"{'+' if self.sign > 0 else '-'}{_AXES[self.axis]}"


def judge_up(markers: NDArray[np.float64]) -> UpVerdict:
    """Which way is up in ``markers`` (T, M, 3), NaN where not seen, in metres (see the
    module docstring). Shared by the readers (:func:`infer_up`) and the live service,
    which warns when a stream is not Z up."""
    T = markers.shape[0]
    if T == 0 or markers.ndim != 3 or markers.shape[1] < MIN_MARKERS:
        return UpVerdict("z")
    Y = markers[np.unique(np.linspace(0, T - 1, min(T, MAX_FRAMES)).astype(np.intp))]
    Y = Y[np.isfinite(Y).all(axis=2).sum(axis=1) >= MIN_MARKERS]
    if Y.shape[0] < MIN_FRAMES:
        return UpVerdict("z")
    low, mid, high = _frame_percentiles(Y, (5.0, 50.0, 95.0))  # (F, 3) each
    spread = np.median(high - low, axis=0)  # (3,)
    q = np.percentile(np.stack([low, high]), [75, 25], axis=1)  # (2, 2, 3)
    edge = q[0] - q[1]  # (2, 3): interquartile range of each edge, [low, high] x axis
    side, axis = (int(i) for i in np.unravel_index(int(np.argmin(edge)), edge.shape))
    steadiest_other = float(np.delete(edge, axis, axis=1).min())
    if (
        steadiest_other >= MIN_EDGE_MOTION_M
        and edge[side, axis] <= FLOOR_RATIO * steadiest_other
        and spread[axis] >= MIN_LYING_M
    ):
        why = (
            f"the floor (the steadiest edge of the markers: along {_AXES[axis]}, "
            f"{edge[side, axis] * 1e3:.0f} mm over the take against "
            f"{steadiest_other * 1e3:.0f} mm or more along the other axes)"
        )
    else:
        order = np.argsort(spread)[::-1]
        tallest = float(spread[order[0]])
        human = HUMAN_SPREAD_M[0] <= tallest <= HUMAN_SPREAD_M[1]
        if not human or tallest < HEIGHT_RATIO * spread[order[1]]:
            return UpVerdict("none")
        axis = int(order[0])
        why = (
            f"height (no floor edge shows; the markers spread {spread[axis]:.2f} m along "
            f"{_AXES[axis]} against at most {spread[order[1]]:.2f} m across)"
        )
    floor, top = _which_way(edge[:, axis], low[:, axis], mid[:, axis], high[:, axis])
    if axis == 2 and not floor == top == -1:
        return UpVerdict("z")  # Z up, or not clearly upside down: a flip needs both cues
    sign = 0 if floor * top < 0 else floor or top or 1  # both silent: +, as writers point
    if sign == 0:
        return UpVerdict("which_way", axis, 1, why)
    return UpVerdict("turn", axis, sign, why)


def _frame_percentiles(
    Y: NDArray[np.float64], qs: tuple[float, ...]
) -> tuple[NDArray[np.float64], ...]:
    """Each frame's percentiles over its seen markers, per axis: ``(F, 3)`` per ``q``, as
    ``np.nanpercentile(Y, q, axis=1)`` (linear) gives them, from one sort (NaN sorts last)
    instead of its slice-by-slice loop: the whole judgement of 2000 frames of 53 markers
    took 270 ms with it, 10 ms with this."""
    S = np.sort(Y, axis=1)  # (F, M, 3)
    n = np.isfinite(Y).sum(axis=1)  # (F, 3), at least MIN_MARKERS here
    out = []
    for q in qs:
        pos = (n - 1) * (q / 100.0)
        lo = np.floor(pos).astype(np.intp)
        hi = np.minimum(lo + 1, n - 1)
        a = np.take_along_axis(S, lo[:, None, :], axis=1)[:, 0]
        b = np.take_along_axis(S, hi[:, None, :], axis=1)[:, 0]
        out.append(a + (b - a) * (pos - lo))
    return tuple(out)


def infer_up(markers: NDArray[np.float64]) -> tuple[NDArray[np.float64] | None, list[str]]:
    """``(world_from_file, notes)`` for a take whose file declares no up axis.

    ``markers``: (T, M, 3), NaN where not seen, in metres. The rotation is None where the
    take is Z up already or shows no up axis; the notes say what was found either way,
    except for a take that is plainly Z up."""
    v = judge_up(markers)
    if v.kind == "z":
        return None, []
    if v.kind == "none":
        return None, [
            "axes: the file declares no up axis and the motion shows none (no steady "
            "floor edge, no axis clearly the tallest): kept as stored, Z taken as up"
        ]
    if v.kind == "which_way":
        return None, [
            f"axes: the file declares no up axis; {_AXES[v.axis]} is the vertical by {v.why}, "
            "but the motion does not say which way is up: kept as stored, Z taken as up"
        ]
    return to_z_up(v.axis, v.sign), [
        f"axes: the file declares no up axis; {v.name} is up by {v.why}: rotated to "
        "right-handed Z up (the skeleton, --axes presets, VMC and BVH take Z as up)"
    ]


def _which_way(
    edge: NDArray[np.float64],
    low: NDArray[np.float64],
    mid: NDArray[np.float64],
    high: NDArray[np.float64],
) -> tuple[int, int]:
    """Two cues to which way the vertical points up, each +1, -1 or 0 (silent): the floor
    edge is the steadier one (``edge``: the low and high edges' spreads), and a
    performer's markers crowd towards the top (trunk, arms and head carry more markers
    than the legs: the median marker sits 1.2-2.7 times as far above the low edge as below
    the high one over the synthetic and real standing takes). They can contradict each
    other: the 2 s start of a synthetic take whose performer is not held to a floor has its
    head steadier than its feet, and a performer rolling on the floor has the crowding
    reversed. The caller turns nothing then."""
    floor = 1 if edge[0] <= SIGN_RATIO * edge[1] else -1 if edge[1] <= SIGN_RATIO * edge[0] else 0
    with np.errstate(divide="ignore", invalid="ignore"):
        crowd = float(np.nanmedian((mid - low) / (high - mid)))
    top = 1 if crowd >= CROWD_RATIO else -1 if crowd <= 1.0 / CROWD_RATIO else 0
    return floor, top
