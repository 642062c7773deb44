"""Input checks and cleaning before any fitting.

Bad input must produce an error naming the problem, never a traceback or a silently
wrong skeleton. Labelling systems are least reliable at the ends of each visible stretch
of a marker, so those frames are trimmed, and markers never seen for half a second in a
row are set aside (reported, not used), as are unlabelled trajectories.
"""

from __future__ import annotations

import numbers
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.errors import BadInputError, TooFewFramesError

Array = NDArray[np.float64]

MIN_SECONDS = 2.0
MIN_FRAMES = 60


def check_rate(rate: object) -> float:
    """The frame rate as a float; any real number type (rates read from file headers are
    often numpy scalars), finite and positive."""
    if isinstance(rate, bool) or not isinstance(rate, numbers.Real):
        raise BadInputError(f"frame rate must be a positive number of Hz, got {rate!r}")
    r = float(rate)
    if not (np.isfinite(r) and r > 0):
        raise BadInputError(f"frame rate must be a positive number of Hz, got {rate!r}")
    return r


def check_labels(labels: Sequence[object]) -> list[str]:
    """Marker labels: strings, each naming one column (a label twice would merge two
    trajectories into one marker of the skeleton)."""
    out = []
    for k, lab in enumerate(labels):
        if not isinstance(lab, str):
            raise BadInputError(f"marker label {k} must be a string, got {lab!r}")
        out.append(lab)
    uniq, counts = np.unique(np.array(out, dtype=object), return_counts=True)
    twice = sorted(str(u) for u in uniq[counts > 1])
    if twice:
        raise BadInputError(
            f"marker labels must be unique; used for more than one column: {twice[:5]}"
        )
    return out


def validate_markers(markers: object, rate: float, labels: object = None) -> Array:
    """Check shape, dtype, finiteness, units and length; return a float64 copy.

    Raises :class:`BadInputError` or :class:`TooFewFramesError` with an actionable message.
    """
    rate = check_rate(rate)
    if labels is not None:
        labels = check_labels(labels)  # type: ignore[arg-type]
    try:
        X = np.array(markers, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"markers must be a numeric (T, M, 3) array: {exc}") from exc
    if X.ndim != 3 or X.shape[2] != 3:
        raise BadInputError(f"markers must have shape (frames, markers, 3); got {X.shape}")
    if np.isinf(X).any():
        n = int(np.isinf(X).any(axis=2).sum())
        raise BadInputError(
            f"markers contain {n} infinite samples; use NaN for markers that were not seen"
        )
    T, M, _ = X.shape
    if labels is not None and len(labels) != M:
        raise BadInputError(f"{len(labels)} labels for {M} marker columns")
    if M < 2:
        raise BadInputError(f"a skeleton needs at least two markers; this take has {M}")
    need = max(MIN_FRAMES, int(MIN_SECONDS * rate))
    if T < need:
        raise TooFewFramesError(
            f"{T} frames ({T / rate:.2f} s at {rate:g} Hz) are too few to calibrate; "
            f"need at least {need} ({need / rate:.1f} s) of the performer moving"
        )
    seen = np.all(np.isfinite(X), axis=2)
    if not seen.any():
        raise BadInputError("no marker is ever seen in this take (all samples missing)")
    X[~seen] = np.nan
    # Units: a capture volume spans metres. Per-frame extents of thousands of "metres" are
    # millimetres; extents of a few thousandths are kilometres or a broken export.
    Xs = X[seen.any(axis=1)]  # frames with something seen (a take may start empty)
    ext = np.nanmax(Xs, axis=1) - np.nanmin(Xs, axis=1)
    spread = float(np.median(ext.max(axis=1)))
    if spread > 50.0:
        # a person spans 0.3-2.5 m: 30-250 units in cm, 300-2500 in mm
        unit = "centimetres (divide by 100)" if spread < 280.0 else "millimetres (divide by 1000)"
        raise BadInputError(
            f"markers span {spread:.0f} units per frame: these look like {unit}; "
            "positions must be in metres"
        )
    if np.isfinite(spread) and M >= 3 and spread < 0.01:
        raise BadInputError(
            f"markers span only {spread * 1000:.2f} mm per frame: check the units "
            "(positions must be in metres) or whether the export is broken"
        )
    return X


@dataclass(frozen=True)
class Cleaned:
    """Markers ready for fitting."""

    markers: Array  # (T, K, 3) the usable markers, trimmed
    used: NDArray[np.intp]  # (K,) their column indices in the input
    unused: dict[int, str]  # column -> why it was set aside


SHORT_GAP_S = 0.02
"""Gaps up to this long (2 frames at 120 Hz) are flicker: a marker that drops out for a
frame or two is not at the edge of an occlusion (whose first and last samples are often
poorly reconstructed), so they neither trim their neighbours nor end a run. Measured on
the occluded human (bursts from 0.05 s): 0.05 s here took its worst joint from 12.6 to
18.6 mm on seed 1, 0.02 s left it at 12.6."""


UNLABELLED = re.compile(r"^\*\d+$")
"""Vicon's name for an unlabelled trajectory (``*113``): a fragment the labeller could not
name, numbered per take, which may be a ghost, a stray reflection or pieces of several
markers: not an identity a skeleton can be built on (or tracked by, take after take)."""


def unlabelled_columns(labels: Sequence[str]) -> dict[int, str]:
    """Columns to set aside as unlabelled trajectories; none when fewer than two labelled
    markers would be left (an unlabelled take is all there is)."""
    out = {j: "unlabelled trajectory" for j, lab in enumerate(labels) if UNLABELLED.match(lab)}
    return out if len(labels) - len(out) >= 2 else {}


def trim_and_select(
    X: Array,
    rate: float,
    trim: int = 2,
    min_run_s: float = 0.5,
    short_gap_s: float = SHORT_GAP_S,
    exclude: Mapping[int, str] | None = None,
) -> Cleaned:
    """Trim ``trim`` frames on both sides of every gap longer than ``short_gap_s``; set
    aside markers never seen for ``min_run_s`` in a row (short gaps do not break a row)
    and the columns in ``exclude`` (column -> why).

    Why: samples next to an occlusion are often half-reconstructed (a marker re-entering a
    camera's view), while a marker that flickers (10 % of frames dropped one at a time, as
    some systems do) is as good as a steady one and must not be set aside for it.
    """
    seen = np.all(np.isfinite(X), axis=2)
    gap = _run_lengths(~seen)
    long_gap = gap > max(0, round(short_gap_s * rate))
    near = long_gap.copy()
    for k in range(1, trim + 1):  # loop over the trim width, not over frames
        near[k:] |= long_gap[:-k]
        near[:-k] |= long_gap[k:]
    keep = seen & ~near
    # a run is any stretch not at an occlusion (``near`` covers the long gaps themselves)
    longest = _run_lengths(~near).max(axis=0, initial=0)
    need = max(3, int(min_run_s * rate))
    unused: dict[int, str] = dict(exclude or {})
    for j in np.flatnonzero(~seen.any(axis=0)):
        unused.setdefault(int(j), "never seen")
    for j in np.flatnonzero(seen.any(axis=0) & (longest < need)):
        unused.setdefault(int(j), f"never seen for {min_run_s:g} s in a row")
    used = np.array([j for j in range(X.shape[1]) if j not in unused], np.intp)
    Y = np.where(keep[..., None], X, np.nan)[:, used]
    return Cleaned(Y, used, unused)


def _run_lengths(mask: NDArray[np.bool_]) -> NDArray[np.intp]:
    """(T, M): for each True cell the length of the run of True it belongs to, else 0."""
    T, M = mask.shape
    out = np.zeros((T, M), np.intp)
    padded = np.zeros((T + 2, M), np.int8)
    padded[1:-1] = mask
    d = np.diff(padded, axis=0)
    sr, sc = np.nonzero(d.T == 1)  # column-major: runs of one column in time order
    _, ec = np.nonzero(d.T == -1)
    lengths = ec - sc
    if lengths.size == 0:
        return out
    # fill each run with its length: one repeat over all runs, no loop
    cols = np.repeat(sr, lengths)
    starts = np.repeat(sc, lengths)
    offs = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    out[starts + offs, cols] = np.repeat(lengths, lengths)
    return out
