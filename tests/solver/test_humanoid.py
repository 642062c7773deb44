"""Humanoid roles and T-pose-relative rotations (solver.humanoid) against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.calibrate import fit_skeleton
from solver.humanoid import NotHumanoidError, _side_vote, map_humanoid, tpose_local_rotations
from solver.ik import solve_take
from solver.rotations import matrix_from_quat

pytestmark = [pytest.mark.filterwarnings("ignore::RuntimeWarning")]

# the generator's segment -> the role it plays
TRUE_ROLE = {
    "pelvis": "Hips",
    "abdomen": "Spine",
    "thorax": "Chest",
    "head": "Head",
    **{
        f"{seg}_{s[0].lower()}": f"{s}{role}"
        for s in ("Left", "Right")
        for seg, role in (
            ("clavicle", "Shoulder"),
            ("upper_arm", "UpperArm"),
            ("forearm", "LowerArm"),
            ("hand", "Hand"),
            ("thigh", "UpperLeg"),
            ("shank", "LowerLeg"),
            ("foot", "Foot"),
        )
    },
}
# true bone directions: role -> (from joint, to joint) of the generator
TRUE_BONE = {
    f"{s}{role}": (f"{a}_{s[0].lower()}", f"{b}_{s[0].lower()}")
    for s in ("Left", "Right")
    for role, a, b in (
        ("UpperArm", "shoulder", "elbow"),
        ("LowerArm", "elbow", "wrist"),
        ("UpperLeg", "hip", "knee"),
        ("LowerLeg", "knee", "ankle"),
    )
}
TPOSE = {"Left": np.array([-1.0, 0, 0]), "Right": np.array([1.0, 0, 0])}


@pytest.fixture(scope="module")
def human():  # type: ignore[no-untyped-def]
    synth = make_case("human", seed=0, duration=20)
    # labels withheld: sides must come from the rest pose alone
    anon = [f"M{i:03d}" for i in range(len(synth.take.labels))]
    seg = dict(zip(anon, (synth.truth.marker_segment[m] for m in synth.take.labels), strict=True))
    skel = fit_skeleton(synth.take.markers, synth.take.rate, anon)
    return synth, anon, seg, skel


def _world_from_locals(hm, local):  # type: ignore[no-untyped-def]
    """What a receiver does: compose the local rotations down Unity's hierarchy."""
    pos = {r: k for k, r in enumerate(hm.order)}
    world = np.empty_like(local)
    for k, r in enumerate(hm.order):
        p = hm.parents[r]
        world[..., k, :, :] = (
            local[..., k, :, :] if p is None else world[..., pos[p], :, :] @ local[..., k, :, :]
        )
    return world


def test_roles_follow_the_true_segments_without_labels(human) -> None:  # type: ignore[no-untyped-def]
    _, _, seg, skel = human
    hm = map_humanoid(skel)
    assert hm.sides_from == "geometry"
    got = {}
    for role, body in hm.roles.items():
        segs = {seg[m] for m in skel.bodies[skel.body_index[body]].markers}
        assert len(segs) == 1, (role, segs)
        got[segs.pop()] = role
    assert got == TRUE_ROLE
    assert hm.parents["LeftUpperArm"] == "LeftShoulder" and hm.parents["Head"] == "Chest"


def test_tpose_rotations_put_every_bone_along_its_true_direction(human) -> None:  # type: ignore[no-untyped-def]
    """Local rotations composed from a T-pose avatar (arms out, legs down) point each limb
    bone where the true joint centres say it points, on every frame of the take."""
    synth, anon, _, skel = human
    hm = map_humanoid(skel)
    poses = solve_take(skel, synth.take.markers, anon)
    local, _ = tpose_local_rotations(hm, skel, matrix_from_quat(poses.body_rotations))
    world = _world_from_locals(hm, local)
    names = list(synth.truth.joints)
    jc = synth.truth.joint_centres
    for role, (a, b) in TRUE_BONE.items():
        true = jc[:, names.index(b)] - jc[:, names.index(a)]
        true /= np.linalg.norm(true, axis=1, keepdims=True)
        k = hm.order.index(role)
        t = TPOSE["Left" if role.startswith("Left") else "Right"]
        t = -np.array([0, 0, 1.0]) if "Leg" in role else t
        got = world[:, k] @ t
        ang = np.degrees(np.arccos(np.clip(np.sum(got * true, axis=1), -1, 1)))
        assert np.median(ang) < 3.0 and np.percentile(ang, 95) < 6.0, (role, np.median(ang))


def test_sides_from_labels_with_a_subject_prefix() -> None:
    assert [_side_vote([x]) for x in ("LKNE", "A:RTHI", "LeftFoot", "l_knee", "RIGHT_HIP")] == [
        1,
        -1,
        1,
        1,
        -1,
    ]
    assert [_side_vote([x]) for x in ("Lumbar", "LowerBack", "Root", "STRN", "C7")] == [0] * 5


def test_real_plug_in_gait_walk_is_mapped_by_its_labels(real_data_dir) -> None:  # type: ignore[no-untyped-def]
    """Plug-in Gait's malleolus marker RANK belongs to the tibia; step 1 put it with the
    foot (HEE, TOE), and since a two-marker shank (RKNE, RTIB) is tested with the marker
    below it (solver.reassign ``_group_moves``) it rides the shank. The knee markers stay
    on the shanks: each thigh has one marker, too few to be tested with a third."""
    from replay_tools.c3d import read_c3d

    take = read_c3d(real_data_dir / "uqam_pig_gait.c3d")
    skel = fit_skeleton(take.markers, take.rate, take.labels)
    hm = map_humanoid(skel)
    assert hm.sides_from == "labels"
    role_of = {m: r for r, b in hm.roles.items() for m in skel.bodies[skel.body_index[b]].markers}
    assert role_of["LASI"] == "Hips" and role_of["LFHD"] == "Head"
    assert role_of["LTHI"] == "LeftUpperLeg" and role_of["RTHI"] == "RightUpperLeg"
    assert role_of["LKNE"] == "LeftLowerLeg" and role_of["RANK"] == "RightLowerLeg"
    assert role_of["LELB"].startswith("Left") and role_of["RELB"].startswith("Right")


def test_a_rod_chain_is_not_a_humanoid() -> None:
    synth = make_case("chain", seed=0, duration=15)
    skel = fit_skeleton(synth.take.markers, synth.take.rate, synth.take.labels)
    with pytest.raises(NotHumanoidError, match="humanoid"):
        map_humanoid(skel)


def test_two_performers_give_one_avatar_from_one_of_them() -> None:
    """A forest of two humans: the mapping stays within one tree (the taller performer,
    whose legs are longest), never mixing limbs of both."""
    synth = make_case("two_subjects", seed=0, duration=20)
    skel = fit_skeleton(synth.take.markers, synth.take.rate, synth.take.labels)
    hm = map_humanoid(skel)
    subjects = {
        m.split(":")[0] for b in hm.roles.values() for m in skel.bodies[skel.body_index[b]].markers
    }
    assert subjects == {"A"} and len(hm.roles) == 18


def test_arms_leaving_the_trunk_from_two_bodies_are_still_mapped(human) -> None:  # type: ignore[no-untyped-def]
    """The right clavicle re-hung from the abdomen (as a real take's acromion marker,
    riding with its upper arm, put one shoulder a body lower): no body has both arms and
    the head, the first search finds no humanoid, and the second, which lets one arm leave
    the spine body under the chest, must still give every segment its true role."""
    import dataclasses

    _, _, seg, skel = human
    body_seg = {b.name: seg[b.markers[0]] for b in skel.bodies}
    by_seg = {s: n for n, s in body_seg.items()}
    bodies = tuple(
        dataclasses.replace(b, parent=by_seg["abdomen"]) if body_seg[b.name] == "clavicle_r" else b
        for b in skel.bodies
    )
    rest = {b.name: np.asarray(b.rest_position) for b in skel.bodies}
    joints = tuple(
        dataclasses.replace(
            j,
            parent=by_seg["abdomen"],
            offset_in_parent=tuple(rest[j.child] - rest[by_seg["abdomen"]]),
        )
        if j.child == by_seg["clavicle_r"]
        else j
        for j in skel.joints
    )
    moved = dataclasses.replace(skel, bodies=bodies, joints=joints)
    assert (
        moved.parent_index[moved.body_index[by_seg["clavicle_r"]]]
        == moved.body_index[by_seg["abdomen"]]
    )
    hm = map_humanoid(moved)
    got = {body_seg[b]: role for role, b in hm.roles.items()}
    assert got == TRUE_ROLE
