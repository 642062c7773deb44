"""Calibration solver against synthetic ground truth (fixed seeds) and bad input.

Targets from the issue that the solver does not reach yet are written as ``xfail``
tests with the measured figure in the reason, so they show in every run instead of
being hidden; they turn into failures of the xfail (XPASS is reported) once reached.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.calibrate import IncrementalCalibrator, fit_skeleton, fit_with_report
from solver.errors import BadInputError, NotIdentifiableError, SkeletonFileError, TooFewFramesError
from solver.skeleton import Skeleton
from tests.solver.truth_match import fit_case, match


@pytest.fixture(scope="module")
def human():
    synth = make_case("human", seed=0)
    skel, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    return synth, skel, report, match(skel, synth)


def test_human_clusters_and_tree_exact(human) -> None:
    synth, skel, _, m = human
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges
    assert not m.false_edges
    assert len(skel.bodies) == len(synth.truth.segments)
    assert len(skel.roots) == 1


def test_human_joint_target_5mm_median_10mm_worst(human) -> None:
    """The issue's targets on seed 0: measured 2.1 mm median, 8.5 mm worst, bones 1.3 mm
    median (before the bundle adjustment: 3.4, 8.7 and 2.5 mm)."""
    _, _, report, m = human
    errs = np.array(list(m.joint_errors_mm.values()))
    assert len(errs) == 17
    assert np.median(errs) <= 5.0, m.joint_errors_mm
    assert errs.max() <= 10.0, m.joint_errors_mm
    assert np.median(m.bone_errors_mm) <= 3.0, m.bone_errors_mm
    assert report.refinement["kept"]
    slid = set(report.refinement["hinges_slid_m"])
    assert len(slid) == 4, slid  # both knees and both elbows


def test_human_every_joint_located_and_its_uncertainty_reported(human) -> None:
    """The fit's uncertainty must not cry wolf on a well-marked subject: every joint of the
    human is identifiable, each carries an uncertainty, and those below the 8 mm limit
    (measured at most 1.5 mm for ball joints; hinges are judged across their axis)."""
    _, skel, report, _ = human
    assert all(j.identifiable for j in skel.joints), [
        (e["name"], e["why_not_identifiable"]) for e in report.joints if not e["identifiable"]
    ]
    unc = [j.uncertainty for j in skel.joints]
    assert all(u is not None and 0.0 < u < 0.004 for u in unc), unc
    reported = {e["name"]: e["uncertainty_m"] for e in report.joints}
    assert reported == {j.name: j.uncertainty for j in skel.joints}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_human_other_seeds_joint_targets(seed: int) -> None:
    """The issue's 5 mm median, 10 mm worst and 3 mm bones on seeds 1-3: measured 2.3/2.6/3.7
    mm median, 8.8/8.4/6.8 mm worst, bones 1.8/2.3/1.8 mm. Before the bundle adjustment
    seeds 1 and 2 missed the worst joint (11.3 and 11.8 mm, knees)."""
    _, _, _, m = fit_case("human", seed=seed)
    # seed 2 has the near-tie of clavicle-clavicle and clavicle-thorax (0.3 % apart)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges, (m.missing_edges, m.false_edges)
    errs = np.array(list(m.joint_errors_mm.values()))
    assert np.median(errs) <= 5.0, m.joint_errors_mm
    assert errs.max() <= 10.0, m.joint_errors_mm
    assert np.median(m.bone_errors_mm) <= 3.0, m.bone_errors_mm


def test_hinges_set_by_convention_are_marked_and_said(human) -> None:
    """Knees and elbows, whose centre along the axis is set by the convention, carry their
    axis in the skeleton (file included) and the fit summary says how the centre was set.
    Before, the refinement slid them but no joint of the human was marked a hinge."""
    from service.commands.fit import summary

    _, skel, report, _ = human
    slid = report.refinement["hinges_slid_m"]
    assert slid
    back = Skeleton.from_json(skel.to_json())
    text = summary(skel, report).splitlines()
    for name in slid:
        j = next(x for x in back.joints if x.name == name)
        assert j.hinge_axis is not None and abs(np.linalg.norm(j.hinge_axis) - 1) < 1e-6
        line = next(t for t in text if t.strip().startswith(f"joint {name}:"))
        assert "midway between its neighbouring joints" in line, line


def test_summary_lists_each_bone_between_its_joints(human) -> None:
    """Each bone on a line of its own: its body (with the humanoid role where one was
    found), the two joints it runs between and its length. The summary used to print
    ``b0 0.373, b0 0.186, ...``, which does not say which bone of the trunk is which."""
    from service.commands.fit import humanoid_roles, summary

    _, skel, report, _ = human
    text = summary(skel, report).splitlines()
    roles = humanoid_roles(skel)
    assert len(roles) >= 15
    for b in skel.bones:
        line = next(t for t in text if f" {b.start} -> {b.end} " in t)
        assert line.split()[0] == b.body and line.endswith(f"{b.length:.3f}"), line
        if b.body in roles:
            assert roles[b.body] in line, line


def test_report_has_stages_and_joints(human) -> None:
    _, skel, report, _ = human
    doc = report.to_dict()
    assert set(doc["stage_seconds"]) >= {"clustering", "topology", "joints", "rigid_skeleton"}
    assert len(doc["joints"]) == len(skel.joints)
    assert all(0.0 <= j["coverage"] <= 1.0 for j in doc["joints"])


def test_skeleton_json_round_trip(human, tmp_path) -> None:
    _, skel, _, _ = human
    p = tmp_path / "s.json"
    skel.save(p)
    back = Skeleton.load(p)
    assert back == skel
    np.testing.assert_allclose(back.marker_offsets, skel.marker_offsets)
    doc = skel.to_dict()
    assert doc["format"] == "bonestream.skeleton" and doc["units"] == "m"
    names = [b["name"] for b in doc["bodies"]]
    for b in doc["bodies"]:  # parents first
        assert b["parent"] is None or names.index(b["parent"]) < names.index(b["name"])
    # "version" is the skeleton's (what a pose's sver matches), "format_version" the layout's
    v3 = skel.with_version(3)
    d3 = v3.to_dict()
    assert (d3["version"], d3["format_version"], d3["skeleton_version"]) == (3, 1, 3)
    assert Skeleton.from_dict(d3).skeleton_version == 3
    # a file from before format_version: "version" was the layout's, the skeleton's apart
    legacy = {k: v for k, v in d3.items() if k != "format_version"} | {"version": 1}
    assert Skeleton.from_dict(legacy).skeleton_version == 3
    with pytest.raises(SkeletonFileError, match="format version 2"):
        Skeleton.from_dict(d3 | {"format_version": 2})
    # joints' uncertainty: optional (files from before it load with None), checked
    assert all(j["uncertainty"] is not None for j in doc["joints"])
    stripped = [{k: v for k, v in j.items() if k != "uncertainty"} for j in doc["joints"]]
    older = doc | {"joints": stripped}
    assert all(j.uncertainty is None for j in Skeleton.from_dict(older).joints)
    bad = doc | {"joints": [doc["joints"][0] | {"uncertainty": "small"}, *doc["joints"][1:]]}
    with pytest.raises(SkeletonFileError, match="uncertainty"):
        Skeleton.from_dict(bad)


def test_chain_middle_rod_within_1mm() -> None:
    synth = make_case("chain", seed=0)
    skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert max(m.joint_errors_mm.values()) <= 3.0, m.joint_errors_mm
    assert m.bone_errors_mm and max(m.bone_errors_mm) <= 1.0, m.bone_errors_mm


def test_occluded_clusters_and_tree() -> None:
    synth = make_case("human_occluded", seed=0)
    skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert m.ari >= 0.95
    assert not m.missing_edges and not m.false_edges


@pytest.fixture(scope="module")
def sparse():
    synth = make_case("sparse", seed=0)
    skel, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    return synth, skel, match(skel, synth), report


def test_sparse_tree_nearly_exact(sparse) -> None:
    """One or two markers per bone: measured 17 of 18 bodies (the lumbar marker rides with
    the thorax: 9-11 deg of trunk motion) and every other edge right."""
    _, _, m, _ = sparse
    assert m.ari >= 0.85
    assert len(m.missing_edges) <= 2 and len(m.false_edges) <= 1


def test_sparse_joints_short_of_markers_are_not_identifiable(sparse) -> None:
    """A joint between bodies carrying fewer than 4 markers in all cannot be located
    (three spheres meet for any radii): the skeleton must say so, not pass it off."""
    _, skel, _, _ = sparse
    n = {b.name: len(b.markers) for b in skel.bodies}
    short = [j for j in skel.joints if n[j.parent] + n[j.child] < 4]
    assert short, "the sparse case has one-marker bodies next to each other"
    assert not any(j.identifiable for j in short)
    assert any(j.identifiable for j in skel.joints if n[j.parent] + n[j.child] >= 4)


def test_sparse_joints_reported_identifiable_are_where_the_truth_is(sparse) -> None:
    """What the skeleton calls identifiable must be near the true centre: on the sparse
    case the hips and sternoclavicular joints (two or three markers each side, above and
    below chains of one-marker bodies) came out 44-122 mm off and were reported
    identifiable. The fit's own uncertainty (8.8-18 mm, 1 s.d.) now marks them loose;
    the neck, 15 mm off, stays. The test is against the generator's centres."""
    synth, skel, m, report = sparse
    located = [j.name for j in skel.joints if j.identifiable]
    assert located, "some joint of the sparse case is located"
    errors = {  # the false edge (the thorax with the lumbar marker, to the pelvis) has no truth
        n: m.joint_errors_mm[synth.truth.joints[m.joint_index[n]]]
        for n in located
        if n in m.joint_index
    }
    assert errors, "a located joint with a true counterpart"
    assert max(errors.values()) < 25.0, errors
    loose = [j for j in report.joints if j.get("loosely_located")]
    assert loose and all("located only to" in j["why_not_identifiable"] for j in loose)
    from service.commands.fit import summary

    text = summary(skel, report)
    for j in loose:
        assert f"joint {j['name']}: not identifiable: located only to" in text, text


def test_sparse_bundle_adjustment_runs_with_a_joint_held() -> None:
    """The bundle adjustment holds a joint that runs far from its markers (on the sparse
    subject's seed 1, two joints of the trunk) and runs again; a held joint then cannot be
    "astray" a second time. It was, as the parent's markers moved by a millimetre: three
    runs each held the same joint and the whole tree fell back to the alternation's
    offsets, on every take where a joint was held (the real-skin seed 2: joints 12.3 mm
    median, 7.0 with the bundle). (Seed 0 held the thorax to shoulder joint until the
    topology fit stopped passing on points its frames left undetermined.)"""
    synth = make_case("sparse", seed=1)
    _, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    held = report.refinement["bundle_held"]
    assert held, "this take holds a joint: the test needs one"
    assert len(held) == len(set(held)), held
    assert report.refinement["bundle_rms_m"], "the bundle adjustment's result was dropped"


@pytest.mark.xfail(
    reason="sparse: lumbar single marker merges with the thorax (ARI 0.87); joint "
    "centres 57-60 mm median on seeds 0-1 (2026-12-24; target 10 mm), 57 mm even with "
    "the true bodies and tree: a joint between bodies with fewer than 4 markers in all "
    "cannot be located (reported as not identifiable)",
    strict=False,
)
def test_sparse_exact_and_joints_within_10mm(sparse) -> None:
    _, _, m, _ = sparse
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 10.0


def test_two_markers_per_limb_exact_and_hinges_placed() -> None:
    """Two markers on every limb segment (Plug-in Gait's thigh, shank and foot): clusters
    and tree exact, joints within the issue's sparse target (10 mm median). Elbows and
    knees turn as hinges, whose centre only a convention places along the axis; two-marker
    bodies were left out of the hinge test and their elbows stayed 28-31 mm off along the
    axis on this seed (then 15-17 mm; with the bundle adjustment median 2.9 mm, elbows
    within 10 mm, the worst joint a knee at 22 mm, which was 46; with the pairs of two-marker
    bodies also fitted from both sides of their markers' plane, the worst is 7 mm; with
    the bundle's marker weights, solver.refine ``bundle_weights``, the right knee is 16 mm
    off, 3.7 mm before: both markers of the two-marker right thigh fit worse than the
    median and weigh about half, RTHI2 0.49 and RKNE 0.42, so less holds its spin)."""
    synth, skel, report, m = fit_case("two_per_limb", seed=0)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 5.0, m.joint_errors_mm
    assert max(m.joint_errors_mm["elbow_l"], m.joint_errors_mm["elbow_r"]) < 12.0, m.joint_errors_mm
    assert max(m.joint_errors_mm.values()) < 20.0, m.joint_errors_mm
    n = {b.name: len(b.markers) for b in skel.bodies}
    slid = report.refinement["hinges_slid_m"]
    assert any(n[j.parent] == n[j.child] == 2 for j in skel.joints if j.name in slid), slid
    # The skeleton calls them hinges, with the generator's axis (rest frame, parent body):
    # measured 1-8 deg here but 21 deg for the right knee, the worst joint (22 mm; its
    # two-marker rotations are the least hinge-like), 0.4-3.9 deg on the full-marker human,
    # whose knees also turn 3-5 deg about their other axes (before the bundle adjustment
    # 4-13 and 2-11 deg). Before that, no joint was marked.
    from scipy.spatial.transform import Rotation

    tr = synth.truth
    rf = skel.rest_frame or 0
    angles = {}
    for j in skel.joints:
        if j.name not in slid:
            continue
        assert j.hinge_axis is not None, j.name
        k = m.joint_index[j.name]
        parent = tr.segments.index(tr.joint_pairs[k][0])
        true_axis = Rotation.from_quat(tr.segment_rotations[rf, parent]).apply(tr.hinge_axes[k])
        cos = abs(float(np.dot(j.hinge_axis, true_axis)))
        angles[tr.joints[k]] = float(np.degrees(np.arccos(min(cos, 1.0))))
    assert max(angles.values()) < 25.0, angles
    assert np.median(list(angles.values())) < 10.0, angles


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_two_markers_per_limb_every_joint_placed(seed: int) -> None:
    """Seeds 1-2 of the two-marker case: every joint within 15 mm (measured 10.6 and
    10.9 mm worst, 3.2 and 3.8 mm median). Before the bundle adjustment the alternation
    stopped at a marker residual of 2.3-2.4 mm where the true skeleton refined reaches
    2.0 mm, and left a knee 72 mm (seed 1) and an elbow 28 mm (seed 2) off."""
    _, _, _, m = fit_case("two_per_limb", seed=seed)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert max(m.joint_errors_mm.values()) <= 15.0, m.joint_errors_mm
    assert np.median(list(m.joint_errors_mm.values())) <= 5.0, m.joint_errors_mm


def test_two_subjects_make_a_forest() -> None:
    synth = make_case("two_subjects", seed=0)
    skel, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert len(skel.roots) == 2
    assert report.cut_edges, "the bogus edge between the two performers must be cut"
    # no edge joins the two performers
    for j in skel.joints:
        pa = skel.bodies[skel.body_index[j.parent]].markers[0].split(":")[0]
        ch = skel.bodies[skel.body_index[j.child]].markers[0].split(":")[0]
        assert pa == ch
    assert len(m.missing_edges) <= 1 and len(m.false_edges) <= 1


def test_two_subjects_tree_exact() -> None:
    """Seed 0 has performer B's clavicles 16 % stiller to each other than to the thorax:
    relative motion alone joined them; the joint residual tells them apart."""
    synth = make_case("two_subjects", seed=0)
    skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert not m.missing_edges and not m.false_edges


@pytest.fixture(scope="module")
def realskin():  # type: ignore[no-untyped-def]
    synth = make_case("human_realskin", seed=0)
    skel, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    return synth, skel, report, match(skel, synth)


def test_realskin_clusters_and_tree_exact(realskin) -> None:  # type: ignore[no-untyped-def]
    """Real-skin wobble (1-8 mm per marker, joint-line markers riding 20-30 % on the
    neighbour): the issue's target, met on seed 0 (measured ARI 1.0, tree exact, joints
    6.4 mm median). Before two groups were merged on the RMS of their own deviations
    rather than the larger, the abdomen merged with the thorax here (ARI 0.90, 7.1 mm).
    Step 1 alone gives ARI 0.79 (0.70 before); the reassignment does the rest."""
    _, skel, _, m = realskin
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0
    assert all(j.identifiable for j in skel.joints)  # soft skin is not a loose fit


def test_realskin_seed_2_elbow_marker_rides_the_upper_arm() -> None:
    """Real-skin seed 2: the right elbow's joint-line marker RELB moved 14.3 mm RMS in the
    forearm's frame and 10.2 mm in the upper arm's, and stayed on the forearm because the
    plain skin level is 10 mm (ARI 0.95, tree exact, joints 8.4 mm median). Outright
    stiller in the parent, it now goes there: clusters and tree exact, joints 6.0 mm."""
    synth = make_case("human_realskin", seed=2)
    skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    mm = skel.marker_map
    assert mm["RELB"].body == mm["RUPA1"].body
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0


@pytest.mark.parametrize("seed", [1, 3, 4, 5, 6])
def test_realskin_other_seeds_exact(seed: int) -> None:
    """Real-skin seeds besides 0 and 2: exact clusters and tree, joints within 8 mm median.
    Before short bodies were tested with the marker below them (solver.reassign
    ``_group_moves``; measured 2026-12-23) a soft thigh or upper arm came out as one- or
    two-marker bodies with its knee or elbow marker on the distal body: ARI 0.86 / 0.94 /
    0.91 / 0.89 / 0.90, 0-2 false edges. Now exact, 5.9 / 4.7 / 4.9 / 6.2 / 6.6 mm; with
    the refit's second start and the hinge limit of 0.30, 5.3 / 4.7 / 5.0 / 6.0 / 6.1 mm."""
    synth = make_case("human_realskin", seed=seed)
    skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0
    assert all(j.identifiable for j in skel.joints)  # at most 5.7 mm uncertain


def test_realskin_soft_markers_weigh_less_and_the_elbow_stays_on_its_axis() -> None:
    """Real-skin seed 3: with every marker at the same weight in the bundle adjustment the
    right elbow ended 30 mm off, 28 mm of it across the hinge axis (so not the slide along
    it that only a convention sets): the upper arm's soft markers, wobbling up to 8 mm,
    pulled as hard as the bony ones. Weighted by how well they fit (solver.refine
    ``bundle_weights``) it is 5.5 mm off, every marker still on its body."""
    *_, m = fit_case("human_realskin", seed=3)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert m.joint_errors_mm["elbow_r"] < 15.0, m.joint_errors_mm
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0


def test_realskin_refit_after_moved_markers_starts_from_the_pass_before() -> None:
    """Real-skin seed 15 is fitted three times (markers change body twice). Steps 2-4
    started each refinement afresh and, on the last pass, put the left knee 136 mm from
    the generator's centre along its hinge axis (the axis itself 45 deg off) and the
    right elbow 76 mm; the pass before had them at 14 and 77 mm. Started also from the
    previous pass's joints (solver.warm_start), that start fits the markers better and
    is kept: worst joint 13-15 mm, median 5.2-5.3 mm (7.7 before)."""
    synth = make_case("human_realskin", seed=15)
    skel, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert report.reassigned, "the test needs markers that change body"
    assert report.refinement["start"] == "previous pass", report.refinement
    assert report.refinement["other_start_rms_m"] > report.refinement["marker_rms_after_m"]
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0
    assert max(m.joint_errors_mm.values()) < 40.0, m.joint_errors_mm


def test_realskin_upper_arm_pieced_together_keeps_the_shoulder_of_the_pass_before() -> None:
    """Real-skin seed 25: the first pass had the right upper arm as three one-marker
    bodies and its shoulder 14 mm from the generator's; the second look made the arm
    whole, and its refit, matched to the middle piece only, did not carry the shoulder
    over: steps 2-4 put it 85 mm off and the fit kept it (76 mm, its sternoclavicular
    joint 28 mm). Carried from the piece next to the clavicle (solver.warm_start), it is
    6.6 mm off."""
    _, _, report, m = fit_case("human_realskin", seed=25)
    assert report.reassigned, "the test needs markers that change body"
    assert report.refinement["start"] == "previous pass", report.refinement
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert m.joint_errors_mm["shoulder_r"] < 20.0, m.joint_errors_mm
    assert m.joint_errors_mm["sternoclavicular_r"] < 15.0, m.joint_errors_mm
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0


def test_realskin_elbow_with_skin_noise_is_slid_as_a_hinge() -> None:
    """Real-skin seed 7: the left elbow's rotations show a secondary/primary spread of
    0.25-0.26 (skin wobble turns the forearm about its other axes), which the hinge test
    took for a joint of more than one axis until its limit rose from 0.22 to 0.30. Not
    slid, the centre stayed 64 mm along the axis from the generator's; slid, 23 mm."""
    synth, skel, _, m = fit_case("human_realskin", seed=7)
    name = next(n for n, k in m.joint_index.items() if synth.truth.joints[k] == "elbow_l")
    elbow = skel.joints[skel.joint_names.index(name)]
    assert elbow.hinge_axis is not None, "the left elbow must be judged a hinge"
    assert m.joint_errors_mm["elbow_l"] < 35.0, m.joint_errors_mm
    assert m.ari == pytest.approx(1.0)
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0


def test_realskin_soft_thigh_keeps_its_leg_attached() -> None:
    """Real-skin seed 11: the left thigh's two markers wobble 7.5 mm and the knee marker
    rides with the shank, so the knee edge (a two-marker thigh against a four-marker
    shank) weighed over five times the tree's median and was cut: shank and foot came out
    as a second performer (ARI 0.90, joints 7.2 mm median). A body of two markers has no
    rigid frame of its own; with the located hip as a third point rigid on the thigh the
    knee fits within the cut's limits and the edge goes back (ARI 0.94, 5.8 mm). The
    right thigh was left as two one-marker bodies, a false edge: the short-body test fitted
    it with the knee the IK had put between its lower piece and the shank (spread 19-20
    mm); without that joint it is one bone, and the refinement's start that then ran that
    knee 42 cm from its markers is refused (ARI 0.95, 5.7 mm)."""
    _, skel, _, m = fit_case("human_realskin", seed=11)
    assert sum(b.parent is None for b in skel.bodies) == 1, "one performer, one tree"
    assert frozenset({"thigh_l", "shank_l"}) not in m.missing_edges
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0


def test_realskin_soft_thigh_marker_past_the_skin_level_of_its_split_thigh() -> None:
    """Real-skin seed 19: the left thigh came out of step 1 as two one-marker bodies, its
    knee marker with the shank. Fitted as one bone with the hip and with the knee the IK
    had placed below the lower piece, the softer thigh marker (7.8 mm of wobble) spread
    14.2 mm, past the 12.5 mm limit, and the thigh stayed in pieces (ARI 0.94, a false
    edge, 6.7 mm median). The knee is the joint the merge places anew, so it is left out
    of that fit: exact, 5.6 mm."""
    _, _, _, m = fit_case("human_realskin", seed=19)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0


def test_realskin_clavicle_seen_as_one_marker_takes_its_acromion_back() -> None:
    """Real-skin seed 21: step 1 left the left clavicle's LCLV alone and put its acromion
    marker LSHO (5.8 mm s.d. to LCLV, 8-11 mm to the upper arm's markers) on the upper
    arm. The second look dissolved the one-marker clavicle into the thorax (12.1 mm in
    its frame) before LSHO could ride up to it (10.5 mm there, 10.9 mm at home): the
    clavicle was gone, the upper arm hung from the thorax (ARI 0.93, two edges missing,
    one false, 8.4 mm median). The lone marker now stays to take the stiller rider:
    exact, 4.2 mm."""
    _, skel, _, m = fit_case("human_realskin", seed=21)
    assert skel.marker_map["LSHO"].body == skel.marker_map["LCLV"].body
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0


def test_realskin_clavicle_in_two_one_marker_bodies_is_one_bone_again() -> None:
    """Real-skin seed 40 (held out until its first measurement): step 1 left the left
    clavicle's LCLV and LSHO as two one-marker bodies in a chain (their distance's s.d.
    5.4 mm, LCLV's to the sternum marker 4.7 mm). The test with the joints the IK had
    placed in that chain could not tell them one bone, and the shoulder came out
    184 mm off, reported identifiable (ARI 0.99, a false edge, 9.0 mm median). Their
    markers and one pivot in the thorax's frame fit one rigid bone within 6.2 mm: exact,
    5.6 mm median, worst joint 10.5 mm."""
    _, skel, _, m = fit_case("human_realskin", seed=40)
    assert skel.marker_map["LSHO"].body == skel.marker_map["LCLV"].body
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 8.0
    assert m.joint_errors_mm["shoulder_l"] < 30.0, m.joint_errors_mm


def test_realskin_hinge_slide_that_moves_markers_is_undone(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Real-skin seed 19, fitted with every marker at full weight in the bundle adjustment
    (as before solver.refine ``bundle_weights``; weighted, its left elbow ends 14 mm off
    and no slide is undone): the left elbow passed the hinge test, but its fitted axis
    was about 20 deg off square to the humerus. Slid 69 mm along it, the elbow no longer let
    the IK fit the upper arm: LUPA1 sat 63 mm from its model on every frame (5 mm before
    the slide), LUPA2 20 mm, and the elbow was 83 mm off. A slide is meant to move no
    marker, so one that leaves its bodies' markers twice as far from the model is undone
    (solver.refine ``SLIDE_WORSE``): every marker fits within 15 mm again, and the elbow,
    left where the fit put it, is 64 mm off. It had been reported identifiable, at 2.1 mm
    (1 s.d.): along its axis nothing locates it, so it is now reported not identifiable,
    located only loosely (the live fit does not wait for it), and the summary says why."""
    from service.commands.fit import summary
    from solver.ik import PoseSolver, to_skeleton_order
    from solver.rotations import matrix_from_quat

    monkeypatch.setattr("solver.refine.BUNDLE_WEIGHT_FLOOR", 1.0)
    synth, skel, report, m = fit_case("human_realskin", seed=19)
    elbow = next(n for n, k in m.joint_index.items() if synth.truth.joints[k] == "elbow_l")
    assert elbow in report.refinement["hinges_unslid_m"], report.refinement
    X = to_skeleton_order(skel, synth.take.markers, synth.take.labels)[::20]
    poses = PoseSolver(skel).solve_take(X)
    R = matrix_from_quat(np.asarray(poses.body_rotations))
    mb = skel.marker_body_index
    model = np.asarray(poses.body_positions)[:, mb] + np.einsum(
        "tmab,mb->tma", R[:, mb], skel.marker_offsets
    )
    rms = np.sqrt(np.nanmean(((model - X) ** 2).sum(axis=2), axis=0))
    worst = int(np.nanargmax(rms))
    assert rms[worst] < 0.015, (skel.marker_labels[worst], rms[worst])
    assert m.ari == pytest.approx(1.0)
    assert m.joint_errors_mm["elbow_l"] < 75.0, m.joint_errors_mm
    assert not next(j for j in skel.joints if j.name == elbow).identifiable
    entry = next(e for e in report.joints if e["name"] == elbow)
    assert entry["loosely_located"] and "hinge slide" in entry["why_not_identifiable"], entry
    assert f"joint {elbow}: not identifiable: it turned as a hinge" in summary(skel, report)
    others = [j for j in skel.joints if j.name != elbow and j.name in m.joint_index]
    assert all(j.identifiable for j in others)  # the rule takes the undone joint only


def test_undone_hinge_slide_is_reported_loose_and_keeps_other_reasons() -> None:
    """A joint whose hinge slide was undone is not identifiable and located only loosely
    (so the live fit's convergence test does not wait for motion that cannot pin it);
    one already not identifiable for another reason keeps that reason, with the undone
    slide added, and keeps its own looseness flag (a joint that barely moved still asks
    for motion). Joints not named are left as they were."""
    from solver.calibrate import FitReport, _loosely_located, _unslid_not_identifiable
    from tests.solver.ik_fixtures import human_skeleton

    skel = human_skeleton()
    a, b, c = (j.name for j in skel.joints[1:4])
    report = FitReport()
    report.joints = [
        {"name": j.name, "identifiable": j.name != b, "loosely_located": False}
        | ({"why_not_identifiable": "barely moved (2.0 deg of swing)"} if j.name == b else {})
        for j in skel.joints
    ]
    out = _unslid_not_identifiable(skel, {a, b}, report)
    flags = {j.name: j.identifiable for j in out.joints}
    assert not flags[a] and not flags[b] and flags[c]
    entry = {e["name"]: e for e in report.joints}
    assert "hinge slide" in entry[a]["why_not_identifiable"]
    assert entry[b]["why_not_identifiable"].startswith("barely moved (2.0 deg of swing); ")
    assert _loosely_located(report) == {a}
    assert _unslid_not_identifiable(skel, set(), FitReport()) is skel


def test_refinement_start_with_a_joint_far_from_its_markers_is_not_kept() -> None:
    """Of two refined starts the lower marker RMS is kept, unless only one of them puts a
    joint further from every marker of its two bodies than a real joint sits (12 cm): a
    hinge centre is free along its axis, and a start that runs it 42 cm along (real-skin
    seed 11) can fit the markers a little better (4.30 against 4.77 mm)."""
    from solver.calibrate import _better_start
    from solver.refine import RefineReport, _joint_offsets, farthest_joint_m, with_offsets
    from tests.solver.ik_fixtures import human_skeleton

    near = human_skeleton()
    o, j = near.marker_offsets.copy(), _joint_offsets(near)
    b = int(np.flatnonzero(near.parent_index >= 0)[-1])  # a body with a proximal joint
    shift = np.array([0.0, 0.42, 0.0])
    j[b] += shift  # the joint moves; its body's markers and joints below stay in the world
    o[near.marker_body_index == b] -= shift
    j[near.parent_index == b] -= shift
    far = with_offsets(near, o, j)
    assert farthest_joint_m(near) < 0.12 < farthest_joint_m(far)
    np.testing.assert_allclose(far.rest_marker_positions, near.rest_marker_positions, atol=1e-12)
    low = RefineReport(rms_after_m=0.0043, kept=True)
    high = RefineReport(rms_after_m=0.0048, kept=True)
    assert not _better_start(far, low, near, high)
    assert _better_start(near, high, far, low)
    assert _better_start(near, low, near, high) and not _better_start(near, high, near, low)


def test_lone_still_marker_beside_the_performer_is_a_body_of_its_own() -> None:
    """A reference marker on the floor (or on a cane, a ball): one trajectory that is on
    no segment. It is a one-body tree of one marker, which leaves the bundle adjustment
    nothing free; the joints' covariances then failed on an empty system and the fit
    ended in a traceback (found by fuzzing the readers with a lone extra marker)."""
    synth = make_case("human", seed=0, duration=20.0)
    T = synth.take.markers.shape[0]
    rng = np.random.default_rng(0)
    floor = np.array([1.0, 0.5, 0.0]) + rng.normal(0.0, 0.0002, (T, 3))
    X = np.concatenate([synth.take.markers, floor[:, None, :]], axis=1)
    skel, _ = fit_with_report(X, synth.take.rate, [*synth.take.labels, "FLOOR1"])
    body = skel.marker_map["FLOOR1"].body
    assert [lab for lab, mm in skel.markers if mm.body == body] == ["FLOOR1"]
    assert skel.bodies[skel.body_index[body]].parent is None
    assert not any(body in (j.parent, j.child) for j in skel.joints)
    seg = dict(zip(synth.truth.marker_labels, synth.truth.marker_segments, strict=True))
    fitted = {frozenset(lab for lab, mm in skel.markers if mm.body == b.name) for b in skel.bodies}
    true = {frozenset(lab for lab in synth.take.labels if seg[lab] == s) for s in set(seg.values())}
    assert fitted == true | {frozenset({"FLOOR1"})}  # the performer's clusters exact


def test_joints_the_bundle_held_are_judged_freed() -> None:
    """The bundle adjustment holds a joint that runs astray (on the sparse subject's seed
    1, two trunk joints); the covariances free it again, since running astray is the
    looseness they are to measure. Held, its offset counted as known and its uncertainty
    came out small: the real-skin seed 11's right knee, 162 mm off and held until the
    reference shapes came from fewer frames, measured 0.6 mm held and 24 mm freed. Here the
    held sternoclavicular joint (67 mm from the generator's centre) must not pass as
    identifiable."""
    synth = make_case("sparse", seed=1)
    skel, report = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    held = set(report.refinement["bundle_held"])
    assert held, "the test needs a held joint"
    truth = {n: synth.truth.joints[k] for n, k in m.joint_index.items()}
    far = {n for n in held if n in truth and m.joint_errors_mm[truth[n]] > 30.0}
    assert far, {n: m.joint_errors_mm.get(truth.get(n, ""), None) for n in held}
    flags = {j.name: j for j in skel.joints}
    for n in held:
        assert (flags[n].uncertainty or 0.0) > 0.008, flags[n]
        assert not flags[n].identifiable, flags[n]


def test_low_noise_system_clusters_and_tree_exact() -> None:
    """A high-end system (0.3 mm camera noise) under the same 2 mm skin: the rigidity
    test's measured floor falls to the steadiest skin pairs (1.25 mm) and, unbounded,
    split the thorax and a clavicle in two."""
    synth = make_case("human", seed=1, noise=0.0003)
    skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges


@pytest.mark.xfail(
    reason="measured 2026-12-24: a child of 1.1-1.2 m under the adult's 1 mm noise and "
    "2 mm skin loses a body: seed 0's right hand merges into its forearm (its markers "
    "5-8 mm against the forearm's, their own pairs 1.6-2.6 mm; ARI 0.95, elbow 108 mm "
    "off), seed 3's right clavicle is lost (ARI 0.94). A tighter tolerance for merging "
    "two groups (2.2 instead of 2.5) made both exact but split the real rolling take's "
    "pelvis front from back (pairs 6-9 mm against 2 mm): the same ratio",
    strict=False,
)
@pytest.mark.parametrize(("seed", "height"), [(0, 1.1), (3, 1.2)])
def test_small_performer_clusters_and_tree_exact(seed: int, height: float) -> None:
    """A child (clinical gait labs capture many): an articulation's signal shrinks with
    the body, the noise does not."""
    synth = make_case("human", seed=seed, height=height)
    skel, _ = fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 5.0


def test_realskin_soft_markers_rejoin_their_segment(realskin) -> None:  # type: ignore[no-untyped-def]
    """Thigh and upper-arm skin markers that step 1 leaves as one-marker bodies (their
    pair distances drift 11-16 mm) end on a body with another marker of their segment."""
    synth, skel, rep, _ = realskin
    seg = synth.truth.marker_segment
    for lab in ("LTHI1", "LTHI2", "RTHI1", "RTHI2", "LUPA1", "RUPA1"):
        mates = skel.bodies[skel.body_index[skel.marker_map[lab].body]].markers
        assert any(seg[m] == seg[lab] for m in mates if m != lab), (lab, mates, rep.reassigned)


def test_briefly_seen_markers_are_placed_or_named() -> None:
    """Four markers seen for 2 s each of the 60 s take (3 %): each used to become a
    one-marker body of its own (ARI 0.93). They now sit out step 1 and are placed on the
    finished skeleton by where they stay still, or are named as left out."""
    synth = make_case("human", seed=0)
    X = synth.take.markers.copy()
    labels = list(synth.take.labels)
    rate = synth.take.rate
    brief = {"LTHI1": 10.0, "RTOE": 30.0, "LFRA": 45.0, "RSHO": 20.0}  # label -> seen from (s)
    for lab, t0 in brief.items():
        hide = np.ones(len(X), bool)
        hide[int(t0 * rate) : int((t0 + 2.0) * rate)] = False
        X[hide, labels.index(lab)] = np.nan
    skel, report = fit_with_report(X, rate, labels)
    seg = synth.truth.marker_segment
    assert len(skel.bodies) == len(synth.truth.segments)
    m = match(skel, synth)
    assert not m.missing_edges and not m.false_edges
    placed = [lab for lab in brief if lab in skel.marker_map]
    assert len(placed) >= 3, report.unused_markers
    for lab in brief:
        if lab in skel.marker_map:
            mates = skel.bodies[skel.body_index[skel.marker_map[lab].body]].markers
            assert len(mates) >= 2 and all(seg[x] == seg[lab] for x in mates), (lab, mates)
        else:
            assert "seen only 2.0 s" in report.unused_markers[lab]
    assert {p["marker"] for p in report.placed} == set(brief)


def test_still_subject_is_not_identifiable() -> None:
    synth = make_case("still", seed=0, duration=10.0)
    with pytest.raises(NotIdentifiableError) as info:
        fit_with_report(synth.take.markers, synth.take.rate, synth.take.labels)
    assert "move" in str(info.value)


@pytest.mark.parametrize(
    ("markers", "err", "words"),
    [
        (np.zeros((0, 5, 3)), TooFewFramesError, "too few"),
        (np.zeros((500, 1, 3)), BadInputError, "at least two markers"),
        (np.zeros((500, 5, 2)), BadInputError, "shape"),
        (np.full((500, 5, 3), np.nan), BadInputError, "no marker is ever seen"),
        (np.full((500, 5, 3), np.inf), BadInputError, "infinite"),
        (np.random.default_rng(0).normal(size=(30, 5, 3)), TooFewFramesError, "too few"),
        (
            np.random.default_rng(0).normal(scale=500, size=(500, 5, 3)),
            BadInputError,
            "millimetres",
        ),
        (
            np.random.default_rng(0).normal(scale=40, size=(500, 5, 3)),
            BadInputError,
            "centimetres",
        ),
        (  # five markers 30 cm apart, each jittering 3 cm: noise, not a subject
            np.eye(5, 3)[None] * 0.3
            + np.random.default_rng(0).normal(scale=0.03, size=(500, 5, 3)),
            NotIdentifiableError,
            "too noisy",
        ),
    ],
)
def test_bad_input_is_named(markers, err, words) -> None:
    with pytest.raises(err) as info:
        fit_with_report(markers, 120.0)
    assert words in str(info.value)


def test_bad_input_found_by_an_outside_audit_is_named() -> None:
    """A rate of 1e9 Hz had been believed (the fit then called 720 frames too few; the
    calibrator asked for 90 TiB); one marker at 1e30 m had been called millimetres;
    labels given as a generator were used up by the checks (a bare IndexError)."""
    synth = make_case("chain", seed=0, duration=4.0)
    X, rate, labels = synth.take.markers, synth.take.rate, list(synth.take.labels)
    for call in (
        lambda: fit_with_report(X, 1e9, labels),
        lambda: IncrementalCalibrator(labels, 1e9),
    ):
        with pytest.raises(BadInputError, match="1e\\+09 Hz is not a capture rate"):
            call()
    far = X.copy()
    far[:, 3] = 1e30
    with pytest.raises(BadInputError) as info:
        fit_with_report(far, rate, labels)
    assert labels[3] in str(info.value) and "1e+06 m from the origin" in str(info.value)
    skel, _ = fit_with_report(X, rate, (lab for lab in labels))
    assert set(skel.marker_labels) <= set(labels) and len(skel.bodies) == 3


def test_a_skeleton_converted_for_a_consumer_is_not_loaded_as_native(tmp_path) -> None:
    """What the service publishes under ``--axes yup`` (or a quaternion order other than
    x y z w) had loaded as native, and solved rotations 90-160 deg off without a word."""
    from solver.axes import convert_skeleton_doc

    synth = make_case("chain", seed=0, duration=10.0)
    skel = fit_skeleton(synth.take.markers, synth.take.rate, synth.take.labels)
    native = skel.to_dict()
    assert Skeleton.from_dict(convert_skeleton_doc(native, "native")).bodies == skel.bodies
    for doc, words in (
        (convert_skeleton_doc(native, "yup"), "skeleton axes 'right-handed, Y up"),
        ({**native, "quaternion_order": "wxyz"}, "quaternion_order 'wxyz'"),
    ):
        with pytest.raises(SkeletonFileError, match=words):
            Skeleton.from_dict(doc)
    path = tmp_path / "yup.json"
    path.write_text(json.dumps(convert_skeleton_doc(native, "yup")))
    with pytest.raises(SkeletonFileError, match=str(path)):  # which file it is about
        Skeleton.load(path)
    del native["bodies"]
    with pytest.raises(SkeletonFileError, match="the field 'bodies' is missing"):
        Skeleton.from_dict(native)


def test_never_seen_marker_is_set_aside() -> None:
    synth = make_case("chain", seed=1, duration=20.0)
    X = synth.take.markers.copy()
    X = np.concatenate([X, np.full((X.shape[0], 1, 3), np.nan)], axis=1)
    labels = [*synth.take.labels, "GHOST"]
    skel, report = fit_with_report(X, synth.take.rate, labels)
    assert "GHOST" not in skel.marker_labels
    assert report.unused_markers == {"GHOST": "never seen"}


def test_calibration_window_keeps_the_newest_frames_in_order() -> None:
    """The window is a ring with spare marker columns (no shift or copy of the whole
    window per chunk on the service's loop): whatever the chunk sizes and however many
    labels are named late, it must hold exactly the newest frames, oldest first, with
    late markers NaN before they were named."""
    rng = np.random.default_rng(3)
    cal = IncrementalCalibrator(["a", "b"], rate=10.0, window_s=5.0)  # 50 frames
    rows: list[np.ndarray] = []  # reference: every frame, padded to the final width
    width = 2
    for step in range(40):
        if step in (5, 17, 30):  # name 9 markers at once: past the spare columns too
            new = [f"m{step}_{i}" for i in range(9)]
            cal.add_labels(new)
            width += len(new)
        chunk = rng.normal(size=(int(rng.integers(1, 23)), width, 3))
        cal.partial_fit(chunk)
        rows.extend(chunk)
    full = np.full((len(rows), width, 3), np.nan)
    for k, row in enumerate(rows):
        full[k, : len(row)] = row
    got = cal.window_frames()
    assert got.shape == (50, width, 3)
    np.testing.assert_array_equal(got, full[-50:])
    last = rng.normal(size=(120, width, 3))  # one chunk longer than the window
    cal.partial_fit(last)
    np.testing.assert_array_equal(cal.window_frames(), last[-50:])


def test_incremental_calibrator_converges_like_batch() -> None:
    synth = make_case("chain", seed=2, duration=30.0)
    tk = synth.take
    cal = IncrementalCalibrator(tk.labels, tk.rate, window_s=30.0)
    chunk = int(tk.rate)
    fits = 0
    for s in range(0, tk.n_frames, chunk):
        cal.partial_fit(tk.markers[s : s + chunk])
        if (s // chunk) % 10 == 9:
            cal.refit()
            fits += 1
    assert fits >= 2
    st = cal.status()
    assert st.frames_seen == tk.n_frames
    assert st.bodies_found == 3
    assert len(st.joints) == 2 and all(j.identified for j in st.joints)
    assert cal.converged_ and st.progress == 1.0
    m = match(cal.skeleton_, synth)
    assert m.ari == pytest.approx(1.0) and not m.false_edges


def test_calibrator_status_counts_the_fits_bodies() -> None:
    """The running pair statistics are not cleaned: a marker with 5 mm of noise (the
    rest 0.5 mm) makes them show 4 bodies on the three-rod chain. Once a fit exists the
    status reports its bodies, which set that marker aside."""
    tk = make_case("chain", seed=2, duration=20.0).take
    X = tk.markers.copy()
    X[:, 5] += np.random.default_rng(0).normal(scale=0.005, size=X[:, 5].shape)
    cal = IncrementalCalibrator(tk.labels, tk.rate, window_s=30.0)
    cal.partial_fit(X)
    assert cal.status().bodies_found == 4  # what the statistics alone say
    skel = cal.refit()
    assert cal.status().bodies_found == len(skel.bodies) == 3
    assert tk.labels[5] in cal.report_.unused_markers  # type: ignore[union-attr]


def test_loosely_located_joints_do_not_hold_the_live_fit_back(human) -> None:
    """A joint the fit locates only loosely has moved: more motion will not pin it, so the
    live calibrator must not wait for it to become identifiable (a joint that barely moved
    still holds the fit back)."""
    from dataclasses import replace

    from solver.calibrate import _same_fit

    _, skel, _, _ = human
    name = skel.joints[3].name
    joints = tuple(replace(j, identifiable=j.name != name) for j in skel.joints)
    unsure = replace(skel, joints=joints)
    assert _same_fit(skel, skel, 0.002)
    assert not _same_fit(skel, unsure, 0.002)  # barely moved: wait for motion
    assert _same_fit(skel, unsure, 0.002, loose_b=frozenset({name}))


def test_calibrator_status_sets_loose_joints_apart() -> None:
    """On the sparse case the live status lists the joints the fit locates only loosely
    apart from those still missing motion (the hips moved; asking for more of it would
    keep a stage waiting for nothing)."""
    tk = make_case("sparse", seed=0).take  # 60 s (30 s of it splits the trunk further)
    cal = IncrementalCalibrator(tk.labels, tk.rate, window_s=60.0)
    cal.partial_fit(tk.markers)
    cal.refit()
    st = cal.status()
    loose = {j.name for j in st.joints if j.loosely_located}
    assert loose, [(j.name, j.identified) for j in st.joints]
    assert not any(j.identified for j in st.joints if j.loosely_located)
    assert "pin down only loosely" in st.message, st.message
    head = st.message.split(";")[0]
    assert not any(n in head for n in loose), st.message
