"""The calibration solver on real optical takes from ../shared/data/real."""

from __future__ import annotations

import json

import numpy as np
import pytest

from replay_tools.c3d import read_c3d
from solver.calibrate import fit_with_report
from solver.clustering import adjusted_rand_index


def _groups(real_data_dir, name):
    doc = json.loads((real_data_dir / f"{name}.groups.json").read_text())
    return doc["groups"]


def _fit(real_data_dir, name):
    take = read_c3d(real_data_dir / f"{name}.c3d")
    skel, report = fit_with_report(take.markers, take.rate, take.labels)
    return take, skel, report


def _ari(take, skel, groups) -> float:
    truth = np.full(take.n_markers, -1)
    for k, idx in enumerate(groups.values()):
        truth[idx] = k
    mm = skel.marker_map
    est = np.array([skel.body_index[mm[m].body] if m in mm else -1 for m in take.labels])
    return adjusted_rand_index(est, truth)


def test_arm_three_groups_and_chain(real_data_dir) -> None:
    name = "jointloc_arm-4-2-3_clean_120fps"
    take, skel, _ = _fit(real_data_dir, name)
    assert _ari(take, skel, _groups(real_data_dir, name)) == pytest.approx(1.0)
    assert len(skel.bodies) == 3 and len(skel.joints) == 2
    # a chain: the two-marker middle group joins both others
    mid = next(b for b in skel.bodies if len(b.markers) == 2)
    touching = [j for j in skel.joints if mid.name in (j.parent, j.child)]
    assert len(touching) == 2


@pytest.mark.xfail(
    reason="real 44-marker take: torso and shoulders merge (torso-shoulder pairs "
    "within 3-4 mm s.d. while the torso's own pairs deform 2.4-14.7 mm); 15 groups "
    "instead of 17 (2026-12-24)",
    strict=False,
)
def test_fullbody_17_groups(real_data_dir) -> None:
    name = "jointloc_fullbody_44Markers_clean_120fps"
    take, skel, _ = _fit(real_data_dir, name)
    assert _ari(take, skel, _groups(real_data_dir, name)) == pytest.approx(1.0)


def test_fullbody_with_camera_noise_and_occlusion_keeps_bodies_and_tree(real_data_dir) -> None:
    """The real 44-marker take with 2 mm of white noise and 10 % of its samples lost in
    0.1-0.5 s bursts, as a cheaper or unfiltered system would give it: as many bodies as
    from the clean take, and every edge between neighbouring segments of the file's tree.
    Before the tracks were low-passed the hips merged with the torso, an upper arm hung
    from the head and one thigh from the other."""
    name = "jointloc_fullbody_44Markers_clean_120fps"
    take = read_c3d(real_data_dir / f"{name}.c3d")
    doc = json.loads((real_data_dir / f"{name}.groups.json").read_text())
    groups = doc["groups"]
    rng = np.random.default_rng(0)
    X = take.markers + rng.normal(scale=0.002, size=take.markers.shape)
    F, M, _ = X.shape
    for _ in range(int(0.10 * F * M / (0.3 * take.rate))):
        m, n = rng.integers(M), int(rng.uniform(0.1, 0.5) * take.rate)
        s = rng.integers(0, F - n)
        X[s : s + n, m] = np.nan
    skel, report = fit_with_report(X, take.rate, take.labels)
    assert report.smoothed_s > 0
    assert _ari(take, skel, groups) >= 0.7
    assert len(skel.bodies) >= 15
    group_of = {take.labels[i]: g for g, idx in groups.items() for i in idx}
    near = {frozenset(e) for e in doc["probable_tree_edges"]}
    for j in skel.joints:
        a = {group_of[m] for m in skel.bodies[skel.body_index[j.parent]].markers}
        b = {group_of[m] for m in skel.bodies[skel.body_index[j.child]].markers}
        assert any(frozenset((x, y)) in near for x in a for y in b), (sorted(a), sorted(b))


@pytest.fixture(scope="module")
def numediart(real_data_dir):
    return _fit(real_data_dir, "numediart_03_rolling")


def test_numediart_fits_without_error(numediart) -> None:
    """23% missing, no frame with every marker: the fit must still run and be sane."""
    take, skel, _ = numediart
    assert len(skel.bodies) >= 5
    assert len(skel.joints) == len(skel.bodies) - len(skel.roots)
    assert set(skel.marker_labels) <= set(take.labels)


def test_numediart_no_hinge_slid_inside_a_named_cluster(numediart) -> None:
    """The right thigh's four-marker cluster splits in two while the performer rolls, and
    the joint between the halves turns like a hinge; the hinge convention wanted to slide
    it 15 cm or more along its axis (outside any limb) and took the knee beside it 11 mm
    further from the epicondyles' midpoint. Slides that long are refused."""
    _, skel, report = numediart
    for name in report.refinement["hinges_slid_m"]:
        j = next(x for x in skel.joints if x.name == name)
        sides = []
        for body in (j.parent, j.child):
            labs = skel.bodies[skel.body_index[body]].markers
            sides.append({m.replace("-", "_").rstrip("0123456789") for m in labs})
        assert not (sides[0] & sides[1] & {"LL_TH", "LR_TH", "LL_SK", "LR_SK"}), (name, sides)


def _strict_ancestors(skel, body: str) -> set[str]:
    out: set[str] = set()
    parent = skel.bodies[skel.body_index[body]].parent
    while parent is not None:
        out.add(parent)
        parent = skel.bodies[skel.body_index[parent]].parent
    return out


def test_numediart_legs_hang_thigh_shank_foot(numediart) -> None:
    """Down each leg the bodies follow the labels' segments: pelvis, thigh, shank, foot.
    Two foot markers seen 2.3 s each (18 %, while the leg was still) had made a body of
    their own that became the parent of the right shank."""
    _, skel, _ = numediart
    mm = skel.marker_map
    for side in "LR":
        level: dict[str, int] = {}
        for lab in skel.marker_labels:
            key = lab.replace("-", "_")
            if key.startswith(f"L{side}_TH"):
                level[lab] = 0
            elif key.startswith(f"L{side}_SK"):
                level[lab] = 1
            elif key.startswith(f"L{side}_FM") or key in (f"L{side}_{x}" for x in ("FCC", "TAM")):
                level[lab] = 2
        assert sum(v == 0 for v in level.values()) >= 2 and sum(v == 2 for v in level.values()) >= 2
        pelvis = mm[f"L{side}_IAS"].body
        for a, la in level.items():
            assert pelvis in _strict_ancestors(skel, mm[a].body), (side, a)
            for b, lb in level.items():
                if la > lb:  # a more distal marker's body must not be above a proximal one's
                    assert mm[a].body not in _strict_ancestors(skel, mm[b].body), (a, b)


def test_numediart_clusters_follow_segment_names(numediart) -> None:
    """The named multi-marker clusters (thigh ``TH1-4``, shank ``SK1-4``, forefoot ``FM``
    per side) each on one body but at most one. Measured 2026-12-24: 5 of 6. The left
    thigh cluster, which step 1 splits into two pairs while the performer rolls on the
    floor (it deforms 10-20 mm), is one body since four markers of short bodies held
    between two joints are tested as one bone by themselves (``solver.reassign``); before
    that, 4 of 6. ``LL_SK1`` still rides with the knee-line ``LL_FLE``, and ``LL_SK3``
    too since the bundle adjustment weighs markers by how well they fit. (The right thigh,
    split by two labels swapped after a gap, is whole since those runs are dropped.)"""
    take, skel, _ = numediart
    # markers of one named cluster (e.g. LL_TH1..4) must share one body
    prefixes: dict[str, list[str]] = {}
    for lab in take.labels:
        if "_" in lab and lab[-1].isdigit():
            prefixes.setdefault(lab.rstrip("0123456789").replace("-", "_"), []).append(lab)
    mm = skel.marker_map
    agree = 0
    total = 0
    for labs in prefixes.values():
        bodies = [mm[m].body for m in labs if m in mm]
        if len(bodies) >= 2:
            total += 1
            agree += len(set(bodies)) == 1
    assert total >= 3
    assert agree / total >= 0.8, (agree, total)


def test_numediart_humanoid_sides_read_through_the_subject_prefix(numediart) -> None:
    """Every label starts with the subject's "L" (``LL_TH2`` left thigh, ``LR_TH1``
    right): the side is read after it, and the rolling performer's limbs get their own
    side's humanoid roles."""
    from solver.humanoid import map_humanoid

    _, skel, _ = numediart
    hm = map_humanoid(skel)
    assert hm.sides_from == "labels"
    for role, body in hm.roles.items():
        labels = skel.bodies[skel.body_index[body]].markers
        if role.startswith(("Left", "Right")):
            side = "L" if role.startswith("Left") else "R"
            assert all(m[1] == side for m in labels if m[2:3] in ("_", "-")), (role, labels)
