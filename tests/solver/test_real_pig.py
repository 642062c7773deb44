"""Our joint centres against Vicon Plug-in Gait's on the uqam takes: a reference, not
ground truth (see benchmarks/report_pig.py); the figures are printed (``-s``)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.report_pig import compare


@pytest.fixture(scope="module")
def pig(real_data_dir):  # type: ignore[no-untyped-def]
    res = compare(real_data_dir)
    for ref, (name, d) in res.items():
        print(f"{ref}: nearest fitted joint {name}, median distance {d * 1e3:.1f} mm")
    return res


def test_pig_centres_are_placed(pig) -> None:  # type: ignore[no-untyped-def]
    """Sanity only (units, placement): each PiG centre has a fitted joint within 20 cm.
    Measured (benchmarks/report_pig.py, 2026-12-18): hips 33-54, knees 56-71, ankles
    24-86, elbows 77-140 mm (first: 40-54, 58-122, 23-98, 132-155). A 5 s walk is
    little range of motion, and these figures move by centimetres with any change to the
    fit (the ankles were 100-213 mm with 40 refit iterations instead of 20)."""
    assert {"LFEP", "RFEP", "LFEO", "RFEO", "LTIO", "RTIO"} <= set(pig)
    d = np.array([v[1] for v in pig.values()])
    assert np.all(np.isfinite(d)) and np.all(d < 0.2), d


def test_joints_stay_near_their_bodies(real_data_dir) -> None:
    """A 5 s walk leaves joints poorly determined: those that barely moved are held where
    step 4 put them, not wherever the refinement drifts (once an ankle 1.2 m from its
    shank). Every joint sits within 60 cm of its parent's origin and of its child's
    markers, as on a human."""
    from pathlib import Path

    from replay_tools.c3d import read_c3d
    from solver.calibrate import fit_with_report

    d = Path(real_data_dir)
    gait = read_c3d(d / "uqam_pig_gait.c3d")
    static = read_c3d(d / "uqam_pig_static.c3d")
    labels = [lab for lab in gait.labels if lab in static.labels]
    X = np.concatenate(
        [
            static.markers[:, [static.labels.index(lab) for lab in labels]],
            gait.markers[:, [gait.labels.index(lab) for lab in labels]],
        ]
    )
    skel, _ = fit_with_report(X, gait.rate, labels)
    for j in skel.joints:
        assert np.linalg.norm(j.offset_in_parent) < 0.6, j
        child = skel.bodies[skel.body_index[j.child]]
        far = max(np.linalg.norm(skel.marker_map[m].offset) for m in child.markers)
        assert far < 0.6, (j.name, far)


def test_walk_alone_hangs_each_thigh_on_the_pelvis(real_data_dir) -> None:
    """The 5 s walk on its own: a thigh carrying one marker (LTHI) varied its distances to
    the far thorax less than to the pelvis during the swing, and joined the thorax, with
    its joint (the hip) 0.37 m from the markers. Far joints now weigh more (topology
    ``FAR_JOINT_M``), and both thighs hang on the pelvis."""
    from pathlib import Path

    from replay_tools.c3d import read_c3d
    from solver.calibrate import fit_with_report

    gait = read_c3d(Path(real_data_dir) / "uqam_pig_gait.c3d")
    skel, _ = fit_with_report(gait.markers, gait.rate, gait.labels)
    mm = skel.marker_map
    pelvis = mm["LASI"].body
    assert {mm[m].body for m in ("RASI", "LPSI", "RPSI")} == {pelvis}
    for thigh in ("LTHI", "RTHI"):
        body = skel.bodies[skel.body_index[mm[thigh].body]]
        assert body.parent == pelvis, (thigh, body.name, body.parent)
