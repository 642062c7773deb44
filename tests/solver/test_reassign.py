"""The second look at marker-to-body assignment (solver.reassign) against ground truth:
a joint-line marker put on the distal body goes back to its proximal one, and a true
skeleton keeps every marker where it is."""

from __future__ import annotations

import dataclasses

import pytest

from replay_tools.synth import make_case
from solver.ik import to_skeleton_order
from solver.reassign import joint_line_moves
from solver.skeleton import MarkerModel, Skeleton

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


@pytest.mark.parametrize("case", ["human", "human_realskin"])
def test_true_skeleton_keeps_its_markers(case) -> None:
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
