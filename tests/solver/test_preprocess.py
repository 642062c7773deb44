"""Which samples and markers the fit uses (solver.preprocess)."""

from __future__ import annotations

import numpy as np
import pytest

from replay_tools.synth import make_case
from solver.calibrate import FitSettings, fit_with_report
from solver.preprocess import (
    drop_excursions,
    marker_noise,
    noisy_columns,
    smooth_tracks,
    trim_and_select,
    unlabelled_columns,
)
from tests.solver.truth_match import fit_case, match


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


def test_a_performer_out_of_view_at_the_start_is_fitted() -> None:
    """The stream (or take) starts before the performer is seen: the IK has no pose for
    those frames, which must not reach the refinement's sums as NaN."""
    synth = make_case("chain", seed=0, duration=6.0)
    X = synth.take.markers.copy()
    X[:30] = np.nan
    skel, _ = fit_with_report(X, synth.take.rate, synth.take.labels)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert max(m.joint_errors_mm.values()) < 5.0, m.joint_errors_mm


def test_second_performer_entering_late_is_fitted() -> None:
    synth = make_case("two_subjects", seed=0, duration=10.0)
    X = synth.take.markers.copy()
    b = [k for k, lab in enumerate(synth.take.labels) if lab.startswith("B:")]
    X[:60, b] = np.nan  # performer B walks in after 0.5 s
    skel, _ = fit_with_report(X, synth.take.rate, synth.take.labels)
    assert len(skel.roots) == 2 and match(skel, synth).ari == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("rate", "window", "words"),
    [
        (float("nan"), 60.0, "frame rate"),
        (0.0, 60.0, "frame rate"),
        (-120.0, 60.0, "frame rate"),
        ("120", 60.0, "frame rate"),
        (120.0, float("nan"), "window"),
        (120.0, 1e7, "window"),
    ],
)
def test_calibrator_arguments_are_checked(rate, window, words) -> None:
    from solver.calibrate import IncrementalCalibrator
    from solver.errors import BadInputError

    with pytest.raises(BadInputError) as info:
        IncrementalCalibrator(["a", "b"], rate, window_s=window)
    assert words in str(info.value)


def test_numpy_rates_are_rates_and_duplicate_labels_are_named() -> None:
    from solver.errors import BadInputError

    synth = make_case("chain", seed=0, duration=6.0)
    tk = synth.take
    skel, _ = fit_with_report(tk.markers, np.float32(tk.rate), tk.labels)
    assert len(skel.bodies) == 3
    labels = list(tk.labels)
    labels[1] = labels[0]
    with pytest.raises(BadInputError) as info:
        fit_with_report(tk.markers, tk.rate, labels)
    assert labels[0] in str(info.value) and "unique" in str(info.value)


def test_calibrator_refuses_a_non_numeric_chunk() -> None:
    from solver.calibrate import IncrementalCalibrator
    from solver.errors import BadInputError

    cal = IncrementalCalibrator(["a", "b"], 120.0)
    with pytest.raises(BadInputError):
        cal.partial_fit("abc")  # type: ignore[arg-type]


def test_unlabelled_trajectories_are_set_aside() -> None:
    """Vicon's ``*N`` fragments are not one marker each: a fragment that is one marker
    for a while and a ghost for the rest must not become a body (nor join one)."""
    synth = make_case("chain", seed=0, duration=8.0)
    X = synth.take.markers
    T = X.shape[0]
    frag = np.full((T, 2, 3), np.nan)
    frag[: T // 2, 0] = X[: T // 2, 0]  # first half: a copy of a real marker
    frag[T // 2 :, 0] = X[T // 2 :, -1] + 0.3  # then somewhere else entirely
    frag[:, 1] = X[:, 1] + 0.05  # a steady one riding on a rod
    labels = [*synth.take.labels, "*113", "*114"]
    skel, report = fit_with_report(np.concatenate([X, frag], axis=1), synth.take.rate, labels)
    assert report.unused_markers == {
        "*113": "unlabelled trajectory",
        "*114": "unlabelled trajectory",
    }
    assert set(skel.marker_labels) == set(synth.take.labels)
    assert match(skel, synth).ari == pytest.approx(1.0)
    # asked for, they are fitted (the steady one joins the rod it rides on)
    skel, report = fit_with_report(
        np.concatenate([X, frag], axis=1),
        synth.take.rate,
        labels,
        settings=FitSettings(use_unlabelled=True),
    )
    assert "*114" in skel.marker_labels and "*114" not in report.unused_markers


def test_an_all_unlabelled_take_is_fitted_as_it_is() -> None:
    assert unlabelled_columns(["*1", "*2", "*3"]) == {}
    assert unlabelled_columns(["A", "*2", "B"]) == {1: "unlabelled trajectory"}
    assert unlabelled_columns(["A*2", "*x", "*"]) == {}


def _swap(
    X: np.ndarray, rate: float, n: int, seed: int, seconds: float = 1.0
) -> list[tuple[int, int, slice]]:
    """Swap the labels of ``n`` random marker pairs for ``seconds`` each (in place)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a, b = rng.choice(X.shape[1], 2, replace=False)
        t0 = int(rng.integers(0, len(X) - seconds * rate))
        sl = slice(t0, t0 + int(seconds * rate))
        X[sl, a], X[sl, b] = X[sl, b].copy(), X[sl, a].copy()
        out.append((int(a), int(b), sl))
    return out


def test_excursions_are_the_swapped_samples() -> None:
    """Nothing goes on a clean take; after swaps, every swapped sample goes (including
    swaps whose ends fall in occlusion gaps) and little else."""
    synth = make_case("human", seed=0, duration=30.0)
    X = synth.take.markers.copy()
    rate = synth.take.rate
    clean, removed = drop_excursions(X, rate)
    assert removed == {}
    swaps = _swap(X, rate, 6, seed=3)
    Y, removed = drop_excursions(X, rate)
    for a, b, sl in swaps:
        for m in (a, b):
            left = np.isfinite(Y[sl, m]).all(axis=1) & ~np.isclose(Y[sl, m], clean[sl, m]).all(
                axis=1
            )
            assert not left.any(), (synth.take.labels[m], int(left.sum()))
    swapped = sum(2 * int(rate) for _ in swaps)
    assert sum(removed.values()) < 2 * swapped, removed


def test_fit_survives_label_swaps() -> None:
    """Ten 1 s label swaps in a 60 s take: before excursions were removed, three gave
    ARI 0.89 and joints 30 mm median."""
    synth = make_case("human", seed=0)
    X = synth.take.markers.copy()
    _swap(X, synth.take.rate, 10, seed=0)
    skel, report = fit_with_report(X, synth.take.rate, synth.take.labels)
    assert report.excursions
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert np.median(list(m.joint_errors_mm.values())) <= 5.0, m.joint_errors_mm


def test_fit_survives_long_label_swaps() -> None:
    """Three 5 s swaps in the 60 s human gave ARI 0.87 and a joint 262 mm off when only
    swaps up to 2 s were caught. Stretches up to 10 s now go when they are 5 cm or more
    from the marker's usual partner distances (a few also hide their ends in gaps)."""
    synth = make_case("human", seed=0)
    X = synth.take.markers.copy()
    swaps = _swap(X, synth.take.rate, 3, seed=0, seconds=5.0)
    skel, report = fit_with_report(X, synth.take.rate, synth.take.labels)
    swapped = sum(2 * (sl.stop - sl.start) for _, _, sl in swaps)
    assert 0.8 * swapped < sum(report.excursions.values()) < 1.2 * swapped
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges
    assert max(m.joint_errors_mm.values()) <= 12.0, m.joint_errors_mm


def test_held_samples_go_but_a_quantised_still_marker_stays() -> None:
    """A stream that holds a marker's last position through an occlusion (15 markers, 1 s
    each) fits exactly; a file quantised to 0.15 mm repeats a still marker's position and
    keeps it."""
    synth = make_case("human", seed=0)
    X = synth.take.markers.copy()
    rate = synth.take.rate
    rng = np.random.default_rng(1)
    for _ in range(15):
        a = int(rng.integers(X.shape[1]))
        t0 = int(rng.integers(1, len(X) - rate))
        X[t0 : t0 + int(rate), a] = X[t0 - 1, a]
    skel, report = fit_with_report(X, rate, synth.take.labels)
    assert sum(report.excursions.values()) >= 15 * (int(rate) - 1)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0) and not m.false_edges and not m.missing_edges
    # a still performer's markers, quantised: repeats, but the partners do not move
    still = make_case("still", seed=0, duration=5.0, noise=5e-5).take.markers
    q = np.round(still / 1.5e-4) * 1.5e-4
    same = np.all(q[1:] == q[:-1], axis=2)
    assert same.sum() > 500  # the repeats are there
    _, removed = drop_excursions(q, rate)
    assert sum(removed.values()) == 0, removed


def _spinning_bodies(rate: float, noise: float, seed: int) -> np.ndarray:
    """Two rigid five-marker bodies spinning at 2-3 turns a second (markers 10-25 cm from
    the axis accelerate 16-90 m/s^2: at 30 Hz they move centimetres between frames)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(20 * rate)) / rate
    out = []
    for w, centre in ((13.0, (0.0, 0.0, 1.0)), (19.0, (1.0, 0.5, 1.2))):
        local = rng.uniform(-0.25, 0.25, (5, 3))
        a = w * t + 0.5 * np.sin(1.7 * t)
        c, s = np.cos(a), np.sin(a)
        x = c[:, None] * local[None, :, 0] - s[:, None] * local[None, :, 1]
        y = s[:, None] * local[None, :, 0] + c[:, None] * local[None, :, 1]
        z = np.broadcast_to(local[None, :, 2], x.shape)
        out.append(np.stack([x, y, z], axis=2) + np.array(centre))
    X = np.concatenate(out, axis=1)
    return X + rng.normal(scale=noise, size=X.shape)


def test_noise_is_measured_per_marker_and_motion_is_not_noise() -> None:
    """Fast motion at a low frame rate is not noise; a marker five times noisier is
    found and its noise measured; a filtered export's small differences are left alone."""
    rng = np.random.default_rng(3)
    X = _spinning_bodies(30.0, 0.001, seed=0)
    assert noisy_columns(X) == {}
    X[:, 7] += rng.normal(scale=0.005, size=X[:, 7].shape)
    found = noisy_columns(X)
    assert list(found) == [7], found
    measured = float(found[7].split(": ")[1].split(" mm")[0])
    assert 4.0 <= measured <= 6.0, found[7]
    # filtered data: 0.05 mm of noise, one marker at 0.3 mm (six times, but harmless)
    Y = _spinning_bodies(120.0, 5e-5, seed=1)
    Y[:, 2] += rng.normal(scale=3e-4, size=Y[:, 2].shape)
    assert noisy_columns(Y) == {}


def test_fit_sets_a_noisy_marker_aside() -> None:
    """A thigh marker with 4 mm of extra noise: fitted, it split off as a body of its own
    and put the hip 110 mm off. Set aside, the fit keeps every other marker on its true
    segment and the tree exact."""
    synth = make_case("human", seed=0)
    X = synth.take.markers.copy()
    labels = list(synth.take.labels)
    j = labels.index("LTHI1")
    X[:, j] += np.random.default_rng(0).normal(scale=0.004, size=X[:, j].shape)
    skel, report = fit_with_report(X, synth.take.rate, labels)
    assert "noisy" in report.unused_markers.get("LTHI1", ""), report.unused_markers
    assert set(report.unused_markers) == {"LTHI1"}
    m = match(skel, synth)
    assert not m.missing_edges and not m.false_edges
    seg = dict(zip(synth.truth.marker_labels, synth.truth.marker_segments, strict=True))
    assert len(skel.bodies) == len(synth.truth.segments)
    for b in skel.bodies:
        assert len({seg[lab] for lab in b.markers}) == 1, b.markers
    assert m.joint_errors_mm["hip_l"] <= 15.0, m.joint_errors_mm
    assert np.median(list(m.joint_errors_mm.values())) <= 5.0, m.joint_errors_mm


def test_smoothing_takes_out_white_noise_keeps_motion_and_never_lags_at_a_gap() -> None:
    """A 2 Hz swing of 10 cm with 2 mm of white noise: after the low-pass the error to
    the true track is under half the noise; next to a gap (where a one-sided average
    would lag behind the moving marker) the samples are the raw ones; unseen stays NaN."""
    rate = 120.0
    t = np.arange(1200) / rate
    true = np.zeros((t.size, 2, 3))
    true[:, 0, 0] = 0.1 * np.sin(2 * np.pi * 2.0 * t)
    true[:, 1, 1] = 0.05 * np.sin(2 * np.pi * 0.7 * t)
    noisy = true + np.random.default_rng(0).normal(scale=0.002, size=true.shape)
    noisy[600:650, 0] = np.nan
    out = smooth_tracks(noisy, rate)
    assert np.isnan(out[600:650, 0]).all() and np.isfinite(out[:600]).all()
    inner = np.r_[10:590, 660:1190]
    err = np.sqrt(np.mean((out[inner] - true[inner]) ** 2))
    assert err < 0.5 * 0.002, err
    # the swing itself survives: amplitude within 3 %
    assert 0.097 <= np.abs(out[inner, 0, 0]).max() <= 0.103
    near = np.r_[596:600, 650:654]  # within the kernel's reach of the gap
    np.testing.assert_array_equal(out[near, 0], noisy[near, 0])
    # a low rate (the kernel under half a frame) is left alone
    np.testing.assert_array_equal(smooth_tracks(noisy[::4], 30.0), noisy[::4])


def test_camera_noise_is_measured_and_only_a_noisy_take_is_smoothed() -> None:
    """2 mm of camera noise is measured as 2 mm and the tracks are low-passed; the 1 mm
    take, which the fit handles as it is, is left alone."""
    noisy = make_case("human", seed=0, duration=15, noise=0.002)
    levels = marker_noise(noisy.take.markers)
    assert levels is not None and 0.0017 <= levels[1] <= 0.0023, levels[1]
    _, report = fit_with_report(noisy.take.markers, noisy.take.rate, noisy.take.labels)
    assert report.smoothed_s > 0 and report.to_dict()["white_noise_m"] > 0.0017
    plain = make_case("human", seed=0, duration=15)
    _, report = fit_with_report(plain.take.markers, plain.take.rate, plain.take.labels)
    assert report.smoothed_s == 0 and 0.0008 <= report.white_noise_m <= 0.0012


@pytest.mark.parametrize("seed", [3])
def test_occluded_noisy_take_is_clustered_exactly(seed: int) -> None:
    """15 % occlusion and 2 mm of camera noise, seed 3: two markers changed body, two
    edges were wrong (ARI 0.96) and a joint was 55 mm off (6.7 mm median) before the
    tracks were low-passed; now exact, 4.1 mm median and 10.6 mm worst."""
    _, _, _, m = fit_case("human_occluded", seed=seed)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges, (m.missing_edges, m.false_edges)
    errs = np.array(list(m.joint_errors_mm.values()))
    assert np.median(errs) <= 5.0 and errs.max() <= 15.0, m.joint_errors_mm


def test_markers_back_under_swapped_labels_after_a_gap_are_dropped() -> None:
    """A whole segment hidden for 1 s, then two of its markers back under each other's
    labels for 3 s before they are lost again (a cluster identified the wrong way round
    after an occlusion, as on numediart's right thigh): no jump shows it, the distances to
    the cluster mates do. Three such swaps (head, left thigh, pelvis): the swapped runs go
    and the fit is exact; kept, they gave ARI 0.92, a missing hip edge and a joint 248 mm
    off."""
    synth = make_case("human", seed=0)
    X = synth.take.markers.copy()
    labels = list(synth.take.labels)
    rate = synth.take.rate
    seg = synth.truth.marker_segment
    swapped = {}
    for a, b, t in (("LFHD", "LBHD", 10.0), ("LTHI1", "LKNE", 30.0), ("RASI", "RPSI", 45.0)):
        mates = [i for i, lab in enumerate(labels) if seg[lab] == seg[a]]
        t0, t1, t2 = int(t * rate), int((t + 1) * rate), int((t + 4) * rate)
        X[t0:t1, mates] = np.nan
        ia, ib = labels.index(a), labels.index(b)
        X[t1:t2, [ia, ib]] = X[t1:t2, [ib, ia]]
        X[t2 : t2 + int(0.3 * rate), [ia, ib]] = np.nan
        swapped[ia] = swapped[ib] = (t1, t2)
    out, _ = drop_excursions(X, rate)
    for i, (t1, t2) in swapped.items():
        seen = np.isfinite(X[t1:t2, i, 0])
        assert np.isnan(out[t1:t2, i, 0][seen]).mean() > 0.9, labels[i]
    skel, _ = fit_with_report(X, rate, labels)
    m = match(skel, synth)
    assert m.ari == pytest.approx(1.0)
    assert not m.missing_edges and not m.false_edges, (m.missing_edges, m.false_edges)
