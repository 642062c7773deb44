"""The previous pass's joints carried onto new bodies (solver.warm_start), checked on the
true skeleton: what carries over must land exactly where the truth has it."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.refine import with_offsets
from solver.skeleton import Body, Joint, MarkerModel, Skeleton
from solver.warm_start import body_matches, warm_start


@pytest.fixture(scope="module")
def truth() -> Skeleton:
    sk = make_case("human", seed=0, duration=2.0).truth.to_skeleton()
    return dataclasses.replace(sk, rest_frame=0)


def _joint_world(s: Skeleton) -> dict[str, np.ndarray]:
    return {j.name: s.rest_positions[s.body_index[j.child]] for j in s.joints}


def _marker_world(s: Skeleton) -> dict[str, np.ndarray]:
    return dict(zip(s.marker_labels, s.rest_marker_positions, strict=True))


def _moved(s: Skeleton, label: str, to_body: str) -> Skeleton:
    """``s`` with one marker on another body, at the same world place, as the
    reassignment leaves it before steps 2-4 run again."""
    src = s.marker_map[label].body
    w = _marker_world(s)[label]
    bodies = tuple(
        dataclasses.replace(
            b,
            markers=tuple(m for m in b.markers if m != label)
            + ((label,) if b.name == to_body else ()),
        )
        for b in s.bodies
    )
    off = w - s.rest_positions[s.body_index[to_body]]
    markers = tuple(
        (lab, MarkerModel(body=to_body, offset=tuple(map(float, off))) if lab == label else m)  # type: ignore[arg-type]
        for lab, m in s.markers
    )
    assert src != to_body
    return dataclasses.replace(s, bodies=bodies, markers=markers)


def _spoiled(truth: Skeleton, new: Skeleton, seed: int) -> Skeleton:
    """``new`` (the truth's bodies and tree, its markers where ``new`` has them) with
    every joint about 3 cm from the truth's, as steps 2-4 might leave them."""
    rng = np.random.default_rng(seed)
    j = np.array(
        [
            truth.rest_positions[b] - truth.rest_positions[p] if p >= 0 else np.zeros(3)
            for b, p in enumerate(truth.parent_index)
        ]
    )
    return with_offsets(
        new,
        new.marker_offsets,
        j + rng.normal(0, 0.03, j.shape) * (truth.parent_index >= 0)[:, None],
    )


def test_joints_and_markers_carry_over_as_world_points(truth: Skeleton) -> None:
    """New bodies (a knee marker moved to the shank) with every joint 3 cm off, as steps
    2-4 might leave them: each joint comes back to the previous skeleton's centre and each
    marker, the moved one too, to its previous place."""
    new = _moved(truth, "LKNE", truth.marker_map["LANK"].body)
    spoiled = _spoiled(truth, new, seed=1)
    before = _joint_world(spoiled)
    assert max(np.linalg.norm(before[n] - p) for n, p in _joint_world(truth).items()) > 0.02
    warm = warm_start(spoiled, truth)
    assert warm is not None
    assert warm.marker_map["LKNE"].body == truth.marker_map["LANK"].body  # new bodies kept
    for name, p in _joint_world(truth).items():
        np.testing.assert_allclose(_joint_world(warm)[name], p, atol=1e-9)
    for label, p in _marker_world(truth).items():
        np.testing.assert_allclose(_marker_world(warm)[label], p, atol=1e-9)


def test_nothing_carries_over_across_rest_frames(truth: Skeleton) -> None:
    """Offsets are world-aligned at the rest frame: from another frame they mean nothing."""
    assert warm_start(truth, dataclasses.replace(truth, rest_frame=5)) is None
    assert warm_start(dataclasses.replace(truth, rest_frame=None), truth) is None


def test_a_split_body_matches_neither_half(truth: Skeleton) -> None:
    """Two new bodies holding one previous body's markers between them are not that body:
    the joints they make keep steps 2-4's centres."""
    head = truth.bodies[truth.body_index[truth.marker_map["LFHD"].body]]
    half = head.markers[: len(head.markers) // 2]
    rest = [
        dataclasses.replace(b, markers=tuple(m for m in b.markers if m not in half))
        for b in truth.bodies
    ]
    extra = Body(name="extra", parent=head.name, markers=half, rest_position=head.rest_position)
    joint = Joint("extra-joint", head.name, "extra", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    split = dataclasses.replace(
        truth,
        bodies=(*rest, extra),
        joints=(*truth.joints, joint),
        markers=tuple(
            (lab, dataclasses.replace(m, body="extra") if lab in half else m)
            for lab, m in truth.markers
        ),
        bones=(),
    )
    match = body_matches(split, truth)
    assert head.name not in match and "extra" not in match
    assert all(match[b.name] == b.name for b in truth.bodies if b.name != head.name)


def _pieced(s: Skeleton, body: str, names: tuple[str, ...]) -> Skeleton:
    """``s`` with ``body`` cut into a chain of one-marker bodies ``names`` (its markers in
    order), as step 1 leaves a wobbling upper arm: the first piece's joint is the body's
    proximal joint and the last piece carries the body's children. Markers keep their
    world places; the pieces past the first sit at their own marker."""
    src = s.bodies[s.body_index[body]]
    assert len(names) == len(src.markers)
    world = _marker_world(s)
    pieces = [
        Body(
            name=n,
            parent=src.parent if i == 0 else names[i - 1],
            markers=(m,),
            rest_position=src.rest_position if i == 0 else tuple(map(float, world[m])),  # type: ignore[arg-type]
        )
        for i, (n, m) in enumerate(zip(names, src.markers, strict=True))
    ]
    bodies: list[Body] = []
    for b in s.bodies:
        if b.name == body:
            bodies.extend(pieces)
        else:
            bodies.append(dataclasses.replace(b, parent=names[-1]) if b.parent == body else b)
    at = {p.markers[0]: p for p in pieces}  # marker -> its piece
    markers = tuple(
        (
            lab,
            dataclasses.replace(
                m,
                body=at[lab].name,
                offset=tuple(map(float, world[lab] - np.array(at[lab].rest_position))),  # type: ignore[arg-type]
            ),
        )
        if lab in at
        else (lab, m)
        for lab, m in s.markers
    )
    joints = [
        dataclasses.replace(j, child=names[0])
        if j.child == body
        else dataclasses.replace(j, parent=names[-1])
        if j.parent == body
        else j
        for j in s.joints
    ]
    joints += [
        Joint(f"{a}-{b}", a, b, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        for a, b in itertools.pairwise(names)
    ]
    return dataclasses.replace(
        s, bodies=tuple(bodies), joints=tuple(joints), markers=markers, bones=()
    )


def test_a_body_pieced_together_takes_the_joints_of_its_end_pieces(truth: Skeleton) -> None:
    """The previous pass had the left upper arm as three one-marker bodies in a chain (a
    tie, which gives the whole arm to the middle one). Its shoulder is the previous
    joint from the clavicle to the first piece, its elbow the joint from the last piece to
    the forearm: both come back to the truth from 3 cm off. Real-skin seed 25's right
    shoulder, in this case, was 76 mm off when not carried over, 6.6 mm when carried."""
    arm = truth.marker_map["LUPA1"].body
    prev = _pieced(truth, arm, ("b7", "b11", "b15"))
    assert body_matches(truth, prev)[arm] == "b11"  # a tie, to the name sorted first
    spoiled = _spoiled(truth, truth, seed=2)
    warm = warm_start(spoiled, prev)
    assert warm is not None
    shoulder = next(jt.name for jt in truth.joints if jt.child == arm)
    elbow = next(jt.name for jt in truth.joints if jt.parent == arm)
    for name in (shoulder, elbow):
        before = np.linalg.norm(_joint_world(spoiled)[name] - _joint_world(truth)[name])
        assert before > 0.01, name
        np.testing.assert_allclose(_joint_world(warm)[name], _joint_world(truth)[name], atol=1e-9)
