"""Compare a fitted skeleton with a synthetic subject's ground truth (test helper).

The solver never sees segment names; here each fitted body is matched to the true
segment most of its markers belong to, and each fitted joint to the true joint between
the matched segments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.clustering import adjusted_rand_index
from solver.skeleton import Skeleton


@dataclass
class Match:
    ari: float
    missing_edges: set[frozenset[str]]
    false_edges: set[frozenset[str]]
    joint_errors_mm: dict[str, float]  # true joint name -> error at the rest frame
    bone_errors_mm: list[float]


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
        body_seg[b.name] = max(set(segs), key=segs.count)
    true_edges = {frozenset(p) for p in truth.joint_pairs}
    est = {j.name: frozenset((body_seg[j.parent], body_seg[j.child])) for j in skel.joints}
    est_edges = set(est.values())
    pairs = [frozenset(p) for p in truth.joint_pairs]
    rf = skel.rest_frame if skel.rest_frame is not None else 0
    errors = {}
    est_pos = {}
    for j in skel.joints:
        if est[j.name] not in pairs:
            continue
        k = pairs.index(est[j.name])
        pb = skel.bodies[skel.body_index[j.parent]]
        pos = np.array(pb.rest_position) + np.array(j.offset_in_parent)
        est_pos[truth.joints[k]] = pos
        errors[truth.joints[k]] = float(np.linalg.norm(pos - truth.joint_centres[rf, k]) * 1e3)
    bone_err = []
    jname = {
        j.name: truth.joints[pairs.index(est[j.name])] for j in skel.joints if est[j.name] in pairs
    }
    true_len = {frozenset((b.start, b.end)): b.length for b in truth.bones}
    for b in skel.bones:
        if b.start in jname and b.end in jname:
            key = frozenset((jname[b.start], jname[b.end]))
            if key in true_len:
                bone_err.append(abs(b.length - true_len[key]) * 1e3)
    return Match(ari, true_edges - est_edges, est_edges - true_edges, errors, bone_err)
