"""Which samples and markers the fit uses (solver.preprocess)."""

from __future__ import annotations

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.calibrate import fit_with_report
from solver.preprocess import trim_and_select
from tests.solver.truth_match import match


def _moving(T: int = 600, M: int = 4) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.cumsum(rng.normal(scale=1e-3, size=(T, M, 3)), axis=0)


def test_flicker_neither_sets_a_marker_aside_nor_trims_around_it() -> None:
    X = _moving()
    drop = np.random.default_rng(1).random(X.shape[:2]) < 0.10  # one frame at a time
    X[drop] = np.nan
    c = trim_and_select(X, 120.0)
    assert not c.unused
    assert np.isnan(c.markers[..., 0]).mean() == pytest.approx(drop.mean(), abs=0.01)


def test_occlusion_edges_are_trimmed_and_rare_markers_set_aside() -> None:
    X = _moving()
    X[100:200, 0] = np.nan  # an occlusion: its two edge samples on each side go
    X[:, 1] = np.nan
    X[300:330, 1] = 1.0  # seen 0.25 s only
    c = trim_and_select(X, 120.0, trim=2)
    assert c.unused == {1: "never seen for 0.5 s in a row"}
    gone = np.isnan(c.markers[:, 0, 0])
    assert gone[98:202].all() and not gone[:98].any() and not gone[202:].any()


def test_fit_survives_flickering_markers() -> None:
    synth = make_case("human", seed=0, duration=20.0)
    X = synth.take.markers.copy()
    X[np.random.default_rng(2).random(X.shape[:2]) < 0.10] = np.nan
    skel, report = fit_with_report(X, synth.take.rate, synth.take.labels)
    assert not report.unused_markers
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
