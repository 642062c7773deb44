"""Joints short of markers placed from the located joint above them (step 3).

``locating_rounds`` says which joints two bodies' markers can locate and which can
borrow their parent's proximal joint as a fourth point; the fit on a synthetic human
whose right thigh keeps one marker (Plug-in Gait's right side, ``THI`` alone) is checked
against the generator's ground truth.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.calibrate import fit_with_report
from solver.rigid_skeleton import locating_rounds
from tests.solver.truth_match import match

pytestmark = [
    pytest.mark.filterwarnings("ignore:All-NaN slice:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning"),
]


def test_a_joint_short_of_markers_borrows_the_located_joint_above_it() -> None:
    # pelvis (4) -> thigh (2) -> shank (1) -> foot (2): the hip has 6 markers, the knee
    # 2 + 1 and the hip, the ankle 1 + 2 and the knee (once that is placed)
    rounds = locating_rounds([(0, 1), (1, 2), (2, 3)], [4, 2, 1, 2])
    assert rounds == [[(0, ())], [(1, (0,))], [(2, (1,))]]


def test_nothing_to_borrow_leaves_a_joint_unplaced() -> None:
    # a two-marker root (no joint above it) with one-marker bodies hanging off it, and a
    # one-marker shank between a one-marker thigh and a two-marker foot
    rounds = locating_rounds([(0, 1), (1, 2), (0, 3), (3, 4), (4, 5)], [2, 1, 1, 4, 1, 1])
    placed = {k for r in rounds for k, _ in r}
    assert placed == {2, 3}  # 2 + 4 and 4 + 1 markers: the rest have three points or fewer
    # the neighbour below does not count: a joint borrows only its parent's proximal one
    assert locating_rounds([(0, 1), (1, 2)], [1, 2, 4]) == [[(1, ())]]


def _fit_without(drop: set[str]):  # type: ignore[no-untyped-def]
    """Fit the 30 s synthetic human with the ``drop`` markers removed; returns
    ``(skeleton, report, match against the truth, truth)``."""
    synth = make_case("human", seed=0, duration=30.0)
    keep = [i for i, lab in enumerate(synth.take.labels) if lab not in drop]
    labels = [synth.take.labels[i] for i in keep]
    skel, report = fit_with_report(synth.take.markers[:, keep], synth.take.rate, labels)
    # what ``match`` reads of a synthetic take: its truth and the fitted labels
    view = SimpleNamespace(truth=synth.truth, take=SimpleNamespace(labels=labels))
    return skel, report, match(skel, view), synth.truth


@pytest.fixture(scope="module")
def one_marker_thigh():  # type: ignore[no-untyped-def]
    """The human with the right thigh's ``RTHI2`` alone and the right knee-line and fibula
    markers gone (the shank keeps ``RTIB`` and ``RANK``), as Plug-in Gait's right side came
    out of the uqam walk's clustering."""
    return _fit_without({"RTHI1", "RKNE", "RFIB"})


def test_one_marker_thigh_knee_placed_from_the_hip(one_marker_thigh) -> None:  # type: ignore[no-untyped-def]
    """Measured, this fit against ground truth: right hip 2.9 mm and right ankle 4.8 mm
    (median over joints 2.9 mm), which were 23.5 and 41.1 mm (median 4.3) when the knee
    between ``RTHI2`` and ``RTIB``/``RANK`` was left wherever three spheres allowed: the
    thigh's shape, fitted to its marker, hip and knee, came out wrong, and the refinement
    carried that to both neighbours. The knee itself, one constraint per frame, still
    lands 14 cm off (was 18): the skeleton says it is not located, and why."""
    _, report, m, truth = one_marker_thigh
    assert m.ari == pytest.approx(1.0)
    err = m.joint_errors_mm
    assert err["hip_r"] < 10.0 and err["ankle_r"] < 15.0, err
    assert np.median(list(err.values())) < 5.0, err
    knee = next(n for n, k in m.joint_index.items() if truth.joints[k] == "knee_r")
    why = {j["name"]: j for j in report.joints}[knee]
    assert not why["identifiable"]
    assert "placed from the joint above" in why["why_not_identifiable"], why


def test_one_marker_thigh_is_not_cut_from_its_shank() -> None:
    """The left thigh down to ``LTHI1``, its shank to ``LTIB`` and ``LANK``: three markers
    give the knee no joint score, and the relative motion of markers that far from the
    knee (6.6 times the tree's median edge) had the edge cut, so shank and foot came out
    as a second performer. With the hip as a fourth point the edge is judged, and kept."""
    skel, report, m, _ = _fit_without({"LTHI2", "LKNE", "LFIB"})
    assert len(skel.roots) == 1 and not report.cut_edges, report.cut_edges
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert m.joint_errors_mm["ankle_l"] < 10.0, m.joint_errors_mm
