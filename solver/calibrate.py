"""The calibration solver: a skeleton from marker trajectories (steps 1-4 of the method).

Two faces on one implementation:

* batch: :func:`fit_skeleton` (and :func:`fit_with_report` for the per-stage report);
* incremental: :class:`IncrementalCalibrator`, fed chunk by chunk by the live service.
  ``partial_fit`` is cheap (it buffers and updates the pairwise-distance statistics of
  the frame samplings); ``refit`` runs the full pipeline on the buffered window and is
  meant to run in a worker; ``status`` says at any time what is known.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solver.clustering import Clustering, PairDistanceStats, cluster_markers, sample_frames
from solver.errors import BadInputError, NotIdentifiableError, TooFewFramesError
from solver.ik import to_skeleton_order
from solver.jointfit import (
    DISTANCE_WEIGHT,
    fill_nan_time,
    fit_free_joints,
    nan_centroid,
    pack_pairs,
)
from solver.preprocess import (
    SMOOTH_ABOVE_M,
    SMOOTH_S,
    check_labels,
    check_rate,
    drop_excursions,
    marker_noise,
    noisy_columns,
    rarely_seen_columns,
    smooth_tracks,
    trim_and_select,
    unlabelled_columns,
    validate_markers,
)
from solver.reassign import SKIN_M as SKIN_M_PLACE
from solver.reassign import Move, joint_line_moves, place_markers
from solver.refine import (
    BUNDLE_ITERATIONS,
    BUNDLE_MAX_NEAREST_M,
    RefineReport,
    farthest_joint_m,
    refine_skeleton,
)
from solver.rigid_skeleton import (
    Rounds,
    choose_rest_frame,
    fit_body_shape,
    joint_motion,
    joint_too_few_markers,
    locating_rounds,
    too_few_markers,
)
from solver.skeleton import Body, Bone, Joint, MarkerModel, Skeleton
from solver.subsample import evenly_spaced
from solver.topology import (
    PairScores,
    Tree,
    best_start_fit,
    fit_with_borrowed_points,
    rejoin_short_edges,
    relative_motion,
    score_pairs,
    spanning_forest,
)
from solver.warm_start import REFINE_ITERATIONS as WARM_ITERATIONS
from solver.warm_start import warm_start

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]
Progress = Callable[[str, float], None]
NOISY_FLOOR_M = 0.010  # noise floor above which one body means noise, not stillness
SPARE_COLUMNS = 16  # marker columns the calibration buffer holds beyond the labels known
LOCATED_SD_M = 0.008
"""A joint whose centre the fit leaves more uncertain than this (1 s.d., metres, in its
worst direction; across the axis for a hinge: see :func:`solver.bundle.joint_covariances`)
is reported not identifiable, however well it moved. The figure is a lower bound (frames
taken as independent, the model as right): the error measured is 2-6 times it. Measured
(2026-12-23): at most 1.5 mm on the synthetic human, occluded, ``two_per_limb``, chain
and two-subject cases (hinges 2-6 mm along their axes, which a slide convention fixes),
5.7 mm on the real-skin subject's seeds 0-12 (a wrist 9.6 mm off), 5.4 mm on the real
Plug-in Gait walk and 5.6 mm on the real 44-marker take; on the sparse case (one or two
markers a bone) 8.9-18 mm at hips and sternoclavicular joints 44-122 mm off, which had
been reported identifiable, and 24 mm at the real-skin seed 11's right knee, 162 mm off
(held by the bundle adjustment, which it no longer is since the reference shapes use 600
frames). Sparse seed 3's sternoclavicular joint, 79 mm off at 7.7 mm, slips under it."""
MAX_WINDOW_S = 600.0  # the buffer is allocated up front: 10 min of 100 markers at 1 kHz is 1.4 GB


@dataclass(frozen=True)
class FitSettings:
    """Solver settings. None of them describe the subject: bodies, tree and joints come
    out of the data."""

    n_samplings: int = 5
    sample_interval_s: float = 0.5
    topology_frames: int = 300
    refit_max_frames: int = 1200
    trim_frames: int = 2
    min_run_s: float = 0.5
    merge_factor: float = 2.5
    cluster_method: str = "rigid"
    reassign_rounds: int = 2
    use_unlabelled: bool = False  # fit Vicon's unlabelled ``*N`` trajectories too
    keep_noisy: bool = False  # fit markers far noisier than the rest too (noisy_columns)
    bundle_iterations: int = BUNDLE_ITERATIONS  # 0: the refinement's alternation only
    seed: int = 0


@dataclass
class FitReport:
    """What happened during a fit (``report.json``)."""

    stage_seconds: dict[str, float] = field(default_factory=dict)
    n_frames: int = 0
    rate: float = 0.0
    unused_markers: dict[str, str] = field(default_factory=dict)
    noise_floor_m: float = 0.0
    white_noise_m: float = 0.0  # the typical marker's, per axis (preprocess.marker_noise)
    smoothed_s: float = 0.0  # s.d. of the low-pass the tracks got; 0 when they needed none
    sampling_agreement: float = 1.0
    pair_scores_m: list[list[float]] = field(default_factory=list)
    cut_edges: list[tuple[str, str]] = field(default_factory=list)
    joints: list[dict[str, Any]] = field(default_factory=list)
    refinement: dict[str, Any] = field(default_factory=dict)
    reassigned: list[dict[str, Any]] = field(default_factory=list)
    excursions: dict[str, int] = field(default_factory=dict)  # label -> samples removed
    placed: list[dict[str, Any]] = field(default_factory=list)  # briefly seen markers

    def to_dict(self) -> dict[str, Any]:
        def clean(x: Any) -> Any:
            if isinstance(x, float):
                return x if np.isfinite(x) else None
            if isinstance(x, list | tuple):
                return [clean(v) for v in x]
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            return x

        return clean(
            {
                "stage_seconds": self.stage_seconds,
                "total_seconds": sum(self.stage_seconds.values()),
                "n_frames": self.n_frames,
                "rate": self.rate,
                "unused_markers": self.unused_markers,
                "excursions_removed": self.excursions,
                "noise_floor_m": self.noise_floor_m,
                "white_noise_m": self.white_noise_m,
                "smoothed_s": self.smoothed_s,
                "sampling_agreement": self.sampling_agreement,
                "pair_scores_m": self.pair_scores_m,
                "cut_edges": self.cut_edges,
                "joints": self.joints,
                "refinement": self.refinement,
                "reassigned": self.reassigned,
                "placed_after_fit": self.placed,
            }
        )


def _noop(stage: str, fraction: float) -> None:
    return None


def fit_skeleton(
    markers: Array,
    rate: float,
    labels: Sequence[str] | None = None,
    settings: FitSettings | None = None,
    progress: Progress | None = None,
) -> Skeleton:
    """Fit a skeleton to marker trajectories.

    Parameters
    ----------
    markers : (T, M, 3) float, metres, NaN where not seen.
    rate : frame rate, Hz.
    labels : M marker labels (default ``M000``...); they name the skeleton's markers only.
    settings : solver settings (:class:`FitSettings`).
    progress : optional ``callback(stage, fraction)``.

    Raises
    ------
    BadInputError : malformed arrays, NaN/inf misuse, wrong units.
    TooFewFramesError : too short a take, or too few usable markers.
    NotIdentifiableError : the performer did not move enough to find any joint.
    """
    return fit_with_report(markers, rate, labels, settings, progress)[0]


def fit_with_report(
    markers: Array,
    rate: float,
    labels: Sequence[str] | None = None,
    settings: FitSettings | None = None,
    progress: Progress | None = None,
) -> tuple[Skeleton, FitReport]:
    """:func:`fit_skeleton`, also returning the :class:`FitReport`."""
    settings = settings or FitSettings()
    progress = progress or _noop
    if labels is not None and not isinstance(labels, str | bytes | Sequence):
        try:  # a generator would be used up by the checks: a bare IndexError came out
            labels = list(labels)
        except TypeError:
            pass  # not iterable: validate_markers says what labels must be
    X = validate_markers(markers, rate, labels)
    labels = list(labels) if labels is not None else [f"M{i:03d}" for i in range(X.shape[1])]
    report = FitReport(n_frames=X.shape[0], rate=float(rate))
    t0 = time.perf_counter()
    X, removed = drop_excursions(X, rate)
    report.excursions = {labels[j]: n for j, n in removed.items()}
    exclude = {} if settings.use_unlabelled else unlabelled_columns(labels)
    # judged among the markers that will be fitted: hundreds of short ghost fragments
    # would otherwise be some markers' "steadiest partners"
    keep = np.array([j for j in range(X.shape[1]) if j not in exclude], np.intp)
    levels = marker_noise(X[:, keep]) if keep.size else None
    if levels is not None:
        report.white_noise_m = levels[1]
        if not settings.keep_noisy:
            noisy = noisy_columns(X[:, keep], levels)
            exclude = {**{int(keep[j]): why for j, why in noisy.items()}, **exclude}
    cleaned = trim_and_select(X, rate, settings.trim_frames, settings.min_run_s, exclude=exclude)
    report.unused_markers = {labels[j]: why for j, why in cleaned.unused.items()}
    if cleaned.used.size < 2:
        raise TooFewFramesError(
            "fewer than two markers are seen long enough to use "
            f"(set aside: {report.unused_markers})"
        )
    # markers seen too briefly to judge in step 1 are placed on the finished skeleton
    rare = rarely_seen_columns(cleaned.markers, rate)
    main = np.setdiff1d(np.arange(cleaned.used.size), rare)
    Y = cleaned.markers[:, main]
    if report.white_noise_m >= SMOOTH_ABOVE_M:
        smoothed = smooth_tracks(Y, rate)  # the same array back where the rate is too low
        report.smoothed_s = SMOOTH_S if smoothed is not Y else 0.0
        Y = smoothed
    used_labels = [labels[j] for j in cleaned.used[main]]
    report.stage_seconds["preprocess"] = time.perf_counter() - t0
    progress("clustering", 0.0)
    rng = np.random.default_rng(settings.seed)
    stats = []
    for _ in range(settings.n_samplings):
        st = PairDistanceStats(Y.shape[1])
        st.update(Y[sample_frames(len(Y), rate, rng, settings.sample_interval_s)])
        stats.append(st)
    skel = _fit_from_stats(Y, rate, used_labels, stats, settings, report, progress)
    if rare.size:
        t = time.perf_counter()
        skel = _place_rare(
            skel,
            to_skeleton_order(skel, Y, used_labels),
            cleaned.markers[:, rare],
            [labels[j] for j in cleaned.used[rare]],
            report,
        )
        _add_time(report, "reassignment", t)
    return skel, report


def _place_rare(
    skel: Skeleton, X: Array, E: Array, labels: list[str], report: FitReport
) -> Skeleton:
    """Briefly seen markers onto the fitted skeleton (:func:`solver.reassign.place_markers`);
    those it cannot place are reported unused, with the evidence."""
    skel, placements = place_markers(skel, X, E, labels, report.rate)
    share = 100.0 * np.isfinite(E).all(axis=2).mean(axis=0)
    for k, p in enumerate(placements):
        report.placed.append(
            {
                "marker": p.label,
                "body": p.body,
                "stillest_body": p.stillest,
                "seen_s": p.seen_s,
                "motion_m": p.motion_m,
                "runner_up": p.runner_up,
                "runner_up_motion_m": p.runner_up_m,
            }
        )
        if p.body is None:
            if p.stillest is None:
                why = "never seen on frames where the skeleton could be posed"
            elif p.motion_m > SKIN_M_PLACE:
                why = f"it moved {p.motion_m * 1e3:.0f} mm or more in every body's frame"
            else:
                why = (
                    f"it moved {p.motion_m * 1e3:.1f} mm in {p.stillest}'s frame and "
                    f"{p.runner_up_m * 1e3:.1f} mm in {p.runner_up}'s: its limb barely "
                    "moved while it was seen"
                )
            report.unused_markers[p.label] = (
                f"seen only {p.seen_s:.1f} s ({share[k]:.0f} % of the take), too briefly "
                f"to cluster, and not placed afterwards: {why}"
            )
    return skel


def _fit_from_stats(
    Y: Array,
    rate: float,
    labels: list[str],
    stats: list[PairDistanceStats],
    settings: FitSettings,
    report: FitReport,
    progress: Progress,
) -> Skeleton:
    t = time.perf_counter()
    clus = cluster_markers(stats, settings.cluster_method, settings.merge_factor)
    report.noise_floor_m = clus.floor
    report.sampling_agreement = clus.agreement
    report.stage_seconds["clustering"] = time.perf_counter() - t
    progress("topology", 0.2)
    bodies = [np.flatnonzero(clus.labels == k) for k in range(clus.labels.max() + 1)]
    if len(bodies) == 1 and clus.floor > NOISY_FLOOR_M:
        raise NotIdentifiableError(
            f"the markers are too noisy to tell rigid bodies apart: even the steadiest "
            f"pairs vary by {clus.floor * 1e3:.0f} mm (s.d.); check the capture's "
            "calibration and labelling (marker swaps), or filter the take",
            which=("all joints",),
        )
    if len(bodies) == 1:
        raise NotIdentifiableError(
            "all markers stayed rigid relative to each other: the performer did not move "
            "any joint. Record a range-of-motion take (move every joint through its range).",
            which=("all joints",),
        )
    skel = _fit_bodies(Y, labels, bodies, clus, settings, report, progress)
    # A second look at joint-line and soft-tissue markers in the skeleton's own frames
    # (solver.reassign); the fit is redone from step 2 when a marker changes body.
    for _ in range(settings.reassign_rounds):
        t = time.perf_counter()
        moves = joint_line_moves(skel, to_skeleton_order(skel, Y, labels))
        _add_time(report, "reassignment", t)
        if not moves:
            break
        report.reassigned.extend(
            {
                "marker": m.label,
                "from_body": m.from_body,
                "to_body": m.to_body,
                "from_motion_m": m.own_m,
                "to_motion_m": m.new_m,
            }
            for m in moves
        )
        bodies = _moved(skel, labels, moves)
        if len(bodies) == 1:
            break
        progress("topology", 0.5)
        skel = _fit_bodies(Y, labels, bodies, clus, settings, report, progress, prev=skel)
    progress("done", 1.0)
    return skel


def _add_time(report: FitReport, stage: str, since: float) -> None:
    """Stage times add up over the passes a reassignment causes."""
    report.stage_seconds[stage] = report.stage_seconds.get(stage, 0.0) + (
        time.perf_counter() - since
    )


def _moved(skel: Skeleton, labels: list[str], moves: list[Move]) -> list[IntArray]:
    """Bodies (column indices of ``labels``) after the moves; emptied bodies dropped."""
    col = {lab: i for i, lab in enumerate(labels)}
    where = {lab: skel.marker_map[lab].body for lab in skel.marker_labels}
    for m in moves:
        where[m.label] = m.to_body
    groups: dict[str, list[int]] = {}
    for lab in skel.marker_labels:
        groups.setdefault(where[lab], []).append(col[lab])
    return [np.array(sorted(g), np.intp) for g in groups.values() if g]


def _fit_bodies(
    Y: Array,
    labels: list[str],
    bodies: list[IntArray],
    clus: Clustering,
    settings: FitSettings,
    report: FitReport,
    progress: Progress,
    prev: Skeleton | None = None,
) -> Skeleton:
    """Steps 2-4 and the refinement for given bodies (index arrays into ``Y``'s columns).

    ``prev``, the skeleton of the pass before (when markers have just changed body), gives
    the refinement a second start (:mod:`solver.warm_start`); of the two refined, the one
    with the lower marker residual is kept.
    """
    t = time.perf_counter()
    T = Y.shape[0]
    ntop = min(T, settings.topology_frames)
    top_idx = evenly_spaced(T, ntop)
    scores = score_pairs(Y[top_idx], bodies)
    motion = relative_motion(clus.sd, bodies)
    tree = spanning_forest(scores, np.array([len(b) for b in bodies]), motion)
    tree = rejoin_short_edges(Y[top_idx], bodies, tree, scores)
    _add_time(report, "topology", t)
    progress("joints", 0.5)
    t = time.perf_counter()
    step = max(1, int(np.ceil(T / settings.refit_max_frames)))
    ref_idx = np.arange(0, T, step)
    Yr = Y[ref_idx]
    start = _interpolated_starts(scores, tree, top_idx, ref_idx, Yr, bodies)
    rounds = locating_rounds(list(tree.edges), [len(b) for b in bodies])
    joint_traj = _refit_joints(Yr, bodies, tree, rounds, step, start)
    _add_time(report, "joints", t)
    progress("rigid skeleton", 0.8)
    t = time.perf_counter()
    skel = _build_skeleton(
        Yr, labels, bodies, tree, rounds, joint_traj, scores, clus, report, ref_idx
    )
    _add_time(report, "rigid_skeleton", t)
    progress("refinement", 0.9)
    t = time.perf_counter()
    X = to_skeleton_order(skel, Y, labels)
    rate = report.rate or None
    fresh = skel
    skel, refined = refine_skeleton(fresh, X, rate=rate, n_bundle=settings.bundle_iterations)
    began, other_rms = "steps 2-4", float("nan")
    warm = None if prev is None else warm_start(fresh, prev)
    if warm is not None:  # see solver.warm_start: the previous pass's joints, refined too
        warm_skel, warm_rep = refine_skeleton(
            warm, X, rate=rate, n_bundle=settings.bundle_iterations, n_iter=WARM_ITERATIONS
        )
        if _better_start(warm_skel, warm_rep, skel, refined):
            other_rms = _kept_rms(refined)
            skel, refined, began = warm_skel, warm_rep, "previous pass"
        else:
            other_rms = _kept_rms(warm_rep)
    report.refinement = {
        "kept": refined.kept,
        "iterations": refined.iterations,
        "marker_rms_before_m": refined.rms_before_m,
        "marker_rms_after_m": refined.rms_after_m,
        "last_change_m": refined.last_change_m,
        "hinges_slid_m": refined.slid,
        "hinges_unslid_m": refined.unslid,
        "bundle_rms_m": refined.bundle_rms_m,
        "bundle_held": refined.bundle_held,
        "note": refined.reason,
        "start": began,
        "other_start_rms_m": other_rms,
    }
    skel = _with_uncertainty(skel, refined.joint_sd_m, report)
    skel = _unslid_not_identifiable(skel, set(refined.unslid), report)
    _add_time(report, "refinement", t)
    return skel


def _better_start(a: Skeleton, a_rep: RefineReport, b: Skeleton, b_rep: RefineReport) -> bool:
    """Whether refinement result ``a`` is to be kept over ``b``: the lower marker RMS,
    unless only one of them puts a joint further than :data:`BUNDLE_MAX_NEAREST_M` from
    every marker of its two bodies, which no real joint is.

    Why: on a hinge the centre is free along the axis, and one start can run it far along
    while fitting the markers a little better. On real-skin seed 11, once its split thigh
    was whole, the previous pass's start refined to 4.30 mm against the fresh start's
    4.77 mm, with a knee 42 cm from its markers (38 cm from the truth: too far for the
    hinge slide to bring back); the fresh start's joints were all within 12 cm.
    """
    far_a = farthest_joint_m(a) > BUNDLE_MAX_NEAREST_M
    far_b = farthest_joint_m(b) > BUNDLE_MAX_NEAREST_M
    if far_a != far_b:
        return far_b
    return _kept_rms(a_rep) < _kept_rms(b_rep)


def _kept_rms(rep: RefineReport) -> float:
    """The marker RMS of what a refinement returned: its own, or step 4's it fell back to."""
    return rep.rms_after_m if rep.kept else rep.rms_before_m


def _with_uncertainty(
    skel: Skeleton, sd: dict[str, tuple[float, float, float]], report: FitReport
) -> Skeleton:
    """Each joint's uncertainty from the bundle adjustment (``sd``: joint -> standard
    deviations along the principal directions, largest first), and joints the fit leaves
    looser than :data:`LOCATED_SD_M` marked not identifiable, in ``skel`` and in
    ``report.joints``. A hinge is judged across its axis: its slide along it is a
    convention of this solver (set midway between its neighbours), not a finding.

    Why here and not from marker counts alone: the same two plus two markers locate
    ``two_per_limb``'s knees within 3-4 mm below a four-marker pelvis, and leave the
    sparse case's hips 10 cm off above a chain of one-marker bodies; only the whole fit
    knows which.
    """
    entry = {j["name"]: j for j in report.joints}
    joints = []
    for j in skel.joints:  # a loop over joints
        e = entry.get(j.name)
        if j.name not in sd:
            if e is not None:
                e["uncertainty_m"], e["loosely_located"] = None, False
            joints.append(j)
            continue
        s = sd[j.name]
        unc = float(min(s[1] if j.hinge_axis is not None else s[0], 1e3))
        loose = unc > LOCATED_SD_M
        if e is not None:
            e["uncertainty_m"] = unc
            e["loosely_located"] = bool(loose and e["identifiable"])
            if loose and e["identifiable"]:
                e["identifiable"] = False
                e["why_not_identifiable"] = (
                    f"located only to {unc * 1e3:.0f} mm (1 s.d.): the markers of its "
                    "bodies and of those around them leave it free to move"
                )
        joints.append(replace(j, uncertainty=unc, identifiable=j.identifiable and not loose))
    return replace(skel, joints=tuple(joints))


def _unslid_not_identifiable(skel: Skeleton, unslid: set[str], report: FitReport) -> Skeleton:
    """The joints whose hinge slide was undone (:data:`solver.refine.SLIDE_WORSE`) marked
    not identifiable, in ``skel`` and in ``report.joints``, and located only loosely (as
    :func:`_with_uncertainty` marks them): it moved enough, and more of the same motion
    will not pin it, so the live calibration does not wait for it to converge.

    Why: such a joint turned as a hinge, which leaves its centre free along the axis; the
    slide that sets it there by convention was undone because the axis was not the one
    the child turned about, so along the axis the centre is wherever noise left it, and
    the bundle adjustment's bound, which takes the model as right, does not show it.
    Measured (2026-12-24): on real-skin seed 19 the left elbow, undone, was 64 mm off and
    reported identifiable at 2.1 mm (1 s.d.); over the 79 fits of the second look's
    sweep the only other undone slide, a knee of a fit with five edges missing (real-skin
    seed 5 at 1.3 m), 144 mm off, was already not identifiable (28 mm).
    """
    if not unslid:
        return skel
    undone = "its hinge slide moved markers and was undone"
    for e in report.joints:  # a loop over joints
        if e["name"] not in unslid:
            continue
        if e["identifiable"]:
            e["identifiable"], e["loosely_located"] = False, True  # more motion won't help
            e["why_not_identifiable"] = (
                "it turned as a hinge, which leaves its centre free along the axis, and "
                f"{undone}: along the axis it is where the fit left it"
            )
        else:
            e["why_not_identifiable"] = "; ".join(
                filter(None, (e.get("why_not_identifiable"), undone))
            )
    joints = tuple(replace(j, identifiable=False) if j.name in unslid else j for j in skel.joints)
    return replace(skel, joints=joints)


def _interpolated_starts(
    scores: PairScores,
    tree: Tree,
    top_idx: IntArray,
    ref_idx: IntArray,
    Yr: Array,
    bodies: list[IntArray],
) -> Array | None:
    """Each tree joint's topology-stage trajectory, interpolated onto the refit frames.

    The topology stage already solved every candidate joint on a frame subsample; carried
    over in time it is a start next to the answer, so the refit needs one run instead of
    a run per start. Frames that fit left undetermined (NaN: one or two markers seen) are
    bridged from their neighbours; a joint it never determined (a pair of two one-marker
    bodies) starts at the midpoint of its bodies' centroids in the refit frames ``Yr``,
    as the topology fit's own first start did.
    """
    out = []
    for p, c in tree.edges:
        key = (min(p, c), max(p, c))
        traj = scores.centres.get(key)
        if traj is None:
            return None
        seen = np.isfinite(traj).all(axis=1)
        if not seen.any():
            halves = [fill_nan_time(nan_centroid(Yr[:, bodies[b]])) for b in (p, c)]
            out.append(0.5 * (halves[0] + halves[1]))
            continue
        t_seen, c_seen = top_idx[seen], traj[seen]
        out.append(np.stack([np.interp(ref_idx, t_seen, c_seen[:, k]) for k in range(3)], 1))
    return np.stack(out) if out else None


def _refit_joints(
    Y: Array,
    bodies: list[IntArray],
    tree: Tree,
    rounds: Rounds,
    step: int = 1,
    start: Array | None = None,
) -> dict[tuple[int, int], Array]:
    """Step 3: refit every tree joint on (nearly) all frames; returns (F, 3) per edge.

    ``Y`` holds every ``step``-th frame. The smoothness pull towards neighbouring frames
    is a second difference, whose bias grows with the square of the frame spacing, so
    its weight shrinks as ``1 / step**2``. ``start`` (E, F, 3), when given, is the one
    start used (see :func:`_interpolated_starts`); otherwise two starts are tried.
    """
    if not tree.edges:
        return {}
    pairs = list(tree.edges)
    smooth = 0.3 / step**2
    if start is not None:
        groups = [np.concatenate([bodies[a], bodies[b]]) for a, b in pairs]
        X, W, _ = pack_pairs(Y, groups)
        # from one start the result must not depend on where the subsample grid fell
        # (refits of a sliding window have to agree): see REFIT_ITERATIONS
        centres = fit_free_joints(
            X,
            W,
            start,
            n_iter=REFIT_ITERATIONS,
            smooth=smooth,
            distance_weight=REFIT_DISTANCE_WEIGHT,
        ).centres
    else:
        centres, _, _, _, _ = best_start_fit(
            Y, bodies, pairs, starts="both", smooth=smooth, distance_weight=REFIT_DISTANCE_WEIGHT
        )
    out = {e: centres[k] for k, e in enumerate(pairs)}
    _place_from_joint_above(Y, bodies, pairs, rounds, out, smooth)
    return out


def _place_from_joint_above(
    Y: Array,
    bodies: list[IntArray],
    pairs: list[tuple[int, int]],
    rounds: Rounds,
    out: dict[tuple[int, int], Array],
    smooth: float,
) -> None:
    """Refit, in place, the joints too short of markers to be located on their own, with
    the trajectory of the parent body's located proximal joint as one more point of the
    parent (:func:`solver.rigid_skeleton.locating_rounds`), one round after another.

    Four points leave one constraint per frame, so such a joint is placed, not located
    (it stays not identifiable), but its trajectory is now rigid on the parent, and the
    parent's shape and both neighbours follow: on a synthetic one-marker thigh the hip
    went from 23.5 to 2.9 mm and the ankle from 41.1 to 4.8 mm, while the knee itself
    stays 14 cm off (was 18). On the Plug-in Gait walk (``RTHI`` alone) the right knee
    went from 134 to 100 mm off PiG's and the hip from 52 to 35 mm.
    """
    for this in rounds[1:]:
        centres, _, _, _, _ = fit_with_borrowed_points(
            Y,
            bodies,
            [pairs[k] for k, _ in this],
            [pairs[k][0] for k, _ in this],  # the parent carries its proximal joint
            [out[pairs[h[0]]] for _, h in this],
            starts="both",
            smooth=smooth,
            distance_weight=REFIT_DISTANCE_WEIGHT,
            n_iter=REFIT_ITERATIONS,
        )
        for (k, _), c in zip(this, centres, strict=True):
            out[pairs[k]] = c


REFIT_DISTANCE_WEIGHT = DISTANCE_WEIGHT
REFIT_ITERATIONS = 20
"""Gauss-Newton iterations of the step-3 refit. The loop never meets its own stopping test
here (a few ill-seen frames keep wandering), so this is its cost: 40 took 1.2 s of a 60 s
human fit, 20 take 0.6 s. Measured on human seeds 0-3 and occluded seeds 0-1, 20 against
40: median joint error 3.2-5.3 mm against 3.2-5.6, worst joints within 0.6 mm either way,
and fits of consecutive 12-23 s prefixes agree (the live convergence test) with both."""


def _build_skeleton(
    Y: Array,
    labels: list[str],
    bodies: list[IntArray],
    tree: Tree,
    rounds: Rounds,
    joint_traj: dict[tuple[int, int], Array],
    scores: PairScores,
    clus: Clustering,
    report: FitReport,
    frame_index: IntArray,
) -> Skeleton:
    """Step 4 and the document: body shapes, offsets, bones, joint identifiability."""
    order = [int(b) for b in tree.order]
    name_of = {b: f"b{k}" for k, b in enumerate(order)}
    rest = choose_rest_frame(Y)
    edges = list(tree.edges)
    eidx = {e: k for k, e in enumerate(edges)}
    shapes = {}
    for b in order:
        mine = [e for e in edges if b in e]
        jt = (
            np.stack([joint_traj[e] for e in mine], axis=1)
            if mine
            else np.zeros((Y.shape[0], 0, 3))
        )
        prox = next((eidx[e] for e in mine if e[1] == b), None)
        shapes[b] = fit_body_shape(Y[:, bodies[b]], jt, tuple(eidx[e] for e in mine), prox, rest)
    out_bodies = []
    out_markers: list[tuple[str, MarkerModel]] = []
    for b in order:
        sh = shapes[b]
        p = int(tree.parent[b])
        mk = tuple(labels[i] for i in bodies[b])
        out_bodies.append(
            Body(
                name=name_of[b],
                parent=None if p < 0 else name_of[p],
                markers=mk,
                rest_position=tuple(map(float, sh.origin_world_rest)),  # type: ignore[arg-type]
            )
        )
        for k, lab in enumerate(mk):
            out_markers.append(
                (
                    lab,
                    MarkerModel(
                        name_of[b],
                        tuple(map(float, sh.marker_offsets[k])),  # type: ignore[arg-type]
                        float(sh.marker_sd[k]),
                    ),
                )
            )
    out_joints = []
    report.joints = []
    # joints short of markers that step 3 placed from the located joint above them
    placed_from = {k: h for r in rounds[1:] for k, h in r}
    for p, c in edges:
        k = eidx[(p, c)]
        ps, cs = shapes[p], shapes[c]
        off_p = ps.joint_offsets[ps.joint_ids.index(k)]
        off_c = cs.joint_offsets[cs.joint_ids.index(k)]
        mot = joint_motion(
            ps.R,
            ps.ok,
            cs.R,
            cs.ok,
            joint_traj[(p, c)],
            Y[:, bodies[c]],
            Y[:, bodies[p]],
            ps.R[int(np.flatnonzero(ps.ok)[0])] if ps.ok.any() else np.eye(3),
        )
        resid = float(scores.rms[p, c])
        name = f"{name_of[p]}-{name_of[c]}"
        short = too_few_markers(len(bodies[p]), len(bodies[c]))
        if short and k in placed_from:
            above = edges[placed_from[k][0]]
            short += (
                f"; placed from the joint above it ({_jname(above, name_of)}) as a fourth "
                "point, which leaves one constraint per frame"
            )
        located = mot.identifiable and not short
        why_not = short or (
            "" if mot.identifiable else f"barely moved ({mot.primary_deg:.1f} deg of swing)"
        )
        out_joints.append(
            Joint(
                name=name,
                parent=name_of[p],
                child=name_of[c],
                offset_in_parent=tuple(map(float, off_p)),  # type: ignore[arg-type]
                offset_in_child=tuple(map(float, off_c)),  # type: ignore[arg-type]
                residual=resid,
                identifiable=located,
                coverage=mot.coverage,
                hinge_axis=None if mot.hinge_axis is None else tuple(map(float, mot.hinge_axis)),  # type: ignore[arg-type]
            )
        )
        report.joints.append(
            {
                "name": name,
                "residual_m": resid,
                "score_m": float(scores.score[p, c]),
                "identifiable": located,
                "why_not_identifiable": why_not,
                "coverage": mot.coverage,
                "primary_spread_deg": mot.primary_deg,
                "secondary_spread_deg": mot.secondary_deg,
                "hinge": mot.hinge_axis is not None,
            }
        )
    # Bones: median over frames of joint-to-joint distances on each body.
    bones = []
    for b in order:
        touching = [e for e in edges if b in e]
        proximal_edges = [e for e in touching if e[1] == b]
        distal_edges = [e for e in touching if e[0] == b]
        if proximal_edges:
            first = proximal_edges[0]
        elif len(distal_edges) >= 2:  # the root: bones run from its first distal joint
            first, distal_edges = distal_edges[0], distal_edges[1:]
        else:
            continue
        for e in distal_edges:
            d = np.linalg.norm(joint_traj[e] - joint_traj[first], axis=1)
            bones.append(
                Bone(name_of[b], _jname(first, name_of), _jname(e, name_of), float(np.nanmedian(d)))
            )
    report.cut_edges = [(name_of[a], name_of[b]) for a, b in tree.cut]
    report.pair_scores_m = [[float(scores.score[a, b]) for b in order] for a in order]
    return Skeleton(
        bodies=tuple(out_bodies),
        joints=tuple(out_joints),
        markers=tuple(out_markers),
        bones=tuple(bones),
        rest_frame=int(frame_index[rest]),
        info=(("unused_markers", dict(report.unused_markers)),),
    )


def _jname(e: tuple[int, int], name_of: dict[int, str]) -> str:
    return f"{name_of[e[0]]}-{name_of[e[1]]}"


# ---------------------------------------------------------------------- incremental
@dataclass(frozen=True)
class JointStatus:
    """One joint as the calibrator sees it. ``marker_limited``: its two bodies carry too
    few markers for any motion to locate it; ``loosely_located``: it moved, but the fit
    locates it only loosely (:data:`LOCATED_SD_M`). More movement helps neither."""

    name: str
    identified: bool
    coverage: float
    residual: float
    marker_limited: bool = False
    loosely_located: bool = False


@dataclass(frozen=True)
class CalibrationStatus:
    """What the incremental calibrator knows right now."""

    frames_seen: int
    seconds_seen: float
    bodies_found: int
    joints: tuple[JointStatus, ...]
    converged: bool
    progress: float
    message: str


class IncrementalCalibrator:
    """Calibrate from a live stream (scikit-learn style: settings in ``__init__``).

    ``partial_fit(chunk)`` buffers up to ``window_s`` seconds and updates the sampled
    pairwise statistics (cheap); ``refit()`` runs steps 1-4 on the window (heavy: call it
    from a worker); ``status()`` reports progress; ``skeleton_`` is the latest fit.
    Convergence: two consecutive refits with the same bodies and tree, every joint
    identified, and the joint geometry steady within ``tolerance_m`` (see
    :func:`_same_fit`).
    """

    def __init__(
        self,
        labels: Sequence[str],
        rate: float,
        window_s: float = 60.0,
        settings: FitSettings | None = None,
        tolerance_m: float = 0.004,
        min_seconds: float = 5.0,
    ) -> None:
        self.labels = check_labels(labels)
        if len(self.labels) < 2:
            raise BadInputError(f"a skeleton needs at least two markers; got {len(self.labels)}")
        self.rate = check_rate(rate)
        w = float(window_s) if isinstance(window_s, int | float | np.number) else float("nan")
        if not 0 < w <= MAX_WINDOW_S:  # also refuses NaN
            raise BadInputError(
                f"calibration window must be 0-{MAX_WINDOW_S:g} s, got {window_s!r}"
            )
        self.window = max(1, int(w * self.rate))
        self.settings = settings or FitSettings()
        self.tolerance_m = tolerance_m
        self.min_seconds = min_seconds
        M = len(self.labels)
        # A ring of the newest ``window`` frames, with spare marker columns (kept NaN) for
        # labels a live source names later: ``partial_fit`` runs on the service's event
        # loop, where shifting a full 60 s window (9 MB at 120 Hz, 53 markers) on every
        # chunk, or copying it for every new label, would stall the stream.
        self._buf = np.full((max(self.window, 1), M + SPARE_COLUMNS, 3), np.nan)
        self._head = 0  # ring index of the oldest frame held
        self._n = 0  # frames held in the buffer
        self.frames_seen_ = 0
        self._rng = np.random.default_rng(self.settings.seed)
        self._stats = [PairDistanceStats(M) for _ in range(self.settings.n_samplings)]
        step = max(1.0, self.settings.sample_interval_s * self.rate / 4)
        self._step = step
        self._next = self._rng.uniform(0, step, size=self.settings.n_samplings)
        self.skeleton_: Skeleton | None = None
        self.report_: FitReport | None = None
        self._history: list[Skeleton] = []
        self.converged_ = False

    def partial_fit(self, chunk: Array) -> IncrementalCalibrator:
        """Add frames ``(F, M, 3)`` (metres, NaN = not seen) in this calibrator's label order."""
        try:
            chunk = np.asarray(chunk, np.float64)
        except (TypeError, ValueError) as exc:
            raise BadInputError(
                f"chunk must be a numeric (frames, markers, 3) array: {exc}"
            ) from exc
        if chunk.ndim == 2:
            chunk = chunk[None]
        if chunk.ndim != 3 or chunk.shape[1:] != (len(self.labels), 3):
            raise BadInputError(f"chunk must be (frames, {len(self.labels)}, 3), got {chunk.shape}")
        chunk = np.where(np.isfinite(chunk), chunk, np.nan)
        F = chunk.shape[0]
        start = self.frames_seen_
        # sampled frames for each sampling: a jittered schedule carried across chunks
        for k, st in enumerate(self._stats):
            idx = []
            while self._next[k] < start + F:
                idx.append(int(self._next[k]) - start)
                self._next[k] += self._step * self._rng.uniform(0.6, 1.4)
            if idx:
                st.update(chunk[np.clip(idx, 0, F - 1)])
        # the ring keeps the newest ``window`` frames
        W = len(self._buf)
        keep = chunk[-W:]
        pos = (self._head + self._n + np.arange(F - len(keep), F)) % W
        self._buf[pos, : len(self.labels)] = keep
        over = max(0, self._n + F - W)
        self._head = (self._head + over) % W
        self._n = min(W, self._n + F)
        self.frames_seen_ += F
        return self

    def add_labels(self, labels: Sequence[str]) -> IncrementalCalibrator:
        """Also calibrate these markers from now on (their earlier frames count as not
        seen). A live source may name only the markers it sees, so the first frame need
        not list every marker. Not while a :meth:`refit` of this calibrator runs."""
        new = check_labels(labels)
        known = set(self.labels)
        again = sorted(lab for lab in new if lab in known)
        if again:
            raise BadInputError(f"markers already calibrated: {again[:5]}")
        if not new:
            return self
        k = len(new)
        need = len(self.labels) + k
        if need > self._buf.shape[1]:  # out of spare columns: grow by half at least
            wider = np.full((len(self._buf), max(need, self._buf.shape[1] * 3 // 2), 3), np.nan)
            wider[:, : len(self.labels)] = self._buf[:, : len(self.labels)]
            self._buf = wider
        for st in self._stats:
            st.grow(k)
        self.labels = [*self.labels, *new]
        return self

    def window_frames(self) -> Array:
        """The buffered frames, oldest first, as a new (frames, markers, 3) array."""
        idx = (self._head + np.arange(self._n)) % len(self._buf)
        return self._buf[idx, : len(self.labels)]

    def refit(self) -> Skeleton:
        """Run the full fit on the buffered window (heavy; call from a worker)."""
        if self._n / self.rate < self.min_seconds:
            raise TooFewFramesError(
                f"{self._n / self.rate:.1f} s buffered; need {self.min_seconds:g} s to fit"
            )
        X = self.window_frames()
        skel, report = fit_with_report(X, self.rate, self.labels, self.settings)
        prev, prev_report = self.skeleton_, self.report_
        self.skeleton_ = skel
        self.report_ = report
        loose_prev = _loosely_located(prev_report) if prev_report is not None else frozenset()
        self.converged_ = prev is not None and _same_fit(
            prev, skel, self.tolerance_m, loose_prev, _loosely_located(report)
        )
        return skel

    def status(self) -> CalibrationStatus:
        secs = self.frames_seen_ / self.rate
        bodies = 0
        if self.skeleton_ is not None:
            # the fit's bodies: cleaned of swaps, noisy and unlabelled markers, and
            # reassigned, where the running statistics below are none of these
            bodies = len(self.skeleton_.bodies)
        elif self.frames_seen_ > 0 and all(st.n.max() >= 8 for st in self._stats):
            try:
                bodies = int(cluster_markers(self._stats).labels.max() + 1)
            except Exception:
                bodies = 0
        joints: tuple[JointStatus, ...] = ()
        if self.skeleton_ is not None:
            sk = self.skeleton_
            loose_now = _loosely_located(self.report_) if self.report_ is not None else frozenset()
            joints = tuple(
                JointStatus(
                    j.name,
                    j.identifiable,
                    j.coverage,
                    j.residual,
                    _marker_limited(sk, j),
                    j.name in loose_now,
                )
                for j in sk.joints
            )
        cover = np.mean([j.coverage for j in joints]) if joints else 0.0
        progress = (
            float(min(1.0, 0.5 * min(1.0, secs / max(self.min_seconds, 1e-9)) * 0.2 + 0.8 * cover))
            if joints
            else min(0.2, secs / 60)
        )
        if self.converged_:
            progress = 1.0
        missing = [
            j.name
            for j in joints
            if (not j.identified or j.coverage < 1.0)
            and not (j.marker_limited or j.loosely_located)
        ]
        limited = [j.name for j in joints if j.marker_limited]
        loose = [j.name for j in joints if j.loosely_located]
        if self.converged_:
            msg = "fit converged"
        elif not joints:
            msg = "collecting motion: move every joint"
        elif missing:
            msg = "keep moving: " + ", ".join(missing[:6]) + (" ..." if len(missing) > 6 else "")
        else:
            msg = "all joints identified; confirming the fit"
        if limited:
            msg += (
                "; too few markers to locate "
                + ", ".join(limited[:6])
                + (" ..." if len(limited) > 6 else "")
            )
        if loose:
            msg += (
                "; the markers pin down only loosely "
                + ", ".join(loose[:6])
                + (" ..." if len(loose) > 6 else "")
            )
        return CalibrationStatus(
            frames_seen=self.frames_seen_,
            seconds_seen=secs,
            bodies_found=bodies,
            joints=joints,
            converged=self.converged_,
            progress=progress,
            message=msg,
        )

    def reset(self) -> IncrementalCalibrator:
        """Forget everything (``recalibrate``)."""
        fresh = IncrementalCalibrator(
            self.labels,
            self.rate,
            self.window / self.rate,
            self.settings,
            self.tolerance_m,
            self.min_seconds,
        )
        self.__dict__.update(fresh.__dict__)
        return self


def _loosely_located(report: FitReport) -> frozenset[str]:
    """Joints that moved enough but that the fit located only loosely (see
    :func:`_with_uncertainty`): more of the same motion will not pin them."""
    return frozenset(j["name"] for j in report.joints if j.get("loosely_located"))


def _same_fit(
    a: Skeleton,
    b: Skeleton,
    tol: float,
    loose_a: frozenset[str] = frozenset(),
    loose_b: frozenset[str] = frozenset(),
) -> bool:
    """Has the fit stopped changing between two refits?

    Same bodies (marker sets) and tree, every joint identified in both (bar those too
    short of markers, or located loosely by the fit, ``loose_a`` / ``loose_b``: no
    motion is missing for them, so they must not hold the fit back), and the joint
    geometry steady: the median change over joints within ``tol`` and the 90th
    percentile within ``3 * tol``. A single weakly fixed joint (a hinge centre that can
    slide along its axis) may still wander; it is reported per joint instead of holding
    the whole skeleton back. Geometry is compared through distances from each joint to
    the markers of its two bodies, which do not depend on which rest frame each fit
    picked (offsets do).
    """
    if len(a.bodies) != len(b.bodies) or len(a.joints) != len(b.joints):
        return False
    ka = {frozenset(x.markers): x for x in a.bodies}
    kb = {frozenset(x.markers): x for x in b.bodies}
    if set(ka) != set(kb):
        return False
    name_map = {ka[k].name: kb[k].name for k in ka}
    # joints as unordered body pairs: a refit may root the same tree elsewhere
    jb = {frozenset((j.parent, j.child)): j for j in b.joints}
    changes = []
    for j in a.joints:
        other = jb.get(frozenset((name_map[j.parent], name_map[j.child])))
        if other is None:
            return False
        if _marker_limited(a, j) or j.name in loose_a or other.name in loose_b:
            continue  # no motion missing (too few markers, or the fit's own looseness)
        if not (j.identifiable and other.identifiable):
            return False
        da = _joint_marker_distances(a, j)
        db = _joint_marker_distances(b, other)
        d = [da[body] - db[name_map[body]] for body in da]
        changes.append(float(np.max(np.abs(np.concatenate(d)))))
    if not changes:
        return True
    return float(np.median(changes)) <= tol and float(np.percentile(changes, 90)) <= 3 * tol


def _marker_limited(s: Skeleton, j: Joint) -> bool:
    """True when the joint's two bodies carry too few markers to locate it."""
    return bool(joint_too_few_markers(s, j))


def _joint_marker_distances(s: Skeleton, j: Joint) -> dict[str, Array]:
    """Body name -> distances from joint ``j`` to that body's markers (sorted labels)."""
    mm = s.marker_map
    out = {}
    for body, off in ((j.parent, j.offset_in_parent), (j.child, j.offset_in_child)):
        labels = sorted(s.bodies[s.body_index[body]].markers)
        out[body] = np.array([np.linalg.norm(np.subtract(mm[m].offset, off)) for m in labels])
    return out


__all__ = [
    "CalibrationStatus",
    "FitReport",
    "FitSettings",
    "IncrementalCalibrator",
    "JointStatus",
    "fit_skeleton",
    "fit_with_report",
]
