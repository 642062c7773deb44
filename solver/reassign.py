"""A second look at which body each marker rides on, once a skeleton exists.

Step 1 decides from pairwise distances alone, and two kinds of marker defeat it on real
skin:

* **joint-line markers** (femoral epicondyle, malleolus, humeral epicondyle): a marker on
  a hinge's axis keeps a constant distance to the markers of *both* segments, and the
  neighbour's markers are often the less wobbly ones, so it lands on the distal body;
* **soft-tissue markers** (thigh, upper arm): a marker that wobbles 5-8 mm cannot pass a
  rigidity test scaled by the take's noise floor and becomes a one-marker body of its own
  between its true segment and the next.

With a skeleton, each body has a frame per frame (from the IK, which uses every marker
*and* the joints shared with the neighbours, so one wobbly marker does not set it), and
the question becomes direct: in which neighbouring body's frame does this marker stay
still? A marker moves to its **parent** when it stays nearly as still there as in its own
body (within :data:`UP_RATIO`) and at skin level in absolute terms (:data:`SKIN_M`): ties
go proximal because the anatomical landmarks on a joint line belong to the distal end of
the proximal bone (epicondyles to the femur and humerus, malleoli to the shank), which is
how every marker set labels them. It also moves to its parent when it is outright
stiller there than in its own body and within the one-marker skin level
(:data:`SINGLE_SKIN_M`): an elbow marker that the forearm's frame (set by wobbling forearm
markers) carried 14.3 mm RMS, and the upper arm's 10.2 mm, had stayed on the forearm by
0.2 mm of the plain skin level. A marker moves to a **child** only when it is clearly
stiller there (:data:`DOWN_RATIO`).

A **one-marker body** has no figure of its own to compare with (its frame is turned to
fit its marker, so its own motion is near zero by construction), and real skin makes
many of them: two thigh markers wobbling 8 mm each drift 11-16 mm apart, which no
rigidity test can tell from a slow joint. So it is judged against its tree neighbours
alone: it joins the neighbour (parent or child) in whose frame its marker stays within
:data:`SINGLE_SKIN_M`, provided that neighbour is clearly the one it rides on (every other
neighbour at least :data:`SINGLE_CONTRAST` times further). With one neighbour only (the
end of a chain) there is nothing to contrast with, and it must stay within the plain
skin level :data:`SKIN_M`: a hand's one marker moved 10.5 mm in its forearm's frame when
the wrist barely turned, a wobbling thigh marker 6-12 mm in its thigh's. A true
one-marker segment is articulated, so its marker moves centimetres in every neighbour's
frame. A body whose marker leaves disappears: its joint was the marker's wobble. It
stays, though, when a marker of a child body rides it (by the parent rule above) more
stilly than its own marker rides away: that is a two-marker segment of which step 1 saw
one marker alone and gave the other to the bone below (real-skin seed 21: the clavicle's
LCLV 12.1 mm in the thorax's frame, its acromion marker LSHO, put on the upper arm by
step 1, 10.5 mm in the clavicle's frame and 10.9 mm on the upper arm).

**Short bodies** (one or two markers) are looked at first, on the raw trajectories
rather than in IK frames: a chain of them with the marker of the body below that sits on
their joint line (a thigh split in two one-marker bodies, its knee marker with the
shank), or a chain of them with four markers or more on its own (a thigh or shank split
into two pairs), becomes one body when the group, with the joints that tie it to the rest of the
skeleton, moves as one rigid bone; a chain of fewer markers (a clavicle in two one-marker
pieces) does when its markers and one pivot in its parent's frame move as one rigid bone
(:func:`_group_moves`). Those bodies then take part in
no other move of the round. The caller refits from step 2 with the new bodies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.ik import PoseSolver
from solver.jointfit import sphere_fit_start
from solver.pose import Poses
from solver.preprocess import nanmedian0
from solver.rigid_frames import rigid_spread
from solver.rotations import matrix_from_quat
from solver.skeleton import MarkerModel, Skeleton
from solver.subsample import evenly_spaced

Array = NDArray[np.float64]

UP_RATIO = 1.5
"""A marker joins its parent body when its residual there is within this factor of its
residual in its own body (whose IK frame it helped fit, so its own figure is biased low)."""

DOWN_RATIO = 0.5
"""A marker joins a child body only when its residual there is below this fraction."""

SKIN_M = 0.010
"""Largest RMS motion (metres) of a marker in a body frame that still counts as riding on
it: real soft-tissue artefact is 1-8 mm RMS per marker; articulation moves a marker
centimetres."""

SINGLE_SKIN_M = 0.0125
"""Largest RMS motion of a one-marker body's marker in a neighbour's frame that still
counts as skin on that neighbour: two 8 mm wobbles (marker and the neighbour's frame,
itself set by wobbling markers) add to about 11 mm; an articulated one-marker segment was
measured at 18 mm and more (a finger marker 8 cm past the wrist) on the sparse takes.
The two overlap near this level, so no level separates them everywhere: at 14 mm real-skin
seed 13's upper-arm marker LUPA1, a body of its own at 12.5 mm in its upper arm's frame,
rejoined (exact), but a clavicle left with its one marker RCLV (the synthetic human with
RSHO seen for 2 s only) moved 12.9 mm in the thorax's frame and was merged into it, its
body lost (2026-12-24)."""

SINGLE_CONTRAST = 3.0
"""A one-marker body joins a neighbour only if every other neighbour is this much further."""

SHORT_BODY = 2
"""Bodies of at most this many markers are *short*: a rigid fit of their markers alone
tests nothing, so step 1 cannot have checked that a wobbling pair or a lone marker is
not one bone with its neighbour (see :func:`_group_moves`)."""

JOINT_LINE_RATIO = 2.5
"""A child's marker goes up into a short body's group only if its spread there is within
this factor of its spread in its own body (both fitted with their joints). Measured on the real-skin
subject (spreads with the joints, seeds 0, 3, 5, 6): elbow markers 3.7-6.3 mm in the
upper arm against 2.7-3.4 in the forearm (x1.4-1.9), knee markers 2.2-3.0 against
2.5-4.1; on the real 44-marker take with 2 mm of added noise a hand's marker at the wrist
spread 11.0 mm in a two-marker forearm's group against 1.2 mm in its hand (x9)."""

MAX_CHAIN = 3
"""Tree-connected short bodies taken together at most (a segment split in three by its
skin markers)."""

OWN_BONE_MARKERS = 4
"""Markers a set of short bodies needs for its own rigid fit (with its joints) to test it
as one bone without a marker from the body below: three wrist and finger markers fit one
rigid body whenever the wrist barely turns (:func:`_group_moves`)."""

PIVOT_SKIN_M = 0.009
"""Largest spread (RMS, m, its worst point) of a set of short bodies with fewer than
:data:`OWN_BONE_MARKERS` markers, fitted rigid together with one pivot fixed in their
parent's frame, that makes the set one bone turning about that pivot
(:func:`_group_moves`). Measured on the second look's candidates (2026-12-24, real-skin
seeds 0, 5, 11, 13, 19, 27, 40, 42, the sparse seeds 0-3): one bone split in two or
three short bodies 2.7-7.9 mm (a real-skin clavicle's LCLV and LSHO 6.2 mm, thigh pairs
3.0-7.9 mm, upper arms 5.7-7.1 mm); sets across a joint 10.4 mm and more (the sparse
subject's two acromion markers chained 10.4 mm, an acromion marker with upper-arm
markers 12.7-15.6 mm, a thigh marker with the knee and fibula-head markers 13.5-17.9
mm). 9 mm is about the geometric mean of 7.9 and 10.4. The 79 synthetic fits of the
second look's sweep came out the same at 7.5 mm but for real-skin seed 40 (7.5 against
5.6 mm median: its left thigh pair, 7.7 mm with its pivot, is not merged in the first
round) and seed 6 (6.3 against 6.1 mm)."""

FRAMES = 600
MIN_SEEN = 20


@dataclass(frozen=True)
class Move:
    """One marker changing body: labels and body names of the skeleton it was judged on."""

    label: str
    from_body: str
    to_body: str
    own_m: float  # RMS motion in its body's frame
    new_m: float  # RMS motion in the new body's frame


def marker_motion_in_bodies(
    skel: Skeleton, markers: Array, n_frames: int = FRAMES, poses: Poses | None = None
) -> Array:
    """(M, B) RMS motion (metres) of each marker in each body's IK frame, NaN if unseen.

    ``markers`` (T, M, 3) in ``skel``'s marker order. The spread is taken about the
    per-marker median position so a short burst of bad frames does not set it.
    ``poses``, when given, are the IK's on the same frames
    (:func:`solver.subsample.evenly_spaced`).
    """
    X = markers[evenly_spaced(markers.shape[0], n_frames)]
    return _motion_in_frames(skel, X, X, poses)[0]


def _motion_in_frames(
    skel: Skeleton, X: Array, E: Array, poses: Poses | None = None
) -> tuple[Array, Array]:
    """RMS motion (K, B) and median position (K, B, 3) of the points ``E`` (t, K, 3) in
    each body's IK frame, the poses solved from the skeleton's markers ``X`` (t, M, 3)
    unless given; NaN where a point and a body were posed together fewer than
    :data:`MIN_SEEN` times."""
    if poses is None:
        poses = PoseSolver(skel).solve_take(X)
    R = matrix_from_quat(poses.body_rotations)  # (t, B, 3, 3)
    org = np.asarray(poses.body_positions)  # (t, B, 3)
    ok_body = np.asarray(np.isfinite(org).all(axis=2) & np.isfinite(R).all(axis=(2, 3)))
    # local[t, m, b] = R_b^T (x_m - o_b)
    d = E[:, :, None, :] - org[:, None, :, :]
    local = np.einsum("tbji,tmbj->tmbi", R, d)
    seen = np.asarray(np.isfinite(local).all(axis=3))
    ok = seen & ok_body[:, None, :]
    loc = np.where(ok[..., None], local, np.nan)
    few = ok.sum(axis=0) < MIN_SEEN
    loc[:, few] = 0.0  # no all-NaN slices: these are NaN'd below
    med = nanmedian0(loc)  # np.nanmedian went slice by slice: 0.2 s of a fit
    r = np.sqrt(np.nanmean(((loc - med) ** 2).sum(axis=3), axis=0))
    r[few] = np.nan
    med[few] = np.nan
    return np.asarray(r, np.float64), np.asarray(med, np.float64)


def joint_line_moves(skel: Skeleton, markers: Array) -> list[Move]:
    """Markers that ride better on a neighbouring body (module docstring)."""
    X = markers[evenly_spaced(markers.shape[0], FRAMES)]
    poses = PoseSolver(skel).solve_take(X)  # one IK for both looks
    r = marker_motion_in_bodies(skel, markers, poses=poses)
    par = skel.parent_index
    mb = skel.marker_body_index
    children: dict[int, list[int]] = {}
    for b, p in enumerate(par):
        if p >= 0:
            children.setdefault(int(p), []).append(b)
    names = skel.body_names
    count = np.bincount(mb, minlength=len(par))
    single = count == 1
    grouped, held = _group_moves(skel, X, np.asarray(poses.body_positions), children)
    r = r.copy()
    r[:, sorted(held)] = np.nan  # bodies a group move reshapes take part in nothing else
    r[np.isin(mb, sorted(held))] = np.nan
    wanted = _wanted_singletons(skel, r, count)
    moves, gone = _singleton_moves(skel, r, children, single, wanted)
    moves = grouped + moves
    for k, lab in enumerate(skel.marker_labels):
        b = int(mb[k])
        own = r[k, b]
        if not np.isfinite(own) or single[b]:
            continue  # one-marker bodies were judged above
        p = int(par[b])
        if p >= 0 and p not in gone and _rides_parent(float(r[k, p]), float(own)):
            moves.append(Move(lab, names[b], names[p], float(own), float(r[k, p])))
            count[b] -= 1
            continue
        if count[b] <= 1:
            continue  # a body's last marker only ever goes up
        kids = [c for c in children.get(b, []) if np.isfinite(r[k, c]) and c not in gone]
        if kids:
            c = min(kids, key=lambda c: r[k, c])
            if r[k, c] < DOWN_RATIO * own and r[k, c] <= SKIN_M:
                moves.append(Move(lab, names[b], names[c], float(own), float(r[k, c])))
                count[b] -= 1
    return moves


def _rides_parent(in_parent: float, own: float) -> bool:
    """A marker moving ``in_parent`` (RMS, m) in its parent's frame and ``own`` in its own
    body's rides the parent: a tie at skin level goes proximal, and outright stiller there,
    at the looser level of two wobbling frames, it goes too (module docstring)."""
    return in_parent <= min(UP_RATIO * own, SKIN_M) or own > in_parent <= SINGLE_SKIN_M


def _group_moves(
    skel: Skeleton, X: Array, joints_at: Array, children: dict[int, list[int]]
) -> tuple[list[Move], set[int]]:
    """Short bodies that make one rigid bone with a marker of the body below them become
    one body with that marker, and four markers or more of short bodies that make one
    rigid bone by themselves become one body; returns the moves and every body they
    touch.

    On real skin a thigh or upper arm often comes out of step 1 as a chain of one- or
    two-marker bodies (two soft markers drift 10-16 mm apart), with the epicondyle marker
    on the distal body: it sits on the hinge axis, so its distances to the shank or
    forearm markers hardly change. In the IK frames of such a chain little can be told,
    its bodies being turned by markers that wobble as much as the joints between them
    move. A rigid fit of the trajectories can tell. For every tree-connected set of
    short bodies (:func:`_short_sets`) and every marker of a child body of three markers
    or more, the candidate is the set's markers with that marker. It is one bone when a
    rigid fit of its markers *and of the joints that tie it to the rest of the skeleton*
    (the top body's proximal joint and every outside child's, placed by the IK) leaves
    each point within :data:`SINGLE_SKIN_M`, the level of two wobbles
    (:func:`solver.rigid_frames.rigid_spread`), and the marker that moves up stays
    within :data:`SKIN_M` there and is not clearly stiller at home
    (:data:`JOINT_LINE_RATIO`). The joints give the test its power: without them, two
    wrist markers on the joint line and the two hand markers of the ``two_per_limb``
    subject fit one rigid body within 5 mm whatever the wrist does; the elbow 25 cm away
    does not (17-58 mm). A marker that rides both bones goes up by the proximal
    convention of the module docstring. The stillest candidate goes first.

    The joint to the body the candidate marker comes from is left out of its fit: it is
    the joint the merge would place anew, and the IK put it between a one-marker piece
    and that body, so it carries the split's error rather than the bone's. On real-skin
    seed 19 it kept a soft left thigh (LTHI1 wobbling 7.8 mm) at 14.2 mm, past the limit,
    and the thigh stayed in one-marker pieces with its knee marker on the shank (ARI
    0.94, worst joint 108 mm); without it the thigh is whole (exact, 83 mm). On seed 11
    the same joint spread 19-20 mm; with the thigh whole, one start of the refinement ran
    that knee 42 cm from its markers, which the choice of start now refuses
    (:func:`solver.calibrate._better_start`): ARI 0.94 -> 0.95, its false edge gone. The
    top body's proximal joint, placed from the well-marked body above, keeps the test's
    power. Real-skin seeds 0-10, 12-18 and 20-25 fit as before (medians within 0.2 mm).

    ``X`` (t, M, 3) are the markers on the frames of the IK poses whose body origins,
    each body's proximal joint in the solver's convention, are ``joints_at`` (t, B, 3).

    Measured on the real-skin subject (markers alone, seeds 0-6): true thighs and upper
    arms with their epicondyle spread 3.1-5.5 mm RMS (worst marker 6.7 mm); a thigh pair
    with the fibula head below the knee 9-13 mm (worst marker 12-20 mm). Merging short
    bodies with no marker from below was tried and dropped for sets of three markers: on
    the Plug-in Gait walk it put the finger marker with the two wrist markers (the wrist
    barely turned in 5 s), and the refit then hung the one-marker thigh from the head; on
    the real-skin seeds the one-marker rule merged the same bodies anyway. A set of
    :data:`OWN_BONE_MARKERS` or more is tested by itself, with its joints, when it has a
    joint at both ends (a bone between them). The real rolling take's (numediart) left
    thigh cluster, which step 1 splits into two pairs while the performer rolls on the
    floor, has no marker from below on its joint line, and is one body again (5 of its 6
    named clusters whole, against 4); so is a shank split into knee and fibula-head,
    tibia and malleolus pairs (real-skin seeds 14 and 19 when two groups were let merge
    only within 2.2 times their deviation, not 2.5). Every synthetic case fits as
    before. A wrist pair with the hand's pair below it, the end of the arm, is not
    tested so.

    A set held at both ends with fewer markers, under a parent of three markers or
    more, is tested against that parent alone: one bone turns about one point of its
    parent's frame, so its markers and that point (a linear sphere fit,
    :func:`solver.jointfit.sphere_fit_start`) fit one rigid body within
    :data:`PIVOT_SKIN_M`. The joints of such a set cannot stand in: two one-marker
    bodies in a chain turn as their markers' wobble lets them, and the IK placed their
    joints accordingly. Real-skin seed 40's left clavicle, LCLV and LSHO two one-marker
    bodies in a chain, had its shoulder 184 mm off and reported identifiable: with its
    sternoclavicular pivot the pair spreads 6.2 mm, and the fit is exact (9.0 -> 5.6 mm
    median, worst joint 184 -> 10.5 mm). Seed 13, whose right thigh pair now merges a
    round earlier, is exact too (its LUPA1 had stayed a body of its own; 7.8 -> 7.1 mm,
    but its right elbow, a hinge slid along an axis 20 deg off square to the bone, goes
    14 -> 80 mm). A pivot set goes only where no
    test with the joints claimed its bodies, so every decision those tests made stands.
    Measured over the sweep of 79 synthetic fits (real-skin seeds 0-45, the human,
    occluded, sparse, ``two_per_limb``, chain, two-subject and small-performer cases):
    no body or edge changed elsewhere but on real-skin seed 42 (a body fewer, one false
    edge fewer, ARI 0.85 -> 0.87); the real takes keep their bodies and trees.
    """
    par = skel.parent_index
    mb = skel.marker_body_index
    count = np.bincount(mb, minlength=len(par))
    short = count <= SHORT_BODY
    if not short.any():
        return [], set()
    pj = skel.proximal_joint_index
    of_body = [np.flatnonzero(mb == b) for b in range(len(par))]

    def spread(members: list[int], ms: NDArray[np.intp], donor: int = -1) -> Array | None:
        """Per-marker spread of the group fitted with its outside joints (but the joint to
        ``donor``, the body a candidate marker comes from); None where a point is too
        rarely seen or past the skin level of two wobbles."""
        ties = [members[0]] if par[members[0]] >= 0 else []
        ties += [c for b in members for c in children.get(b, []) if c not in (*members, donor)]
        pts = np.concatenate([X[:, ms], joints_at[:, ties]], axis=1)
        sp = rigid_spread(pts, MIN_SEEN)
        if not np.isfinite(sp).all() or sp.max() > SINGLE_SKIN_M:
            return None
        return sp[: ms.size]

    def held_at_both_ends(members: list[int]) -> bool:
        """Whether the set has a joint above it and one below it. Held at one end only it
        can turn about that end unseen: a wrist pair, whose line is the wrist's flexion
        axis, its proximal joint beside it, and a hand pair below fit one rigid body
        however the wrist flexes (real-skin seed 42 under the 2.2 tolerance above)."""
        below = any(c not in members for b in members for c in children.get(b, []))
        return bool(par[members[0]] >= 0 and below)

    def pivot_spread(members: list[int], ms: NDArray[np.intp]) -> Array | None:
        """Spread of the group's markers, and last of the pivot, fitted rigid with the one
        point of its parent's frame its markers keep their distances to (a linear sphere
        fit); None where the parent has no frame or a point is too rarely seen."""
        piv = sphere_fit_start(X[:, of_body[par[members[0]]]], X[:, ms])
        if piv is None:
            return None
        sp = rigid_spread(np.concatenate([X[:, ms], piv[:, None]], axis=1), MIN_SEEN)
        return sp if np.isfinite(sp).all() else None

    # each child's own spread, the yardstick for its markers, is the same whichever set
    # of short bodies above it asks
    home_of = {
        c: spread([c], of_body[c])
        for c in range(len(par))
        if count[c] > SHORT_BODY and pj[c] >= 0 and short[par[c]]
    }
    cands: list[tuple[float, list[int], int, int, Array, float]] = []
    pivoted: list[tuple[float, list[int], int, int, Array, float]] = []
    for members in _short_sets(short, children):
        ms = np.concatenate([of_body[b] for b in members])
        both = len(members) > 1 and held_at_both_ends(members)
        if both and ms.size >= OWN_BONE_MARKERS:
            sp = spread(members, ms)
            if sp is not None:  # a bone of its own markers: none comes up from below
                cands.append((float(sp.max()), members, -1, -1, sp, 0.0))
        elif both and not short[par[members[0]]]:
            sp = pivot_spread(members, ms)
            if sp is not None and sp.max() <= PIVOT_SKIN_M:  # a bone turning on its parent
                pivoted.append((float(sp.max()), members, -1, -1, sp[: ms.size], 0.0))
        for c in (c for b in members for c in children.get(b, [])):
            if c not in home_of or c in members:
                continue
            at_home = home_of[c]
            if at_home is None or ms.size < 2:  # a bone needs three markers to be tested
                continue
            for k, m in enumerate(map(int, of_body[c])):
                sp = spread(members, np.append(ms, m), c)
                if sp is not None and _joint_line(sp[-1], at_home[k]):
                    cands.append((float(sp.max()), members, c, m, sp, float(at_home[k])))
    names = skel.body_names
    labels = skel.marker_labels
    moves: list[Move] = []
    held: set[int] = set()
    # a pivot set is taken only where no test with joints claimed its bodies: a thigh pair
    # that is one bone with its knee marker too must take that marker along
    for _, members, child, up, sp, home in sorted(cands, key=lambda x: x[0]) + sorted(
        pivoted, key=lambda x: x[0]
    ):
        touched = {*members, child} - {-1}
        if touched & held:
            continue
        held |= touched
        top = members[0]  # the group keeps its most proximal body's name
        group = [int(k) for b in members for k in of_body[b]] + ([up] if up >= 0 else [])
        for k, mk_spread in zip(group, sp, strict=True):
            if mb[k] == top:
                continue
            # a one- or two-marker body is rigid by construction: its own figure is 0
            own = home if k == up else 0.0
            moves.append(Move(labels[k], names[mb[k]], names[top], own, float(mk_spread)))
    return moves, held


def _joint_line(in_group: float, at_home: float) -> bool:
    """A child's marker spreading ``in_group`` (RMS, m) in a short body's group and
    ``at_home`` in its own body rides both, as a joint-line marker does: at skin level in
    the group, and not clearly stiller at home (:data:`JOINT_LINE_RATIO`)."""
    return in_group <= min(SKIN_M, JOINT_LINE_RATIO * at_home)


def _short_sets(short: NDArray[np.bool_], children: dict[int, list[int]]) -> list[list[int]]:
    """Every tree-connected set of at most :data:`MAX_CHAIN` short bodies, its most
    proximal body first (a split segment's pieces hang from one another, but not always
    in a line: a soft marker can hang from its neighbour beside the next segment)."""
    out: list[list[int]] = []
    seen: set[tuple[int, ...]] = set()
    for top in map(int, np.flatnonzero(short)):
        grow = [[top]]
        while grow:
            members = grow.pop()
            key = (members[0], *sorted(members[1:]))
            if key in seen:
                continue
            seen.add(key)
            out.append(members)
            if len(members) < MAX_CHAIN:
                for b in members:
                    kids = [c for c in children.get(b, []) if short[c] and c not in members]
                    grow += [[*members, c] for c in kids]
    return out


def _wanted_singletons(skel: Skeleton, r: Array, count: NDArray[np.intp]) -> dict[int, float]:
    """Per one-marker body, the stillest RMS motion (m) in its frame of a marker of a
    child body (of two markers or more) that rides it by the parent rule
    (:func:`_rides_parent`): a lone marker rising less stilly than that stays where it
    is, to take the child's marker (module docstring). ``count`` (B,): markers per body."""
    par = skel.parent_index
    mb = skel.marker_body_index
    out: dict[int, float] = {}
    for k in range(len(mb)):
        b = int(mb[k])
        p = int(par[b])
        if p < 0 or count[p] != 1 or count[b] < 2:
            continue
        own, up = float(r[k, b]), float(r[k, p])
        if np.isfinite(own) and np.isfinite(up) and _rides_parent(up, own):
            out[p] = min(out.get(p, np.inf), up)
    return out


def _singleton_moves(
    skel: Skeleton,
    r: Array,
    children: dict[int, list[int]],
    single: NDArray[np.bool_],
    wanted: dict[int, float],
) -> tuple[list[Move], set[int]]:
    """One-marker bodies absorbed by the neighbour they ride on (module docstring).

    Taken stillest first; a body that has just lost its marker cannot take one, and a body
    that has just taken one is not dissolved in turn, so two one-marker neighbours merge
    instead of swapping.

    ``wanted`` (:func:`_wanted_singletons`): a one-marker body that a child's marker rides
    more stilly than its own marker rides away stays, to take that marker.

    A one-marker body whose neighbours all have one marker too (a link of a sparse arm)
    stays: a one-marker body's frame is turned to fit its marker about the joint, so a
    marker near that joint stays nearly still in it whether it rides the body or not. On
    the sparse subject's true skeleton, posed without failed frames, the forearm's wrist
    marker (31 mm from the wrist, which turns 31 deg median) moved 12 mm RMS in the
    one-marker hand's frame and 127 mm in the upper arm's, which passed for a soft marker
    of the hand. A split thigh still has its pelvis or shank beside it.
    """
    par = skel.parent_index
    mb = skel.marker_body_index
    names = skel.body_names
    cands: list[tuple[float, int, int, int]] = []
    for k in map(int, np.flatnonzero(single[mb])):
        b = int(mb[k])
        hood = ([int(par[b])] if par[b] >= 0 else []) + children.get(b, [])
        hood = [n for n in hood if np.isfinite(r[k, n])]
        if not hood or single[hood].all():
            continue  # every figure is in a frame one marker sets: nothing to tell by
        hood.sort(key=lambda n: r[k, n])
        best = hood[0]
        if len(hood) > 1:
            if r[k, best] > SINGLE_SKIN_M or r[k, hood[1]] < SINGLE_CONTRAST * r[k, best]:
                continue
        elif r[k, best] > SKIN_M:
            continue  # nothing to contrast with: the plain skin level
        if wanted.get(b, np.inf) < r[k, best]:
            continue  # a child's marker rides this body more stilly than it rides away
        cands.append((float(r[k, best]), k, b, best))
    moves: list[Move] = []
    gone: set[int] = set()
    took: set[int] = set()
    for motion, k, b, to in sorted(cands):
        if to in gone or b in took:
            continue
        moves.append(Move(skel.marker_labels[k], names[b], names[to], float(r[k, b]), motion))
        gone.add(b)
        took.add(to)
    return moves, gone


PLACE_CONTRAST = 2.0
"""A briefly seen marker (:func:`solver.preprocess.rarely_seen_columns`) joins the body
in whose frame it stays stillest only if it moves at least this much more in every other
body's frame. While a limb is still its marker is still in every frame of the limb, and
which body it rides on cannot be told: it is then left out, named, rather than guessed."""


@dataclass(frozen=True)
class Placement:
    """Where a briefly seen marker went (``body`` None: left out), and on what evidence."""

    label: str
    body: str | None
    stillest: str | None  # the body it moved least in (NaN motion: never posed with one)
    motion_m: float  # RMS motion in the stillest body's frame
    runner_up: str | None
    runner_up_m: float
    seen_s: float


def place_markers(
    skel: Skeleton, markers: Array, extra: Array, labels: Sequence[str], rate: float
) -> tuple[Skeleton, list[Placement]]:
    """Put markers that took no part in the fit onto the body they ride on.

    ``markers`` (T, M, 3) in ``skel``'s marker order, ``extra`` (T, K, 3) the other markers
    (named ``labels``) on the same frames. The bodies are posed by the IK from the fitted
    markers on up to :data:`FRAMES` of the frames where an extra marker is seen; a marker
    joins the body in whose frame it is stillest, at skin level (:data:`SKIN_M`) and by a
    clear margin over every other body (:data:`PLACE_CONTRAST`). Its offset is its median
    position in that frame. Joints, bones and the other markers are left as they are: a
    marker seen this briefly would not have moved them much, and refitting from step 2
    would cost a whole fit.
    """
    seen: NDArray[np.bool_] = np.asarray(np.isfinite(extra).all(axis=2))  # (T, K)
    frames = np.flatnonzero(seen.any(axis=1))
    if frames.size == 0 or not labels:
        return skel, []
    idx = frames[evenly_spaced(frames.size, FRAMES)]
    r, med = _motion_in_frames(skel, markers[idx], extra[idx])
    names = skel.body_names
    adds: dict[str, list[tuple[str, MarkerModel]]] = {}
    out: list[Placement] = []
    floor = float(np.median(skel.marker_sd)) if len(skel.markers) else 0.002
    for k, lab in enumerate(labels):
        order = [int(b) for b in np.argsort(np.where(np.isfinite(r[k]), r[k], np.inf))]
        order = [b for b in order if np.isfinite(r[k, b])]
        secs = float(seen[:, k].sum()) / rate
        if not order:
            out.append(Placement(lab, None, None, float("nan"), None, float("nan"), secs))
            continue
        best = order[0]
        second = order[1] if len(order) > 1 else None
        r2 = float(r[k, second]) if second is not None else float("inf")
        ok = r[k, best] <= SKIN_M and r2 >= PLACE_CONTRAST * r[k, best]
        out.append(
            Placement(
                lab,
                names[best] if ok else None,
                names[best],
                float(r[k, best]),
                names[second] if second is not None else None,
                r2,
                secs,
            )
        )
        if ok:
            model = MarkerModel(
                body=names[best],
                offset=tuple(float(v) for v in med[k, best]),  # type: ignore[arg-type]
                sd=max(float(r[k, best]), floor),
            )
            adds.setdefault(names[best], []).append((lab, model))
    if not adds:
        return skel, out
    bodies = tuple(
        dataclasses.replace(b, markers=b.markers + tuple(lab for lab, _ in adds.get(b.name, [])))
        for b in skel.bodies
    )
    new = tuple(pair for b in skel.bodies for pair in adds.get(b.name, []))
    return dataclasses.replace(skel, bodies=bodies, markers=skel.markers + new), out
