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
how every marker set labels them. A marker moves to a **child** only when it is clearly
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

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.ik import PoseSolver
from solver.rotations import matrix_from_quat
from solver.skeleton import Skeleton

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
    X = markers[idx]
    poses = PoseSolver(skel).solve_take(X)
    R = matrix_from_quat(poses.body_rotations)  # (t, B, 3, 3)
    org = np.asarray(poses.body_positions)  # (t, B, 3)
    ok_body = np.asarray(np.isfinite(org).all(axis=2))
    # local[t, m, b] = R_b^T (x_m - o_b)
    d = X[:, :, None, :] - org[:, None, :, :]
    local = np.einsum("tbji,tmbj->tmbi", R, d)
    seen = np.asarray(np.isfinite(local).all(axis=3))
    ok = seen & ok_body[:, None, :]
    loc = np.where(ok[..., None], local, np.nan)
    with np.errstate(all="ignore"):
        med = np.nanmedian(loc, axis=0)
        r = np.sqrt(np.nanmean(((loc - med) ** 2).sum(axis=3), axis=0))
    r[ok.sum(axis=0) < MIN_SEEN] = np.nan
    return np.asarray(r, np.float64)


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
        if p >= 0 and p not in gone and r[k, p] <= min(UP_RATIO * own, SKIN_M):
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
