"""Step 1's rigidity-tested agglomeration (solver.clustering) on hand-built deviations."""

from __future__ import annotations

import numpy as np

from solver.clustering import rigid_agglomerate

# Measured on the real-skin synthetic human, seed 1 (s.d. of pair distances, mm): the
# left elbow's joint-line marker LELB, the forearm's LFRA, LWRA, LWRB, the hand's LFIN,
# LMC5; then two pairs elsewhere on the body, which set the take's noise floor (2.2 mm).
_ARM = {
    (0, 1): 7.9, (0, 2): 4.0, (0, 3): 5.0, (0, 4): 11.0, (0, 5): 13.0,
    (1, 2): 4.5, (1, 3): 4.6, (1, 4): 9.5, (1, 5): 11.7,
    (2, 3): 1.7, (2, 4): 11.7, (2, 5): 8.7,
    (3, 4): 8.7, (3, 5): 10.1,
    (4, 5): 1.8,
    (6, 7): 2.2, (8, 9): 2.2,
}  # fmt: skip


def _sd() -> np.ndarray:
    sd = np.full((10, 10), 0.040)
    for (a, b), v in _ARM.items():
        sd[a, b] = sd[b, a] = v * 1e-3
    np.fill_diagonal(sd, 0.0)
    return sd


def test_a_stiff_hand_is_not_swallowed_by_a_forearm_a_joint_line_marker_widened() -> None:
    """The elbow marker rides on both forearm and upper arm, so the forearm group it joins
    tolerates 4.8 mm; the hand's two markers keep within 1.8 mm of each other, and its
    cross deviations to the forearm (8.7-13 mm) are articulation. Judged against the
    larger of the two groups' tolerances (2.5 x 4.8 mm) the hand merged; against their
    RMS (2.5 x 3.7 mm) it stays apart."""
    labels = rigid_agglomerate(_sd())
    assert len({labels[1], labels[2], labels[3]}) == 1  # the forearm stays whole
    assert labels[4] == labels[5]  # and so does the hand
    assert labels[4] != labels[2]  # apart from each other
    assert len(set(labels[6:].tolist())) == 2  # the pairs elsewhere: two groups
