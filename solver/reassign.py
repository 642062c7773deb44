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
frame. A body whose
marker leaves disappears: its joint was the marker's wobble. The caller refits from
step 2 with the new bodies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.ik import PoseSolver
from solver.rotations import matrix_from_quat
from solver.skeleton import MarkerModel, Skeleton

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
measured at 18 mm and more (a finger marker 8 cm past the wrist) on the sparse takes."""

SINGLE_CONTRAST = 3.0
"""A one-marker body joins a neighbour only if every other neighbour is this much further."""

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


def marker_motion_in_bodies(skel: Skeleton, markers: Array, n_frames: int = FRAMES) -> Array:
    """(M, B) RMS motion (metres) of each marker in each body's IK frame, NaN if unseen.

    ``markers`` (T, M, 3) in ``skel``'s marker order. The spread is taken about the
    per-marker median position so a short burst of bad frames does not set it.
    """
    T = markers.shape[0]
    idx = np.unique(np.linspace(0, T - 1, min(T, n_frames)).astype(np.intp))
    return _motion_in_frames(skel, markers[idx], markers[idx])[0]


def _motion_in_frames(skel: Skeleton, X: Array, E: Array) -> tuple[Array, Array]:
    """RMS motion (K, B) and median position (K, B, 3) of the points ``E`` (t, K, 3) in
    each body's IK frame, the poses solved from the skeleton's markers ``X`` (t, M, 3);
    NaN where a point and a body were posed together fewer than :data:`MIN_SEEN` times."""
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
    med = np.nanmedian(loc, axis=0)
    r = np.sqrt(np.nanmean(((loc - med) ** 2).sum(axis=3), axis=0))
    r[few] = np.nan
    med[few] = np.nan
    return np.asarray(r, np.float64), np.asarray(med, np.float64)


def joint_line_moves(skel: Skeleton, markers: Array) -> list[Move]:
    """Markers that ride better on a neighbouring body (module docstring)."""
    r = marker_motion_in_bodies(skel, markers)
    par = skel.parent_index
    mb = skel.marker_body_index
    children: dict[int, list[int]] = {}
    for b, p in enumerate(par):
        if p >= 0:
            children.setdefault(int(p), []).append(b)
    names = skel.body_names
    count = np.bincount(mb, minlength=len(par))
    single = count == 1
    moves, gone = _singleton_moves(skel, r, children, single)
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


def _singleton_moves(
    skel: Skeleton, r: Array, children: dict[int, list[int]], single: NDArray[np.bool_]
) -> tuple[list[Move], set[int]]:
    """One-marker bodies absorbed by the neighbour they ride on (module docstring).

    Taken stillest first; a body that has just lost its marker cannot take one, and a body
    that has just taken one is not dissolved in turn, so two one-marker neighbours merge
    instead of swapping.
    """
    par = skel.parent_index
    mb = skel.marker_body_index
    names = skel.body_names
    cands: list[tuple[float, int, int, int]] = []
    for k in map(int, np.flatnonzero(single[mb])):
        b = int(mb[k])
        hood = ([int(par[b])] if par[b] >= 0 else []) + children.get(b, [])
        hood = [n for n in hood if np.isfinite(r[k, n])]
        if not hood:
            continue
        hood.sort(key=lambda n: r[k, n])
        best = hood[0]
        if len(hood) > 1:
            if r[k, best] > SINGLE_SKIN_M or r[k, hood[1]] < SINGLE_CONTRAST * r[k, best]:
                continue
        elif r[k, best] > SKIN_M:
            continue  # nothing to contrast with: the plain skin level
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
    idx = frames[np.unique(np.linspace(0, frames.size - 1, min(frames.size, FRAMES)).astype(int))]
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
