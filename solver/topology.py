"""Step 2 of the method: score every pair of bodies as a joint, keep the spanning tree.

Each pair's free-point joint fit (:mod:`solver.jointfit`) gives a residual; the residuals
weight a complete graph whose minimum spanning tree is the skeleton. A spanning *tree*
must connect everything, so two performers in one volume would get a bogus edge: an edge
whose score or whose joint-to-marker distance is far above the tree's median is cut,
leaving a forest. Each tree is rooted at its centre (smallest hop eccentricity), which
for a human is the pelvis or trunk.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path

from solver.jointfit import (
    FreeJointFit,
    anchor_frame,
    dof_corrected,
    fill_nan_time,
    fit_free_joints,
    nan_centroid,
    pack_pairs,
    sphere_fit_start,
)
from solver.rigid_skeleton import MIN_JOINT_MARKERS

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]

CUT_SCORE_FACTOR = 5.0
CUT_DISTANCE_FACTOR = 3.0
MIN_CUT_DISTANCE = 0.35
SCORE_EXPONENT = 0.5
"""Weight of the joint-fit residual (relative to the median over trusted pairs) in an
edge's weight: relative motion times sqrt(residual ratio). Measured on seeds 0-3 of the
synthetic cases: three clavicle-clavicle edges became clavicle-thorax, no other edge
changed. A move of an edge only ever goes to a body with more markers, so it ends."""
TRUSTED_JOINT_MARKERS = 5
"""Markers a pair needs for its joint residual to count: with 4 or fewer the fit has at
most one spare equation per frame and can drive its residual below the noise."""
FAR_JOINT_M = 0.30
"""A joint further than this from its two bodies' markers (mean distance) is implausible
on a human (true edges: 0.15-0.22 m on the synthetic human, up to 0.28 m on the real
takes), and its edge weight grows with the square of the excess ratio: the method's own
cost carries a small term on the mean distance for the same reason. On a 5 s Plug-in
Gait walk a one-marker thigh joined the thorax (its sphere centre, the hip, 0.37 m from
the markers) rather than the pelvis (0.19 m), as the thigh marker's distances to the
distant thorax varied less than to the pelvis during the swing."""
FAR_JOINT_EXPONENT = 2.0
TIE_PENALTY = 0.05
"""Relative-motion edge weights are raised by ``TIE_PENALTY / sqrt(pairs)``: 1.8 % for a
thorax-clavicle edge (8 marker pairs), 2.5 % for clavicle-clavicle (4). Only near-ties
change; the smallest value that settled the measured one (0.3 % apart) with margin."""


@dataclass(frozen=True)
class PairScores:
    """Pairwise joint scores between bodies (symmetric ``(B, B)``, inf on the diagonal)."""

    score: Array  # DoF-corrected RMS residual, metres
    rms: Array  # raw RMS residual, metres
    mean_distance: Array  # mean joint-to-marker distance, metres
    centres: dict[tuple[int, int], Array] = field(default_factory=dict)  # (a<b) -> (F, 3)


def best_start_fit(
    markers: Array,
    bodies: list[IntArray],
    pairs: list[tuple[int, int]],
    starts: str = "both",
    **fit_kw: float,
) -> tuple[Array, Array, Array, Array, Array]:
    """Fit the free joint of every pair from several starts; keep the best per pair.

    ``starts``: ``"both"`` (the bodies' midpoint and the rigid-frame sphere fit, the better
    kept per pair) or ``"sphere"`` (the sphere fit where a body has a frame, else the
    midpoint: half the work, for the refit of known joints). A pair with no sphere start
    (neither body has three markers) is also fitted from both sides of its markers' plane
    (:func:`mirror_starts`).
    Returns ``(centres (P,F,3), rms (P,), score (P,), mean_distance (P,), radii (P,N))``.
    """
    groups = [np.concatenate([bodies[a], bodies[b]]) for a, b in pairs]
    X, W, _ = pack_pairs(markers, groups)
    used = {x for pr in pairs for x in pr}
    centroid = {b: fill_nan_time(nan_centroid(markers[:, bodies[b]])) for b in used}
    # one rigid frame per body with three or more markers, shared by all its pairs
    frames = {b: anchor_frame(markers[:, bodies[b]]) for b in used if len(bodies[b]) >= 3}
    mid = []
    sph = []
    no_sphere = []
    for k, (a, b) in enumerate(pairs):
        mid.append(0.5 * (centroid[a] + centroid[b]))
        s = None
        for anchor, moving in ((a, b), (b, a)):
            if frames.get(anchor) is not None:
                s = sphere_fit_start(
                    markers[:, bodies[anchor]], markers[:, bodies[moving]], frames[anchor]
                )
                if s is not None:
                    break
        if s is None and len(groups[k]) >= MIN_JOINT_MARKERS:
            no_sphere.append(k)
        sph.append(s if s is not None else mid[-1])
    start_list = [np.stack(sph)] if starts == "sphere" else [np.stack(mid), np.stack(sph)]
    best: tuple[FreeJointFit, Array] | None = None
    for start in start_list:
        fit = fit_free_joints(X, W, start, **fit_kw)  # type: ignore[arg-type]
        best = (fit, dof_corrected(fit)) if best is None else _better(best, fit, None)
    assert best is not None
    if no_sphere:
        sel = np.array(no_sphere, np.intp)
        for side in mirror_starts(markers, [groups[k] for k in sel]):
            fit = fit_free_joints(X[sel], W[sel], side, **fit_kw)  # type: ignore[arg-type]
            best = _better(best, fit, sel)
    fit, score = best
    return fit.centres, fit.rms, score, fit.mean_distance, fit.radii


def _better(
    best: tuple[FreeJointFit, Array], fit: FreeJointFit, sel: IntArray | None
) -> tuple[FreeJointFit, Array]:
    """Per pair, the lower-scoring of ``best`` and ``fit`` (which covers pairs ``sel``,
    or all of them when None)."""
    f0, s0 = best
    idx = np.arange(len(s0)) if sel is None else sel
    score = dof_corrected(fit)
    won = idx[score < s0[idx]]
    if not won.size:
        return best
    pos = np.searchsorted(idx, won) if sel is not None else won

    def put(old: Array, new: Array) -> Array:
        out = old.copy()
        out[won] = new[pos]
        return out

    merged = FreeJointFit(
        centres=put(f0.centres, fit.centres),
        radii=put(f0.radii, fit.radii),
        rms=put(f0.rms, fit.rms),
        mean_distance=put(f0.mean_distance, fit.mean_distance),
        frame_rms=put(f0.frame_rms, fit.frame_rms),
        n_markers=f0.n_markers,
        cost=put(f0.cost, fit.cost),
    )
    return merged, put(s0, score)


MIRROR_OFFSET = 0.6
"""Distance of the mirror starts from the markers' plane, in units of the markers' RMS
distance from their centroid (about 12 cm for a pelvis with two markers and a thigh with
two)."""


def mirror_starts(markers: Array, groups: list[IntArray]) -> tuple[Array, Array]:
    """Two starts ``(P, F, 3)`` per pair of marker columns, on either side of the plane
    that best fits the pair's markers in each frame.

    Why: four markers (two two-marker bodies) leave the joint a near-mirror twin through
    their plane, and the midpoint start sits on that plane, so the fit falls to whichever
    side its first steps lean; the better side shows in the cost. (Three markers leave an
    exact twin with the same cost, so :func:`best_start_fit` does not try these there.)
    Measured with the true bodies handed in: the ball joints between two-marker bodies of
    the ``two_per_limb`` subject, seed 1, 4-37 mm off from the midpoint (median 20) and
    4-8 mm with these starts as well; the sparse subject's hips (a two-marker pelvis and
    two-marker thighs) 64 and 178 mm off, and 35 and 163 mm. The plane's normal keeps one
    side over time (its sign follows the previous frame's).
    """
    plus, minus = [], []
    for g in groups:
        pts = markers[:, g]
        c = fill_nan_time(nan_centroid(pts))
        seen = np.asarray(np.isfinite(pts).all(axis=2))
        ok = np.asarray(seen.sum(axis=1) >= 3)  # a plane needs three points
        q = np.where(seen[..., None], pts - c[:, None], 0.0)
        _, vec = np.linalg.eigh(np.einsum("tni,tnj->tij", q, q))
        n = fill_nan_time(np.where(ok[:, None], vec[:, :, 0], np.nan))
        flip = np.sign(np.einsum("ti,ti->t", n[1:], n[:-1]))
        n[1:] *= np.cumprod(np.where(flip == 0, 1.0, flip))[:, None]
        spread = np.sqrt((q**2).sum(axis=2).sum(axis=1) / np.maximum(seen.sum(axis=1), 1))
        d = MIRROR_OFFSET * float(np.median(spread[ok])) if ok.any() else 0.0
        plus.append(c + d * n)
        minus.append(c - d * n)
    return np.stack(plus), np.stack(minus)


def fit_with_borrowed_points(
    markers: Array,
    bodies: list[IntArray],
    pairs: list[tuple[int, int]],
    on: list[int],
    borrowed: list[Array],
    starts: str = "both",
    **fit_kw: float,
) -> tuple[Array, Array, Array, Array, Array]:
    """:func:`best_start_fit` for pairs short of markers, each with one more point: body
    ``on[k]`` of pair ``k`` also carries the trajectory ``borrowed[k]`` (F, 3), a joint
    already fitted on it (rigid on that body, so a fourth sphere for the pair's joint).

    All pairs are fitted in one batch; a body borrowing different points for different
    pairs gets a copy per pair.
    """
    M = markers.shape[1]
    Ya = np.concatenate([markers, np.stack(borrowed, axis=1)], axis=1)
    aug = list(bodies)
    sub = []
    for k, ((a, b), side) in enumerate(zip(pairs, on, strict=True)):
        aug.append(np.append(bodies[side], M + k))
        sub.append((len(aug) - 1, b) if side == a else (a, len(aug) - 1))
    return best_start_fit(Ya, aug, sub, starts, **fit_kw)


def candidate_pairs(markers: Array, bodies: list[IntArray], k: int = 6) -> list[tuple[int, int]]:
    """Body pairs worth scoring: each body with its ``k`` nearest bodies.

    Nearness is the median over frames of the closest marker-to-marker distance. Bodies
    joined by a joint are neighbours in space, so this drops most of the ``B^2/2`` pairs
    (and all of a second performer's) without a distance threshold.
    """
    B = len(bodies)
    if B <= k + 1:
        return [(a, b) for a in range(B) for b in range(a + 1, B)]
    F = markers.shape[0]
    sub = markers[np.linspace(0, F - 1, min(F, 100)).astype(np.intp)]
    d = np.linalg.norm(sub[:, :, None] - sub[:, None], axis=3)  # (F, M, M)
    near = np.full((B, B), np.inf)
    for a in range(B):
        for b in range(a + 1, B):
            block = d[:, bodies[a]][:, :, bodies[b]]
            with np.errstate(all="ignore"):
                closest = np.nanmin(np.where(np.isfinite(block), block, np.inf), axis=(1, 2))
            closest = closest[np.isfinite(closest)]
            if closest.size:
                near[a, b] = near[b, a] = float(np.median(closest))
    keep = set()
    for a in range(B):
        for b in np.argsort(near[a])[:k]:
            if np.isfinite(near[a, b]) and a != b:
                keep.add((min(a, int(b)), max(a, int(b))))
    return sorted(keep)


def score_pairs(markers: Array, bodies: list[IntArray]) -> PairScores:
    """Score all body pairs on (already subsampled) frames ``markers (F, M, 3)``."""
    B = len(bodies)
    pairs = candidate_pairs(markers, bodies)
    score = np.full((B, B), np.inf)
    rms = np.full((B, B), np.inf)
    dist = np.full((B, B), np.inf)
    centres: dict[tuple[int, int], Array] = {}
    if pairs:
        c, r, s, d, _ = best_start_fit(markers, bodies, pairs)
        for k, (a, b) in enumerate(pairs):
            centres[(a, b)] = c[k]
            sk = s[k] if np.isfinite(s[k]) else np.inf
            score[a, b] = score[b, a] = sk
            rms[a, b] = rms[b, a] = r[k]
            dist[a, b] = dist[b, a] = d[k]
    return PairScores(score, rms, dist, centres)


@dataclass(frozen=True)
class Tree:
    """The skeleton's topology."""

    parent: IntArray  # (B,) parent body index, -1 for roots
    order: IntArray  # (B,) bodies parents-first
    edges: tuple[tuple[int, int], ...]  # (parent, child) in ``order``
    cut: tuple[tuple[int, int], ...]  # spanning-tree edges removed as implausible


def relative_motion(sd: Array, bodies: list[IntArray]) -> Array:
    """(B, B) median deviation of the distances between the markers of two bodies.

    Markers one joint apart vary less than markers two joints apart, so this ranks
    neighbours without any joint model; unlike the joint fit it needs no minimum number
    of markers, which is what makes it informative for one- and two-marker bodies.
    """
    B = len(bodies)
    out = np.full((B, B), np.inf)
    for a in range(B):
        for b in range(a + 1, B):
            x = sd[np.ix_(bodies[a], bodies[b])].ravel()
            x = x[np.isfinite(x)]
            if x.size:
                out[a, b] = out[b, a] = float(np.median(x))
    return out


SHARED_JOINT_M = 0.06
"""Two joints of one body closer than this (median over frames) are the same place on it,
within what a joint estimate can tell on a skin-marker take."""
REATTACH_RATIO = 1.25
"""How much worse (relative weight) the edge to the hub may be and still be preferred."""


def _reattach_at_shared_joints(
    edges: list[tuple[int, int]],
    w: Array,
    big: float,
    centres: dict[tuple[int, int], Array],
    n_markers: IntArray,
) -> list[tuple[int, int]]:
    """Hang a body from the hub rather than from a sibling that meets the hub where it does.

    The two clavicles both meet the thorax at the sternum: the tree thorax - clavicle_r -
    clavicle_l puts the clavicle_l joint where clavicle_r's own joint to the thorax is, and
    the data cannot tell it from thorax - clavicle_l (weights within a few per cent, and
    the choice flips between refits of a live calibration). When body C hangs from P at a
    joint within ``SHARED_JOINT_M`` of P's joint to a neighbour G that carries more
    markers (the trunk), and the edge C - G was fitted and is nearly as good
    (``REATTACH_RATIO``), C hangs from G. Replacing C - P by C - G keeps a tree: G is on
    P's side of the cut.
    """
    cur = [(int(a), int(b)) for a, b in edges]
    for _ in range(len(cur)):  # each move goes to a body with more markers: a few at most
        move = _first_reattachment(cur, w, big, centres, n_markers)
        if move is None:
            break
        cur[move[0]] = move[1]
    return cur


def _first_reattachment(
    edges: list[tuple[int, int]],
    w: Array,
    big: float,
    centres: dict[tuple[int, int], Array],
    n_markers: IntArray,
) -> tuple[int, tuple[int, int]] | None:
    """The first edge C - P that should become C - G (see the caller), as (index, (G, C))."""
    nbr: dict[int, set[int]] = {}
    for a, b in edges:
        nbr.setdefault(a, set()).add(b)
        nbr.setdefault(b, set()).add(a)
    for k, (a, b) in enumerate(edges):
        for c, p in ((a, b), (b, a)):
            for g in sorted(nbr[p] - {c}):
                hub = n_markers[g] > n_markers[p] and w[g, c] < big
                if hub and w[g, c] <= REATTACH_RATIO * w[p, c] and _same_place(centres, c, p, g):
                    return k, (g, c)
    return None


def _same_place(centres: dict[tuple[int, int], Array], c: int, p: int, g: int) -> bool:
    """Is joint C - P where joint P - G is (median over frames within SHARED_JOINT_M)?"""
    j_cp, j_pg = centres.get((min(c, p), max(c, p))), centres.get((min(p, g), max(p, g)))
    if j_cp is None or j_pg is None:
        return False
    with np.errstate(invalid="ignore"):
        d = np.linalg.norm(j_cp - j_pg, axis=1)
    d = d[np.isfinite(d)]
    return bool(d.size) and float(np.median(d)) < SHARED_JOINT_M


def spanning_forest(scores: PairScores, n_markers: IntArray, motion: Array | None = None) -> Tree:
    """Minimum spanning tree of the pair scores, with implausible edges cut.

    With ``motion`` (:func:`relative_motion`), edges are weighted by the relative motion,
    over the pairs whose joint was fitted (the joint score alone is blind for pairs with
    few markers: it can be driven to zero), scaled by the joint score where the pair has
    enough markers to trust it (``SCORE_EXPONENT``) and by a small penalty for weights
    measured over few marker pairs (``TIE_PENALTY``). The joint fit still decides which
    pairs are candidates and which edges are cut. Without ``motion`` the joint scores
    weight the edges, as in the paper.
    """
    B = scores.score.shape[0]
    if B == 1:
        return Tree(np.array([-1], np.intp), np.array([0], np.intp), (), ())
    # only pairs whose joint was fitted can be edges: the cut below needs their joint
    scored = np.isfinite(scores.score)
    if motion is None:
        w = scores.score.copy()
    else:
        # The weight is a median over n_a * n_b marker pairs: between near-equal weights
        # (both clavicles meet the thorax at the sternum, so clavicle-clavicle moves as
        # little as clavicle-thorax, within 0.5 %) prefer the edge measured over more
        # pairs, as an upper confidence bound would (its error shrinks as 1/sqrt(pairs)).
        n = n_markers.astype(np.float64)
        w = np.where(scored, motion * (1.0 + TIE_PENALTY / np.sqrt(np.outer(n, n))), np.inf)
        # Where the joint fit is over-determined enough to trust (5 markers or more on
        # the pair), its residual also weighs in, as the paper's only weight, relative to
        # the median over trusted pairs: a pair whose joint fits well earns a discount
        # that a pair too small to be judged (two clavicles, 2 + 2 markers) cannot. The
        # clavicles meet the thorax at the sternum and can move less against each other
        # than against the thorax (16 % less on two_subjects seed 0).
        tot = n[:, None] + n[None, :]
        rel = scored & (tot >= TRUSTED_JOINT_MARKERS)
        if rel.any():
            med = float(np.median(scores.score[rel]))
            ratio = np.where(rel, scores.score, med) / max(med, 1e-12)
            w = np.where(rel, w * ratio**SCORE_EXPONENT, w)
        far = np.nan_to_num(scores.mean_distance, nan=0.0, posinf=0.0) / FAR_JOINT_M
        w = np.where(scored & (far > 1.0), w * np.maximum(far, 1.0) ** FAR_JOINT_EXPONENT, w)
    finite = np.isfinite(w)
    big = (np.nanmax(w[finite]) if finite.any() else 1.0) * 1e3 + 1.0
    w[~finite] = big
    np.fill_diagonal(w, 0.0)
    mst = minimum_spanning_tree(w + 1e-12 * (1 - np.eye(B))).toarray()
    edges = [(int(a), int(b)) for a, b in zip(*np.nonzero(mst), strict=True)]
    if motion is not None:
        edges = _reattach_at_shared_joints(edges, w, big, scores.centres, n_markers)
    e_w = np.array([w[a, b] for a, b in edges])
    e_dist = np.array([scores.mean_distance[a, b] for a, b in edges])
    ok_w = e_w < big
    med_w = float(np.median(e_w[ok_w])) if ok_w.any() else 0.0
    far_cut = cut_distance(e_dist)
    keep: list[tuple[int, int]] = []
    cut: list[tuple[int, int]] = []
    for (a, b), s, d in zip(edges, e_w, e_dist, strict=True):
        # an edge the spanning tree needed only to connect (never scored), a joint far
        # from its markers, or an edge far worse than the tree's typical one
        too_far = not np.isfinite(d) or d > far_cut
        too_bad = s >= big or s > CUT_SCORE_FACTOR * med_w
        (cut if (too_far or too_bad) else keep).append((a, b))
    return rooted_tree(B, keep, cut, n_markers)


def cut_distance(dists: Array) -> float:
    """Mean joint-to-marker distance beyond which a tree edge is cut: ``CUT_DISTANCE_FACTOR``
    times the median over the tree's edges (``dists``, non-finite ignored), never below
    ``MIN_CUT_DISTANCE``."""
    d = dists[np.isfinite(dists)]
    return max(CUT_DISTANCE_FACTOR * (float(np.median(d)) if d.size else 0.0), MIN_CUT_DISTANCE)


def rooted_tree(
    B: int, keep: list[tuple[int, int]], cut: list[tuple[int, int]], n_markers: IntArray
) -> Tree:
    """The forest of the ``keep`` edges over ``B`` bodies, each tree rooted at its centre
    (ties to the body with more markers) and listed parents first."""
    adj = np.zeros((B, B))
    for a, b in keep:
        adj[a, b] = adj[b, a] = 1
    hops = shortest_path(adj, unweighted=True, directed=False)
    parent = np.full(B, -1, np.intp)
    order: list[int] = []
    seen = np.zeros(B, bool)
    for start in range(B):
        if seen[start]:
            continue
        comp = np.flatnonzero(np.isfinite(hops[start]))
        ecc = hops[np.ix_(comp, comp)].max(axis=1)
        # centre of the tree; ties go to the body with more markers
        cand = comp[ecc == ecc.min()]
        root = int(cand[np.argmax(n_markers[cand])])
        queue = [root]
        seen[root] = True
        while queue:
            u = queue.pop(0)
            order.append(u)
            for v in np.flatnonzero(adj[u]):
                if not seen[v]:
                    seen[v] = True
                    parent[v] = u
                    queue.append(int(v))
    tree_edges = tuple((int(parent[c]), int(c)) for c in order if parent[c] >= 0)
    return Tree(parent, np.array(order, np.intp), tree_edges, tuple(cut))


def rejoin_short_edges(
    markers: Array, bodies: list[IntArray], tree: Tree, scores: PairScores
) -> Tree:
    """Put back cut edges that only lacked a point to be judged by.

    A pair with three markers between its bodies (a one-marker thigh and a two-marker
    shank, ``THI`` | ``TIB``, ``ANK``) has no joint score, so only its relative motion
    weighs it, and markers far from the knee move a lot: on a synthetic human with the
    left thigh cut down to one marker that edge weighed 6.6 times the tree's median and
    was cut, leaving shank and foot as a second performer. The located joint at the other
    end of either body (the hip) is a fourth point rigid on it; a true joint meets all
    four spheres, an edge between unrelated bodies does not. The edge goes back when that
    fit scores within :data:`CUT_SCORE_FACTOR` of the tree's trusted edges and its joint
    is near the markers; ``markers`` are the frames ``scores`` were fitted on.

    An edge with a body of one or two markers is tried too, whatever the pair's total: such
    a body has no rigid frame of its own, and when its markers wobble the pair's own fit
    goes astray. On real-skin seed 11 the left thigh's two markers (7.5 mm of wobble)
    against the shank's four put the knee 0.47 m from its markers and the edge at over
    five times the median; with the hip it fits, and the leg is no longer a second
    performer. Between two performers' bodies the borrowed joint meets nothing (the
    synthetic two-subject seeds 0-3 stay two trees).
    """
    n = np.array([len(b) for b in bodies])
    short = [(a, b) for a, b in tree.cut if n[a] + n[b] < MIN_JOINT_MARKERS or min(n[a], n[b]) < 3]
    kept = list(tree.edges)
    trusted = [
        scores.score[a, b]
        for a, b in kept
        if n[a] + n[b] >= TRUSTED_JOINT_MARKERS and np.isfinite(scores.score[a, b])
    ]
    if not short or not trusted:
        return tree
    limit = CUT_SCORE_FACTOR * float(np.median(trusted))
    far = cut_distance(np.array([scores.mean_distance[a, b] for a, b in kept]))
    # every (cut edge, located joint on either of its bodies) in one batch
    tried, on, borrowed = [], [], []
    for a, b in short:
        for x, y in kept:
            key = (min(x, y), max(x, y))
            if {x, y} & {a, b} and n[x] + n[y] >= MIN_JOINT_MARKERS and key in scores.centres:
                tried.append((a, b))
                on.append(a if a in (x, y) else b)
                borrowed.append(scores.centres[key])
    if not tried:
        return tree
    _, _, score, dist, _ = fit_with_borrowed_points(markers, bodies, tried, on, borrowed)
    ok = np.isfinite(score) & (dist <= far) & (score <= limit)
    good = {t for t, k in zip(tried, ok, strict=True) if k}
    back = [e for e in short if e in good]
    if not back:
        return tree
    cut = [e for e in tree.cut if e not in back]
    keep = [*kept, *back]
    return rooted_tree(len(bodies), keep, cut, n)
