"""Speed of the batched free-point joint fit (method steps 2 and 3), against its earlier form.

    .venv/bin/python benchmarks/bench_jointfit.py [--repeats 5]

The inputs are the two batches a 60 s fit of the synthetic human runs through
:func:`solver.jointfit.fit_free_joints`: every candidate pair of its true bodies on 300
subsampled frames (the topology, step 2) and its 17 joints on 1200 frames with the
smoothing pull (the refit, step 3). The baseline is the same Gauss-Newton written with
numpy's batched ``matmul`` / ``einsum`` over ``(P, F, 3, N)`` blocks, the form it had
until 2026-12-23, kept here so both run in one process on the same inputs. Printed:
median wall time of each, their ratio, and the largest differences in radii and
residuals (rounding only).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from numpy.typing import NDArray

from replay_tools.synth import make_case
from solver.jointfit import (
    DISTANCE_WEIGHT,
    fill_nan_time,
    fit_free_joints,
    nan_centroid,
    pack_pairs,
)
from solver.topology import candidate_pairs

Array = NDArray[np.float64]


def _reference_fit(
    X: Array, W: Array, start: Array, n_iter: int = 15, smooth: float = 0.0
) -> tuple[Array, Array]:
    """The earlier form (batched 3x3 and 3xN products); returns ``(radii, rms)``."""
    N = X.shape[2]
    shrink = 0.5 * DISTANCE_WEIGHT
    c = start.copy()
    nseen = W.sum(axis=2)
    ok = (nseen >= 4).astype(np.float64)
    Wr = W * ok[..., None]
    denom = np.maximum(Wr.sum(axis=1), 1e-12)
    r = (Wr * np.maximum(np.linalg.norm(c[:, :, None] - X, axis=3), 1e-9)).sum(axis=1) / denom
    pad = W.sum(axis=1) == 0
    for _ in range(n_iter):
        diff = c[:, :, None] - X
        d = np.maximum(np.sqrt((diff**2).sum(axis=3)), 1e-9)
        u = diff / d[..., None]
        e = d - (r[:, None] - shrink)
        Wu = u * W[..., None]
        Hcc = np.matmul(Wu.swapaxes(-1, -2), u)
        Hcc = Hcc + (1e-3 * np.trace(Hcc, axis1=2, axis2=3)[..., None, None] / 3 + 1e-9) * np.eye(3)
        gc = (Wu * e[..., None]).sum(axis=2)
        if smooth > 0:
            nb = np.empty_like(c)
            nb[:, 1:-1] = 0.5 * (c[:, :-2] + c[:, 2:])
            nb[:, 0], nb[:, -1] = c[:, 1], c[:, -2]
            Hcc = Hcc + smooth * np.eye(3)
            gc = gc + smooth * (c - nb)
        Hcr = -(u * Wr[..., None]).swapaxes(-1, -2)
        gr = -(Wr * e).sum(axis=1)
        Hinv = _inv3(Hcc)
        K = np.matmul(Hinv, Hcr)
        S = -np.matmul(Hcr.swapaxes(-1, -2), K).sum(axis=1)
        S[:, np.arange(N), np.arange(N)] += (Wr.sum(axis=1) + pad) * (1 + 1e-6) + 1e-12
        rhs = -gr + np.matmul(gc[:, :, None, :], K)[:, :, 0, :].sum(axis=1)
        dr = np.linalg.solve(S, rhs[..., None])[..., 0]
        dr[pad] = 0.0
        v = gc + np.matmul(Hcr, dr[:, None, :, None])[..., 0]
        dc = -np.matmul(Hinv, v[..., None])[..., 0]
        norm = np.linalg.norm(dc, axis=2, keepdims=True)
        c = c + dc * np.minimum(1.0, 0.05 / np.maximum(norm, 1e-12))
        r = r + np.clip(dr, -0.05, 0.05)
        if float(np.abs(dc).max()) < 2e-6 and float(np.abs(dr).max()) < 2e-6:
            break
    d = np.linalg.norm(c[:, :, None] - X, axis=3)
    r = (Wr * d).sum(axis=1) / denom
    rms = np.sqrt((((d - r[:, None]) ** 2) * Wr).sum(axis=(1, 2)) / Wr.sum(axis=(1, 2)))
    return r, rms


def _inv3(H: Array) -> Array:
    """Adjugate inverses of symmetric 3x3 matrices, stacked back into (..., 3, 3)."""
    a, b, c = H[..., 0, 0], H[..., 0, 1], H[..., 0, 2]
    e, f, i = H[..., 1, 1], H[..., 1, 2], H[..., 2, 2]
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    E, F_, I_ = a * i - c * c, b * c - a * f, a * e - b * b
    det = a * A + b * B + c * C
    det = np.where(np.abs(det) > 1e-300, det, 1e-300)
    return (np.stack([A, B, C, B, E, F_, C, F_, I_], axis=-1) / det[..., None]).reshape(H.shape)


def _batches() -> list[tuple[str, Array, Array, Array, dict[str, float]]]:
    synth = make_case("human", seed=0, duration=60.0)
    tr = synth.truth
    seg = dict(zip(tr.marker_labels, tr.marker_segments, strict=True))
    labels = list(synth.take.labels)
    names = sorted(set(tr.segments))
    bodies = [np.array([i for i, lab in enumerate(labels) if seg[lab] == g]) for g in names]
    out = []
    for title, frames, pairs, kw in (
        ("topology: candidate pairs", 300, None, {}),
        ("refit: tree joints", 1200, [(names.index(a), names.index(b)) for a, b in tr.joint_pairs],
         {"n_iter": 20, "smooth": 0.3 / 6**2}),
    ):  # fmt: skip
        X = synth.take.markers[np.linspace(0, len(synth.take.markers) - 1, frames).astype(int)]
        prs = pairs if pairs is not None else candidate_pairs(X, bodies)
        groups = [np.concatenate([bodies[a], bodies[b]]) for a, b in prs]
        Xp, Wp, _ = pack_pairs(X, groups)
        mid = np.stack([fill_nan_time(nan_centroid(X[:, g])) for g in groups])
        out.append((f"{title} ({len(prs)} x {frames} frames)", Xp, Wp, mid, kw))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    for title, X, W, start, kw in _batches():
        new, old = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            _reference_fit(X, W, start, **kw)  # type: ignore[arg-type]
            old.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            fit_free_joints(X, W, start, **kw)  # type: ignore[arg-type]
            new.append(time.perf_counter() - t0)
        r_old, rms_old = _reference_fit(X, W, start, **kw)  # type: ignore[arg-type]
        fit = fit_free_joints(X, W, start, **kw)  # type: ignore[arg-type]
        mo, mn = statistics.median(old), statistics.median(new)
        print(
            f"{title}: {mn * 1e3:.0f} ms against {mo * 1e3:.0f} ms for the earlier form "
            f"(x{mn / mo:.2f}); radii differ by {np.abs(fit.radii - r_old).max():.1e} m, "
            f"residuals by {np.abs(fit.rms - rms_old).max():.1e} m"
        )


if __name__ == "__main__":
    main()
