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
