"""Markers on skin: rigid placement, soft-tissue wobble, joint-line blending, noise, gaps.

Real skin markers are not rigidly attached to bone. What a solver meets on real full-body
takes, and what this module imitates:

* **Wobble** (soft-tissue artefact): each marker moves in its segment frame by a smooth,
  zero-mean displacement made of four parts: a slow drift (low-pass filtered noise: skin
  sliding, clothing), an inertial part (a damped spring of about 10 Hz driven by the
  segment's acceleration and by gravity, so the tissue lags, jiggles and sags as the limb
  turns), a part coupled to the angles of the joints the marker is near, and skin stretch
  along the bone (proximal and distal markers of a segment slide apart as nearby joints
  bend). ``amplitude`` is the achieved RMS length of the displacement over the take, per
  marker, exactly; the declared offset is the mean position on the segment.
* **Joint-line blending**: epicondyle, malleolus and acromion markers sit on the skin over a
  joint and ride partly on the neighbouring segment: their position is a weighted mean of
  where the declared segment and the neighbour would carry them.
* **Noise**: white, per axis (``noise`` is the per-axis s.d.).
* **Occlusion**: bursts of 0.05-1 s, clustered in time (someone walks in front, an arm
  covers the chest), some hiding every marker of a segment at once; optional per-sample
  dropout and a forced window for whole limbs.

With ``realskin`` amplitudes (bony landmarks 1-3.5 mm, soft tissue 3.5-8 mm) and 20-30%
blending, the s.d. over time of the distance between two markers of one segment is about
3 mm typically (90th percentile about 7 mm) and 11-13 mm for the worst thigh and upper-arm
pairs, while markers on each side of a knee or ankle (epicondyle and fibular head,
malleolus and toe) stay within 2-5 mm of each other: no single rigidity threshold separates
the segments, as on real data (see ``test_realskin_distance_sd_is_like_real_skin``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import bilinear, butter, lfilter, sosfiltfilt

from replay_tools.synth.bodies import Body
from replay_tools.synth.motion import Kinematics

Array = NDArray[np.float64]
GRAVITY = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class SkinSettings:
    """How markers deviate from rigid placement.

    noise : per-axis s.d. of white noise, metres.
    wobble : RMS soft-tissue displacement, metres: one value for every marker, or a
        ``(lo, hi)`` range to draw per-marker amplitudes from (log-uniform; bony landmarks
        in the lower 60% of the log range, soft tissue in the upper 40%: ``realskin``).
    blend : weight of the neighbouring segment for joint-line markers: one value or a
        ``(lo, hi)`` range drawn per marker. 0 keeps every marker on its own segment.
    mix : relative weights of the (drift, inertial, joint-coupled, stretch) wobble parts.
    drift_hz : cut-off of the slow drift, Hz.
    tissue_hz, tissue_damping : natural frequency (Hz) and damping ratio of the soft
        tissue's spring.
    """

    noise: float = 0.001
    wobble: float | tuple[float, float] = 0.002
    blend: float | tuple[float, float] = 0.0
    mix: tuple[float, float, float, float] = (0.45, 0.3, 0.5, 1.2)
    drift_hz: float = 0.8
    tissue_hz: float = 10.0
    tissue_damping: float = 0.3


@dataclass(frozen=True, eq=False)
class SkinnedMarkers:
    """Markers of one body.

    markers : (T, M, 3) metres, noise and wobble included, no gaps yet.
    rigid : (T, M, 3) where the declared segment alone would carry each marker.
    amplitude : (M,) RMS length of each marker's wobble over the take, metres (exact).
    blend_weight : (M,) weight of the neighbour segment (0 for most markers).
    blend_segment : M names of the neighbour segment ("" when not blended).
    """

    markers: Array
    rigid: Array
    amplitude: Array
    blend_weight: Array
    blend_segment: tuple[str, ...]


def marker_tables(body: Body) -> tuple[tuple[str, ...], NDArray[np.intp], Array]:
    """Labels, (M,) segment index and (M, 3) offsets in the segment frame."""
    index = {s.name: i for i, s in enumerate(body.segments)}
    labels = tuple(m.label for _, m in body.markers)
    seg = np.array([index[s] for s, _ in body.markers], dtype=np.intp)
    off = np.array([m.offset for _, m in body.markers], dtype=np.float64).reshape(-1, 3)
    return labels, seg, off


def rest_origins(body: Body) -> Array:
    """(S, 3) rest-pose world position of every segment origin."""
    index = {s.name: i for i, s in enumerate(body.segments)}
    out = np.zeros((len(body.segments), 3))
    for i, s in enumerate(body.segments):
        o = np.asarray(s.origin, dtype=np.float64)
        out[i] = o if s.parent is None else out[index[s.parent]] + o
    return out


def carry(kin: Kinematics, seg: NDArray[np.intp], offsets: Array) -> Array:
    """(T, M, 3) world positions of points fixed at ``offsets`` (M, 3) in segments ``seg``."""
    R = kin.matrices
    out = kin.positions[:, seg].copy()
    for s in np.unique(seg):  # one matrix product per segment, not a (T, M, 3, 3) gather
        sel = np.flatnonzero(seg == s)
        out[:, sel] += np.matmul(R[:, s], offsets[sel].T).transpose(0, 2, 1)
    return out


def _to_body(R: Array, seg: NDArray[np.intp], v: Array) -> Array:
    """(T, M, 3) world vectors ``v`` of markers on segments ``seg`` in their segment frames."""
    out = np.empty_like(v)
    for s in np.unique(seg):
        sel = np.flatnonzero(seg == s)
        out[:, sel] = np.matmul(v[:, sel], R[:, s])
    return out


def _to_world(R: Array, seg: NDArray[np.intp], v: Array) -> Array:
    """(T, M, 3) segment-frame vectors ``v`` of markers on ``seg`` in the world frame."""
    out = np.empty_like(v)
    for s in np.unique(seg):
        sel = np.flatnonzero(seg == s)
        out[:, sel] = np.matmul(v[:, sel], R[:, s].transpose(0, 2, 1))
    return out


def _amplitudes(body: Body, wobble: float | tuple[float, float], rng: np.random.Generator) -> Array:
    tissue = [m.tissue for _, m in body.markers]
    M = len(tissue)
    if isinstance(wobble, tuple):
        lo, hi = float(wobble[0]), float(wobble[1])
        if not 0 < lo <= hi:
            raise ValueError(f"wobble range must satisfy 0 < lo <= hi, got {wobble}")
        u = rng.uniform(size=M)
        frac = np.array(
            [0.6 * x if t == "bony" else 0.6 + 0.4 * x for t, x in zip(tissue, u, strict=True)]
        )
        amp = lo * (hi / lo) ** frac
    else:
        amp = np.full(M, float(wobble))
    return np.where(np.array([t == "rigid" for t in tissue], dtype=bool), 0.0, amp)


def _normalise(x: Array, floor: float) -> Array:
    """Zero-mean each marker's (T, M, 3) displacement and scale it to unit RMS length.

    ``floor`` is the smallest RMS still scaled up to one: a component that barely moves in
    this take (the joint-coupled parts of a subject standing still) stays small instead of
    being blown up to full amplitude.
    """
    x = x - x.mean(axis=0)
    rms = np.sqrt(np.mean(np.sum(x * x, axis=2), axis=0))
    return x / np.maximum(rms, floor)[None, :, None]


# RMS a component reaches on a range-of-motion take, times about a quarter: below it a
# component is not scaled up (see ``_normalise``). Specific force m/s^2; rotation rad.
_FLOOR_FORCE = 1.0
_FLOOR_ROTATION = 0.1
_FLOOR_STRETCH = 0.01


def _wobble(
    body: Body,
    kin: Kinematics,
    rigid: Array,
    seg: NDArray[np.intp],
    rate: float,
    settings: SkinSettings,
    rng: np.random.Generator,
) -> Array:
    """(T, M, 3) zero-mean wobble in each marker's segment frame, unit RMS length.

    The parts are each brought to unit RMS and mixed by ``settings.mix``; the mix is then
    scaled to unit RMS again, so ``amplitude`` is exactly the achieved RMS.
    """
    T, M, _ = rigid.shape
    w_drift, w_inertial, w_joint, w_stretch = settings.mix
    # 1. drift: zero-phase low-pass filtered white noise.
    white = rng.standard_normal((T, M, 3))
    if T > 12:
        sos = butter(2, min(settings.drift_hz, 0.45 * rate), fs=rate, output="sos")
        drift = _normalise(sosfiltfilt(sos, white, axis=0, padlen=min(T - 1, 60)), 0.0)
    else:
        drift = _normalise(white, 0.0)
    # 2. inertial: damped spring driven by the specific force (acceleration less gravity)
    # in the segment frame: the tissue sags as the limb turns and lags as it accelerates.
    if T >= 3:
        dt = 1.0 / rate
        acc = np.gradient(np.gradient(rigid, dt, axis=0), dt, axis=0)
    else:
        acc = np.zeros_like(rigid)
    force = _to_body(kin.matrices, seg, acc - GRAVITY)
    force -= force.mean(axis=0)
    wn = 2.0 * math.pi * min(settings.tissue_hz, 0.4 * rate)
    b, a = bilinear([wn * wn], [1.0, 2.0 * settings.tissue_damping * wn, wn * wn], fs=rate)
    inertial = _normalise(lfilter(b, a, force, axis=0), _FLOOR_FORCE)
    # 3. coupled to the joints at both ends of the segment (rotation vectors through a
    # random 3x3 per marker and joint, weighted by closeness), and 4. skin stretch: along
    # the bone, markers slide apart in proportion to how far the nearby joints are from
    # rest, proximal markers one way and distal ones the other. Stretch is what makes two
    # soft-tissue markers of one thigh or upper arm vary in distance by a centimetre.
    joint_part = np.zeros((T, M, 3))
    stretch = np.zeros((T, M, 3))
    index = {s.name: i for i, s in enumerate(body.segments)}
    children: dict[int, list[int]] = {i: [] for i in range(len(body.segments))}
    for i, sg in enumerate(body.segments):
        if sg.parent is not None:
            children[index[sg.parent]].append(i)
    # Rotation vectors straight from the quaternions (scipy's as_rotvec is slow here).
    q = kin.local_rotations * np.where(kin.local_rotations[..., 3:] < 0, -1.0, 1.0)
    sin_half = np.linalg.norm(q[..., :3], axis=2)
    bend = 2.0 * np.arctan2(sin_half, q[..., 3])
    scale = np.where(sin_half > 1e-12, bend / np.maximum(sin_half, 1e-300), 2.0)
    rotvec = q[..., :3] * scale[..., None]
    origins = rest_origins(body)
    _, _, offsets = marker_tables(body)
    for m in range(M):
        si = int(seg[m])
        sg = body.segments[si]
        ends = ([] if sg.parent is None else [si]) + children[si]
        pos_rest = origins[si] + offsets[m]
        drive = np.zeros(T)
        for e in ends:
            gain = math.exp(-float(np.linalg.norm(origins[e] - pos_rest)) / 0.2)
            A = rng.standard_normal((3, 3)) / math.sqrt(3.0)
            joint_part[:, m] += gain * (rotvec[:, e] @ A.T)
            drive += gain * bend[:, e]
        distal = origins[children[si][0]] - origins[si] if children[si] else sg.end
        if sg.parent is not None and distal is not None:
            axis = np.asarray(distal, dtype=np.float64)
            length = float(np.linalg.norm(axis))
            lam = float(offsets[m] @ axis) / (length * length)
            stretch[:, m] = np.outer(drive * (lam - 0.5) * length, axis / length)
    joint_part = _normalise(joint_part, _FLOOR_ROTATION)
    stretch = _normalise(stretch, _FLOOR_STRETCH)
    mixed = w_drift * drift + w_inertial * inertial + w_joint * joint_part + w_stretch * stretch
    return _normalise(mixed, 0.0)


def skin_markers(
    body: Body,
    kin: Kinematics,
    rate: float,
    settings: SkinSettings,
    rng: np.random.Generator,
) -> SkinnedMarkers:
    """Place ``body``'s markers on the moving segments and make them behave like skin.

    Every step is vectorised over frames; the only Python loops run over markers and
    joints (a few dozen), never frames.
    """
    labels, seg, off = marker_tables(body)
    M = len(labels)
    rigid = carry(kin, seg, off)
    amp = _amplitudes(body, settings.wobble, rng)
    # Joint-line markers: where the neighbour segment would carry the same rest point.
    index = {s.name: i for i, s in enumerate(body.segments)}
    origins = rest_origins(body)
    bw = np.zeros(M)
    bseg = [""] * M
    for m, (_, spec) in enumerate(body.markers):
        if spec.blend_with is None:
            continue
        if isinstance(settings.blend, tuple):
            w = float(rng.uniform(*settings.blend))
        else:
            w = float(settings.blend)
        if w > 0:
            bw[m] = w
            bseg[m] = spec.blend_with
    out = rigid.copy()
    blended = np.flatnonzero(bw > 0)
    if blended.size:
        nb = np.array([index[bseg[m]] for m in blended], dtype=np.intp)
        rest_world = origins[seg[blended]] + off[blended]
        nb_pos = carry(kin, nb, rest_world - origins[nb])
        wb = bw[blended][None, :, None]
        out[:, blended] = (1.0 - wb) * rigid[:, blended] + wb * nb_pos
    if np.any(amp > 0) and M:
        d_body = _wobble(body, kin, rigid, seg, rate, settings, rng) * amp[None, :, None]
        out += _to_world(kin.matrices, seg, d_body)
    if settings.noise > 0:
        out += settings.noise * rng.standard_normal(out.shape)
    return SkinnedMarkers(
        markers=out,
        rigid=rigid,
        amplitude=amp,
        blend_weight=bw,
        blend_segment=tuple(bseg),
    )


# ---------------------------------------------------------------------- occlusion
@dataclass(frozen=True)
class OcclusionSettings:
    """Where and when markers go missing.

    fraction : target fraction of marker-samples missing (bursts plus dropout).
    burst : (shortest, longest) burst, seconds (log-uniform in between).
    segment_wide : probability that a burst hides every marker of a segment.
    cluster_s : s.d. (s) of burst starts around their cluster centre; bursts come in
        clusters as occluders come and go.
    dropout : probability that any one sample is lost on its own.
    windows : forced gaps, ``((marker indices), t0, t1)`` in seconds, for IK tests.
    """

    fraction: float = 0.03
    burst: tuple[float, float] = (0.05, 1.0)
    segment_wide: float = 0.2
    cluster_s: float = 1.5
    dropout: float = 0.0
    windows: tuple[tuple[tuple[int, ...], float, float], ...] = ()


def occlusion_mask(
    n_frames: int,
    groups: Sequence[Sequence[int]],
    rate: float,
    settings: OcclusionSettings,
    rng: np.random.Generator,
) -> NDArray[np.bool_]:
    """(T, M) True where a marker is hidden.

    ``groups`` lists the marker indices of each segment (the unit of segment-wide
    bursts). Bursts are added in batches sized to the remaining shortfall until the
    target fraction is reached, so the achieved fraction overshoots by at most about one
    batch's last burst. Each batch is laid with difference arrays, not a loop over frames.
    """
    M = sum(len(g) for g in groups)
    T = n_frames
    mask = np.zeros((T, M), dtype=bool)
    if settings.dropout > 0:
        mask |= rng.random((T, M)) < settings.dropout
    target = float(settings.fraction)
    if not 0.0 <= target < 0.9:
        raise ValueError(f"occlusion fraction must be in [0, 0.9), got {target}")
    members = [np.asarray(g, dtype=np.intp) for g in groups]
    group_of = np.zeros(M, dtype=np.intp)
    for i, g in enumerate(members):
        group_of[g] = i
    # Some markers are hidden more than others (hands at the body, medial side, feet).
    weight = rng.gamma(2.0, 1.0, size=M)
    weight /= weight.sum()
    lo, hi = settings.burst
    hi = min(hi, max(lo, T / rate / 20.0))  # short takes: shorter bursts, or one overshoots
    mean_len = (hi - lo) / math.log(hi / lo) * rate if hi > lo else lo * rate
    n_clusters = max(1, round(T / rate / 4.0))
    centres = rng.uniform(0, T, size=n_clusters)
    total = T * M
    for _ in range(200):
        frac = mask.sum() / total
        if frac >= target or M == 0 or T == 0:
            break
        need = (target - frac) * total
        mean_cells = mean_len * (
            1.0 + settings.segment_wide * (np.mean([len(g) for g in groups]) - 1.0)
        )
        n = max(1, round(0.7 * need / max(mean_cells, 1.0)))
        length = np.maximum(1, np.round(np.exp(rng.uniform(math.log(lo), math.log(hi), n)) * rate))
        clustered = rng.random(n) < 0.7
        start = np.where(
            clustered,
            centres[rng.integers(0, n_clusters, n)] + rng.normal(0, settings.cluster_s * rate, n),
            rng.uniform(0, T, n),
        )
        start = np.clip(np.round(start), 0, T - 1).astype(np.intp)
        marker = rng.choice(M, size=n, p=weight)
        whole = rng.random(n) < settings.segment_wide
        rows_m, rows_s, rows_e = [marker[~whole]], [start[~whole]], [start[~whole]]
        rows_e[0] = start[~whole] + length[~whole].astype(np.intp)
        for burst in np.flatnonzero(whole):
            mem = members[group_of[marker[burst]]]
            jitter = rng.integers(0, 4, size=(2, mem.size))  # members vanish a frame or so apart
            rows_m.append(mem)
            rows_s.append(start[burst] + jitter[0])
            rows_e.append(start[burst] + int(length[burst]) - jitter[1])
        mm = np.concatenate(rows_m)
        ss = np.clip(np.concatenate(rows_s), 0, T)
        ee = np.clip(np.concatenate(rows_e), 0, T)
        keep = ee > ss
        diff = np.zeros((T + 1, M), dtype=np.int32)
        np.add.at(diff, (ss[keep], mm[keep]), 1)
        np.add.at(diff, (ee[keep], mm[keep]), -1)
        mask |= np.cumsum(diff[:T], axis=0) > 0
    for idx, t0, t1 in settings.windows:
        a = max(0, math.floor(t0 * rate))
        b = min(T, math.ceil(t1 * rate))
        if b > a and len(idx):
            mask[a:b, np.asarray(idx, dtype=np.intp)] = True
    return mask
