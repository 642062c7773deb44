"""Step 4, refined: the rigid skeleton adjusted to every marker of every body at once.

Theory of operation
-------------------
The method's steps 1-3 never use body rotations, which is what lets them work with one or
two markers on a bone; step 4 then projects the joints and markers onto a rigid skeleton
body by body. Body by body is where accuracy is lost: a thigh's three skin markers lie
close to one line, so its own rigid frame is poorly determined about that line, and the
knee located in that frame moves with it (measured on the synthetic human: ankles 40 mm
and sternoclavicular joints 17-48 mm off while the same skeleton's markers fit within
2 mm).

Once a skeleton exists its *pose* in each frame is well determined: the inverse
kinematics (:mod:`solver.ik`) solves all bodies together, each held to its neighbours by
the joints. And with the rotations known, every marker is *linear* in the skeleton's
offsets::

    x_m(t) = p_root(t) + sum_{c on the path root->b} R_parent(c)(t) j_c + R_b(t) u_m

(``j_c`` a joint's ``offset_in_parent``, ``u_m`` the marker's offset in its body ``b``,
rotations from the rest pose). So we alternate, bundle-adjustment style: IK for the
rotations of a frame subsample with the current skeleton, then one linear least-squares
solve for all marker and joint offsets over those frames (the root origins eliminated
frame by frame by subtracting each tree's mean), then IK again. Each solve uses every
marker of every body, so a body's poorly determined directions are pinned by its
neighbours. A small ridge towards the current offsets keeps directions the data cannot
see where they are: above all the slide of a hinge's centre along its axis, which no
amount of flexion determines and which :func:`_slide_hinges` sets by convention.

The alternation gets most of the way in a few iterations but then crawls (and, run long,
wanders: it is not a descent on one cost, the IK having its own priors), so it is
followed by a bundle adjustment proper (:mod:`solver.bundle`): Gauss-Newton steps on
poses and offsets together, each frame's pose eliminated by its Schur complement.
Measured on the synthetic human, seeds 0-3 (60 s): median joint error 3.4/3.6/3.8/4.8 ->
2.1/2.3/2.6/3.7 mm, worst 8.7/11.3/11.8/10.0 -> 8.5/8.8/8.4/6.8 mm; with two markers per
limb segment the knees that stayed 46-72 mm off come within 11-22 mm.

The refined offsets are kept only when they lower the markers' RMS residual over the
subsample; otherwise step 4's are. Either way hinges are then slid along their axis to
midway between their neighbouring joints (:func:`_slide_hinges`), the one choice the
data leaves to a convention.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from solver.bundle import (
    BundleProblem,
    BundleResult,
    BundleState,
    bundle_adjust,
    joint_covariances,
)
from solver.ik import PoseSolver
from solver.pose import HELD, Poses
from solver.rigid_skeleton import joint_too_few_markers
from solver.rotations import matrix_from_quat
from solver.skeleton import Bone, Joint, Skeleton
from solver.subsample import evenly_spaced

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]

HINGE_RATIO = 0.30
"""Secondary/primary spread of a joint's local rotations below which it turned as a hinge.
Measured on the synthetic human (rotations from the refined skeleton's IK): knees and
elbows 0.10-0.16, two-axis wrists and ankles 0.29-0.68 (never tested here: a hand or foot
has no body below it), ball joints 0.43-0.90. Real skin adds secondary rotation to a
hinge: on the real-skin subject (seeds 7, 8 and 10) elbows and knees measure 0.10-0.31,
ball joints (shoulders, hips, lumbar) 0.41-0.84. At 0.22 (until 2026-12-23) elbows of
0.24-0.28 were not slid and stayed where noise left them along the axis: seed 7's left
elbow 64 mm off, seed 10's 39 mm. At 0.30 real-skin seeds 0-17 have worst joints
23 / 19 / 22 / 19 / 16 mm on seeds 7 / 10 / 2 / 8 / 14 (against 64 / 39 / 37 / 47 /
19), the others within 0.3 mm; medians within 0.1 mm but seed 8's 7.1 -> 6.3 and seed
17's 6.4 -> 7.5 mm, and seed 7's bone lengths 7.5 -> 9.1 mm median; human 0-3, occluded
0-1, ``two_per_limb`` 0-3, the chain, two subjects and sparse are unchanged, as are the
arm take, numediart and the Plug-in Gait walk. On the real 44-marker take a knee (0.26)
and a hip (0.29, as hinge-like as its rotations allow: its least spread is 0.27) are now
slid, by 43 and 22 mm. 0.33 gave the same on all the real-skin seeds and real takes."""
MAX_SLIDE_M = 0.15  # a hinge needing a longer slide is left where it is
POST_SLIDE_ITERATIONS = 2  # plain refinement steps after the hinge slide
SLIDE_CHECK_FRAMES = 300  # frames the markers' fit is compared on, before and after a slide
SLIDE_WORSE = 2.0
"""A hinge's slide is undone when, after the steps that follow it, the markers of its two
bodies sit this many times further (RMS) from where the IK puts them than before it. The
slide moves no marker only if the axis is the one the child turns about; one estimated
from a joint that also turns about its other axes (within :data:`HINGE_RATIO`) does not
say so. Measured (2026-12-24): real-skin seed 19's left elbow, slid 69 mm along an
axis about 20 deg off square to the humerus, left its upper arm's LUPA1 63 mm from its
model (5 mm before) and the elbow 83 mm off; undone, the elbow is 64 mm off and every
marker within 15 mm. An earlier pass's 52 mm slide of the same elbow left LUPA1 at
5.5 mm against 4.9. Over the 79-fit sweep of :mod:`solver.reassign` the check changed
three fits only: seeds 19 and 15 (5.2 -> 5.1 mm median, bones 4.1 -> 1.8 mm) and seed 5
at 1.3 m, a fit with five edges missing (worst joint 115 -> 144 mm)."""
MIN_HINGE_DEG = 5.0  # a hinge that turned less than this (s.d.) is left where it is
MIN_HINGE_MARKERS = 2
"""Markers each of the two bodies needs for its hinge to be tested. Two are enough: the
IK fixes a two-marker body's spin about its marker line by its joints, which its
neighbours' markers place. Measured on the ``two_per_limb`` case (two markers per limb
segment, as Plug-in Gait has on the thigh, shank and foot), seeds 0-3: with three
required, elbows and knees stayed 20-120 mm off along their axes; with two, the median
joint error 6.2/8.1/5.2/17.7 -> 5.5/6.1/5.0/13.9 mm, worst 48/78/36/122 -> 45/74/31/88 mm
(what is left are hinges whose two-marker rotations look less hinge-like than
:data:`HINGE_RATIO`, and ankles). The full-marker human is unchanged; real-skin seed 0,
whose fit has two-marker thigh and shoulder bodies, went from 12.2 to 10.4 mm median."""
REFINE_FRAMES = 600  # frames the alternation runs on (evenly spread over the take)
REFINE_ITERATIONS = 4
BUNDLE_ITERATIONS = 4
BUNDLE_FRAMES = 200
"""The bundle adjustment's frames (of the alternation's, evenly spread) and iterations.
Each iteration costs about 0.1 s per 100 frames for 50 markers. Measured on human seeds
1-2: 200 frames give the joints of 600 within 0.2 mm; the residual falls most in the
first iteration and by under 0.05 mm after the third. With it the alternation needs
fewer iterations (4, was 7); at 3 the real-skin case's reassignment, which works on
the first pass's skeleton, left an upper-arm marker alone."""
BUNDLE_WEIGHT_FLOOR = 0.25
"""The lowest weight :func:`bundle_weights` gives a marker in the bundle adjustment."""
RESIDUAL_MIN_FRAMES = 20
"""A marker usable on fewer frames has no residual worth the name: it keeps its ``sd``
(:func:`_with_marker_sd`) and its full weight in the bundle (:func:`bundle_weights`)."""
BUNDLE_MAX_NEAREST_M = 0.12
"""A joint the bundle adjustment leaves further than this from every marker of its two
bodies (and further than it was) is held (see :func:`_bundle`). Real joint centres sit
3-10 cm from the nearest marker of their bodies (knee, elbow: the epicondyle marker;
hip: the pelvis's front markers)."""
OVER_RELAXATION = 1.5
RELAXATION_GROWTH = 1.25
MAX_RELAXATION = 3.0
"""Each accepted over-relaxed step lengthens the next by this factor, up to
``MAX_RELAXATION``. Measured on human seeds 0-3 and occluded seeds 0-1 against a fixed
1.5 with 8 iterations, at the same number of IK solves (7 iterations): the markers' RMS
residual lower on all six (the alternation gets further), median joint error
3.39/3.93/3.83/5.14 -> 3.40/3.59/3.80/4.83 mm, worst 8.8/11.2/11.8/10.4 ->
8.7/11.3/11.8/10.0 mm; occluded worst 9.8/9.8 -> 9.5/9.5 mm. Run to convergence (15-19
iterations, 2-3 s more) the same takes reach 3.6 and 4.1 mm median on seeds 1 and 3."""
RIDGE = 1e-6  # relative to the mean diagonal of the normal matrix
CONVERGED_M = 5e-4  # stop once no offset moved more than this (metres)
REST_SMOOTH_S = 0.05
"""Half-width (s) of the window the rest pose is estimated over (:func:`_rest_aligned`)."""
REST_SMOOTH_FRAMES = 6  # the same at 120 Hz, where no rate is given


@dataclass
class RefineReport:
    """What the refinement did: iterations run, marker RMS before and after (metres),
    whether the result was kept, and the largest offset change of the last iteration."""

    iterations: int = 0
    rms_before_m: float = float("nan")
    rms_after_m: float = float("nan")
    kept: bool = False
    last_change_m: float = float("nan")
    reason: str = ""
    slid: dict[str, float] = dataclasses.field(default_factory=dict)  # joint -> metres
    unslid: dict[str, float] = dataclasses.field(default_factory=dict)  # undone: SLIDE_WORSE
    bundle_rms_m: list[float] = dataclasses.field(default_factory=list)
    bundle_held: list[str] = dataclasses.field(default_factory=list)
    # joint -> s.d. of its centre along its principal directions, largest first (metres)
    joint_sd_m: dict[str, tuple[float, float, float]] = dataclasses.field(default_factory=dict)


def refine_skeleton(
    skel: Skeleton,
    markers: Array,
    n_frames: int = REFINE_FRAMES,
    n_iter: int = REFINE_ITERATIONS,
    ridge: float = RIDGE,
    rate: float | None = None,
    n_bundle: int | None = None,
) -> tuple[Skeleton, RefineReport]:
    """Alternate IK and a linear least-squares solve of all offsets (module docstring).

    Parameters
    ----------
    skel : a skeleton in the solver's convention (body frames world-aligned at rest,
        ``offset_in_child`` zero); others are returned unchanged.
    markers : (T, M, 3) metres in ``skel``'s marker order, NaN where not seen.
    rate : frame rate (Hz), which sets the window the rest pose is smoothed over
        (:data:`REST_SMOOTH_S`); without it, :data:`REST_SMOOTH_FRAMES` frames.

    Returns the refined skeleton (same bodies, joints, markers and names; new offsets,
    rest positions and bone lengths) and a :class:`RefineReport`.
    """
    rep = RefineReport()
    n_bundle = BUNDLE_ITERATIONS if n_bundle is None else n_bundle
    if not _conventional(skel):
        rep.reason = "skeleton not in the solver's convention"
        return skel, rep
    T = markers.shape[0]
    idx = evenly_spaced(T, n_frames)
    X = markers[idx]
    current = skel
    poses = first = PoseSolver(current).solve_take(X)
    rep.rms_before_m = _rms(current, X, poses)
    rms = rep.rms_before_m
    relax = OVER_RELAXATION
    for _ in range(n_iter):
        o_ls, j_ls = _solve_offsets(current, X, poses, ridge)
        o0, j0 = current.marker_offsets, _joint_offsets(current)
        # Over-relaxed step: the alternation zig-zags (the IK rotations absorb part of an
        # offset error, the next solve takes back part of that), so each plain step does
        # only part of the way; 1.5 times the step reached in 8 iterations what 14 plain
        # ones did on the synthetic human. A step that raises the residual is redone plain
        # (the plain step cannot: it minimises over the offsets at fixed poses, and the IK
        # then lowers the residual further). While the longer steps keep paying off they
        # grow (see RELAXATION_GROWTH); an overshoot starts again from 1.5.
        for omega in (relax, 1.0):
            o = o0 + omega * (o_ls - o0)
            j = j0 + omega * (j_ls - j0)
            trial = with_offsets(current, o, j)
            trial_poses = PoseSolver(trial).solve_take(X)
            trial_rms = _rms(trial, X, trial_poses)
            if trial_rms <= rms * (1 + 1e-3) or omega == 1.0:
                break
        relax = min(relax * RELAXATION_GROWTH, MAX_RELAXATION) if omega > 1.0 else OVER_RELAXATION
        change = max(float(np.abs(o - o0).max(initial=0.0)), float(np.abs(j - j0).max(initial=0.0)))
        current, poses, rms = trial, trial_poses, trial_rms
        rep.iterations += 1
        rep.last_change_m = change
        if change < CONVERGED_M:
            break
    if n_bundle > 0:
        current, poses, rms = _bundle(current, X, poses, rms, n_bundle, rep)
    rep.rms_after_m = rms
    rep.kept = rep.rms_after_m < rep.rms_before_m
    if not rep.kept:
        rep.reason = "the offsets did not lower the marker residual: step 4's are kept"
        current, poses = skel, first
    if rep.kept:  # the IK weights markers by these: step 4's included its frames' errors
        current = _with_marker_sd(current, X, poses)
    usable, anchor, before = _usable(current, X, poses), _joint_offsets(skel), current
    current, rep.slid = _slide_hinges(before, poses, usable, anchor)
    if rep.slid:
        current = _after_slide(current, X, ridge)
        check = X[evenly_spaced(X.shape[0], SLIDE_CHECK_FRAMES)]
        spoilt = _spoilt_slides(before, current, check, rep.slid)
        if spoilt:
            rep.unslid = {name: rep.slid[name] for name in sorted(spoilt)}
            current, rep.slid = _slide_hinges(before, poses, usable, anchor, skip=spoilt)
            current = _after_slide(current, X, ridge) if rep.slid else before
    if rep.kept or rep.slid:
        half = REST_SMOOTH_FRAMES if rate is None else round(REST_SMOOTH_S * rate)
        current = _rest_aligned(current, markers, skel.rest_frame, half)
    return current, rep


# --------------------------------------------------------------------------- internals


def _bundle(
    skel: Skeleton, X: Array, poses: Poses, rms: float, n_iter: int, rep: RefineReport
) -> tuple[Skeleton, Poses, float]:
    """Poses and offsets solved together from where the alternation left them
    (:mod:`solver.bundle`), on :data:`BUNDLE_FRAMES` of its frames, one tree (performer)
    at a time: trees share no parameter, and the cost grows with the cube of a tree's
    size. Kept only if the IK then finds a lower marker residual. Markers that fit far
    worse than the rest weigh less (:func:`bundle_weights`).

    Where the bodies are wrong (two segments in one body, a segment split) the model has
    freedom the data does not pin, and a joint can run along it far from every marker
    (measured on a real-skin take whose forearm and hand were one body: the elbow went
    24 cm along its axis). A joint that ends more than :data:`BUNDLE_MAX_NEAREST_M` from
    the nearest marker of its two bodies, and further than it was, is held where it was,
    with its child's markers, and the tree's run repeated (twice at most; then the tree
    keeps the alternation's offsets).

    Each joint's covariance (:func:`solver.bundle.joint_covariances`, every marker at
    full weight, so that the flags of loose joints mean what they meant) goes into
    ``rep.joint_sd_m``: at the run's last linearisation when the result is kept, at the
    alternation's state when it is not (a tree whose runs all went astray included), with
    the joints held here freed: they were held for being loose, which is what the
    covariances are to tell (the real-skin seed 11's right knee, 16 cm off and held
    before the reference shapes used 600 frames: 0.6 mm held, 24 mm freed; the sparse
    seed 1's held trunk joints: 6.7 mm held, over 8 mm freed).
    """
    sub = evenly_spaced(len(X), BUNDLE_FRAMES)
    usable = _usable(skel, X, poses)[sub].astype(np.float64)
    w_all = usable * bundle_weights(skel, X, poses)[None, :]
    R_all = matrix_from_quat(np.asarray(poses.body_rotations)[sub])
    posed = np.asarray(np.isfinite(R_all).all(axis=(2, 3)), dtype=bool)
    R_all = np.where(posed[:, :, None, None], R_all, np.eye(3))
    pos = np.asarray(poses.body_positions)[sub]
    o_all, j_all = skel.marker_offsets.copy(), _joint_offsets(skel)
    j0_all = j_all.copy()
    free_all = _free_offsets(skel)
    M = len(skel.markers)
    mb_all = skel.marker_body_index
    tree = skel.tree_index
    near0 = _nearest_marker(skel, o_all, j_all)
    Xs = X[sub]
    # each tree, with its accepted run (None if every run went astray), for the joints'
    # covariances; these free the joints held below: held for being loose, which is
    # what the covariances are to tell
    trees: list[_TreeRun] = []
    for k in range(int(tree.max()) + 1):  # a loop over performers
        bodies = np.flatnonzero(tree == k)
        marks = np.flatnonzero(tree[mb_all] == k)
        if not bodies.size or not marks.size:
            continue
        local = np.full(len(tree), -1, np.intp)
        local[bodies] = np.arange(bodies.size)
        par = np.where(skel.parent_index[bodies] >= 0, local[skel.parent_index[bodies]], -1)
        mb = local[mb_all[marks]]
        free_o = free_all[: 3 * M].reshape(M, 3)[marks]
        free_j = free_all[3 * M :].reshape(-1, 3)[bodies]
        root = bodies[par < 0]
        p = np.where(np.isfinite(pos[:, root]), pos[:, root], 0.0)
        unheld = np.concatenate([free_o.reshape(-1), free_j.reshape(-1)])
        problem = BundleProblem(
            Xs[:, marks],
            w_all[:, marks],
            par,
            skel.path_matrix[np.ix_(bodies, bodies)],
            mb,
            np.zeros(bodies.size, np.intp),
            unheld,
        )
        start = BundleState(R_all[:, bodies], p, o_all[marks], j_all[bodies])
        for _ in range(3):
            free = np.concatenate([free_o.reshape(-1), free_j.reshape(-1)])
            res = bundle_adjust(start, dataclasses.replace(problem, free=free), n_iter=n_iter)
            o_try, j_try = o_all.copy(), j_all.copy()
            o_try[marks], j_try[bodies] = res.marker_offsets, res.joint_offsets
            near = _nearest_marker(skel, o_try, j_try)[bodies]
            astray = (near > BUNDLE_MAX_NEAREST_M) & (near > near0[bodies] + 1e-3)
            # A held joint only seems to move as its parent's markers do (a millimetre):
            # counted again, it was held three times over and the tree's run discarded.
            astray &= free_j.any(axis=1)
            if not astray.any():
                o_all, j_all = o_try, j_try
                rep.bundle_rms_m.extend(res.rms)
                break
            pj = skel.proximal_joint_index[bodies[astray]]
            rep.bundle_held.extend(skel.joints[q].name for q in pj)
            # hold the joint in its parent and the child's markers about it (a two-marker
            # child would otherwise carry the joint round its marker line instead)
            free_j[astray] = False
            free_o[astray[mb]] = False
        else:
            res = None
        # the covariances take every marker at full weight (see bundle_weights)
        plain = dataclasses.replace(problem, w=usable[:, marks])
        reweighted = bool((w_all[:, marks] != usable[:, marks]).any())
        trees.append(_TreeRun(bodies, marks, plain, p, res, reweighted))
    trial = with_offsets(skel, o_all, j_all)
    trial_poses = PoseSolver(trial).solve_take(X)
    trial_rms = _rms(trial, X, trial_poses)
    kept = trial_rms < rms
    for t in trees:  # a loop over performers
        if kept and t.run is not None and t.run.linearised is not None:
            state = t.run.linearised.state
            normal = None if t.reweighted else t.run.linearised.normal
        else:  # the alternation's state, which the skeleton returned keeps
            state = BundleState(
                R_all[:, t.bodies], t.p0, skel.marker_offsets[t.marks], j0_all[t.bodies]
            )
            normal = None
        try:
            cov = joint_covariances(state, t.problem, normal)
            sd = np.sqrt(np.clip(np.linalg.eigvalsh(cov)[:, ::-1], 0.0, None))
        except np.linalg.LinAlgError:  # a degenerate system: the joints stay unestimated
            continue
        for i, b in enumerate(t.bodies):
            q = skel.proximal_joint_index[b]
            if q >= 0 and np.isfinite(sd[i]).all():
                s0, s1, s2 = (float(v) for v in sd[i])
                rep.joint_sd_m[skel.joints[q].name] = (s0, s1, s2)
    if kept:
        return trial, trial_poses, trial_rms
    return skel, poses, rms


@dataclass
class _TreeRun:
    """One performer's part of the bundle adjustment: its bodies and markers (indices into
    the skeleton's), its problem as the covariances take it (every marker at full weight,
    the offsets every run's holds had fixed freed), its roots' origins at the start, the
    run kept (None: every run went astray) and whether that run weighted some markers
    down (then its last normal equations are not the covariances' and are built again)."""

    bodies: IntArray
    marks: IntArray
    problem: BundleProblem
    p0: Array
    run: BundleResult | None
    reweighted: bool = False  # whether the run's weights differ from the problem's


def farthest_joint_m(skel: Skeleton) -> float:
    """The largest distance (metres) from a joint to the nearest marker of its two bodies,
    for a skeleton in the solver's convention (0 without joints): real centres sit 3-10
    cm from one (see :data:`BUNDLE_MAX_NEAREST_M`)."""
    return float(_nearest_marker(skel, skel.marker_offsets, _joint_offsets(skel)).max(initial=0.0))


def _nearest_marker(skel: Skeleton, o: Array, j: Array) -> Array:
    """(B,) distance from each body's proximal joint to the nearest marker of the joint's
    two bodies (0 for roots), from offsets ``o`` (M, 3) and ``j`` (B, 3)."""
    mb = skel.marker_body_index
    par = skel.parent_index
    # child markers: the joint is the child's origin; parent markers: relative to j_c
    d_child = np.linalg.norm(o, axis=1)  # (M,)
    out = np.zeros(len(par))
    for c in np.flatnonzero(par >= 0):  # a loop over joints, once per fit
        dc = d_child[mb == c]
        dp = np.linalg.norm(o[mb == par[c]] - j[c], axis=1)
        both = np.concatenate([dc, dp])
        out[c] = both.min() if both.size else 0.0
    return out


def _conventional(skel: Skeleton) -> bool:
    rest_identity = np.allclose(skel.rest_rotations, [0.0, 0.0, 0.0, 1.0], atol=1e-9)
    child_zero = all(np.allclose(jt.offset_in_child, 0.0, atol=1e-12) for jt in skel.joints)
    return bool(rest_identity and child_zero and skel.joints)


def _joint_offsets(skel: Skeleton) -> Array:
    """(B, 3) offset of each body's proximal joint in its parent (zero for roots)."""
    pj = skel.proximal_joint_index
    out = np.zeros((len(skel.bodies), 3))
    for b, k in enumerate(pj):
        if k >= 0:
            out[b] = skel.joints[k].offset_in_parent
    return out


def _usable(skel: Skeleton, X: Array, poses: Poses) -> NDArray[np.bool_]:
    """(T, M) markers seen, not rejected by the IK, on a body the IK solved."""
    seen = np.all(np.isfinite(X), axis=2) & ~np.asarray(poses.rejected, bool)
    held = (np.asarray(poses.flags) & HELD) != 0  # (T, B)
    # a body with no pose at all (a frame before any of its tree's markers was seen, so
    # the IK had nothing to hold) is as unusable as a held one
    posed = np.isfinite(np.asarray(poses.body_rotations)).all(axis=2) & np.isfinite(
        np.asarray(poses.body_positions)
    ).all(axis=2)
    ok = ~held & posed
    return seen & ok[:, skel.marker_body_index]


def _solve_offsets(skel: Skeleton, X: Array, poses: Poses, ridge: float) -> tuple[Array, Array]:
    """The linear least-squares step: new (M, 3) marker and (B, 3) joint offsets.

    The normal equations are assembled block by block from the sparse structure (a
    marker's equation touches its own offset and the joint offsets on its body's path),
    and each tree's per-frame origin is eliminated by its Schur complement: the same
    matrix as stacking every equation with the tree's mean subtracted, in O(T (M B + U^2/T))
    instead of O(T M U^2).
    """
    M, B = len(skel.markers), len(skel.bodies)
    U = 3 * M + 3 * B
    mb = skel.marker_body_index
    par = skel.parent_index
    C = skel.path_matrix[mb]  # (M, B) the joint offsets that move each marker
    tree = skel.tree_index[mb]  # (M,) tree of each marker
    onehot = np.eye(int(tree.max()) + 1)[tree]  # (M, K)
    R = matrix_from_quat(poses.body_rotations)  # (T, B, 3, 3)
    # unposed bodies (weight 0 below) must not turn the sums into NaN: identity there
    finite = np.asarray(np.isfinite(R).all(axis=(2, 3)))
    R = np.where(finite[..., None, None], R, np.eye(3))
    Rm = R[:, mb]  # (T, M, 3, 3) rotation of each marker's body
    Rp = np.where((par < 0)[None, :, None, None], 0.0, R[:, np.maximum(par, 0)])  # (T, B, 3, 3)
    w = _usable(skel, X, poses).astype(np.float64)  # (T, M)
    x = np.where(w[..., None] > 0, X, 0.0)
    H = np.zeros((U, U))
    g = np.zeros(U)
    # marker-marker blocks: sum_t w I (rotations are orthonormal)
    n_m = w.sum(axis=0)
    H[: 3 * M, : 3 * M] = np.kron(np.diag(n_m), np.eye(3))
    # marker-joint blocks: sum_t w_ti C_ic R_b(i)^T R_par(c)
    mj = np.einsum("ti,ic,tiab,tcae->ibce", w, C, Rm, Rp, optimize=True)  # (M, 3, B, 3)
    H[: 3 * M, 3 * M :] = mj.reshape(3 * M, 3 * B)
    H[3 * M :, : 3 * M] = H[: 3 * M, 3 * M :].T
    # joint-joint blocks: sum_t sum_i w_ti C_ic C_id R_par(c)^T R_par(d)
    N = np.einsum("ti,ic,id->tcd", w, C, C, optimize=True)  # (T, B, B)
    jj = np.einsum("tcd,tcab,tdae->cbde", N, Rp, Rp, optimize=True)
    H[3 * M :, 3 * M :] = jj.reshape(3 * B, 3 * B)
    g[: 3 * M] = np.einsum("ti,tiab,tia->ib", w, Rm, x, optimize=True).reshape(-1)
    wx = np.einsum("ti,ic,tia->tca", w, C, x, optimize=True)  # (T, B, 3)
    g[3 * M :] = np.einsum("tcab,tca->cb", Rp, wx, optimize=True).reshape(-1)
    # Schur complement of each tree's per-frame origin
    cnt = w @ onehot  # (T, K)
    inv = np.where(cnt > 0, 1.0 / np.maximum(cnt, 1.0), 0.0)
    S_m = np.einsum("ti,ik,tiab->tkaib", w, onehot, Rm, optimize=True)  # (T, K, 3, M, 3)
    K_tc = np.einsum("ti,ik,ic->tkc", w, onehot, C, optimize=True)  # (T, K, B)
    S_j = np.einsum("tkc,tcab->tkacb", K_tc, Rp, optimize=True)  # (T, K, 3, B, 3)
    n_t, n_k = cnt.shape
    S = np.concatenate(
        [S_m.reshape(n_t, n_k, 3, 3 * M), S_j.reshape(n_t, n_k, 3, 3 * B)], axis=3
    )  # (T, K, 3, U)
    sx = np.einsum("ti,ik,tia->tka", w, onehot, x, optimize=True)  # (T, K, 3)
    Sw = S * np.sqrt(inv)[:, :, None, None]
    flat = Sw.reshape(-1, U)
    H -= flat.T @ flat
    g -= np.einsum("tkau,tka->u", S, sx * inv[:, :, None], optimize=True)
    x0 = np.concatenate([skel.marker_offsets.reshape(-1), _joint_offsets(skel).reshape(-1)])
    free = _free_offsets(skel)
    scale = float(np.trace(H)) / max(int(free.sum()), 1)
    lam = ridge * scale + 1e-12
    # frozen parameters: move their known contribution to the right-hand side
    fz = ~free
    g_f = g[free] - H[np.ix_(free, fz)] @ x0[fz]
    H_f = H[np.ix_(free, free)] + lam * np.eye(int(free.sum()))
    sol = x0.copy()
    sol[free] = np.linalg.solve(H_f, g_f + lam * x0[free])
    sol[3 * M :][~np.repeat(par >= 0, 3)] = 0.0
    return sol[: 3 * M].reshape(M, 3), sol[3 * M :].reshape(B, 3)


def _free_offsets(skel: Skeleton) -> NDArray[np.bool_]:
    """(3M + 3B,) the offset coordinates the data can move (marker offsets, then joints)."""
    M, B = len(skel.markers), len(skel.bodies)
    mb = skel.marker_body_index
    par = skel.parent_index
    U = 3 * M + 3 * B
    # Free: marker offsets and the joint offsets expressed in a body's frame, for bodies
    # whose own markers fix their rotation (two or more: with the joints, a frame). A body
    # with one marker gets its rotation from the IK's prior, so its marker's offset and its
    # children's joints would trade off freely and drift (measured on a Plug-in Gait walk:
    # ankles 4 -> 22 cm off); those keep step 4's values.
    n_markers = np.bincount(mb, minlength=B)
    framed = n_markers >= 2
    free = np.ones(U, bool)
    free[: 3 * M] = np.repeat(framed[mb], 3)
    # A joint that barely moved is not fixed by these data either: freed, the tiny ridge is
    # all that holds it and it drifts (measured on a 5 s walk: an ankle that swung 3 deg
    # ran 1.2 m from its shank). One short of markers stays free: the joints around it
    # and the IK's rotations are what locate it at all (held too, the real-skin seed 1
    # went from 19 to 28 mm median joint error).
    still = np.array(
        [k >= 0 and _barely_moved(skel, skel.joints[k]) for k in skel.proximal_joint_index]
    )
    free[3 * M :] = np.repeat((par >= 0) & framed[np.maximum(par, 0)] & ~still, 3)
    return free


def _barely_moved(skel: Skeleton, joint: Joint) -> bool:
    """Not identifiable for want of motion, not for want of markers."""
    return not joint.identifiable and not joint_too_few_markers(skel, joint)


def _rms(skel: Skeleton, X: Array, poses: Poses) -> float:
    """RMS distance (metres) of the usable markers from where the pose puts them."""
    pred = _predict(skel, poses)
    w = _usable(skel, X, poses)
    if not w.any():
        return float("inf")
    d2 = ((pred - np.where(w[..., None], X, 0.0)) ** 2).sum(axis=2)
    return float(np.sqrt(d2[w].mean()))


def _predict(skel: Skeleton, poses: Poses) -> Array:
    """(T, M, 3) marker positions of the posed skeleton."""
    R = matrix_from_quat(poses.body_rotations)
    mb = skel.marker_body_index
    origin = np.asarray(poses.body_positions)[:, mb]  # (T, M, 3)
    return origin + np.einsum("tmab,mb->tma", R[:, mb], skel.marker_offsets)


def with_offsets(skel: Skeleton, o: Array, j: Array) -> Skeleton:
    """``skel`` with new marker and joint offsets (rest positions follow from the root's)."""
    markers = tuple(
        (lab, dataclasses.replace(m, offset=tuple(map(float, o[k]))))  # type: ignore[arg-type]
        for k, (lab, m) in enumerate(skel.markers)
    )
    pj = skel.proximal_joint_index
    joints = list(skel.joints)
    for b, k in enumerate(pj):
        if k >= 0:
            off = (float(j[b, 0]), float(j[b, 1]), float(j[b, 2]))
            joints[k] = dataclasses.replace(joints[k], offset_in_parent=off)
    par = skel.parent_index
    rest = np.array(skel.rest_positions, np.float64)
    for b in range(len(par)):  # parents first
        if par[b] >= 0:
            rest[b] = rest[par[b]] + j[b]
    bodies = tuple(
        dataclasses.replace(bd, rest_position=tuple(map(float, rest[b])))  # type: ignore[arg-type]
        for b, bd in enumerate(skel.bodies)
    )
    out = dataclasses.replace(skel, bodies=bodies, joints=tuple(joints), markers=markers)
    return dataclasses.replace(out, bones=_bones(out))


def bundle_weights(skel: Skeleton, X: Array, poses: Poses) -> Array:
    """(M,) each marker's weight in the bundle adjustment: ``(s / s_m)^2`` for a marker
    whose RMS residual ``s_m`` under ``poses`` is above the median ``s`` of all markers,
    at least :data:`BUNDLE_WEIGHT_FLOOR`; 1 for the others (residuals floored at 1 mm).

    Why: the bundle minimises the markers' squared residuals, so a soft marker that
    wobbles 8 mm pulls on the joints as much as a bony one that sits within 1-2 mm, and
    on real-skin takes it pulls a hinge's centre off its axis (elbows 25-30 mm off,
    mostly across the axis rather than along it, with every marker seen). Weighting by
    the inverse variance is the maximum-likelihood choice; the IK that follows weights
    its markers by their ``sd`` likewise. Only down, and by at most a factor of four: the
    residual also holds what the fit got wrong (a marker far off because its joint is),
    which full inverse-variance weights would lock in.

    Measured 2026-12-24 over a 75-fit sweep (real-skin seeds 0-45, human 0-4, sparse
    0-3, two per limb 0-2, chain, occluded, two subjects, small performers), against
    every marker at weight 1: real-skin exact fits 43 -> 44 of 46 (seed 13 whole again),
    mean of their median joint errors 6.01 -> 5.64 mm, all their joints' median 5.80 ->
    5.50 mm, elbows' 90th percentile 28.3 -> 22.3 mm (seed 3's right elbow 30 -> 5.5 mm,
    seed 19's left 64 -> 14 mm, seed 23's left 33 -> 13 mm); joints reported identifiable
    yet over 25 mm off 18 -> 17. Worse: seed 11's right arm (shoulder 6 -> 44 mm, elbow
    5 -> 39 mm: the first pass changed, and with it the second), seed 13's right elbow
    13 -> 80 mm, two-per-limb seed 0's right knee 3.7 -> 16 mm. The human's medians
    2.14/2.33/2.62/3.71/3.05 -> 2.09/1.97/2.67/3.86/3.11 mm (no marker there is down to
    the floor). A floor of 0.5 gained less (42 exact, 5.75 mm); one of 0.1 spread the
    results further (seed 9's right elbow 7 -> 69 mm, seed 25's left 13 -> 61 mm), and
    so did weights also up to 4 for the stiffest markers. The real takes keep their
    bodies and trees, but for one shank marker of numediart's rolling take (LL_SK3 joins
    LL_SK1 on the knee-line LL_FLE's body; 5 of 6 named clusters whole, as before);
    their reference distances move both ways (Plug-in Gait's right knee 72 -> 42 mm,
    right ankle 63 -> 91 mm; numediart's within 4 mm but the right ankle, 65 -> 51 mm).
    """
    sd, n = _marker_residuals(skel, X, poses)
    ok = n >= RESIDUAL_MIN_FRAMES
    if not ok.any():
        return np.ones(sd.size)
    sd = np.maximum(sd, 1e-3)
    typical = float(np.median(sd[ok]))
    return np.where(ok, np.clip((typical / sd) ** 2, BUNDLE_WEIGHT_FLOOR, 1.0), 1.0)


def _marker_residuals(skel: Skeleton, X: Array, poses: Poses) -> tuple[Array, NDArray[np.intp]]:
    """(M,) each marker's RMS distance from where ``poses`` put it (0 where never usable)
    and (M,) the frames it was usable on."""
    w = _usable(skel, X, poses)
    d2 = np.where(
        w, ((_predict(skel, poses) - np.where(w[..., None], X, 0.0)) ** 2).sum(axis=2), 0.0
    )
    n = w.sum(axis=0)
    return np.sqrt(d2.sum(axis=0) / np.maximum(n, 1)), n


def _with_marker_sd(skel: Skeleton, X: Array, poses: Poses) -> Skeleton:
    """Each marker's ``sd`` from its residual under the refined skeleton's poses."""
    sd, n = _marker_residuals(skel, X, poses)  # RMS distance, as step 4 measures it
    markers = tuple(
        (
            lab,
            dataclasses.replace(m, sd=float(max(sd[k], 5e-4)))
            if n[k] >= RESIDUAL_MIN_FRAMES
            else m,
        )
        for k, (lab, m) in enumerate(skel.markers)
    )
    return dataclasses.replace(skel, markers=markers)


def _bones(skel: Skeleton) -> tuple[Bone, ...]:
    """Bone lengths from the joint offsets (a joint sits at its child's origin)."""
    where: dict[tuple[str, str], Array] = {}
    for jt in skel.joints:
        where[(jt.name, jt.parent)] = np.asarray(jt.offset_in_parent, np.float64)
        where[(jt.name, jt.child)] = np.zeros(3)
    out = []
    for bone in skel.bones:
        a = where.get((bone.start, bone.body))
        b = where.get((bone.end, bone.body))
        if a is None or b is None:
            out.append(bone)
            continue
        out.append(dataclasses.replace(bone, length=float(np.linalg.norm(b - a))))
    return tuple(out)


def _after_slide(skel: Skeleton, X: Array, ridge: float) -> Skeleton:
    """Plain refinement steps after a hinge slide. The slide follows an estimated axis: a
    few degrees off, a 5 cm slide puts the centre 1-2 cm off the true axis, which only
    the data can pull back (the slide direction itself is nearly free, so it stays).
    Measured on human seeds 0-3: median joint error 4.5 -> 4.25 mm, seed 3's worst
    15.9 -> 11.3 mm."""
    for _ in range(POST_SLIDE_ITERATIONS):
        o, j = _solve_offsets(skel, X, PoseSolver(skel).solve_take(X), ridge)
        skel = with_offsets(skel, o, j)
    return skel


def _marker_rms(skel: Skeleton, X: Array) -> Array:
    """(M,) each marker's RMS distance from where the IK puts it on the frames ``X``; NaN
    for a marker it never used."""
    rms, n = _marker_residuals(skel, X, PoseSolver(skel).solve_take(X))
    return np.where(n > 0, rms, np.nan)


def _spoilt_slides(before: Skeleton, after: Skeleton, X: Array, slid: dict[str, float]) -> set[str]:
    """The slid hinges whose two bodies' markers ``after`` fits :data:`SLIDE_WORSE` times
    worse (RMS over them) than ``before`` did, on the frames ``X``."""
    r0, r1 = _marker_rms(before, X), _marker_rms(after, X)
    mb = before.marker_body_index
    out: set[str] = set()
    for name in slid:  # a loop over slid hinges
        jt = before.joints[before.joint_names.index(name)]
        mine = np.isin(mb, [before.body_index[jt.parent], before.body_index[jt.child]])
        ok = mine & np.isfinite(r0) & np.isfinite(r1)
        if ok.any() and np.sqrt((r1[ok] ** 2).mean()) > SLIDE_WORSE * np.sqrt((r0[ok] ** 2).mean()):
            out.add(name)
    return out


def _slide_hinges(
    skel: Skeleton,
    poses: Poses,
    usable: NDArray[np.bool_],
    anchor: Array | None = None,
    skip: set[str] | frozenset[str] = frozenset(),
) -> tuple[Skeleton, dict[str, float]]:
    """Slide each hinge's centre along its axis to midway between its neighbours.

    A joint that turns about one axis fixes its centre only up to a slide along that axis
    (no marker distance changes); the fit leaves it wherever noise did (2-5 cm on
    synthetic knees and elbows, towards the skin markers). Anatomically the centre lies
    on the bone line, between the parent's origin (its proximal joint) and the child's
    next joint (hip and ankle for a knee), so along the axis it is put midway between
    them. The local rotations of the IK tell a hinge cleanly (see
    :data:`HINGE_RATIO`): far more cleanly than the rigid frames of three skin markers.
    The slide moves the joint and, by the same amount, the child's markers and distal
    joints, so no marker moves in the world: the fit is unchanged (for the axis the child
    turns about; :data:`SLIDE_WORSE` undoes a slide that moved markers). ``usable`` (T, M) marks
    the markers the IK used in each frame; ``anchor`` (B, 3), the joint offsets steps 2-4
    gave, is what the longest slide allowed (:data:`MAX_SLIDE_M`) is measured from. The
    joints named in ``skip`` are left where they are (:data:`SLIDE_WORSE`).
    """
    moved: dict[str, float] = {}
    axes: dict[int, Array] = {}  # joint index -> the hinge axis it was slid along
    pj = skel.proximal_joint_index
    j = _joint_offsets(skel)
    o = skel.marker_offsets.copy()
    par = skel.parent_index
    mb = skel.marker_body_index
    L = np.asarray(poses.local_rotations)
    # Frames where every marker of a body was used: there its rotation comes from its own
    # markers, not from a neighbour's joint or the prior (under occlusion those blur the
    # secondary spread: hinge ratios 0.2-0.4 instead of 0.1-0.16 with 15 % missing)
    full = np.stack([usable[:, mb == b].all(axis=1) for b in range(len(par))], axis=1)
    full &= (np.asarray(poses.flags) & HELD) == 0
    n_markers = np.bincount(mb, minlength=len(par))
    for c in range(len(par)):  # a loop over bodies, once per fit
        if par[c] < 0 or par[par[c]] < 0 or skel.joints[pj[c]].name in skip:
            continue  # no bone line above a root's joints (a hip has no joint above it)
        kids = np.flatnonzero(par == c)
        if min(n_markers[c], n_markers[par[c]]) < MIN_HINGE_MARKERS:
            continue  # the bodies' own markers must take part in their rotations
        ok = full[:, c] & full[:, par[c]]
        if kids.size == 0 or ok.sum() < 20:
            continue
        rot = Rotation.from_quat(L[ok, c])
        rv = (rot * rot.mean().inv()).as_rotvec()
        w = np.linalg.eigvalsh(np.cov(rv.T))
        if w[2] <= 0 or np.degrees(np.sqrt(w[2])) < MIN_HINGE_DEG:
            continue
        if np.sqrt(max(w[1], 0.0) / w[2]) > HINGE_RATIO:
            continue
        J = j[c]
        Rl = rot.as_matrix()  # (F, 3, 3) child in parent
        # The axis, in the parent's (rest-aligned) frame: the direction along which the
        # child's points (markers, next joints) keep their position while they turn. The
        # main direction of the rotation vectors says nearly the same but is pulled off by
        # the secondary rotations (knees 2-4 mm worse).
        pts = np.concatenate([o[mb == c], j[kids]])  # in the child's frame
        traj = np.einsum("fab,nb->nfa", Rl, pts)  # (n, F, 3) in the parent's frame
        dev = traj - traj.mean(axis=1, keepdims=True)
        a = np.linalg.eigh(np.einsum("nfa,nfb->ab", dev, dev))[1][:, 0]
        B = np.einsum("fab,b->fa", Rl, j[kids].mean(axis=0)) + J  # child's next joint
        # Along the axis, put the centre midway between the parent's origin (0 here) and
        # the child's next joint: both turn about the axis, so their positions along it
        # are constant, and a knee's lie between the hip's and the ankle's. (The point of
        # the axis nearest the hip-ankle line says the same for an exact axis but moves
        # 2-3 cm with flexion when the axis is a few degrees off.)
        if np.linalg.norm(np.median(B, axis=0)) <= np.linalg.norm(J):
            # The child's next joint sits nearer the parent's origin than the hinge does:
            # not a limb folding about a hinge between two bones (a knee would have to
            # stay flexed past 120 deg), so "midway along the axis" means nothing. Seen
            # on a real take whose shank was split off as two knee-line markers.
            continue
        shift = float(0.5 * np.median(B @ a) - J @ a)
        start = J if anchor is None else anchor[c]  # where steps 2-4 put it
        if abs(float((J - start) @ a) + shift) > MAX_SLIDE_M:
            # A centre that far along the axis from the bone line is outside any limb:
            # what turned like a hinge is not a joint of that line (seen on a real take
            # between the two halves of a thigh cluster split while the performer rolled).
            continue
        j[c] = J + shift * a
        j[kids] -= shift * a
        o[mb == c] -= shift * a
        moved[skel.joints[pj[c]].name] = shift
        axes[int(pj[c])] = a
    if not moved:
        return skel, moved
    out = with_offsets(skel, o, j)
    # The skeleton says which joints are hinges (their centre is a convention along the
    # axis): step 4 can tell only from rigid frames of three markers, this test from the IK.
    joints = tuple(
        dataclasses.replace(jt, hinge_axis=tuple(map(float, axes[k])))  # type: ignore[arg-type]
        if k in axes
        else jt
        for k, jt in enumerate(out.joints)
    )
    return dataclasses.replace(out, joints=joints), moved


def _rest_aligned(
    skel: Skeleton, markers: Array, rest_frame: int | None, half: int = REST_SMOOTH_FRAMES
) -> Skeleton:
    """Re-express the refined skeleton so its body frames are world-aligned in the rest
    frame again (the convention of :mod:`solver.skeleton`): the IK pose of that frame,
    with its rotations folded into the offsets and its positions as the rest positions.

    The pose is smoothed over ``half`` frames either side (a quadratic in time per body,
    evaluated at the rest frame): one frame's pose carries that frame's marker noise, and
    every local rotation the service streams is measured from it. Measured on the
    synthetic human (seeds 0, 1): local rotation error 2.55 / 2.52 -> 2.07 / 2.30 deg
    median over the take, with +-6 frames at 120 Hz (+-2: 2.22 / 2.31, +-9: 2.11 / 2.31).
    """
    if rest_frame is None or not 0 <= rest_frame < markers.shape[0]:
        return skel
    lo, hi = max(0, rest_frame - half), min(markers.shape[0], rest_frame + half + 1)
    window = PoseSolver(skel).solve_take(markers[lo:hi])
    at = rest_frame - lo
    if np.all(np.asarray(window.flags[at]) & HELD):
        return skel
    R, root_pos = _smoothed_pose(window, at)
    mb = skel.marker_body_index
    o = np.einsum("mab,mb->ma", R[mb], skel.marker_offsets)
    par = skel.parent_index
    j = np.zeros((len(par), 3))
    jo = _joint_offsets(skel)
    for b in range(len(par)):
        if par[b] >= 0:
            j[b] = R[par[b]] @ jo[b]
    # root rest positions from the pose; the rest follow from the rotated offsets
    roots = [b for b in range(len(par)) if par[b] < 0]
    bodies = list(skel.bodies)
    for b in roots:
        bodies[b] = dataclasses.replace(
            bodies[b],
            rest_position=tuple(map(float, root_pos[b])),  # type: ignore[arg-type]
        )
    out = dataclasses.replace(skel, bodies=tuple(bodies))
    out = with_offsets(out, o, j)
    joints = tuple(
        jt
        if jt.hinge_axis is None
        else dataclasses.replace(
            jt,
            hinge_axis=tuple(  # type: ignore[arg-type]
                map(float, R[skel.body_index[jt.parent]] @ np.asarray(jt.hinge_axis))
            ),
        )
        for jt in out.joints
    )
    return dataclasses.replace(out, joints=joints)


def _smoothed_pose(window: Poses, at: int) -> tuple[Array, Array]:
    """Body rotations (B, 3, 3) and positions (B, 3) at frame ``at`` of ``window``, from a
    quadratic in time fitted to the window's poses (rotations as rotation vectors of the
    small turns away from frame ``at``'s pose). Fewer than 5 frames: frame ``at`` as it is.
    """
    R = matrix_from_quat(np.asarray(window.body_rotations, np.float64))  # (W, B, 3, 3)
    pos = np.asarray(window.body_positions, np.float64)  # (W, B, 3)
    W, B = R.shape[:2]
    ok = np.asarray(np.isfinite(R).all(axis=(1, 2, 3)) & np.isfinite(pos).all(axis=(1, 2)))
    if W < 5 or ok.sum() < 5 or not ok[at]:
        return R[at], pos[at]
    turn = R[ok] @ np.swapaxes(R[at], -1, -2)[None]  # (W', B, 3, 3) away from frame at
    rv = Rotation.from_matrix(turn.reshape(-1, 3, 3)).as_rotvec().reshape(-1, B * 3)
    t = (np.flatnonzero(ok) - at).astype(np.float64)
    A = np.stack([np.ones_like(t), t, t * t], axis=1)
    coef, *_ = np.linalg.lstsq(A, np.concatenate([rv, pos[ok].reshape(-1, B * 3)], axis=1))
    r0 = coef[0, : B * 3].reshape(B, 3)
    p0 = coef[0, B * 3 :].reshape(B, 3)
    return Rotation.from_rotvec(r0).as_matrix() @ R[at], p0
