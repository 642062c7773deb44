"""Compare a fitted skeleton with a synthetic subject's ground truth (test helper).

The solver never sees segment names; here each fitted body is matched to the true
segment most of its markers belong to, and each fitted joint to the true joint between
the matched segments.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from replay_tools.synth import make_case
from solver.calibrate import FitReport, fit_with_report
from solver.clustering import adjusted_rand_index
from solver.skeleton import Skeleton


@dataclass
class Match:
    ari: float
    missing_edges: set[frozenset[str]]
    false_edges: set[frozenset[str]]
    joint_errors_mm: dict[str, float]  # true joint name -> error at the rest frame
    bone_errors_mm: list[float]
    joint_index: dict[str, int]  # fitted joint name -> index of its true joint


def match(skel: Skeleton, synth) -> Match:  # type: ignore[no-untyped-def]
    truth = synth.truth
    labels = list(synth.take.labels)
    seg = dict(zip(truth.marker_labels, truth.marker_segments, strict=True))
    true_lab = np.array([truth.segments.index(seg[m]) for m in labels])
    mm = skel.marker_map
    est_lab = np.array([skel.body_index[mm[m].body] if m in mm else -1 for m in labels])
    ari = adjusted_rand_index(est_lab, true_lab)
    body_seg = {}
    for b in skel.bodies:
        segs = [seg[m] for m in b.markers]
        # the majority segment; a tie (a knee-line marker and a shank marker) goes to
        # the segment named first, not to whatever order a set of strings iterates in
        # (that changed with PYTHONHASHSEED and made a fit look different run to run)
        body_seg[b.name] = max(sorted(set(segs)), key=segs.count)
    true_edges = {frozenset(p) for p in truth.joint_pairs}
    est = {j.name: frozenset((body_seg[j.parent], body_seg[j.child])) for j in skel.joints}
    est_edges = set(est.values())
    pairs = [frozenset(p) for p in truth.joint_pairs]
    rf = skel.rest_frame if skel.rest_frame is not None else 0
    index = {j.name: pairs.index(est[j.name]) for j in skel.joints if est[j.name] in pairs}
    errors = {}
    for j in skel.joints:
        if j.name not in index:
            continue
        k = index[j.name]
        pb = skel.bodies[skel.body_index[j.parent]]
        pos = np.array(pb.rest_position) + np.array(j.offset_in_parent)
        errors[truth.joints[k]] = float(np.linalg.norm(pos - truth.joint_centres[rf, k]) * 1e3)
    bone_err = []
    jname = {name: truth.joints[k] for name, k in index.items()}
    true_len = {frozenset((b.start, b.end)): b.length for b in truth.bones}
    for b in skel.bones:
        if b.start in jname and b.end in jname:
            key = frozenset((jname[b.start], jname[b.end]))
            if key in true_len:
                bone_err.append(abs(b.length - true_len[key]) * 1e3)
    return Match(ari, true_edges - est_edges, est_edges - true_edges, errors, bone_err, index)


def fit_case(name: str, seed: int = 0, **overrides: Any) -> tuple[Any, Skeleton, FitReport, Match]:
    """Generate a synthetic case, fit it and match the fit with its truth (the block most
    accuracy tests start with): ``(synth, skeleton, report, match)``."""
    synth = make_case(name, seed=seed, **overrides)
    skel, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    return synth, skel, report, match(skel, synth)
