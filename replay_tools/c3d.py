"""C3D files in and out, converted to the array convention at the edge.

ezc3d gives ``(4, n_points, n_frames)`` in the file's units with model outputs, angles and
forces all mixed in among the markers, and gaps stored three different ways. Everything past
:func:`read_c3d` sees only the convention of :mod:`replay_tools.take`: markers
``float64 (T, M, 3)``, metres, right-handed Z up, NaN where not seen, and a list of notes saying
what was changed on the way in.

What real files do, and what the reader does about it (each is recorded in ``Take.notes``):

* Gaps are NaN, or exact ``(0, 0, 0)`` (Qualisys, many older writers), or flagged by a negative
  residual (the C3D standard). All three become NaN. Camera masks are not used: writers fill
  them inconsistently (the jointloc files have all-false masks on valid samples).
* ``POINT:UNITS`` may be "mm", "cm", "m", missing, or wrong. Unknown or absurd units are
  inferred from the size of the subject (markers seen in one frame span about 0.3-2.5 m and
  sit 5-50 cm from their nearest neighbour), not from the capture volume, which grows with
  how far the subject moves; volumes no length unit can make plausible are refused.
* Vicon Plug-in Gait stores its model among the points: segment points and joint centres
  (``LFEO``, ``PELP`` ..., which go to ``Take.extra_points``) and angles, forces, moments and
  powers (stored as points, angles scaled 1/1000, which are excluded). They are recognised by
  the ``POINT:ANGLES``/``FORCES``/``MOMENTS``/``POWERS``/``SCALARS``/``REACTIONS``/``MODELED``
  parameters when the writer kept them, and by their names when it did not (files re-written
  by ezc3d or other tools drop those parameters, as the uqam files did).
* Points never seen are dropped; a trajectory identical to an earlier one wherever both are
  seen is merged into the earlier one; repeated labels get a ``#2`` suffix.
* ``POINT:Y_SCREEN`` of ``+Y``/``-Y`` (a Y-up file) is rotated to Z up. Other values are kept
  as stored and noted: Qualisys writes ``-Z`` on files whose data are plainly Z up. Without
  a usable ``POINT:Y_SCREEN`` the up axis comes from the motion where it shows one
  (:mod:`replay_tools.up_axis`: the floor, or the tallest axis of a static trial).

ezc3d silently reads a truncated file as a shorter take and may crash on garbage, so the
header is checked by hand before ezc3d sees the file; files ezc3d crashes on, misreads or
refuses, and the frames of a take past its 16-bit frame counter, are read by
:mod:`replay_tools.c3d_raw` instead (with a note).
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ezc3d
import numpy as np
from numpy.typing import ArrayLike, NDArray

from replay_tools.c3d_raw import (
    MAX_HEADER_FRAME,
    RawHeader,
    check_header,
    ezc3d_like,
    ezc3d_unsafe,
    frame_count,
    read_point_block,
)
from replay_tools.errors import ReaderError
from replay_tools.take import Take
from replay_tools.up_axis import infer_up
from solver.preprocess import MAX_RATE_HZ

__all__ = [
    "length_unit_factor",
    "listing",
    "read_c3d",
    "resolve_length_scale",
    "unique_labels",
    "write_c3d",
]

# --------------------------------------------------------------------------------------------
# Length units (shared with the TRC reader)
# --------------------------------------------------------------------------------------------

_UNIT_FACTORS: dict[str, float] = {
    "mm": 1e-3,
    "millimeter": 1e-3,
    "millimeters": 1e-3,
    "millimetre": 1e-3,
    "millimetres": 1e-3,
    "cm": 1e-2,
    "centimeter": 1e-2,
    "centimeters": 1e-2,
    "centimetre": 1e-2,
    "centimetres": 1e-2,
    "m": 1.0,
    "meter": 1.0,
    "meters": 1.0,
    "metre": 1.0,
    "metres": 1.0,
    "in": 0.0254,
    "inch": 0.0254,
    "inches": 0.0254,
    "ft": 0.3048,
    "foot": 0.3048,
    "feet": 0.3048,
}
# Inference order: the most common unit of optical capture files first, so that an ambiguous
# spread (500 file units: 0.5 m in mm or 5 m in cm) resolves the way most files are written.
_INFER_ORDER: tuple[tuple[str, float], ...] = (("mm", 1e-3), ("m", 1.0), ("cm", 1e-2))
# Robust spread (0.5-99.5 percentile box diagonal) of a human capture, metres.
_HUMAN_SPREAD_M = (0.2, 20.0)
# Spreads beyond these are impossible for a capture volume whatever the units.
_MIN_SPREAD_M, _MAX_SPREAD_M = 0.01, 100.0
_SPREAD_SAMPLES = 200_000
# Three or more markers on a performer always span more than this (metres).
_MIN_BODY_SPREAD_M = 0.05
# A human subject in one frame, metres: the largest side of its markers' box (0.3 m for a
# hand or an arm cluster up to 2.5 m for a person lying or reaching), and the distance from
# a marker to its nearest neighbour on the body.
_SUBJECT_EXTENT_M = (0.3, 2.5)
_NEIGHBOUR_GAP_M = (0.05, 0.5)
# Median nearest-marker distance a declared unit must give to be believed, metres. Markers
# 9-25 mm across never sit closer than about their size, and none on a body is over 60 cm
# from all the others; the takes here give 47-160 mm. A factor of 10 off ("mm" kept as
# the exporter's default on centimetres: 9 mm; "cm" on millimetres: 0.9 m) lands outside.
_BELIEVED_NEIGHBOUR_M = (0.012, 0.6)
_WHOLE_BODY_MARKERS = 20  # a full-body set (more than a hand's): its spacing can be judged
_SIZED_MARKERS = 6  # a sparse set (12 markers on a person) is sized, for a note only
_EXTENT_PERCENTILE = 5.0  # the box spans percentiles 5-95 of the markers seen in a frame
_SCALE_FRAMES = 400  # frames sampled to measure the subject
_SCALE_PAIRS = 1_000_000  # marker pairs measured at most (memory: 8 bytes each, a few arrays)


def _n_seen_markers(xyz: NDArray[np.float64]) -> int:
    """Markers seen at least once in a (T, M, 3) array (1 for other shapes)."""
    if xyz.ndim != 3:
        return 1
    return int(np.any(np.all(np.isfinite(xyz), axis=2), axis=0).sum())


def length_unit_factor(unit: str | None) -> float | None:
    """Metres per file unit for a unit name ("mm", "Millimeters", "m" ...), None if unknown."""
    if unit is None:
        return None
    return _UNIT_FACTORS.get(unit.strip().lower())


def _robust_spread(xyz: NDArray[np.float64]) -> float:
    """Diagonal of the 0.5-99.5 percentile box of all seen positions, in file units.

    Percentiles rather than min/max so that one wild sample (a ghost marker at 10 km) cannot
    decide the units of a whole file.
    """
    pts = xyz.reshape(-1, 3)
    pts = pts[~np.isnan(pts).any(axis=1)]
    if pts.shape[0] == 0:
        return 0.0
    if pts.shape[0] > _SPREAD_SAMPLES:  # a strided subsample is plenty for a percentile
        pts = pts[:: pts.shape[0] // _SPREAD_SAMPLES + 1]
    lo, hi = np.percentile(pts, [0.5, 99.5], axis=0)
    return float(np.linalg.norm(hi - lo))


def resolve_length_scale(
    declared: str | None, xyz: NDArray[np.float64], source: str
) -> tuple[float, list[str]]:
    """Decide metres per file unit from the declared unit and the spread of the data.

    Parameters
    ----------
    declared : the unit the file states (``POINT:UNITS``, TRC ``Units``), or None.
    xyz : (..., 3) positions in file units, NaN where not seen (markers only: angles and
        forces would distort the spread).
    source : file name for messages.

    Returns
    -------
    factor : metres per file unit.
    notes : what was decided, when it was not simply the declared unit.

    Raises
    ------
    ReaderError
        When no length unit makes the spread of the markers plausible for a capture volume.
    """
    spread = _robust_spread(xyz)
    factor = length_unit_factor(declared)
    if factor is not None:
        spread_m = spread * factor
        # Trust the declared unit unless it makes the capture absurdly large (the usual lie:
        # "m" or no unit on millimetres). A tiny spread is trusted: one still marker is real.
        # The other lie, "mm" kept as a default on data written in metres, shows as a
        # whole set of markers packed into a few centimetres: three or more markers on a
        # person span more than that, so then the data decide.
        packed = spread_m < _MIN_BODY_SPREAD_M and _n_seen_markers(xyz) >= 3
        if spread_m <= _MAX_SPREAD_M and not packed:
            # ... and the markers' spacing on the subject is that of markers on a body: a
            # unit off by 10 (cm and mm) keeps the volume possible but not the spacing
            # (judged on a full marker set only: a few markers say little about spacing)
            n_seen = _n_seen_markers(xyz)
            whole = n_seen >= _WHOLE_BODY_MARKERS
            # the size alone is noted from a sparse set on, not judged: a hand is that small
            sized = _subject_scale(xyz) if n_seen >= _SIZED_MARKERS else None
            scale = sized if whole else None
            gap = None if scale is None else scale.neighbour * factor
            lo, hi = _BELIEVED_NEIGHBOUR_M
            if gap is None or lo <= gap <= hi:
                if sized is not None and sized.extent * factor < _SUBJECT_EXTENT_M[0]:
                    return factor, [
                        f"units: with the declared {declared!r} the markers span only "
                        f"{sized.extent * factor:.3g} m per frame: if this is a whole person "
                        "and not a hand, the file's units are wrong (cm written as mm?)"
                    ]
                return factor, []
            inferred = _infer_unit(xyz, spread, scale)
            if inferred is None or inferred[1] == factor:
                return factor, []
            why = (
                f"declared units {declared!r} put the markers {gap * 1e3:.3g} mm from their "
                "nearest neighbour (markers on a body sit 12-600 mm apart)"
            )
            name, new, evidence = inferred
            return new, [f"units: {why}; inferred {name} from {evidence}"]
        inferred = _infer_unit(xyz, spread)
        if spread_m <= _MAX_SPREAD_M and inferred is None:
            return factor, []
        why = f"declared units {declared!r} give a marker spread of {spread_m:.3g} m"
    else:
        inferred = _infer_unit(xyz, spread)
        no_unit = declared is None or not declared.strip()
        why = (
            "no length unit declared"
            if no_unit
            else f"declared units {declared!r} are not a unit this reader knows "
            f"({', '.join(sorted({k for k in _UNIT_FACTORS if len(k) <= 2}))})"
        )
    if inferred is None:
        raise ReaderError(
            f"{source}: {why}, and the markers' spread of {spread:.3g} file units is not a "
            "plausible capture volume (about 0.2-20 m) in mm, cm or m; check the file's units"
        )
    name, factor, evidence = inferred
    return factor, [f"units: {why}; inferred {name} from {evidence}"]


def _infer_unit(
    xyz: NDArray[np.float64], spread: float, scale: _SubjectScale | None = None
) -> tuple[str, float, str] | None:
    """The unit (mm, m, cm) the data are most plausibly in, with the evidence for a note.

    The size of the subject decides when two markers are ever seen together: it does not
    grow with how far the subject walks, which the capture volume does (a 4 m walk in cm
    spans 450 units, a plausible 0.45 m in mm). A lone marker has no size: then the volume.
    ``scale``: the subject's size when the caller measured it already.
    """
    if scale is None:
        scale = _subject_scale(xyz)
    if scale is None:
        by_volume = _infer_unit_from_spread(spread)
        if by_volume is None:
            return None
        name, factor = by_volume
        evidence = f"the marker spread ({spread:.4g} file units = {spread * factor:.3g} m)"
        return name, factor, evidence
    by_subject = _infer_unit_from_subject(scale, spread)
    if by_subject is None:
        return None
    name, factor = by_subject
    evidence = (
        f"the size of the subject (median extent {scale.extent:.4g} file units = "
        f"{scale.extent * factor:.3g} m, median nearest-marker distance "
        f"{scale.neighbour * factor:.3g} m)"
    )
    return name, factor, evidence


@dataclass(frozen=True)
class _SubjectScale:
    """How big the subject is in file units, from markers seen in the same frame."""

    extent: float  # median over frames of the largest side of the seen markers' 5-95 % box
    neighbour: float  # median distance from a seen marker to its nearest seen neighbour


def _sample_frames(seen: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Frames with two or more markers seen, evenly thinned so the pairwise distances of
    :func:`_subject_scale` stay within a fixed budget whatever the take's length."""
    rows = np.flatnonzero(seen.sum(axis=1) >= 2)
    budget = max(1, min(_SCALE_FRAMES, _SCALE_PAIRS // max(seen.shape[1] ** 2, 1)))
    if rows.size > budget:
        rows = rows[np.linspace(0, rows.size - 1, budget).astype(np.intp)]
    return rows


def _subject_scale(xyz: NDArray[np.float64]) -> _SubjectScale | None:
    """Median per-frame extent and nearest-neighbour distance of the markers, or None when
    no frame has two markers seen (so no size can be measured).

    The extent is the largest side of the 5-95 percentile box of the markers seen in a
    frame, so that a stray marker in the room (uqam static has two, 5 m away) does not make
    the subject look huge; medians over frames so that a few frames with ghosts, or with most
    markers hidden, cannot decide the units. Exact copies of a marker (distance 0, merged
    later) are not neighbours.
    """
    if xyz.ndim != 3 or xyz.shape[1] < 2:
        return None
    seen: NDArray[np.bool_] = np.asarray(np.isfinite(xyz).all(axis=2))
    rows = _sample_frames(seen)
    if rows.size == 0:
        return None
    pts, ok = xyz[rows], seen[rows]
    seen_pts = np.where(ok[..., None], pts, np.nan)
    lo, hi = np.nanpercentile(seen_pts, [_EXTENT_PERCENTILE, 100 - _EXTENT_PERCENTILE], axis=1)
    extent = float(np.median((hi - lo).max(axis=1)))
    safe = np.where(ok[..., None], pts, 0.0)
    d2 = sum((safe[:, :, None, k] - safe[:, None, :, k]) ** 2 for k in range(3))
    pair = ok[:, :, None] & ok[:, None, :]
    dist = np.where(pair & (d2 > 0), np.sqrt(d2), np.inf)
    nearest = dist.min(axis=2)[ok]
    nearest = nearest[np.isfinite(nearest)]
    if nearest.size == 0 or not extent > 0:
        return None
    return _SubjectScale(extent=extent, neighbour=float(np.median(nearest)))


def _window_miss(value: float, window: tuple[float, float]) -> float:
    """How far ``value`` lies outside ``window``, as a log ratio (0 inside): a soft test, so
    a tall subject in a T-pose or a tight marker cluster only costs a little."""
    lo, hi = window
    return float(abs(np.log(min(max(value, lo), hi) / value)))


def _infer_unit_from_subject(scale: _SubjectScale, spread: float) -> tuple[str, float] | None:
    """The unit that makes the subject most human-sized: extent 0.3-2.5 m and markers
    5-50 cm from their nearest neighbour. Units that make the whole capture volume
    impossible (under 1 cm or over 100 m) are not candidates; ties go to mm, m, cm."""
    candidates = [
        (name, factor)
        for name, factor in _INFER_ORDER
        if _MIN_SPREAD_M <= spread * factor <= _MAX_SPREAD_M
    ]
    if not candidates:
        return None
    return min(
        candidates,
        key=lambda c: (
            _window_miss(scale.extent * c[1], _SUBJECT_EXTENT_M)
            + _window_miss(scale.neighbour * c[1], _NEIGHBOUR_GAP_M)
        ),
    )


def _infer_unit_from_spread(spread: float) -> tuple[str, float] | None:
    """The first unit (mm, m, cm) that makes ``spread`` a human-sized capture, else None."""
    if not np.isfinite(spread) or spread <= 0:
        return None
    for name, factor in _INFER_ORDER:
        if _HUMAN_SPREAD_M[0] <= spread * factor <= _HUMAN_SPREAD_M[1]:
            return name, factor
    # A small or large but still possible volume: the unit closest (in ratio) to a 2 m spread.
    ok = [(abs(np.log(spread * f / 2.0)), n, f) for n, f in _INFER_ORDER]
    ok = [c for c in ok if _MIN_SPREAD_M <= spread * c[2] <= _MAX_SPREAD_M]
    if not ok:
        return None
    _, name, factor = min(ok)
    return name, factor


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

# Vicon Plug-in Gait segment codes: each segment exports points <code>O/A/L/P (origin,
# anterior, lateral, proximal); the joint centres are among them (hip = FEP, knee = FEO ...).
_PIG_SEGMENTS = (
    "HED TRX PEL LCL RCL LHU RHU LRA RRA LHN RHN LFE RFE LTI RTI LFO RFO LTO RTO".split()
)
_PIG_SEGMENT_POINT = re.compile(rf"^(?:{'|'.join(_PIG_SEGMENTS)})[OALP]$")
_POSITIONAL_OUTPUT = re.compile(
    # Plug-in Gait's centre of mass; joint centres as CGM 2.x, Visual3D and lab pipelines
    # name them (LHJC, RKJC, L_AJC, LHipJC, LKneeJointCentre); no marker set ends in "JC"
    r"^(?:Cent(?:re|er)OfMass(?:Floor)?|[A-Za-z_]{0,12}JC|[A-Za-z_]{0,12}JointCent(?:re|er))$"
)


def is_positional_output(label: str) -> bool:
    """Whether a point's name says it is a model output with a position (a joint centre,
    the centre of mass), past a ``Subject:`` prefix and a ``#2`` duplicate suffix."""
    return _POSITIONAL_OUTPUT.match(label.split("#", 1)[0].rsplit(":", 1)[-1]) is not None


# Nexus names of non-positional outputs (camel case, so marker names in capitals never match).
_KINETIC_OUTPUT = re.compile(
    r"(?:Angles?|Powers?|Forces?|Moments?|GRF|Reactions?|Scalars?)$", re.IGNORECASE
)
# A segment exports all four of O/A/L/P; an A/L/P point without at least two of its
# companions (a lone LTIA) is a marker (tibia anterior), not a model output.
_PIG_MIN_COMPANIONS = 3
_KINETIC_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")
_POSITIONAL_GROUPS = ("MODELED",)

_UP_ROTATIONS: dict[str, NDArray[np.float64]] = {
    # world_from_file for files whose screen-up axis is Y: +90 deg / -90 deg about X.
    "+Y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "-Y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}

_MAX_LISTED = 8


def listing(names: Sequence[str]) -> str:
    """A short, readable list of names for a note (shared with the TRC reader)."""
    shown = ", ".join(names[:_MAX_LISTED])
    return shown + (f", ... ({len(names)} in all)" if len(names) > _MAX_LISTED else "")


def _param(params: Mapping[str, Any], group: str, name: str) -> list[Any] | None:
    """A parameter's value with its continuation parameters (``LABELS2``, ``LABELS3`` ...)."""
    grp = params.get(group)
    if grp is None or name not in grp:
        return None
    values = list(np.ravel(grp[name]["value"])) if grp[name]["value"] is not None else []
    i = 2
    while f"{name}{i}" in grp:
        values.extend(np.ravel(grp[f"{name}{i}"]["value"]))
        i += 1
    return values


def _string_param(params: Mapping[str, Any], group: str, name: str) -> str | None:
    values = _param(params, group, name)
    if not values:
        return None
    return str(values[0]).strip()


def _decoded_label(label: str) -> str:
    """A label as its writer meant it. C3D strings carry no encoding; ezc3d hands bytes that
    are not UTF-8 over as surrogate escapes, which cannot be printed or written. Those are
    read as Windows-1252 (the code page of the Windows tools that write such labels)."""
    if not any("\udc80" <= ch <= "\udcff" for ch in label):
        return label
    raw = label.encode("utf-8", "surrogateescape")
    return raw.decode("cp1252", errors="replace")


def _unique_labels(raw: Sequence[str], n_points: int) -> tuple[list[str], list[str]]:
    """Stripped labels made unique, one per point; notes for what had to change.

    Labels are otherwise kept exactly as written (numediart's ``LR-SK1`` typo stays): renaming
    is for the user to do, and other tools will show the file's names.
    """
    notes: list[str] = []
    labels = [_decoded_label(str(s)).strip() for s in raw[:n_points]]
    empty = [i for i, s in enumerate(labels) if not s]
    if empty:
        notes.append(f"labels: {len(empty)} empty labels named *<index>")
    if len(labels) < n_points:
        notes.append(
            f"labels: POINT:LABELS has {len(labels)} names for {n_points} points; "
            "the rest are named *<index>"
        )
        empty += list(range(len(labels), n_points))
        labels += [""] * (n_points - len(labels))
    for i in empty:
        labels[i] = f"*{i}"  # Vicon's own name for unlabelled trajectories
    labels, unique_notes = unique_labels(labels)
    return labels, notes + unique_notes


def unique_labels(labels: Sequence[str]) -> tuple[list[str], list[str]]:
    """Labels made unique with ``#2``, ``#3`` ... suffixes, and a note if any changed.

    The first of a repeated label keeps its name, so code looking a marker up by name finds
    the one the file lists first. Shared with the TRC reader.
    """
    out = list(labels)
    count: dict[str, int] = {}
    renamed: list[str] = []
    taken = set(out)
    for i, s in enumerate(out):
        if s in count:
            k = count[s] + 1
            while f"{s}#{k}" in taken:
                k += 1
            count[s] = k
            out[i] = f"{s}#{k}"
            taken.add(out[i])
            renamed.append(f"{s!r} -> {out[i]!r}")
        else:
            count[s] = 1
    notes = [f"labels: repeated labels made unique: {listing(renamed)}"] if renamed else []
    return out, notes


def _duplicate_of(xyz: NDArray[np.float64]) -> NDArray[np.intp]:
    """For each trajectory, the earlier one it duplicates, or -1.

    Two trajectories are duplicates when they are exactly equal on every frame where both are
    seen (and both are seen on at least one). Exact equality is the test because writers copy
    a trajectory bit for bit (e.g. a label assigned twice); measured markers never coincide.

    Rather than comparing all pairs over all frames (T x M^2), each frame's samples are
    sorted by (x, y, z): equal samples become neighbours, so counting equal pairs costs
    O(TM log M) (sorting all samples at once by frame too took 8 s on a 10-minute take).
    Runs of three or more identical samples pair each member with the run's first
    (lowest-index) trajectory only, which is what "keep the first" needs.
    """
    n_markers = xyz.shape[1]
    out = np.full(n_markers, -1, dtype=np.intp)
    seen: NDArray[np.bool_] = ~np.asarray(np.isnan(xyz).any(axis=2))
    if n_markers < 2 or not seen.any():
        return out
    v = np.where(seen[..., None], xyz, np.nan)
    # Within each frame, sorted by (x, y, z); stable, so equal samples keep marker order.
    order = np.lexsort((v[..., 2], v[..., 1], v[..., 0]), axis=-1)
    vs = np.take_along_axis(v, order[..., None], axis=1)
    same = (vs[:, 1:] == vs[:, :-1]).all(axis=2)  # NaN (not seen) equals nothing
    if not same.any():
        return out
    run_start = np.ones(order.shape, dtype=bool)
    run_start[:, 1:] = ~same
    at = np.where(run_start, np.arange(n_markers), 0)
    heads = np.take_along_axis(order, np.maximum.accumulate(at, axis=1), axis=1)
    member = ~run_start
    equal = np.zeros((n_markers, n_markers), dtype=np.int64)
    np.add.at(equal, (heads[member], order[member]), 1)
    s: NDArray[np.float64] = seen.astype(np.float64)
    both = np.rint(s.T @ s).astype(np.int64)  # frames where both are seen
    dup = (equal > 0) & (equal == both)
    for j in np.flatnonzero(dup.any(axis=0)):  # a loop over the few duplicated markers
        firsts = np.flatnonzero(dup[:j, j] & (out[:j] < 0))
        if firsts.size:
            out[j] = firsts[0]
    return out


def _load_ezc3d(path: Path) -> Any:
    """ezc3d's reading of the file, its exceptions converted to :class:`ReaderError`."""
    try:
        return ezc3d.c3d(str(path), extract_forceplat_data=False)
    except Exception as exc:  # the library's boundary: whatever it raises, the file is bad
        raise ReaderError(f"{path}: ezc3d cannot parse this C3D: {exc}") from exc


def read_c3d(path: str | os.PathLike[str]) -> Take:
    """Read a C3D file into a :class:`Take` in the array convention.

    Parameters
    ----------
    path : a ``.c3d`` file.

    Returns
    -------
    Take
        ``markers`` ``(T, M, 3)`` float64 metres, Z up, NaN where not seen; ``labels`` as in
        the file (stripped, made unique); ``frames`` counted from 0 as ezc3d numbers them
        (the header's first frame, which counts from 1, minus one; 0 for a writer that
        stored 0; ``TRIAL:ACTUAL_START_FIELD`` for a take starting past frame 65535);
        ``times = (frames - frames[0]) / rate``, from 0 on the first frame read; Plug-in Gait
        segment points and joint centres (and other positional model outputs) in
        ``extra_points``; every correction in ``notes`` (see the module docstring).

    Raises
    ------
    ReaderError
        Empty, truncated, corrupt or non-C3D files; files without frames, points or markers;
        files whose scale no length unit makes plausible.
    """
    p = Path(path)
    if not p.is_file():
        raise ReaderError(f"{p}: {'a directory, not a take' if p.is_dir() else 'no such file'}")
    header = check_header(p)
    fc = frame_count(p, header)
    notes: list[str] = []
    unsafe = ezc3d_unsafe(header)
    if unsafe is None:
        c3d = _load_ezc3d(p)
        params = c3d["parameters"]
        points = np.asarray(c3d["data"]["points"], dtype=np.float64)
        if points.ndim != 3 or points.shape[0] < 3:
            raise ReaderError(f"{p}: ezc3d returned points of shape {points.shape}")
        residuals = c3d["data"].get("meta_points", {}).get("residuals")
        listed_rate = float(c3d["header"]["points"]["frame_rate"])  # POINT:RATE, per ezc3d
        if fc.padded or points.shape[2] < fc.n:
            # ezc3d stops at the 16-bit header counter (65535 frames: 9 min at 120 Hz,
            # 4.5 min at 240 Hz), or reads the last block's padding as frames: the data
            # block is read here instead, to the count frame_count found
            points, residuals = read_point_block(p, header, fc.n, sure=fc.sure)
        elif points.shape[2] > fc.n:  # the last block's padding, read as frames
            points = points[:, :, : fc.n]
            if residuals is not None and np.ndim(residuals) == 3:
                residuals = np.asarray(residuals)[:, :, : fc.n]
    else:
        params = ezc3d_like(header)
        points, residuals = read_point_block(p, header, fc.n, sure=fc.sure)
        listed_rate = float((_param(params, "POINT", "RATE") or [header.rate or 0.0])[0])
        notes.append(f"read without ezc3d, which {unsafe}: the header's frame layout was used")
    n_points, n_frames = points.shape[1], points.shape[2]
    if n_points == 0 or n_frames == 0:
        raise ReaderError(f"{p}: the C3D holds no data ({n_points} points, {n_frames} frames)")
    if fc.how is not None and n_frames > fc.listed:
        notes.append(
            f"frames: {n_frames} frames, more than the 16-bit header counts ({fc.how}); "
            "read from the data block directly"
        )

    labels, label_notes = _unique_labels(_param(params, "POINT", "LABELS") or [], n_points)
    notes += label_notes

    # Convention layout at once: (T, N, 3) float64, NaN where not seen.
    xyz = np.ascontiguousarray(points[:3].transpose(2, 1, 0))
    nan: NDArray[np.bool_] = np.asarray(np.isnan(xyz).any(axis=2))
    inf: NDArray[np.bool_] = np.asarray(np.isinf(xyz).any(axis=2))
    far = far_samples(xyz)
    zero: NDArray[np.bool_] = np.asarray((xyz == 0.0).all(axis=2))
    negative = np.zeros_like(nan)
    if residuals is not None and np.shape(residuals) == (1, n_points, n_frames):
        negative = np.asarray(residuals)[0].T < 0
    missing = nan | inf | far | zero | negative
    xyz[missing] = np.nan

    kinds = classify_points(labels, params)
    kinetic = kinds == "kinetic"
    if kinetic.any():
        names = [labels[i] for i in np.flatnonzero(kinetic)]
        notes.append(
            f"model outputs: excluded {len(names)} non-positional points (angles, forces, "
            f"moments, powers): {listing(names)}"
        )
    never = ~kinetic & missing.all(axis=0)
    if never.any():
        names = [labels[i] for i in np.flatnonzero(never)]
        notes.append(
            f"never seen: dropped {len(names)} points with no valid sample: {listing(names)}"
        )
    is_marker = (kinds == "marker") & ~never
    is_extra = (kinds == "positional") & ~never
    if not is_marker.any():
        raise ReaderError(
            f"{p}: no marker trajectories: of {n_points} points, {int(kinetic.sum())} are "
            f"angles/forces, {int((kinds == 'positional').sum())} model points and "
            f"{int(never.sum())} never seen"
        )

    m_missing = missing[:, is_marker]
    counts = {
        "stored as NaN": int((nan[:, is_marker]).sum()),
        "stored as exact (0,0,0)": int((zero[:, is_marker] & ~nan[:, is_marker]).sum()),
        "with residual < 0": int(negative[:, is_marker].sum()),
        "non-finite": int(inf[:, is_marker].sum()),
        f"beyond {FARTHEST_FILE_UNITS:g} file units": int(far[:, is_marker].sum()),
    }
    positional = np.flatnonzero(~kinetic)  # every such point, also those left never seen
    notes += far_note(far[:, positional], [labels[i] for i in positional])
    if m_missing.any():
        how = ", ".join(f"{n} {k}" for k, n in counts.items() if n)
        notes.append(
            f"gaps: {int(m_missing.sum())} of {m_missing.size} marker samples "
            f"({100.0 * m_missing.mean():.2f} %) not seen ({how}); set to NaN"
        )

    markers = xyz[:, is_marker]
    marker_labels = [labels[i] for i in np.flatnonzero(is_marker)]
    extra_idx = np.flatnonzero(is_extra)

    units = _string_param(params, "POINT", "UNITS")
    factor, unit_notes = resolve_length_scale(units, markers, str(p))
    notes += unit_notes
    if not unit_notes and factor != 1.0:
        notes.append(f"units: POINT:UNITS {units!r}, scaled by {factor:g} to metres")

    rotation, axis_notes = _up_rotation(params, markers * factor)
    notes += axis_notes
    world_from_file = factor * (rotation if rotation is not None else np.eye(3))
    markers = markers @ world_from_file.T
    extras = {labels[i]: xyz[:, i] @ world_from_file.T for i in extra_idx}
    if extras:
        notes.append(
            f"model outputs: {len(extras)} positional points (segment points, joint centres) "
            f"moved to extra_points: {listing(list(extras))}"
        )

    markers, marker_labels, dup_notes = _merge_duplicates(markers, marker_labels)
    notes += dup_notes

    rate, rate_notes = _frame_rate(p, listed_rate, header.rate)
    notes += rate_notes
    first, frame_notes = _first_frame(header)
    notes += frame_notes
    steps = np.arange(n_frames, dtype=np.int64)
    return Take(
        markers=np.ascontiguousarray(markers, dtype=np.float64),
        labels=tuple(marker_labels),
        rate=rate,
        frames=first + steps,
        times=steps / rate,
        extra_points=extras,
        notes=tuple(notes),
        source=str(p),
    )


FARTHEST_FILE_UNITS = 1e8
"""A coordinate past this, in the file's units, is no position (100 km in mm, 100 m in
micrometres): one marker at 1e30 among good ones had been taken for a unit problem, and a
take of such markers merged into one "duplicate" trajectory. Such samples are not seen."""


def far_note(far: NDArray[np.bool_], labels: Sequence[str]) -> list[str]:
    """The note naming the points of ``far`` (:func:`far_samples`), if any."""
    if not far.any():
        return []
    names = [labels[int(i)] for i in np.flatnonzero(far.any(axis=0))]
    return [
        f"positions: {int(far.sum())} samples of {listing(names)} lie beyond "
        f"{FARTHEST_FILE_UNITS:g} file units from the origin, no place in a capture volume "
        "in any unit; not seen"
    ]


def far_samples(xyz: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(T, N) samples with a coordinate past :data:`FARTHEST_FILE_UNITS` (NaN, inf aside)."""
    with np.errstate(invalid="ignore"):
        return np.asarray(
            (np.abs(xyz) > FARTHEST_FILE_UNITS).any(axis=2) & ~np.isinf(xyz).any(axis=2)
        )


def _frame_rate(p: Path, listed: float, stated: float | None) -> tuple[float, list[str]]:
    """The take's frame rate: ``POINT:RATE`` (``listed``, as C3D readers take it) unless it
    is not a capture rate (0, negative, NaN, or past ``MAX_RATE_HZ``: 1e9 Hz had been
    believed and the fit then called 720 frames too few), else the header's own word
    (``stated``); notes when the two disagree."""

    def plausible(r: float | None) -> bool:
        return r is not None and bool(np.isfinite(r)) and 0 < r <= MAX_RATE_HZ

    if plausible(listed):
        notes = []
        if stated is not None and plausible(stated) and abs(stated / listed - 1) > 1e-3:
            # ezc3d reports POINT:RATE as the header's rate too; the header's own word is
            # read here, so that a file edited in one place says so, not replay off speed
            notes.append(
                f"rate: the header says {stated:g} Hz but POINT:RATE {listed:g} Hz: "
                f"{listed:g} Hz used (the parameter, as C3D readers take it); check the "
                "take's frame rate"
            )
        return listed, notes
    if plausible(stated):
        assert stated is not None
        return stated, [
            f"rate: POINT:RATE {listed:g} Hz is not a capture rate; the header's {stated:g} Hz used"
        ]
    raise ReaderError(
        f"{p}: no frame rate a capture could have: POINT:RATE {listed:g} Hz, the header "
        f"{stated if stated is None else format(stated, 'g')} Hz (believed: above 0, at "
        f"most {MAX_RATE_HZ:g} Hz)"
    )


def _first_frame(header: RawHeader) -> tuple[int, list[str]]:
    """The take's first frame number counted from 0, as ezc3d numbers it, and notes.

    C3D counts frames from 1 (the header's first frame word), ezc3d and the take from 0, so a
    take cropped to start at frame 261 reads as ``frames[0] == 260``; a writer that counted
    from 0 stores 0 and reads as 0 too (not -1). The header word is 16 bits: a take that
    starts past frame 65535 has its true start only in ``TRIAL:ACTUAL_START_FIELD``. A TRIAL
    start that disagrees with a header that could hold it is stale (a tool cropped the take
    and rewrote only the header) and is not used.
    """
    stored = header.first_frame
    if header.trial_range is not None:
        start = header.trial_range[0]
        return start - 1, [
            f"frames: first frame {start} (counted from 1) from TRIAL:ACTUAL_START_FIELD; "
            f"the 16-bit header holds {stored}"
        ]
    notes = []
    if stored == 0:
        notes.append(
            "frames: the header's first frame is 0 (a writer counting from 0; C3D counts "
            "from 1); frames numbered from 0"
        )
    first = max(stored - 1, 0)
    trial = header.trial_start
    if trial is not None and max(trial - 1, 0) != first:
        notes.append(
            f"frames: TRIAL:ACTUAL_START_FIELD says the take starts at frame {trial}, the "
            f"header at {stored} (both counted from 1); kept the header's"
        )
    return first, notes


def classify_points(labels: Sequence[str], params: Mapping[str, Any]) -> NDArray[np.str_]:
    """Label each point "marker", "positional" (model point) or "kinetic" (angle, force ...).

    The parameter lists are authoritative when present; the name rules catch files whose
    writer dropped them, and TRC files, which have no lists (:func:`replay_tools.trc.read_trc`
    calls this with ``params`` empty).
    """
    listed_kinetic = {
        str(s).strip() for g in _KINETIC_GROUPS for s in (_param(params, "POINT", g) or [])
    }
    listed_positional = {
        str(s).strip() for g in _POSITIONAL_GROUPS for s in (_param(params, "POINT", g) or [])
    }
    listed_kinetic.discard("")
    listed_positional.discard("")
    kinds = np.full(len(labels), "marker", dtype="<U10")
    # name rules look past a "Subject:" prefix and a "#2" duplicate suffix
    bases = [s.split("#", 1)[0] for s in labels]
    names = [b.rsplit(":", 1)[-1] for b in bases]
    prefixes = [b.rsplit(":", 1)[0] if ":" in b else "" for b in bases]
    pig_count: dict[tuple[str, str], int] = {}
    for pre, nm in set(zip(prefixes, names, strict=True)):
        if _PIG_SEGMENT_POINT.match(nm):
            pig_count[(pre, nm[:-1])] = pig_count.get((pre, nm[:-1]), 0) + 1
    for i, (base, pre, name) in enumerate(zip(bases, prefixes, names, strict=True)):
        pig = (
            _PIG_SEGMENT_POINT.match(name) is not None
            and (
                name.endswith("O")  # the origin is the joint centre, often exported alone
                or pig_count.get((pre, name[:-1]), 0) >= _PIG_MIN_COMPANIONS
            )
        )
        if base in listed_kinetic or _KINETIC_OUTPUT.search(name):
            kinds[i] = "kinetic"
        elif base in listed_positional or pig or is_positional_output(base):
            kinds[i] = "positional"
    return kinds


def _up_rotation(
    params: Mapping[str, Any], markers: NDArray[np.float64]
) -> tuple[NDArray[np.float64] | None, list[str]]:
    """world_from_file rotation for a Y-up file (from ``POINT:Y_SCREEN``), and notes; from
    the motion (:func:`replay_tools.up_axis.infer_up`) when the file says nothing usable."""
    y_screen = _string_param(params, "POINT", "Y_SCREEN")
    if not y_screen:
        return infer_up(markers)
    key = y_screen.upper().replace(" ", "")
    key = key if key[:1] in "+-" else "+" + key
    if key == "+Z":
        return None, []
    if key in _UP_ROTATIONS:
        return _UP_ROTATIONS[key], [
            f"axes: POINT:Y_SCREEN is {y_screen!r} (Y up); rotated {'+' if key == '+Y' else '-'}"
            "90 deg about X to right-handed Z up"
        ]
    screen = f"axes: POINT:Y_SCREEN is {y_screen!r}; it describes a viewer's screen, not gravity"
    rotation, notes = infer_up(markers)
    if rotation is not None or notes:
        return rotation, [screen, *notes]
    return None, [
        f"{screen}, so the axes are kept as stored (Z up; the motion does not say otherwise)"
    ]


def _merge_duplicates(
    markers: NDArray[np.float64], labels: list[str]
) -> tuple[NDArray[np.float64], list[str], list[str]]:
    """Drop trajectories identical to an earlier one, filling the earlier one's gaps first."""
    dup = _duplicate_of(markers)
    if not (dup >= 0).any():
        return markers, labels, []
    notes = []
    for j in np.flatnonzero(dup >= 0):
        i = int(dup[j])
        fill = np.isnan(markers[:, i, 0]) & ~np.isnan(markers[:, j, 0])
        markers[fill, i] = markers[fill, j]
        extra = (
            f", {int(fill.sum())} of its samples filled gaps of {labels[i]!r}" if fill.any() else ""
        )
        notes.append(
            f"duplicates: {labels[j]!r} is identical to {labels[i]!r} wherever both are seen; "
            f"dropped{extra}"
        )
    keep = dup < 0
    return markers[:, keep], [s for s, k in zip(labels, keep, strict=True) if k], notes


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _check_labels(labels: Sequence[str], what: str) -> list[str]:
    out = [str(s) for s in labels]
    for s in out:
        if not s.strip() or s != s.strip():
            raise ValueError(f"{what} label {s!r} is empty or has surrounding whitespace")
    if len(set(out)) != len(out):
        repeated = sorted({s for s in out if out.count(s) > 1})
        raise ValueError(f"{what} labels repeat: {repeated}")
    return out


def write_c3d(
    path: str | os.PathLike[str],
    markers: ArrayLike,
    labels: Sequence[str],
    rate: float,
    first_frame: int = 0,
    extra_points: Mapping[str, ArrayLike] | None = None,
) -> None:
    """Write marker trajectories (and model points) to a float C3D in millimetres.

    Parameters
    ----------
    path : destination; written to a temporary file beside it and renamed, so a reader never
        sees half a file and a failed write leaves any old file intact.
    markers : (T, M, 3) metres, NaN where not seen. Missing samples are written as (0, 0, 0)
        with residual -1, the C3D way every reader understands.
    labels : M unique marker labels.
    rate : frame rate, Hz.
    first_frame : first frame number as ezc3d and :func:`read_c3d` number it (from 0; the
        header stores it as a 16-bit word, plus one). A take of more than 65535 frames, or
        one starting past the header's reach (a live recording numbered on for hours: at
        120 Hz frame 65535 comes after 9 minutes), also gets
        ``TRIAL:ACTUAL_START_FIELD``/``ACTUAL_END_FIELD``, the 32-bit frame range Vicon
        writes; the header then starts at frame 1 (``first_frame`` 0), so a reader that
        knows no TRIAL range still reads every frame.
    extra_points : label -> (T, 3) metres, positional model outputs. They are written after
        the markers and listed in ``POINT:MODELED`` so that :func:`read_c3d` returns them in
        ``extra_points`` again.

    Notes
    -----
    ``read_c3d(path)`` gives back the same arrays within float32 precision (about 1e-7
    relative), and the same samples seen and missing, except that a marker never seen is
    dropped (as the reader does for every file). A seen sample that would be stored as
    exactly (0, 0, 0), the gap marker of many writers, is moved 1e-41 m along X so that it
    still reads as seen.

    Raises
    ------
    ValueError
        Inconsistent shapes, repeated or empty labels, infinite values, bad rate or frame.
    """
    p = Path(path)
    xyz = np.asarray(markers, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.shape[0] == 0 or xyz.shape[1] == 0:
        raise ValueError(f"markers must be (T>0, M>0, 3), got {xyz.shape}")
    n_frames = xyz.shape[0]
    names = _check_labels(labels, "marker")
    if len(names) != xyz.shape[1]:
        raise ValueError(f"{xyz.shape[1]} marker columns but {len(names)} labels")
    extras = dict(extra_points or {})
    extra_names = _check_labels(list(extras), "extra point")
    clash = set(names) & set(extra_names)
    if clash:
        raise ValueError(f"extra point labels also used by markers: {sorted(clash)}")
    columns = [xyz]
    for name in extra_names:
        e = np.asarray(extras[name], dtype=np.float64)
        if e.shape != (n_frames, 3):
            raise ValueError(f"extra point {name!r} must be ({n_frames}, 3), got {e.shape}")
        columns.append(e[:, None, :])
    allxyz = np.concatenate(columns, axis=1)
    if np.isinf(allxyz).any():
        raise ValueError("positions must be finite or NaN (missing); got infinities")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be positive, got {rate}")
    if int(first_frame) != first_frame or not 0 <= first_frame < 2**32 - n_frames:
        raise ValueError(
            f"first_frame must be an integer from 0, the take ending before frame 2**32 "
            f"(C3D's 32-bit TRIAL range), got {first_frame}"
        )

    missing: NDArray[np.bool_] = np.asarray(np.isnan(allxyz).any(axis=2))
    mm = np.where(missing[..., None], 0.0, allxyz * 1000.0)
    at_origin = ~missing & (mm.astype(np.float32) == 0.0).all(axis=2)
    mm[at_origin, 0] = np.finfo(np.float32).tiny  # seen at the origin: not a gap
    n_all = allxyz.shape[1]
    pts = np.ones((4, n_all, n_frames))
    pts[:3] = mm.transpose(2, 1, 0)

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(names + extra_names)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    # Z up, said in the file: readers need not infer it from the motion (up_axis)
    c.add_parameter("POINT", "X_SCREEN", ["+X"])
    c.add_parameter("POINT", "Y_SCREEN", ["+Z"])
    if extra_names:
        c.add_parameter("POINT", "MODELED", extra_names)
    c["data"]["points"] = pts
    c["data"]["meta_points"]["residuals"] = np.where(missing, -1.0, 0.0).T[None]
    c["data"]["meta_points"]["camera_masks"] = np.zeros((7, n_all, n_frames), dtype=bool)
    past_header = first_frame >= MAX_HEADER_FRAME
    c["header"]["points"]["first_frame"] = 0 if past_header else int(first_frame)
    if n_frames > MAX_HEADER_FRAME or past_header:
        # The header and ezc3d's POINT:FRAMES are 16-bit and stop at 65535: Vicon's TRIAL
        # words (1-based, two unsigned 16-bit words, low first) carry the whole take.
        for name, frame in (
            ("ACTUAL_START_FIELD", int(first_frame) + 1),
            ("ACTUAL_END_FIELD", int(first_frame) + n_frames),
        ):
            c.add_parameter("TRIAL", name, [frame & 0xFFFF, frame >> 16])
            c["parameters"]["TRIAL"][name]["type"] = 2  # int16 words, as Vicon writes them

    if not p.parent.is_dir():
        raise FileNotFoundError(f"{p}: the directory {p.parent} does not exist")
    if p.is_dir():
        raise IsADirectoryError(f"{p} is a directory, not a file to write")
    # ezc3d appends ".c3d" to names without it, so the temporary name ends with it.
    tmp = p.with_name(f".{p.name}.{uuid.uuid4().hex[:8]}.tmp.c3d")
    try:
        c.write(str(tmp))
        if not tmp.is_file():  # ezc3d reports a failed open by writing nothing
            raise OSError(f"cannot write {p}: ezc3d could not create a file in {p.parent}")
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
