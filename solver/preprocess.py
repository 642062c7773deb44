"""Input checks and cleaning before any fitting.

Bad input must produce an error naming the problem, never a traceback or a silently
wrong skeleton. Labelling systems are least reliable at the ends of each visible stretch
of a marker, so those frames are trimmed, and markers never seen for half a second in a
row are set aside (reported, not used), as are unlabelled trajectories.
"""

from __future__ import annotations

import numbers
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d, minimum_filter1d

from solver.errors import BadInputError, TooFewFramesError
from solver.subsample import evenly_spaced

Array = NDArray[np.float64]

MIN_SECONDS = 2.0
MIN_FRAMES = 60


MAX_RATE_HZ = 20_000.0
"""Fastest frame rate believed: optical systems reach a few kHz at reduced resolution. A
rate of 1e9 Hz (a header field written as nanoseconds) had been believed, and the fit
then blamed the take: "720 frames (0.00 s) are too few", or asked for 90 TiB."""


def check_rate(rate: object) -> float:
    """The frame rate as a float; any real number type (rates read from file headers are
    often numpy scalars), finite, positive and at most :data:`MAX_RATE_HZ`."""
    if isinstance(rate, bool) or not isinstance(rate, numbers.Real):
        raise BadInputError(f"frame rate must be a positive number of Hz, got {rate!r}")
    r = float(rate)
    if not (np.isfinite(r) and r > 0):
        raise BadInputError(f"frame rate must be a positive number of Hz, got {rate!r}")
    if r > MAX_RATE_HZ:
        raise BadInputError(
            f"frame rate {r:g} Hz is not a capture rate (optical systems run at most a few "
            f"kHz; at most {MAX_RATE_HZ:g} Hz is believed): check the take's rate"
        )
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


FARTHEST_M = 1e6
"""A sample farther than this from the origin is no position in a capture volume, in any
unit a take could be in (1000 km in metres, 1 km in millimetres, which the unit check then
names): one marker at 1e30 among good ones had been called millimetres ("divide by
1000")."""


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
    far = seen & (np.abs(np.where(seen[..., None], X, 0.0)).max(axis=2) > FARTHEST_M)
    if far.any():
        cols = np.flatnonzero(far.any(axis=0))
        names = [str(labels[j]) if labels is not None else f"column {j}" for j in cols[:5]]
        raise BadInputError(
            f"{int(far.sum())} samples of {len(cols)} markers ({', '.join(names)}"
            f"{' ...' if len(cols) > 5 else ''}) lie more than {FARTHEST_M:g} m from the "
            f"origin (up to {float(np.abs(X[far]).max()):.3g}): no capture volume is that "
            "large; positions must be in metres, NaN where not seen"
        )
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
            f"markers span only {spread * 1000:.3g} mm per frame: check the units "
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


UNLABELLED = re.compile(r"^(\*\d+|unlabell?ed[ _:\-]?\d+)$", re.IGNORECASE)
"""The names systems give an unlabelled trajectory: Vicon's ``*113``, OptiTrack Motive's
``Unlabeled 1234`` (also with ``:``/``_``). A fragment the labeller could not name,
numbered per take, which may be a ghost, a stray reflection or pieces of several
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


RARE_FRACTION = 0.25
RARE_S = 15.0
"""A marker seen in less than a quarter of the take *and* for less than 15 s in all is
judged apart (:func:`rarely_seen_columns`). Step 1 compares each pair over the frames
where both were seen; a marker seen briefly has its pairs judged on one moment of the
take, and a moment in which its limb was still makes it rigid with every neighbour. On
numediart's rolling take two markers seen 2.4 s (18 %) each joined a one-marker thigh,
and that thigh became the parent of the shank and the foot. 15 s is more than any
calibration motion leaves a limb still; a quarter keeps long takes' brief markers in."""


def rarely_seen_columns(Y: Array, rate: float) -> NDArray[np.intp]:
    """Columns of ``Y`` (T, K, 3) seen too briefly to take part in step 1 (see
    :data:`RARE_FRACTION`). None when fewer than four markers would be left: a take of
    brief markers only is all there is."""
    T = Y.shape[0]
    if T == 0:
        return np.zeros(0, np.intp)
    n_seen = np.isfinite(Y).all(axis=2).sum(axis=0)
    rare = np.flatnonzero((n_seen < RARE_FRACTION * T) & (n_seen < RARE_S * rate))
    return rare if Y.shape[1] - rare.size >= 4 else np.zeros(0, np.intp)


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


JUMP_ACCEL = 400.0
"""Acceleration (m/s^2) beyond which a marker's step from its straight-line prediction is a
labelling error, not motion: 40 g, several times a hand's impact; at 120 Hz, 2.8 cm."""

JUMP_NOISE_FACTOR = 10.0
"""...and at least this many times the marker's median prediction error, so camera noise
(2 mm noise: 5 mm median) never trips it at high frame rates."""

MAX_EXCURSION_S = 2.0
"""A marker that jumps away and jumps (or drops out) again within this time spent the
stretch between on the wrong marker: a label swap or a ghost."""

LONG_EXCURSION_S = 10.0
"""Up to this long, such a stretch goes too when its distances to the marker's partners
are far from usual (:data:`LONG_DEV_M`, and three times the kept piece's): three 5 s
swaps in the 60 s human gave ARI 0.87 and a joint 262 mm off."""

LONG_DEV_M = 0.05
"""How far from the usual partner distances a stretch longer than :data:`MAX_EXCURSION_S`
must be to go. Partners are not always rigid: rolling on the floor, an acromion's
steadiest partners were a knee and a foot, and a 3.3 s stretch at 33 mm was posture, not
a swap (numediart); swapped markers are usually decimetres apart."""


RUN_DEV_M = 0.03  # a short run this far from the usual partner distances is not the marker
PARTNERS = 3  # steadiest partners a marker's samples are checked against
PARTNER_FRAMES = 400  # frames the steadiness of each pair is judged on


def drop_excursions(X: Array, rate: float) -> tuple[Array, dict[int, int]]:
    """Remove label swaps and ghost spikes: stretches a marker spends somewhere it cannot
    have moved to. Returns the cleaned copy and, per column, the samples removed.

    Why: the method's first statistic is the standard deviation of pairwise distances, and a
    1 s swap between two markers half a metre apart adds 60-130 mm to every deviation of
    both markers: three such swaps in a 60 s take broke clusters, tree and joints (ARI
    0.89, joints 30 mm). A swap shows in time as a jump out and a jump back (or into a
    gap): each sample is compared with the straight line through its two predecessors,
    and a step beyond both :data:`JUMP_ACCEL` and :data:`JUMP_NOISE_FACTOR` times the
    marker's median step is a jump. A stretch between jumps (or between a jump and a gap)
    shorter than :data:`MAX_EXCURSION_S` that is not where the marker keeps its usual
    distances to its partners goes (see :func:`_excursion_mask`). Samples a system held
    at a marker's last position go first (:func:`_drop_held`).
    """
    T, M, _ = X.shape
    out, removed = _drop_held(X)
    if T < 3:
        return out, removed
    X = out
    pred = 2.0 * X[1:-1] - X[:-2]  # prediction of frames 2..T-1
    err = np.linalg.norm(X[2:] - pred, axis=2)  # (T-2, M), NaN where any of the 3 unseen
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a column never seen 3 in a row
        typical = np.nanmedian(err, axis=0)
    thr = np.maximum(JUMP_ACCEL / rate**2, JUMP_NOISE_FACTOR * np.nan_to_num(typical, nan=0.0))
    jump = np.zeros((T, M), bool)
    jump[2:] = err > thr[None, :]
    seen = np.all(np.isfinite(X), axis=2)
    horizon = round(MAX_EXCURSION_S * rate)
    long_horizon = round(LONG_EXCURSION_S * rate)
    for m in map(int, np.flatnonzero(jump.any(axis=0))):  # the few markers that jumped
        mask = _excursion_mask(
            seen[:, m], jump[:, m], horizon, _partner_deviation(X, m), long_horizon
        )
        if mask.any():
            out[mask, m] = np.nan
            removed[m] = removed.get(m, 0) + int(mask.sum())
    for m, mask in _relabelled_runs(out, long_horizon).items():
        out[mask, m] = np.nan
        removed[m] = removed.get(m, 0) + int(mask.sum())
    return out, removed


RELABEL_MADS = 12.0
"""A run (between gaps, or a gap and the take's end) whose distance to one of the marker's
steadiest partners sits this many median absolute deviations of that pair (about 8 s.d.)
and :data:`LONG_DEV_M` from its usual value, while staying within a tenth of that offset
of its own level, came back under the wrong label: a rigid cluster of markers identified
the wrong way round after an occlusion keeps its distances but swaps them. Seen on
numediart (rolling): after a gap 0.9 s before the end two markers of the right thigh's
four-marker cluster return swapped, 59-61 mm off one mate and steady within 0.4-0.9 mm,
which made most of the 18.7 mm s.d. that split the cluster. Posture shifts stay within a
few MADs of their pair (the same take's acromion, 55 mm from the sternum for 3.3 s, is
8.5 MADs)."""


def nanmedian0(a: Array) -> Array:
    """Median over axis 0 ignoring NaN (NaN where a column has none), by one sort:
    ``np.nanmedian`` goes column by column in Python when NaNs are present."""
    srt = np.sort(a, axis=0)  # NaN sort last
    n = np.isfinite(a).sum(axis=0)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[None], axis=0)[0]
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0)[None], axis=0)[0]
    out = 0.5 * (lo + hi)
    out[n == 0] = np.nan
    return np.asarray(out)


def _relabelled_runs(X: Array, long_horizon: int) -> dict[int, NDArray[np.bool_]]:
    """Per column, the samples of runs that came back under the wrong label (see
    :data:`RELABEL_MADS`): runs up to ``long_horizon`` samples and up to half of the
    marker's samples (the rest must say what is usual).

    Cheap where nothing is wrong: the steadiest partners of every candidate come from one
    batched computation (:func:`_pair_steadiness`), and a marker whose distances never
    leave their usual value by :data:`LONG_DEV_M` is passed over before any run is looked
    at.
    """
    T, M, _ = X.shape
    seen = np.all(np.isfinite(X), axis=2)
    out: dict[int, NDArray[np.bool_]] = {}
    cand: dict[int, list[tuple[int, int]]] = {}
    for m in range(M):  # a loop over markers: their runs
        starts, ends = _runs(seen[:, m])
        if starts.size < 2:
            continue  # one run: nothing else says what is usual
        total = int(seen[:, m].sum())
        short = [
            (int(a), int(b))
            for a, b in zip(starts, ends, strict=True)
            if b - a <= long_horizon and 2 * (b - a) <= total
        ]
        if short:
            cand[m] = short
    if not cand or M < 2:
        return out
    rows = np.fromiter(cand, np.intp)
    med_all, mad_all = _pair_steadiness(X, rows)
    for k, (m, short) in enumerate(cand.items()):  # the few markers with runs between gaps
        best, med, mad = _steadiest(med_all[k], mad_all[k])
        if best.size == 0:
            continue
        coarse = np.linalg.norm(X[::3, best] - X[::3, m : m + 1], axis=2)
        if not np.any(np.abs(coarse - med) > LONG_DEV_M):
            continue  # never 5 cm from usual (every third frame: runs are longer)
        d = np.linalg.norm(X[:, best] - X[:, m : m + 1], axis=2)  # (T, P)
        dev = np.abs(d - med)
        mask = np.zeros(T, bool)
        for a, b in short:
            if not np.any(dev[a:b] > LONG_DEV_M):
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                level = np.nanmedian(d[a:b], axis=0)
                spread = np.nanmedian(np.abs(d[a:b] - level), axis=0)
            off = np.abs(level - med)
            bad = (off > np.maximum(LONG_DEV_M, RELABEL_MADS * mad)) & (spread < 0.1 * off)
            if np.any(bad & np.isfinite(off)):
                mask[a:b] = True
        if mask.any():
            out[m] = mask & seen[:, m]
    return out


def _excursion_mask(
    seen: NDArray[np.bool_],
    jump: NDArray[np.bool_],
    horizon: int,
    deviation: Array,
    long_horizon: int = 0,
) -> NDArray[np.bool_]:
    """(T,) samples of one marker to drop, given where it was seen, where it jumped and
    how far it was, sample by sample, from its usual distances to its partners.

    Jumps cut each visible run into pieces (the samples flagged within two frames of each
    other are one jump: the straight line through a wrong sample is wrong too). In a run
    with jumps, the piece whose distances to the marker's steadiest partners stay nearest
    their usual values is the marker itself (the longest, where none can be compared);
    any other piece no longer than ``horizon`` samples is an excursion onto another marker
    and goes, whichever end of the run it is at (a swap may begin before the marker came
    into view or outlast it).
    A longer piece, up to ``long_horizon`` samples, goes only when it is far from the
    usual distances (:data:`LONG_DEV_M` and three times the kept piece's deviation);
    longer still, it stays: a lone spurious jump in fast motion costs only its own samples.
    A run with no jump (both ends hidden by gaps) goes when its distances are three times
    further from usual than the marker's median and :data:`RUN_DEV_M` (up to ``horizon``
    samples) or :data:`LONG_DEV_M` (up to ``long_horizon``) away.
    """
    mask = jump.copy()
    starts, ends = _runs(seen)
    t_jump = np.flatnonzero(jump)
    usual = _nanmedian_or_inf(deviation)
    for a, b in zip(starts, ends, strict=True):  # loop over the runs of this marker
        inside = t_jump[(t_jump >= a) & (t_jump < b)]
        if inside.size == 0:
            # a short run between two gaps can be all excursion (a swap that the gaps
            # hid both ends of): it goes when it is far from the marker's usual distances
            dev = _nanmedian_or_inf(deviation[a:b])
            if np.isfinite(dev) and (
                (b - a <= horizon and dev > max(3.0 * usual, RUN_DEV_M))
                or (b - a <= long_horizon and dev > max(3.0 * usual, LONG_DEV_M))
            ):
                mask[a:b] = True
            continue
        # pieces: between consecutive jump events (an event = flags <= 2 frames apart)
        brk = np.flatnonzero(np.diff(inside) > 2)
        ev_start = np.concatenate([[inside[0]], inside[brk + 1]])
        ev_end = np.concatenate([inside[brk], [inside[-1]]]) + 1
        lo = np.concatenate([[a], ev_end])
        hi = np.concatenate([ev_start, [b]])
        length = np.maximum(hi - lo, 0)
        # the piece where the marker keeps its usual distances to its steadiest partners
        score = np.array([_nanmedian_or_inf(deviation[lo[k] : hi[k]]) for k in range(length.size)])
        keep = int(np.argmin(score)) if np.isfinite(score).any() else int(np.argmax(length))
        other = np.arange(length.size) != keep
        far = score > max(3.0 * score[keep], LONG_DEV_M)  # inf: never compared, stays
        far &= np.isfinite(score)
        drop = other & ((length <= horizon) | ((length <= long_horizon) & far))
        for k in np.flatnonzero(drop):
            mask[lo[k] : hi[k]] = True
    return mask & seen


def _partner_deviation(X: Array, m: int) -> Array:
    """(T,) median over marker ``m``'s steadiest partners of how far each sample's distance
    to them is from its usual (median) value; NaN where none is seen.

    Steadiness is the median absolute deviation of the pair's distance over a frame
    subsample: a swap covers a few per cent of the frames, which a median ignores.
    """
    T = X.shape[0]
    best, med = _steadiest_partners(X, m)
    if best.size == 0:
        return np.full(T, np.nan)
    d = np.linalg.norm(X[:, best] - X[:, m : m + 1], axis=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.asarray(np.nanmedian(np.abs(d - med), axis=1), np.float64)


def _steadiest_partners(X: Array, m: int) -> tuple[NDArray[np.intp], Array]:
    """Columns of the :data:`PARTNERS` markers whose distance to ``m`` varies least (median
    absolute deviation over a frame subsample, which a few per cent of swapped or held
    samples cannot move), and those distances' medians."""
    med, mad = _pair_steadiness(X, np.array([m], np.intp))
    best, med_best, _ = _steadiest(med[0], mad[0])
    return best, med_best


def _pair_steadiness(X: Array, rows: NDArray[np.intp]) -> tuple[Array, Array]:
    """(n, M) median and median absolute deviation of the distance from each marker in
    ``rows`` to every marker, over :data:`PARTNER_FRAMES` frames (inf MAD for itself and
    for pairs never seen together). Distances in the Gram form, medians by one sort
    (:func:`nanmedian0`): no (F, n, M, 3) array, no column-by-column ``nanmedian``."""
    T = X.shape[0]
    idx = evenly_spaced(T, PARTNER_FRAMES)
    P = X[idx]  # (F, M, 3)
    sq = (P * P).sum(axis=2)
    gram = P[:, rows] @ P.transpose(0, 2, 1)  # (F, n, M)
    sub = np.sqrt(np.maximum(sq[:, rows, None] + sq[:, None, :] - 2.0 * gram, 0.0))
    med = nanmedian0(sub)
    mad = nanmedian0(np.abs(sub - med))
    mad[~np.isfinite(mad)] = np.inf
    mad[np.arange(rows.size), rows] = np.inf
    return med, mad


def _steadiest(med: Array, mad: Array) -> tuple[NDArray[np.intp], Array, Array]:
    """The :data:`PARTNERS` columns of least ``mad`` (finite only), with their ``med`` and
    ``mad``, from one row of :func:`_pair_steadiness`."""
    best = np.argsort(mad)[: min(PARTNERS, mad.size - 1)]
    best = best[np.isfinite(mad[best])].astype(np.intp)
    return best, med[best], mad[best]


def _nanmedian_or_inf(x: Array) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("inf")


HELD_FRAMES = 4
"""A marker repeating the very same position this many frames in a row, while its
steadiest partners move away from it by more than :data:`HELD_MOVE_M`, is being held by
the capture system (some live streams hold the last known position through an
occlusion). Repeats alone are not enough: files quantised to 0.1-0.15 mm repeat a still
marker's position exactly (the jointloc takes' feet)."""

HELD_MOVE_M = 0.005
"""How far (metres) the partners must move from a repeated sample for it to be held."""


def _drop_held(X: Array) -> tuple[Array, dict[int, int]]:
    """NaN the repeats of a held marker (the first sample of the run is its last real
    position and stays)."""
    out = X.copy()
    removed: dict[int, int] = {}
    if X.shape[0] < HELD_FRAMES:
        return out, removed
    same = np.zeros(X.shape[:2], bool)
    same[1:] = np.all(X[1:] == X[:-1], axis=2)  # NaN never equals: gaps are not repeats
    runs = _run_lengths(same)
    cand = same & (runs >= HELD_FRAMES - 1)
    for m in map(int, np.flatnonzero(cand.any(axis=0))):  # the few markers with repeats
        partners, _ = _steadiest_partners(X, m)
        if partners.size == 0:
            continue
        d = np.linalg.norm(X[:, partners] - X[:, m : m + 1], axis=2)  # (T, P)
        starts, ends = _runs(cand[:, m])
        held = np.zeros(X.shape[0], bool)
        for a, b in zip(starts, ends, strict=True):  # loop over runs of repeats
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                moved = np.nanmedian(np.abs(d[a:b] - d[a - 1]), axis=1)  # vs the last real one
            if np.nanmax(moved, initial=0.0) > HELD_MOVE_M:
                held[a:b] = True
        if held.any():
            out[held, m] = np.nan
            removed[m] = int(held.sum())
    return out, removed


def _runs(mask: NDArray[np.bool_]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Starts and (exclusive) ends of the runs of True in a 1-D mask."""
    padded = np.concatenate([[False], mask, [False]])
    starts = np.flatnonzero(~padded[:-1] & padded[1:])
    ends = np.flatnonzero(padded[:-1] & ~padded[1:])
    return starts, ends


NOISE_FACTOR = 3.5
"""A marker whose frame-to-frame noise is this many times the take's typical noise is set
aside (:func:`noisy_columns`)..."""

NOISE_EXCESS_M = 0.002
"""...when it is also this much (metres, s.d.) above it: filtered exports have 0.05-0.1 mm
of noise, where a marker five times noisier is still harmless."""

NOISE_TRIPLETS = 400  # runs of three consecutive frames the noise is measured on
_HALF_NORMAL_MEDIAN = 0.6745  # median of |N(0, 1)|


def marker_noise(X: Array) -> tuple[Array, float] | None:
    """Each marker's white noise (per-axis s.d., metres; NaN where not measurable) and the
    take's typical marker's; None when fewer than three markers can be measured.

    How: motion must not count as noise (a hand at 30 Hz moves centimetres between frames
    with accelerations that a still pelvis does not have), so the measure is the second
    difference in time of the *distance* to the marker's steadiest partners, which does
    not move when a rigid body does. For a pair with white noise ``s_a, s_b`` (per axis)
    its median absolute value is ``0.6745 * sqrt(6 (s_a² + s_b²))``; the marker's own
    variance is the median over its partners of ``s_a² + s_b²`` less the typical marker's
    (half the median pair's).
    """
    T, M, _ = X.shape
    if T < 3 or M < 3:
        return None
    # triplets of consecutive frames spread over the take
    mid = np.unique(np.linspace(1, T - 2, min(T - 2, NOISE_TRIPLETS)).astype(np.intp))
    frames = X[np.stack([mid - 1, mid, mid + 1], axis=1)]  # (K, 3, M, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames with no marker seen
        c = frames[:, 1] - np.nanmean(frames[:, 1], axis=1, keepdims=True)  # small numbers
    sq = np.einsum("kmi,kmi->km", c, c)
    gram = np.einsum("kmi,kni->kmn", c, c)  # |a-b|² = |a|² + |b|² - 2ab: no (K,M,M,3) array
    d = np.sqrt(np.maximum(sq[:, :, None] + sq[:, None, :] - 2.0 * gram, 0.0))  # (K, M, M)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pairs never seen together
        spread = np.nanstd(d, axis=0)  # runs after drop_excursions: no swaps left to skew it
    spread[np.arange(M), np.arange(M)] = np.inf
    spread[~np.isfinite(spread)] = np.inf
    best = np.argsort(spread, axis=1)[:, :PARTNERS]  # (M, P) steadiest partners
    ok = np.isfinite(np.take_along_axis(spread, best, axis=1))
    dp = np.linalg.norm(frames[:, :, best] - frames[:, :, :, None], axis=-1)  # (K, 3, M, P)
    acc = np.abs(dp[:, 2] - 2.0 * dp[:, 1] + dp[:, 0])  # NaN where any of the three unseen
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        v = (np.nanmedian(acc, axis=0) / (_HALF_NORMAL_MEDIAN * np.sqrt(6.0))) ** 2  # (M, P)
        own_pairs = np.nanmedian(np.where(ok, v, np.nan), axis=1)  # (M,) s_m² + a partner's
    known = np.isfinite(own_pairs)
    if known.sum() < 3:
        return None
    typical_var = 0.5 * float(np.median(own_pairs[known]))
    own = np.sqrt(np.maximum(own_pairs - typical_var, 0.0))
    typical = np.sqrt(typical_var)
    return np.where(known, own, np.nan), typical


def noisy_columns(X: Array, levels: tuple[Array, float] | None = None) -> dict[int, str]:
    """Columns whose noise is far above the take's typical noise, with why; none when
    fewer than two markers would be left.

    Why: one marker with 4 mm of white noise among markers with 1 mm splits off as a body
    of its own, and the joint fitted to it put the hip 110 mm off (synthetic human, seed
    0; 3 mm was harmless). Such a marker (a loose marker, one seen by a badly calibrated
    camera) is not part of any rigid body the data can show, so it is set aside and
    reported rather than fitted. The measure is :func:`marker_noise` (``levels``, when the
    caller has it already).
    """
    M = X.shape[1]
    if levels is None:
        levels = marker_noise(X)
    if levels is None:
        return {}
    own, typical = levels
    known = np.isfinite(own)
    noisy = known & (own > NOISE_FACTOR * typical) & (own - typical > NOISE_EXCESS_M)
    if M - int(noisy.sum()) < 2:
        return {}
    return {
        int(j): (
            f"too noisy: {own[j] * 1e3:.1f} mm frame-to-frame noise against "
            f"{typical * 1e3:.1f} mm typical (a loose marker or a badly calibrated camera)"
        )
        for j in np.flatnonzero(noisy)
    }


SMOOTH_S = 0.015
"""Gaussian s.d. (seconds) of the low-pass applied to the tracks the fit uses
(:func:`smooth_tracks`)."""
SMOOTH_ABOVE_M = 0.0012
"""Tracks are smoothed when the take's typical marker has this much white noise (per
axis) or more. Measured on the real 44-marker take with white noise added (and 10 % of
its samples lost in bursts): unsmoothed, 1.0 mm changed nothing and 1.5 mm merged the
hips with the torso and hung an arm from the head; smoothed, 2 and 3 mm changed nothing.
Below the threshold the low-pass is left out because it is not free: it shrinks the
fastest moments, and on 1 mm synthetic takes it moved single soft-tissue markers between
one-marker bodies (real-skin case) and lumbar and thigh edges (sparse case). The real
takes here have 0.02-0.09 mm (their systems filter already)."""


def smooth_tracks(X: Array, rate: float, sigma_s: float = SMOOTH_S) -> Array:
    """A zero-phase Gaussian low-pass of every track, where its whole window is seen.

    Why: camera noise is white, a body's motion is not. Every step of the method measures
    how a distance *varies*, and white noise adds to that variance on every pair: with
    2 mm of it the real 44-marker take's hips merged with its torso and two limbs hung
    from the wrong bodies. A 15 ms Gaussian keeps 89 % of a 5 Hz movement and removes
    60 % of white noise's s.d. at 120 Hz

    Samples whose window (2.5 s.d. either side) is not fully seen are left as they are: a
    one-sided average next to a gap lags behind a moving marker (12 mm at 1 m/s).
    """
    sig = sigma_s * rate
    if sig < 0.5 or X.shape[0] < 3:
        return X
    half = max(1, int(np.ceil(2.5 * sig)))
    seen = np.all(np.isfinite(X), axis=2)
    whole = minimum_filter1d(seen.astype(np.uint8), 2 * half + 1, axis=0, mode="constant")
    filled = np.where(seen[..., None], X, 0.0)
    smooth = gaussian_filter1d(filled, sig, axis=0, mode="constant", truncate=half / sig)
    return np.where(whole.astype(bool)[..., None], smooth, X)
