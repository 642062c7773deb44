"""Synthetic subjects: the truth must be exactly consistent, the skin as bad as real skin.

Fixed seeds throughout. Takes are short (a few seconds) except where a statistic needs a
real range of motion (realskin figures, occlusion fraction).
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from replay_tools.errors import ReaderError
from replay_tools.synth import (
    CASES,
    SynthError,
    SynthTake,
    Truth,
    case_names,
    load_truth,
    make_case,
    with_limb_occluded,
)

MM = 1e-3


@pytest.fixture(scope="module")
def clean_human() -> SynthTake:
    """Rigid markers: no noise, no wobble, no gaps."""
    return make_case("human", seed=3, duration=6.0, noise=0.0, wobble=0.0, occlusion=0.0)


@pytest.fixture(scope="module")
def realskin() -> SynthTake:
    return make_case("human_realskin", seed=0, duration=40.0, occlusion=0.0)


def _pair_sd(x: np.ndarray, i: int, j: int) -> float:
    d = np.linalg.norm(x[:, i] - x[:, j], axis=1)
    return float(np.nanstd(d))


def _same_segment_pairs(truth: Truth) -> list[tuple[int, int]]:
    segs = truth.marker_segments
    return [(i, j) for i, j in itertools.combinations(range(len(segs)), 2) if segs[i] == segs[j]]


def _adjacent_segment_pairs(truth: Truth) -> list[tuple[int, int]]:
    segs = truth.marker_segments
    edges = truth.edges
    return [
        (i, j)
        for i, j in itertools.combinations(range(len(segs)), 2)
        if frozenset((segs[i], segs[j])) in edges
    ]


# ---------------------------------------------------------------------- the human
def test_human_tree_and_markers_look_like_a_lab() -> None:
    s = make_case("human", duration=1.0)
    tr = s.truth
    assert len(tr.segments) == 18 and len(tr.joints) == 17
    assert tr.roots == ("pelvis",)
    assert s.take.markers.shape == (120, 53, 3)
    for name in ("pelvis", "head", "thigh_l", "shank_r", "foot_l", "hand_r", "clavicle_l"):
        assert name in tr.segments
    per_segment = [len(tr.markers_on(seg)) for seg in tr.segments]
    assert min(per_segment) >= 2 and max(per_segment) <= 5
    assert {"LASI", "RTHI1", "LKNE", "RANK", "C7", "LFHD"} <= set(s.take.labels)
    assert all(lab.isalnum() and lab.upper() == lab for lab in s.take.labels)
    assert tr.joint_kinds[tr.joints.index("knee_l")] == "hinge"
    assert tr.joint_kinds[tr.joints.index("hip_r")] == "ball"
    # The hinge axis is mediolateral in the thigh frame.
    np.testing.assert_array_equal(tr.hinge_axes[tr.joints.index("knee_l")], [0.0, 1.0, 0.0])


def test_rigid_markers_keep_their_distances(clean_human: SynthTake) -> None:
    x = clean_human.take.markers
    worst = max(_pair_sd(x, i, j) for i, j in _same_segment_pairs(clean_human.truth))
    assert worst < 1e-9
    np.testing.assert_allclose(x, clean_human.truth.rigid_markers(), atol=1e-12)


def test_joint_centres_agree_from_parent_and_child(clean_human: SynthTake) -> None:
    tr = clean_human.truth
    si = tr.segment_index
    for j, (parent, child) in enumerate(tr.joint_pairs):
        p, c = si[parent], si[child]
        from_parent = tr.segment_positions[:, p] + Rotation.from_quat(
            tr.segment_rotations[:, p]
        ).apply(tr.joint_offsets[j])
        from_child = tr.segment_positions[:, c]  # offset in the child frame is zero
        np.testing.assert_allclose(from_parent, from_child, atol=1e-9)
        np.testing.assert_allclose(tr.joint_centres[:, j], from_child, atol=1e-9)
        # Local rotation = parent^-1 * child, and identity at rest.
        local = Rotation.from_quat(tr.segment_rotations[:, p]).inv() * Rotation.from_quat(
            tr.segment_rotations[:, c]
        )
        err = (local.inv() * Rotation.from_quat(tr.local_rotations[:, c])).magnitude()
        assert err.max() < 1e-9
        np.testing.assert_allclose(
            tr.rest_joint_centres[j], tr.rest_segment_positions[p] + tr.joint_offsets[j], atol=1e-12
        )
    # Rest markers are the offsets in rest (axis-aligned) frames.
    seg = [si[s] for s in tr.marker_segments]
    np.testing.assert_allclose(
        tr.rest_markers, tr.rest_segment_positions[seg] + tr.marker_offsets, atol=1e-12
    )


def test_bone_lengths_constant_and_adult(clean_human: SynthTake) -> None:
    tr = clean_human.truth
    ji = {n: i for i, n in enumerate(tr.joints)}
    lengths = {}
    for b in tr.bones:
        d = np.linalg.norm(
            tr.joint_centres[:, ji[b.start]] - tr.joint_centres[:, ji[b.end]], axis=1
        )
        assert np.ptp(d) < 1e-9 and abs(d[0] - b.length) < 1e-9
        lengths[b.segment] = b.length
    assert 0.36 < lengths["thigh_l"] < 0.50 and 0.36 < lengths["shank_r"] < 0.50
    assert 0.25 < lengths["upper_arm_l"] < 0.35 and 0.20 < lengths["forearm_r"] < 0.30
    assert all(b.segment != "hand_l" for b in tr.bones)  # a leaf has no distal joint


def test_markers_sit_2_to_7_cm_off_the_long_bones() -> None:
    for seed in range(5):
        tr = make_case("human", seed=seed, duration=0.1).truth
        for m, seg in enumerate(tr.marker_segments):
            if not seg.startswith(("upper_arm", "forearm", "thigh", "shank")):
                continue
            s = tr.segment_index[seg]
            kid = tr.parents.index(seg)
            a, b = tr.rest_segment_positions[s], tr.rest_segment_positions[kid]
            u = (b - a) / np.linalg.norm(b - a)
            v = tr.rest_markers[m] - a
            off_axis = np.linalg.norm(v - (v @ u) * u)
            assert 0.015 < off_axis < 0.075, (seed, tr.marker_labels[m], off_axis)


def test_range_of_motion_exercises_every_joint() -> None:
    tr = make_case("human", seed=1, duration=20.0, occlusion=0.0).truth
    rng = np.degrees(tr.joint_ranges())
    for j, (name, kind) in enumerate(zip(tr.joints, tr.joint_kinds, strict=True)):
        assert rng[j].max() >= 25.0, name
        if kind == "hinge":
            assert rng[j, 0] >= 110.0, name  # knees and elbows flex 0-120 deg
            assert 2.0 < rng[j, 1:].max() <= 12.0, name  # and barely leave their axis
        if kind == "ball":
            assert (rng[j] >= 20.0).sum() >= 2, name
    knee = tr.joints.index("knee_l")
    assert tr.joint_angles[:, knee, 0].min() >= -1e-12  # never hyperextends
    # The root roams the volume and turns round; nothing goes through the floor.
    root = tr.segment_positions[:, 0]
    assert np.ptp(root[:, 0]) > 1.0 and np.ptp(root[:, 1]) > 1.0
    yaw = Rotation.from_quat(tr.segment_rotations[:, 0]).as_euler("ZYX")[:, 0]
    assert np.ptp(np.unwrap(yaw)) > np.radians(180)
    # The subject stands on the floor: the lowest marker is just above it most of the time.
    lowest = tr.rigid_markers()[..., 2].min(axis=1)
    assert lowest.min() >= 0.0069 and np.median(lowest) < 0.1


def test_still_subject_barely_moves() -> None:
    tr = make_case("still", duration=5.0).truth
    assert np.degrees(tr.joint_ranges()).max() < 1.5
    assert np.ptp(tr.segment_positions[:, 0], axis=0).max() < 0.02


def test_deterministic_and_streams_independent() -> None:
    a = make_case("human", seed=5, duration=2.0)
    b = make_case("human", seed=5, duration=2.0)
    np.testing.assert_array_equal(a.take.markers, b.take.markers)
    c = make_case("human", seed=6, duration=2.0)
    assert not np.allclose(a.truth.joint_centres, c.truth.joint_centres)
    # Other noise and occlusion: same subject, same motion.
    d = make_case("human", seed=5, duration=2.0, noise=0.004, occlusion=0.1)
    np.testing.assert_array_equal(a.truth.joint_centres, d.truth.joint_centres)
    np.testing.assert_array_equal(a.truth.marker_offsets, d.truth.marker_offsets)


# ---------------------------------------------------------------------- skin
def test_wobble_amplitude_is_the_rms_and_smooth() -> None:
    s = make_case("human", seed=2, duration=20.0, noise=0.0, occlusion=0.0)
    d = s.take.markers - s.truth.rigid_markers()
    rms = np.sqrt(np.mean(np.sum(d * d, axis=2), axis=0))
    np.testing.assert_allclose(rms, 0.002, rtol=1e-9)
    np.testing.assert_allclose(s.truth.marker_wobble, 0.002)
    # Zero mean over the take in the segment frame: the declared offset is the mean place.
    tr = s.truth
    for m, seg in enumerate(tr.marker_segments):
        rot = Rotation.from_quat(tr.segment_rotations[:, tr.segment_index[seg]])
        np.testing.assert_allclose(rot.inv().apply(d[:, m]).mean(axis=0), 0.0, atol=1e-12)
    # Skin moves smoothly, unlike noise: consecutive frames are strongly correlated.
    lag = np.sum(d[1:] * d[:-1]) / np.sum(d * d)
    assert lag > 0.95


def test_noise_is_white_at_the_requested_level() -> None:
    a = make_case("human", seed=2, duration=10.0, wobble=0.0, occlusion=0.0, noise=0.0)
    b = make_case("human", seed=2, duration=10.0, wobble=0.0, occlusion=0.0, noise=0.0015)
    e = b.take.markers - a.take.markers
    assert abs(e.std() - 0.0015) < 0.00005
    assert abs(np.sum(e[1:] * e[:-1]) / np.sum(e * e)) < 0.03


def test_realskin_distance_sd_is_like_real_skin(realskin: SynthTake) -> None:
    """Real full-body takes: within a segment 2-7 mm typically, 11-16 mm for some limb
    pairs; across a joint some markers stay within 4-5 mm. Printed for comparison."""
    tr, x = realskin.truth, realskin.take.markers[::2]
    intra = np.array([_pair_sd(x, i, j) for i, j in _same_segment_pairs(tr)]) / MM
    cross = np.array([_pair_sd(x, i, j) for i, j in _adjacent_segment_pairs(tr)]) / MM
    worst = sorted(
        (
            (_pair_sd(x, i, j) / MM, tr.marker_labels[i], tr.marker_labels[j])
            for i, j in _same_segment_pairs(tr)
        ),
        reverse=True,
    )[:4]
    print(
        f"\nrealskin intra-segment distance s.d. (mm): median {np.median(intra):.1f}, "
        f"p10 {np.percentile(intra, 10):.1f}, p90 {np.percentile(intra, 90):.1f}, "
        f"max {intra.max():.1f}; worst {[(a, b, round(v, 1)) for v, a, b in worst]}; "
        f"adjacent-segment pairs: min {cross.min():.1f}, p10 {np.percentile(cross, 10):.1f}, "
        f"median {np.median(cross):.1f}"
    )
    assert 2.0 <= np.median(intra) <= 7.0
    assert 10.0 <= intra.max() <= 18.0
    assert np.percentile(intra, 90) <= 9.0
    assert cross.min() < 5.0  # no single threshold separates the segments
    assert (cross < intra.max()).sum() >= 10
    # Per-marker amplitudes span 1-8 mm; joint-line markers ride 20-30% on the neighbour.
    amp = tr.marker_wobble / MM
    assert amp.min() >= 1.0 and amp.max() <= 8.0 and amp.max() > 6.0 and amp.min() < 2.0
    bw = tr.marker_blend_weight[tr.marker_blend_weight > 0]
    assert len(bw) == 8 and bw.min() >= 0.2 and bw.max() <= 0.3
    knee = tr.marker_labels.index("LKNE")
    assert tr.marker_segments[knee] == "thigh_l" and tr.marker_blend_segment[knee] == "shank_l"


# ---------------------------------------------------------------------- occlusion
@pytest.mark.parametrize(("case", "target"), [("human", 0.03), ("human_occluded", 0.15)])
def test_occlusion_fraction_and_bursts(case: str, target: float) -> None:
    s = make_case(case, seed=4, duration=30.0)
    gone = np.isnan(s.take.markers).any(axis=2)
    assert np.isnan(s.take.markers).any(axis=2).sum() == np.isnan(s.take.markers).sum() / 3
    assert abs(gone.mean() - target) < 0.005
    assert abs(s.truth.settings["occlusion"] - gone.mean()) < 1e-12
    assert gone.any(axis=0).sum() > 20  # spread over many markers
    assert (~gone).any(axis=0).all()  # and every marker is seen at some time
    # Gaps are bursts: lengths from a few frames to about a second, not single samples.
    padded = np.pad(gone, ((1, 1), (0, 0)))
    starts = np.flatnonzero(np.diff(padded.astype(np.int8), axis=0).T.ravel() == 1)
    ends = np.flatnonzero(np.diff(padded.astype(np.int8), axis=0).T.ravel() == -1)
    lengths = ends - starts
    assert np.median(lengths) >= 6 and lengths.max() <= 2.2 * 120
    # Some bursts hide a whole segment at once.
    whole = 0
    for seg in s.truth.segments:
        idx = [s.truth.marker_labels.index(m) for m in s.truth.markers_on(seg)]
        whole += int(gone[:, idx].all(axis=1).sum())
    assert whole > 30


def test_limb_occlusion_window_and_dropout() -> None:
    s = make_case(
        "human", duration=4.0, occlusion=0.0, dropout=0.01, limb_occlusion=("upper_arm_l", 1, 2)
    )
    tr = s.truth
    arm = [i for i, seg in enumerate(tr.marker_segments) if seg in tr.descendants("upper_arm_l")]
    assert {tr.marker_segments[i] for i in arm} == {"upper_arm_l", "forearm_l", "hand_l"}
    gone = np.isnan(s.take.markers[..., 0])
    assert gone[120:240, arm].all()
    others = np.setdiff1d(np.arange(len(tr.marker_labels)), arm)
    assert 0.005 < gone[:, others].mean() < 0.015


def test_with_limb_occluded_hides_a_limb_of_an_existing_take() -> None:
    s = make_case("human", duration=3.0, occlusion=0.0)
    hidden = with_limb_occluded(s, "thigh_r", 0.5, 1.5)
    cols = [s.truth.marker_labels.index(m) for m in ("RTHI1", "RKNE", "RANK", "RTOE")]
    assert np.isnan(hidden.take.markers[60:180, cols]).all()
    assert not np.isnan(hidden.take.markers[:60]).any()
    assert not np.isnan(s.take.markers).any()  # the original is untouched
    assert hidden.truth is s.truth and "thigh_r" in hidden.take.notes[-1]


# ---------------------------------------------------------------------- other cases
def test_sparse_case_moves_like_the_human() -> None:
    full = make_case("human", seed=7, duration=2.0)
    sparse = make_case("sparse", seed=7, duration=2.0)
    counts = [len(sparse.truth.markers_on(seg)) for seg in sparse.truth.segments]
    assert min(counts) >= 1 and max(counts) <= 2
    assert sparse.truth.segments == full.truth.segments
    np.testing.assert_array_equal(sparse.truth.joint_centres, full.truth.joint_centres)
    assert set(sparse.take.labels) < set(full.take.labels)


def test_two_per_limb_keeps_two_markers_on_every_limb_segment() -> None:
    full = make_case("human", seed=7, duration=2.0)
    two = make_case("two_per_limb", seed=7, duration=2.0)
    tr = two.truth
    trunk = {"thorax", "abdomen", "pelvis", "head"}
    for seg in tr.segments:
        on = two.truth.markers_on(seg)
        if seg in trunk:
            assert on == full.truth.markers_on(seg), seg
        else:
            assert len(on) == 2, (seg, on)
    np.testing.assert_array_equal(tr.joint_centres, full.truth.joint_centres)


def test_chain_is_the_papers_linkage() -> None:
    s = make_case("chain", duration=10.0, noise=0.0, occlusion=0.0)
    tr = s.truth
    assert tr.segments == ("rod1", "rod2", "rod3") and tr.roots == ("rod1",)
    assert tr.joint_kinds == ("universal", "universal")
    assert s.take.markers.shape[1] == 12
    worst = max(_pair_sd(s.take.markers, i, j) for i, j in _same_segment_pairs(tr))
    assert worst < 1e-9
    assert [(b.segment, round(b.length, 6)) for b in tr.bones] == [("rod2", 0.4)]
    # Universal joints: no twist about the rod, two large angles.
    assert np.all(tr.joint_angles[..., 2] == 0.0)
    assert np.degrees(tr.joint_ranges()[:, :2]).min() > 100
    # No rod's markers are collinear.
    for seg in tr.segments:
        pts = tr.rest_markers[[tr.marker_labels.index(m) for m in tr.markers_on(seg)]]
        sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        assert sv[1] > 0.01
    assert s.truth.settings["noise"] == 0.0
    default = make_case("chain", duration=1.0)
    assert default.truth.settings["noise"] == 0.0005 and default.truth.settings["wobble"] == 0.0


def test_two_subjects_make_a_forest() -> None:
    s = make_case("two_subjects", duration=10.0)
    tr = s.truth
    assert tr.roots == ("A:pelvis", "B:pelvis")
    assert len(tr.segments) == 36 and s.take.n_markers == 106
    for parent, child in tr.joint_pairs:  # no edge joins the subjects
        assert parent[:2] == child[:2]
    tops = set()
    for seg in tr.segments:
        i = tr.segment_index[seg]
        while tr.parent_index[i] >= 0:
            i = tr.parent_index[i]
        tops.add((seg[:2], tr.segments[i]))
    assert tops == {("A:", "A:pelvis"), ("B:", "B:pelvis")}
    assert all(tr.marker_segment[m][:2] == m[:2] for m in tr.marker_labels)
    gap = np.linalg.norm(tr.segment_positions[:, 0] - tr.segment_positions[:, 18], axis=1)
    assert gap.min() > 1.5 and gap.mean() > 2.5
    # Different people, different motions.
    assert tr.bones[10].length != tr.bones[10 + 17].length
    assert not np.allclose(tr.joint_angles[:, :17], tr.joint_angles[:, 17:], atol=0.1)


def test_unknown_case_and_override_are_refused() -> None:
    with pytest.raises(SynthError, match="human_realskin"):
        make_case("humn")
    with pytest.raises(SynthError, match="duration"):
        make_case("human", durration=3)
    with pytest.raises(SynthError, match="occlusion"):
        make_case("human", duration=1, occlusion=1.5)
    assert (
        set(case_names())
        == set(CASES)
        >= {
            "human",
            "human_occluded",
            "human_realskin",
            "sparse",
            "two_per_limb",
            "chain",
            "two_subjects",
            "still",
        }
    )


def test_sixty_second_human_is_quick() -> None:
    # CPU time, not wall time: the check is about the code, not about a busy machine.
    t = time.process_time()
    s = make_case("human")
    elapsed = time.process_time() - t
    assert s.take.markers.shape == (7200, 53, 3)
    assert elapsed < 3.0, elapsed  # about 0.5-1 s here


# ---------------------------------------------------------------------- files and CLI
def test_truth_round_trip(tmp_path: Path) -> None:
    s = make_case("two_subjects", duration=1.0)
    path = tmp_path / "take.c3d"
    npz, js = s.truth.save(path)
    assert npz.name == "take.truth.npz" and js.name == "take.truth.json"
    back = load_truth(path)
    for name in (
        "segments",
        "parents",
        "joints",
        "joint_pairs",
        "joint_kinds",
        "joint_seqs",
        "marker_labels",
        "marker_segments",
        "marker_blend_segment",
        "bones",
        "rate",
    ):
        assert getattr(back, name) == getattr(s.truth, name), name
    for name in ("joint_centres", "segment_rotations", "local_rotations", "hinge_axes"):
        np.testing.assert_array_equal(getattr(back, name), getattr(s.truth, name))
    assert back.settings["case"] == "two_subjects"
    assert back.marker_segment["A:LKNE"] == "A:thigh_l"
    with pytest.raises(ReaderError, match="no such truth file"):
        load_truth(tmp_path / "other.c3d")
    js.write_text("{}")
    with pytest.raises(ReaderError, match="not a bonestream"):
        load_truth(path)


def test_truth_converts_to_a_valid_skeleton() -> None:
    tr = make_case("human", duration=0.5).truth
    sk = tr.to_skeleton()
    assert sk.roots == ("pelvis",) and len(sk.joints) == 17
    knee = sk.joints[sk.joint_names.index("knee_l")]
    assert knee.parent == "thigh_l" and knee.hinge_axis == (0.0, 1.0, 0.0)
    assert sk.marker_map["LKNE"].body == "thigh_l"


def test_cli_writes_c3d_and_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("replay_tools.c3d")
    from replay_tools.synth import read_synth
    from service.cli import main

    out = tmp_path / "h.c3d"
    rc = main(["synth", "human", "--out", str(out), "--duration", "3", "--seed", "2"])
    assert rc == 0
    said = capsys.readouterr().out
    assert "53 markers" in said and "h.truth.json" in said
    back = read_synth(out)
    ref = make_case("human", seed=2, duration=3.0)
    assert back.take.labels == ref.take.labels
    np.testing.assert_allclose(back.take.markers, ref.take.markers, atol=1e-6)
    assert back.truth.marker_segment == ref.truth.marker_segment

    rc = main(
        [
            "synth",
            "chain",
            "--out",
            str(tmp_path / "c.c3d"),
            "--duration",
            "1",
            "--noise",
            "0.1",
            "--occlusion",
            "0",
            "--with-joints",
        ]
    )
    assert rc == 0
    chain = read_synth(tmp_path / "c.c3d")
    assert abs(chain.truth.settings["noise"] - 1e-4) < 1e-12
    assert set(chain.take.extra_points) == {"ujoint1", "ujoint2"}
    assert chain.take.n_markers == 12

    rc = main(["synth", "humn", "--out", str(tmp_path / "x.c3d")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown synthetic case 'humn'" in err and "two_subjects" in err
    assert not (tmp_path / "x.c3d").exists()
