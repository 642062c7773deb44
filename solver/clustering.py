"""Step 1 of the method: which markers ride on one rigid body.

Two markers on one bone keep a constant distance, so the statistic is the standard
deviation over time of each pairwise distance (frames where both are seen). Where the
paper spectrally clusters a Gaussian affinity of it, we found (on synthetic skin and the
real 44-marker take) that a single kernel scale cannot serve both a clean pelvis cluster
(1-2 mm) and a wobbly thigh (up to 16 mm) while neighbouring segments share 4-5 mm pairs
near the joint. So each sampling is clustered by a *rigidity-tested agglomeration*:

* groups merge in order of average linkage (mean deviation over all cross pairs, which a
  single low pair near a joint cannot fake);
* a merge is accepted only if the upper quartile of the cross deviations is within
  ``merge_factor`` times the groups' own internal deviation (or the take's noise floor for
  a singleton): the threshold comes from the groups themselves, never from the user. A
  marker joining a group is judged against the group's deviation; two groups against the
  RMS of their two, not the larger: a wobbly group, or one a joint-line marker has
  widened (an elbow marker riding on both forearm and upper arm), would otherwise swallow
  a stiff neighbour (a hand). Measured on the real-skin synthetic human, seeds 0-3: step
  1's ARI 0.70 / 0.67 / 0.74 / 0.70 with the larger, 0.79 / 0.73 / 0.80 / 0.78 with the
  RMS; the clean, occluded, two-marker, sparse, chain and two-subject cases and the real
  takes unchanged (the smaller of the two instead split numediart's clusters further);
* the noise floor is the median over markers of each marker's nearest-neighbour deviation.

Spectral clustering with an eigengap is kept as ``method="spectral"`` for comparison.
Several jittered frame samplings are clustered independently and merged through a
co-association matrix (how often two markers end in one group), cut at one half: a
partition that only one sampling produced cannot win, and no sampling's group count is
forced on the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import squareform

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]


class PairDistanceStats:
    """Running sums of pairwise distances over sampled frames (for incremental use).

    ``update`` is cheap: one ``(F, M, M)`` distance computation for the sampled frames of a
    chunk. The standard deviation comes from the sums; with distances near 1 m and
    deviations near 1 mm the float64 cancellation error is about 1e-10 m, far below noise.
    """

    def __init__(self, n_markers: int) -> None:
        self.n = np.zeros((n_markers, n_markers))
        self.s1 = np.zeros((n_markers, n_markers))
        self.s2 = np.zeros((n_markers, n_markers))
        self.offset: Array | None = None  # per-pair shift for numerical stability

    def update(self, frames: Array) -> None:
        """Add frames ``(F, M, 3)`` (NaN = missing)."""
        if frames.shape[0] == 0:
            return
        diff = frames[:, :, None, :] - frames[:, None, :, :]
        d = np.sqrt((diff**2).sum(axis=3))
        seen = np.isfinite(d)
        if self.offset is None:
            # per-pair shift (any typical distance) so the sums of squares stay small
            cnt = seen.sum(axis=0)
            self.offset = np.where(seen, d, 0.0).sum(axis=0) / np.maximum(cnt, 1)
        dz = np.where(seen, d - self.offset, 0.0)
        self.n += seen.sum(axis=0)
        self.s1 += dz.sum(axis=0)
        self.s2 += (dz**2).sum(axis=0)

    def grow(self, n_new: int) -> None:
        """Make room for ``n_new`` more markers (a live source naming a marker for the first
        time); their pairs start with no samples."""
        if n_new <= 0:
            return
        pad = ((0, n_new), (0, n_new))
        self.n = np.pad(self.n, pad)
        self.s1 = np.pad(self.s1, pad)
        self.s2 = np.pad(self.s2, pad)
        if self.offset is not None:
            self.offset = np.pad(self.offset, pad)

    def std(self, min_count: int = 8) -> tuple[Array, Array]:
        """(M, M) deviation (inf where co-seen fewer than ``min_count`` times) and mean."""
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = self.s1 / self.n
            var = self.s2 / self.n - mean**2
        sd = np.sqrt(np.maximum(var, 0.0))
        sd[self.n < min_count] = np.inf
        np.fill_diagonal(sd, 0.0)
        off = self.offset if self.offset is not None else 0.0
        return sd, mean + off


def sample_frames(
    n_frames: int,
    rate: float,
    rng: np.random.Generator,
    interval_s: float = 0.5,
    min_samples: int = 200,
) -> IntArray:
    """Frame indices every ``interval_s`` with a jitter of a few frames.

    The interval shrinks for short takes so every sampling has about ``min_samples``
    frames; the jitter keeps periodic motion from biasing which phases are seen.
    """
    step = max(1.0, min(interval_s * rate, n_frames / min_samples))
    base = np.arange(0.0, n_frames, step)
    jitter = rng.uniform(-0.4, 0.4, size=base.shape) * step
    idx = np.clip(np.round(base + jitter), 0, n_frames - 1).astype(np.intp)
    return np.unique(idx)


def noise_floor(sd: Array) -> float:
    """Median over markers of their nearest-neighbour deviation (the take's noise level)."""
    s = sd.copy()
    np.fill_diagonal(s, np.inf)
    nn = s.min(axis=1)
    nn = nn[np.isfinite(nn)]
    return float(np.median(nn)) if nn.size else 1e-3


MIN_RIGID_SD_M = 0.0015
"""Smallest tolerance floor of the rigidity test (metres). The floor is measured (the
take's median nearest-neighbour deviation), but on a low-noise system it measures the
steadiest skin pairs only: at 0.3 mm camera noise and 2 mm soft tissue it fell to
1.25 mm, and a thorax (pairs 1.5-3.5 mm, all skin) split in two. Skin markers on one bone
do not keep their distance better than about 1.5 mm s.d., so the floor is not let below
it; articulated pairs vary by centimetres."""

SQRT2 = float(np.sqrt(2.0))

QUANTILE = 0.75
"""Upper quartile of pair deviations, for both the cross pairs and the group's own pairs:
an articulation shows in the pairs far from the joint, which a median can outvote."""


def rigid_agglomerate(sd: Array, merge_factor: float = 2.5) -> IntArray:
    """Cluster markers by rigidity-tested average-linkage agglomeration (see module doc).

    The average linkage between groups is kept in a matrix updated by the Lance-Williams
    rule, so each merge costs one masked ``argmin`` over the groups; the rigidity test's
    quantile is computed only for the pair about to merge.
    """
    M = sd.shape[0]
    floor = max(noise_floor(sd), MIN_RIGID_SD_M)
    big = 1e3
    s = np.where(np.isfinite(sd), sd, big)
    members: list[list[int]] = [[i] for i in range(M)]
    size = np.ones(M)
    internal = np.full(M, floor)
    link = s.copy()
    np.fill_diagonal(link, np.inf)
    active = np.ones(M, bool)
    blocked = np.zeros((M, M), bool)  # pairs that failed the test (until either merges)
    while active.sum() > 1:
        cand = np.where(blocked | ~active[:, None] | ~active[None, :], np.inf, link)
        flat = int(np.argmin(cand))
        a, b = divmod(flat, M)
        if not np.isfinite(cand[a, b]) or cand[a, b] >= big / 2:
            break
        cross = s[np.ix_(members[a], members[b])]
        q = float(np.quantile(cross, QUANTILE))
        multi = len(members[a]) > 1 and len(members[b]) > 1
        if multi:
            # two groups: both must be as rigid as their common tolerance says (module doc)
            tau = merge_factor * max(float(np.hypot(internal[a], internal[b])) / SQRT2, floor)
        else:
            tau = merge_factor * max(internal[a], internal[b], floor)
        if q > tau:
            blocked[a, b] = blocked[b, a] = True
            continue
        merged = members[a] + members[b]
        if multi:
            new_internal = max(internal[a], internal[b])
        else:
            # bounded growth: a wobbly marker may widen its group's tolerance by at most
            # half, or a wobbly trunk snowballs into every neighbour
            sub = s[np.ix_(merged, merged)][np.triu_indices(len(merged), 1)]
            cap = 1.5 * max(internal[a], internal[b], floor)
            new_internal = min(float(np.quantile(sub, QUANTILE)), cap)
        # Lance-Williams update for average linkage; slot ``a`` becomes the merged group
        row = (size[a] * link[a] + size[b] * link[b]) / (size[a] + size[b])
        link[a, :] = row
        link[:, a] = row
        link[a, a] = np.inf
        active[b] = False
        size[a] += size[b]
        members[a] = merged
        members[b] = []
        internal[a] = max(new_internal, floor)
        blocked[a, :] = False
        blocked[:, a] = False
    labels = np.empty(M, np.intp)
    for k, g in enumerate(m for m in members if m):
        labels[g] = k
    return labels


def spectral_eigengap(sd: Array, scale: float | None = None, max_k: int | None = None) -> IntArray:
    """Paper-style spectral clustering (Ng-Jordan-Weiss) with the eigengap choosing k."""
    from scipy.cluster.vq import kmeans2

    M = sd.shape[0]
    sigma = scale if scale is not None else 2.0 * max(noise_floor(sd), 5e-4)
    s = np.where(np.isfinite(sd), sd, 1e3)
    A = np.exp(-0.5 * (s / sigma) ** 2)
    np.fill_diagonal(A, 0.0)
    deg = A.sum(axis=1)
    dinv = 1.0 / np.sqrt(np.maximum(deg, 1e-12))
    L = np.eye(M) - dinv[:, None] * A * dinv[None, :]
    w, v = np.linalg.eigh(L)
    kmax = max_k or M - 1
    gaps = np.diff(w[: kmax + 1])
    k = int(np.argmax(gaps)) + 1
    Y = v[:, :k]
    Y = Y / np.maximum(np.linalg.norm(Y, axis=1, keepdims=True), 1e-12)
    rng = np.random.default_rng(0)
    _, labels = kmeans2(Y, k, minit="++", seed=rng)
    return labels.astype(np.intp)


def coassociation_merge(partitions: list[IntArray]) -> IntArray:
    """Merge several partitions: average linkage on 1 - co-association, cut at 1/2."""
    P = np.stack(partitions)
    M = P.shape[1]
    if M == 1:
        return np.zeros(1, np.intp)
    C = (P[:, :, None] == P[:, None, :]).mean(axis=0)
    D = 1.0 - C
    np.fill_diagonal(D, 0.0)
    Z = linkage(squareform(D, checks=False), method="average")
    labels = fcluster(Z, t=0.5, criterion="distance") - 1
    return _canonical(labels.astype(np.intp))


def _canonical(labels: IntArray) -> IntArray:
    """Relabel so groups are numbered by their first marker (stable across runs)."""
    _, first = np.unique(labels, return_index=True)
    order = np.argsort(first)
    remap = np.empty(order.size, np.intp)
    remap[order] = np.arange(order.size)
    uniq = np.unique(labels)
    lut = {int(u): int(remap[i]) for i, u in enumerate(uniq)}
    return np.array([lut[int(x)] for x in labels], np.intp)


@dataclass(frozen=True)
class Clustering:
    """Result of step 1."""

    labels: IntArray  # (M,) body index per marker (of the markers given)
    sd: Array  # (M, M) pooled pairwise deviation, metres
    floor: float  # noise floor, metres
    agreement: float  # mean co-association purity across samplings (1 = all agreed)
    partitions: tuple[IntArray, ...]


def cluster_markers(
    stats: list[PairDistanceStats], method: str = "rigid", merge_factor: float = 2.5
) -> Clustering:
    """Cluster from one deviation matrix per sampling and merge the samplings.

    Parameters
    ----------
    stats : one :class:`PairDistanceStats` per frame sampling (several, jittered).
    method : ``"rigid"`` (default, see module doc) or ``"spectral"`` (paper's eigengap).
    """
    parts = []
    sds = []
    for st in stats:
        sd, _ = st.std()
        sds.append(sd)
        if method == "spectral":
            parts.append(spectral_eigengap(sd))
        else:
            parts.append(rigid_agglomerate(sd, merge_factor))
    labels = coassociation_merge(parts)
    pooled = np.median(np.stack(sds), axis=0)
    agree = float(np.mean([_ari_like(p, labels) for p in parts]))
    return Clustering(labels, pooled, noise_floor(pooled), agree, tuple(parts))


def _ari_like(a: IntArray, b: IntArray) -> float:
    """Fraction of marker pairs on which two partitions agree (Rand index)."""
    sa = a[:, None] == a[None, :]
    sb = b[:, None] == b[None, :]
    iu = np.triu_indices(a.size, 1)
    return float((sa == sb)[iu].mean()) if iu[0].size else 1.0


def adjusted_rand_index(a: IntArray, b: IntArray) -> float:
    """Adjusted Rand index of two labelings (1 = identical partitions)."""
    a = np.asarray(a)
    b = np.asarray(b)
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    table = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(table, (ai, bi), 1)

    def comb2(x: Array) -> Array:
        return x * (x - 1) / 2

    sum_ij = comb2(table).sum()
    sa = comb2(table.sum(axis=1)).sum()
    sb = comb2(table.sum(axis=0)).sum()
    total = comb2(np.array(float(a.size)))
    expected = sa * sb / total if total > 0 else 0.0
    maxv = 0.5 * (sa + sb)
    if maxv == expected:
        return 1.0
    return float((sum_ij - expected) / (maxv - expected))
