"""The second look at marker-to-body assignment (solver.reassign) against ground truth:
a joint-line marker put on the distal body goes back to its proximal one, and a true
skeleton keeps every marker where it is."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.ik import to_skeleton_order
from solver.reassign import joint_line_moves
from solver.skeleton import Body, Joint, MarkerModel, Skeleton

pytestmark = [
    pytest.mark.filterwarnings("ignore:All-NaN slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning"),
]


@pytest.fixture(scope="module")
def realskin():  # type: ignore[no-untyped-def]
    return make_case("human_realskin", seed=0, duration=30.0)


def _with_marker_on(skel: Skeleton, synth, label: str, body: str) -> Skeleton:  # type: ignore[no-untyped-def]
    """``skel`` with ``label`` carried by ``body`` at its true rest offset from that body."""
    tr = synth.truth
    m = tr.marker_labels.index(label)
    b = tr.segment_index[body]
    off = tr.rest_markers[m] - tr.rest_segment_positions[b]  # rest frames are world-aligned
    bodies = tuple(
        dataclasses.replace(
            bd,
            markers=tuple(x for x in bd.markers if x != label)
            + ((label,) if bd.name == body else ()),
        )
        for bd in skel.bodies
    )
    markers = tuple(
        (lab, MarkerModel(body, tuple(map(float, off)), mk.sd) if lab == label else mk)  # type: ignore[arg-type]
        for lab, mk in skel.markers
    )
    return dataclasses.replace(skel, bodies=bodies, markers=markers)


@pytest.mark.parametrize(
    ("label", "wrong", "right"), [("LANK", "foot_l", "shank_l"), ("RKNE", "shank_r", "thigh_r")]
)
def test_joint_line_marker_goes_back_up(realskin, label, wrong, right) -> None:
    truth = realskin.truth.to_skeleton()
    spoiled = _with_marker_on(truth, realskin, label, wrong)
    X = to_skeleton_order(spoiled, realskin.take.markers, realskin.take.labels)
    moves = {m.label: m for m in joint_line_moves(spoiled, X)}
    assert label in moves, moves
    assert moves[label].to_body == right
    # nothing else is disturbed
    tr = realskin.truth
    for m in moves.values():
        assert m.to_body == tr.marker_segment[m.label], m


@pytest.mark.parametrize("case", ["human", "human_realskin", "two_per_limb"])
def test_true_skeleton_keeps_its_markers(case) -> None:
    """Their two-marker clavicles and hands are short bodies: every upper-arm marker is
    tried with each clavicle pair, and none goes up. The ``two_per_limb`` subject's
    thigh, shank and foot carry two markers each: their four to six markers are tried as
    one bone of their own (with the hip, knee and ankle), and none merges."""
    synth = make_case(case, seed=1, duration=30.0)
    truth = synth.truth.to_skeleton()
    X = to_skeleton_order(truth, synth.take.markers, synth.take.labels)
    moves = joint_line_moves(truth, X)
    tr = synth.truth
    # a move off the declared segment is allowed only onto the segment a joint-line
    # marker is blended with (it rides on both)
    blend = dict(zip(tr.marker_labels, tr.marker_blend_segment, strict=True))
    wrong = [m for m in moves if m.to_body != blend[m.label]]
    assert not wrong, wrong


def _split_off(skel: Skeleton, synth, label: str) -> Skeleton:  # type: ignore[no-untyped-def]
    """``skel`` with ``label`` on a one-marker body of its own, jointed to the segment it
    rides on at that segment's origin: what step 1 makes of a soft-tissue marker on real
    skin. The new body turns freely about that joint, so it follows its marker's wobble
    and its own residual is near zero (only the radial part is left)."""
    tr = synth.truth
    seg = tr.marker_segment[label]
    origin = tr.rest_segment_positions[tr.segment_index[seg]]
    off = tuple(map(float, tr.rest_markers[tr.marker_labels.index(label)] - origin))
    lone = Body(name="lone", parent=seg, markers=(label,), rest_position=tuple(map(float, origin)))  # type: ignore[arg-type]
    rest = [
        dataclasses.replace(bd, markers=tuple(x for x in bd.markers if x != label))
        for bd in skel.bodies
    ]
    bodies = (*rest, lone)
    joint = Joint(
        name=f"{seg}-lone",
        parent=seg,
        child="lone",
        offset_in_parent=(0.0, 0.0, 0.0),
        offset_in_child=(0.0, 0.0, 0.0),
    )
    markers = tuple(
        (lab, MarkerModel("lone", off, mk.sd) if lab == label else mk)  # type: ignore[arg-type]
        for lab, mk in skel.markers
    )
    return dataclasses.replace(skel, bodies=bodies, joints=(*skel.joints, joint), markers=markers)


def test_split_thigh_takes_its_knee_marker_back(realskin) -> None:
    """What step 1 makes of a soft thigh on real skin: RTHI1 and RTHI2 one-marker bodies,
    one hanging from the other, and the knee's joint-line marker RKNE on the shank. The
    two pieces and RKNE are one rigid bone with the hip and knee (their spread, with the
    joints, within two skin wobbles), so they become one body, and nothing else moves."""
    truth = realskin.truth.to_skeleton()
    spoiled = _split_off(_with_marker_on(truth, realskin, "RKNE", "shank_r"), realskin, "RTHI2")
    X = to_skeleton_order(spoiled, realskin.take.markers, realskin.take.labels)
    moves = {m.label: m.to_body for m in joint_line_moves(spoiled, X)}
    assert moves.get("RTHI2") == "thigh_r", moves
    assert moves.get("RKNE") == "thigh_r", moves
    tr = realskin.truth
    blend = dict(zip(tr.marker_labels, tr.marker_blend_segment, strict=True))
    seg = tr.marker_segment
    # any other move is a joint-line marker onto the segment it is blended with
    assert all(to in (seg[lab], blend[lab]) for lab, to in moves.items()), moves


def _split_pair(skel: Skeleton, synth, segment: str, pair: tuple[str, str], at) -> Skeleton:  # type: ignore[no-untyped-def]
    """``skel`` with the markers ``pair`` of ``segment`` on a body of their own, "piece",
    jointed to ``segment`` at the rest-pose point ``at`` (world, metres), the body below
    ``segment`` hanging from the piece: a bone in two short pieces, as step 1 leaves one."""
    tr = synth.truth
    below = next(j for j in skel.joints if j.parent == segment)
    off = np.asarray(at) - tr.rest_segment_positions[tr.segment_index[segment]]

    def vec(v) -> tuple[float, float, float]:  # type: ignore[no-untyped-def]
        return (float(v[0]), float(v[1]), float(v[2]))

    bodies = []
    for bd in skel.bodies:
        parent = "piece" if bd.name == below.child else bd.parent
        kept = tuple(x for x in bd.markers if x not in pair)
        bodies.append(dataclasses.replace(bd, parent=parent, markers=kept))
        if bd.name == segment:
            bodies.append(Body("piece", segment, pair, vec(at)))
    moved = np.asarray(below.offset_in_parent) - off
    joints = [
        dataclasses.replace(j, parent="piece", offset_in_parent=vec(moved)) if j is below else j
        for j in skel.joints
    ]
    joints.append(Joint(f"{segment}-piece", segment, "piece", vec(off), (0.0, 0.0, 0.0)))
    rest = {lab: tr.rest_markers[k] for k, lab in enumerate(tr.marker_labels)}
    markers = tuple(
        (lab, MarkerModel("piece", vec(rest[lab] - at), mk.sd) if lab in pair else mk)
        for lab, mk in skel.markers
    )
    return dataclasses.replace(skel, bodies=tuple(bodies), joints=tuple(joints), markers=markers)


def test_shank_split_in_two_pairs_is_one_bone_again(realskin) -> None:
    """The left shank in two pairs, as step 1 split it on real-skin seeds 14 and 19 under a
    tighter group tolerance: the knee's joint-line marker LKNE with the fibula head LFIB,
    and LTIB with the malleolus LANK on a piece jointed midway down the shank. The two
    pieces have no marker from below on their joint line
    (the foot's markers are not on the ankle's axis), but their four markers and the
    joints that tie them to the thigh and the foot fit one rigid bone: the lower pair
    goes up, and nothing else moves but joint-line markers onto their blended segment."""
    tr = realskin.truth
    knee_on_shank = _with_marker_on(tr.to_skeleton(), realskin, "LKNE", "shank_l")
    ankle = next(j for j in knee_on_shank.joints if j.parent == "shank_l")
    midway = tr.rest_segment_positions[tr.segment_index["shank_l"]] + 0.5 * np.asarray(
        ankle.offset_in_parent
    )
    spoiled = _split_pair(knee_on_shank, realskin, "shank_l", ("LTIB", "LANK"), midway)
    X = to_skeleton_order(spoiled, realskin.take.markers, realskin.take.labels)
    moves = {m.label: m.to_body for m in joint_line_moves(spoiled, X)}
    assert moves.get("LTIB") == "shank_l" and moves.get("LANK") == "shank_l", moves
    blend = dict(zip(tr.marker_labels, tr.marker_blend_segment, strict=True))
    seg = tr.marker_segment
    others = {lab: to for lab, to in moves.items() if lab not in ("LTIB", "LANK")}
    assert all(to in (seg[lab], blend[lab]) for lab, to in others.items()), moves


def test_wrist_pair_and_hand_at_the_end_of_the_arm_stay_apart() -> None:
    """Four markers of short bodies are tested as one bone of their own only between a
    joint above and one below: a wrist pair (its line nearly the wrist's flexion axis)
    with its proximal joint beside it and the hand's pair below fit one rigid body
    however the wrist flexes, and on real-skin seed 42 they merged."""
    synth = make_case("human_realskin", seed=42, duration=30.0)
    tr = synth.truth
    pair = ("LWRA", "LWRB")
    # jointed between the two wrist markers, where a fit puts the joint of a piece whose
    # markers are all there
    between = tr.rest_markers[[tr.marker_labels.index(lab) for lab in pair]].mean(axis=0)
    spoiled = _split_pair(tr.to_skeleton(), synth, "forearm_l", pair, between)
    X = to_skeleton_order(spoiled, synth.take.markers, synth.take.labels)
    moves = {m.label: m.to_body for m in joint_line_moves(spoiled, X)}
    assert "LFIN" not in moves and "LMC5" not in moves, moves
    assert moves.get("LWRA") != "hand_l" and moves.get("LWRB") != "hand_l", moves


def test_clavicle_in_two_one_marker_pieces_is_one_bone_again(realskin) -> None:
    """The left clavicle's LCLV and LSHO as two one-marker bodies in a chain, the upper
    arm hanging from the second, as step 1 left them on real-skin seed 40 (where the
    shoulder then came out 184 mm off). Two markers have no rigid fit of their own, and
    the IK put the joints of such a chain where the pieces' wobble let it, so the test
    with the joints cannot tell; but both markers keep their distances to one point of
    the thorax's frame, the sternoclavicular joint, and with that point they fit one
    rigid bone: LSHO goes back to the clavicle."""
    tr = realskin.truth
    truth = tr.to_skeleton()
    shoulder = next(j for j in truth.joints if j.parent == "clavicle_l")
    at = tr.rest_segment_positions[tr.segment_index["clavicle_l"]] + 0.5 * np.asarray(
        shoulder.offset_in_parent
    )
    spoiled = _split_pair(truth, realskin, "clavicle_l", ("LSHO",), at)
    X = to_skeleton_order(spoiled, realskin.take.markers, realskin.take.labels)
    moves = {m.label: m.to_body for m in joint_line_moves(spoiled, X)}
    assert moves.get("LSHO") == "clavicle_l", moves
    blend = dict(zip(tr.marker_labels, tr.marker_blend_segment, strict=True))
    seg = tr.marker_segment
    others = {lab: to for lab, to in moves.items() if lab != "LSHO"}
    assert all(to in (seg[lab], blend[lab]) for lab, to in others.items()), moves


def test_clavicle_and_one_marker_upper_arm_stay_apart(realskin) -> None:
    """The same pivot test across a joint: the two-marker clavicle and an upper arm left
    with one marker (LUPA1) are short bodies held between the thorax and the forearm,
    but the upper arm turns about the shoulder, not about the clavicle's pivot in the
    thorax: nothing merges."""
    tr = realskin.truth
    truth = tr.to_skeleton()
    gone = ("LUPA2", "LELB")
    bodies = tuple(
        dataclasses.replace(b, markers=tuple(m for m in b.markers if m not in gone))
        for b in truth.bodies
    )
    markers = tuple((lab, mk) for lab, mk in truth.markers if lab not in gone)
    thin = dataclasses.replace(truth, bodies=bodies, markers=markers)
    X = to_skeleton_order(thin, realskin.take.markers, realskin.take.labels)
    moves = {m.label: m.to_body for m in joint_line_moves(thin, X)}
    assert moves.get("LUPA1") != "clavicle_l", moves
    assert moves.get("LCLV") != "upper_arm_l" and moves.get("LSHO") != "upper_arm_l", moves


@pytest.mark.parametrize("label", ["RTHI1", "LUPA2"])
def test_one_marker_body_of_skin_rejoins_its_segment(realskin, label) -> None:
    truth = realskin.truth.to_skeleton()
    spoiled = _split_off(truth, realskin, label)
    X = to_skeleton_order(spoiled, realskin.take.markers, realskin.take.labels)
    moves = {m.label: m for m in joint_line_moves(spoiled, X)}
    assert label in moves, moves
    assert moves[label].to_body == realskin.truth.marker_segment[label]


def test_articulated_one_marker_bodies_stay() -> None:
    """The sparse take's one-marker segments (arms, shanks) move centimetres in every
    neighbour's frame: none is absorbed."""
    synth = make_case("sparse", seed=0, duration=30.0)
    truth = synth.truth.to_skeleton()
    X = to_skeleton_order(truth, synth.take.markers, synth.take.labels)
    moves = joint_line_moves(truth, X)
    tr = synth.truth
    assert all(m.to_body == tr.marker_segment[m.label] for m in moves), moves
    assert not [m for m in moves if m.from_body == tr.marker_segment[m.label]], moves


def _chain(n_markers: tuple[int, ...]) -> Skeleton:
    """A chain b0 -> b1 -> ... with the given number of markers per body."""
    bodies, joints, markers = [], [], []
    for b, n in enumerate(n_markers):
        labs = tuple(f"m{b}_{k}" for k in range(n))
        bodies.append(Body(name=f"b{b}", parent=f"b{b - 1}" if b else None, markers=labs))
        markers += [(lab, MarkerModel(f"b{b}", (0.0, 0.0, 0.1 * k))) for k, lab in enumerate(labs)]
        if b:
            joints.append(Joint(f"b{b - 1}-b{b}", f"b{b - 1}", f"b{b}", (0, 0, 0.3), (0, 0, 0)))  # type: ignore[arg-type]
    return Skeleton(bodies=tuple(bodies), joints=tuple(joints), markers=tuple(markers))


def _moves_for(monkeypatch, skel: Skeleton, motion_mm: dict[tuple[str, str], float]):  # type: ignore[no-untyped-def]
    """Run the decision rule on a given motion table (mm; other entries 100 mm)."""
    import numpy as np

    import solver.reassign as ra

    r = np.full((len(skel.marker_labels), len(skel.bodies)), 0.1)
    for (lab, body), mm in motion_mm.items():
        r[skel.marker_labels.index(lab), skel.body_names.index(body)] = mm / 1e3
    monkeypatch.setattr(ra, "marker_motion_in_bodies", lambda s, x, **_: r)
    return {m.label: m.to_body for m in ra.joint_line_moves(skel, np.zeros((1, r.shape[0], 3)))}


def test_one_marker_body_rule(monkeypatch) -> None:
    """A one-marker body's own figure is ~0 by construction and is not the yardstick; it
    joins the neighbour it clearly rides on; two such neighbours merge, never swap."""
    skel = _chain((3, 1, 1, 3))
    # b1's marker: 0.3 mm "own", 6 mm on b0, far elsewhere -> joins b0
    got = _moves_for(monkeypatch, skel, {("m1_0", "b1"): 0.3, ("m1_0", "b0"): 6.0})
    assert got == {"m1_0": "b0"}
    # b1 and b2 each ride on the other: one move, into the one that stays
    got = _moves_for(
        monkeypatch,
        skel,
        {("m1_0", "b1"): 0.3, ("m1_0", "b2"): 9.0, ("m2_0", "b2"): 0.3, ("m2_0", "b1"): 7.0},
    )
    assert got == {"m2_0": "b1"}
    # still on two neighbours alike: ambiguous, stays
    got = _moves_for(
        monkeypatch, skel, {("m1_0", "b1"): 0.3, ("m1_0", "b0"): 6.0, ("m1_0", "b2"): 9.0}
    )
    assert got == {}
    # articulated: centimetres in every neighbour's frame, stays
    got = _moves_for(monkeypatch, skel, {("m1_0", "b1"): 0.3, ("m1_0", "b0"): 18.0})
    assert got == {}
    # at the end of a chain there is no second neighbour to contrast with: the plain
    # skin level (a hand's marker 10.5 mm in a forearm's frame when the wrist barely turned)
    leaf = _chain((3, 1))
    assert _moves_for(monkeypatch, leaf, {("m1_0", "b1"): 0.3, ("m1_0", "b0"): 10.5}) == {}
    got = _moves_for(monkeypatch, leaf, {("m1_0", "b1"): 0.3, ("m1_0", "b0"): 6.0})
    assert got == {"m1_0": "b0"}


def test_one_marker_body_a_child_marker_rides_stays(monkeypatch) -> None:
    """A one-marker body that a marker of its child rides more stilly than it rides away
    keeps its marker and takes the child's: real-skin seed 21's clavicle, its LCLV 12.1 mm
    in the thorax's frame, its acromion marker LSHO put on the upper arm by step 1 and
    10.5 mm in the clavicle's frame (10.9 mm at home). Where the lone marker rides away
    more stilly, it goes, and the child's marker stays where it is."""
    skel = _chain((3, 1, 3))
    base = {("m1_0", "b1"): 0.3, ("m1_0", "b0"): 12.1, ("m1_0", "b2"): 40.0}
    got = _moves_for(monkeypatch, skel, {**base, ("m2_0", "b2"): 10.9, ("m2_0", "b1"): 10.5})
    assert got == {"m2_0": "b1"}
    got = _moves_for(monkeypatch, skel, {**base, ("m2_0", "b2"): 12.8, ("m2_0", "b1"): 12.4})
    assert got == {"m1_0": "b0"}
