"""A synthetic human-like marker take for the reader tests (units, truncation).

Real takes are the best test of unit guessing, but the real files all state their units; this
one is made to resemble them: a 1.75 m person with Plug-in Gait-like markers, 5-25 cm apart,
walking a few metres, so that the capture volume is much larger than the subject.
"""

from __future__ import annotations

import numpy as np

# Standing pose, metres: x forward, y left, z up; feet at the origin.
_BODY: dict[str, tuple[float, float, float]] = {
    "LFHD": (0.08, 0.07, 1.72),
    "RFHD": (0.08, -0.07, 1.72),
    "LBHD": (-0.08, 0.07, 1.70),
    "RBHD": (-0.08, -0.07, 1.70),
    "C7": (-0.07, 0.0, 1.50),
    "CLAV": (0.07, 0.0, 1.45),
    "STRN": (0.10, 0.0, 1.30),
    "T10": (-0.10, 0.0, 1.25),
    "LSHO": (0.0, 0.19, 1.46),
    "RSHO": (0.0, -0.19, 1.46),
    "LELB": (-0.02, 0.23, 1.12),
    "RELB": (-0.02, -0.23, 1.12),
    "LWRA": (0.03, 0.24, 0.86),
    "RWRA": (0.03, -0.24, 0.86),
    "LFIN": (0.04, 0.25, 0.76),
    "RFIN": (0.04, -0.25, 0.76),
    "LASI": (0.10, 0.12, 1.00),
    "RASI": (0.10, -0.12, 1.00),
    "LPSI": (-0.10, 0.05, 1.02),
    "RPSI": (-0.10, -0.05, 1.02),
    "LKNE": (0.02, 0.12, 0.52),
    "RKNE": (0.02, -0.12, 0.52),
    "LANK": (-0.01, 0.10, 0.08),
    "RANK": (-0.01, -0.10, 0.08),
    "LHEE": (-0.06, 0.09, 0.04),
    "RHEE": (-0.06, -0.09, 0.04),
    "LTOE": (0.14, 0.08, 0.03),
    "RTOE": (0.14, -0.08, 0.03),
}
# How much each marker swings forward with its side's leg (+1 left leg, -1 right leg; arms
# swing against their leg).
_SWING = {"KNE": 0.5, "ANK": 1.0, "HEE": 1.0, "TOE": 1.0, "ELB": -0.3, "WRA": -0.6, "FIN": -0.7}


def human_walk(
    n_frames: int = 240, distance: float = 4.0, gaps: float = 0.03, seed: int = 0
) -> tuple[np.ndarray, list[str]]:
    """(T, M, 3) metres of a person walking ``distance`` along x, NaN gaps, and the labels."""
    rng = np.random.default_rng(seed)
    labels = list(_BODY)
    pose = np.array([_BODY[s] for s in labels])
    phase = np.linspace(0.0, 4.0 * np.pi, n_frames)[:, None]
    side = np.array([1.0 if s[0] == "L" else -1.0 if s[0] == "R" else 0.0 for s in labels])
    swing = np.array([_SWING.get(s[1:], 0.0) for s in labels])
    xyz = np.repeat(pose[None], n_frames, axis=0)
    xyz[..., 0] += np.linspace(-distance / 2, distance / 2, n_frames)[:, None]
    xyz[..., 0] += 0.3 * swing * side * np.sin(phase)
    xyz[..., 2] += 0.02 * np.sin(2.0 * phase)  # bobbing
    xyz += rng.normal(0.0, 0.001, xyz.shape)  # 1 mm marker noise
    xyz[rng.random(xyz.shape[:2]) < gaps] = np.nan
    return xyz, labels
