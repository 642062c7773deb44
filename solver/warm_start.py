"""A second start for the refinement after markers change body: the previous pass's joints.

Why: when the second look at the markers (:mod:`solver.reassign`) moves a marker to
another body, the fit is redone from step 2 on the new bodies. Steps 2-4 then start the
refinement afresh, from joint centres that a few skin markers place, and on a hinge
(knee, elbow) the refinement can settle in a poor minimum: a centre 5-14 cm along the
axis with the axis itself 20-70 deg off, which the hinge slide then locks in. The
previous pass had refined that joint already, and usually well (on the real-skin
subject's seed 9 the right elbow was 9 mm from the truth after the first pass and 90 mm
after the second). Its bodies differ from the new ones by the moved markers only, so its
joint centres and marker places carry over.

Carried over as world positions in the rest pose: both passes take the same rest frame
(chosen from the markers alone) and the solver's body frames are world-aligned there, so
a joint is a point and a marker is a point, whatever body they belong to. A body of the
new skeleton is matched to the previous body that holds most of its markers (one to one);
a new joint whose two bodies match the two bodies of a previous joint takes that joint's
centre. Failing that, it takes the centre of the one previous joint between a body
holding markers of its parent and a body holding markers of its child, if there is
exactly one (a body pieced together from several previous ones: :func:`_spanning_joint`).
Everything else (joints between bodies that changed otherwise, the root's origin, markers
the previous pass did not place) keeps what steps 2-4 gave.

The caller refines both starts and keeps the one that fits the markers better
(:func:`solver.calibrate._fit_bodies`): the previous pass may itself have gone wrong on
the marker that has just moved. A start that ends with a joint far from all its markers
is not kept for a better fit (:func:`solver.calibrate._better_start`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from solver.refine import with_offsets
from solver.skeleton import Skeleton

Array = NDArray[np.float64]

REFINE_ITERATIONS = 0
"""Alternation steps the refinement of the carried-over start runs before its bundle
adjustment (a fresh start runs :data:`solver.refine.REFINE_ITERATIONS`, 4): none, since
it starts from a refined skeleton. Measured 2026-12-23 on real-skin seeds 1, 5, 6, 9, 10
and 15 against one step: worst joints 17.5 / 42.8 / 24.8 / 11.7 / 38.8 / 15.4 mm against
17.6 / 13.1 / 25.8 / 47.7 / 37.4 / 13.5 (seed 5 kept the fresh start here, its carried one
there), medians within 0.3 mm; against four steps on seeds 0, 1, 8, 9, 13 and 15, one
step gave worst joints within 3 mm and medians within 0.1 mm, but seed 8's 6.9 against
5.9 mm. Each step is two IK solves over 600 frames."""


def body_matches(new: Skeleton, prev: Skeleton) -> dict[str, str]:
    """New body name -> the previous body holding most of its markers, one to one (a
    previous body claimed by two new ones, as when a body is split, matches neither)."""
    where = {label: m.body for label, m in prev.markers}
    best: dict[str, str] = {}
    for b in new.bodies:  # a loop over bodies
        votes = [where[m] for m in b.markers if m in where]
        if votes:  # ties go to the name sorted first, so the result is deterministic
            best[b.name] = max(sorted(set(votes)), key=votes.count)
    claimed = list(best.values())
    return {n: p for n, p in best.items() if claimed.count(p) == 1}


def warm_start(new: Skeleton, prev: Skeleton) -> Skeleton | None:
    """``new``'s bodies, tree and markers with ``prev``'s joint centres and marker places.

    None when nothing carries over: the two skeletons have different rest frames, or no
    joint of ``new`` joins two bodies that a joint of ``prev`` joined.
    """
    if new.rest_frame is None or new.rest_frame != prev.rest_frame:
        return None
    match = body_matches(new, prev)
    prev_rest = prev.rest_positions
    centre = {  # a joint sits at its child's origin
        frozenset((j.parent, j.child)): prev_rest[prev.body_index[j.child]] for j in prev.joints
    }
    where = prev.marker_map
    holders = {  # new body -> the previous bodies holding its markers
        b.name: {where[m].body for m in b.markers if m in where} for b in new.bodies
    }
    rest = new.rest_positions.copy()
    par = new.parent_index
    carried = 0
    for b, body in enumerate(new.bodies):  # a loop over bodies
        if body.parent is None:
            continue
        a, c = match.get(body.parent), match.get(body.name)
        key = frozenset((a, c)) if a is not None and c is not None else None
        if key is None or key not in centre:
            key = _spanning_joint(holders[body.parent], holders[body.name], centre)
        if key is not None:
            rest[b] = centre[key]
            carried += 1
    if carried == 0:
        return None
    prev_world = prev.rest_marker_positions
    prev_col = {label: k for k, label in enumerate(prev.marker_labels)}
    world = new.rest_marker_positions.copy()
    for k, label in enumerate(new.marker_labels):
        if label in prev_col:
            world[k] = prev_world[prev_col[label]]
    offsets = world - rest[new.marker_body_index]
    joints = np.where((par >= 0)[:, None], rest - rest[np.maximum(par, 0)], 0.0)
    return with_offsets(new, offsets, joints)


def _spanning_joint(
    parent_side: set[str], child_side: set[str], joints: dict[frozenset[str], Array]
) -> frozenset[str] | None:
    """The one previous joint with one body holding markers of the new parent and the
    other markers of the new child, or None if there is none or more than one.

    Why: when a body is pieced together from several previous bodies (the second look's
    group moves: an upper arm of three one-marker bodies made whole), no previous body
    matches it one to one, but the joint to its parent is still the previous joint from
    that parent to its nearest piece, and the joint to its child the one from its last
    piece. Real-skin seed 25's first pass had its right shoulder 14 mm from the truth,
    between the clavicle and the one-marker body of RUPA1; the whole upper arm was
    matched to its middle piece (a tie, to the name sorted first), so the shoulder was
    not carried, steps 2-4 put it 85 mm off and the fit kept it there (76 mm); carried,
    it is 6.6 mm off, its sternoclavicular joint 28 -> 5.3 mm and the marker RMS 4.05 ->
    3.45 mm. Measured over the 79 fits of the second look's
    sweep (2026-12-24): real-skin seeds 0-45 as many exact (43; seed 11 now exact, 63 ->
    12 mm worst joint; seed 13 not, an upper-arm marker alone again, ARI 0.98, but its
    worst joint 80 -> 32 mm), mean of their worst joints 27.6 -> 21.9 mm, of their medians
    6.09 -> 6.04 mm; seed 42's shoulder 204 -> 98 mm; worse: seed 23's left elbow 8 -> 33 mm
    (median 5.9 -> 6.8) and seed 7's 23 -> 32 mm. Joints reported identifiable yet over
    25 mm off: 22 instead of 31 (8 instead of 13 in fits with exact bodies).
    """
    found = [
        key
        for key in joints  # each a parent and a child
        if any(x in parent_side and y in child_side for x in key for y in key if x != y)
    ]
    return found[0] if len(found) == 1 else None
