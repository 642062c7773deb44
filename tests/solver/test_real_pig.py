"""Our joint centres against Vicon Plug-in Gait's on the uqam takes: a reference, not
ground truth (see benchmarks/report_pig.py); the figures are printed (``-s``)."""

from __future__ import annotations

import numpy as np

from benchmarks.report_pig import compare


def test_pig_reference_distances_are_reported(real_data_dir) -> None:
    res = compare(real_data_dir)
    assert {"LFEP", "RFEP", "LFEO", "RFEO", "LTIO", "RTIO"} <= set(res)
    for ref, (name, d) in res.items():
        print(f"{ref}: nearest fitted joint {name}, median distance {d * 1e3:.1f} mm")
    d = np.array([v[1] for v in res.values()])
    # sanity only (units, placement): every PiG centre has a fitted joint within 20 cm
    assert np.all(np.isfinite(d)) and np.all(d < 0.2)


def test_joints_that_barely_moved_stay_near_their_bodies(real_data_dir) -> None:
    """A 5 s walk leaves some joints (an ankle that swung 3 deg) not identifiable: they are
    reported so and stay where step 4 put them, not wherever the refinement drifts (it
    once put one 1.2 m from its shank). Every joint sits within 60 cm of its parent's
    origin and its child's markers, as on a human."""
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
    skel, rep = fit_with_report(X, gait.rate, labels)
    assert any("barely moved" in j["why_not_identifiable"] for j in rep.joints), rep.joints
    for j in skel.joints:
        assert np.linalg.norm(j.offset_in_parent) < 0.6, j
        child = skel.bodies[skel.body_index[j.child]]
        far = max(np.linalg.norm(skel.marker_map[m].offset) for m in child.markers)
        assert far < 0.6, (j.name, far)
