"""Frame subsamples shared by the solver's stages."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def evenly_spaced(T: int, n: int) -> NDArray[np.intp]:
    """Up to ``n`` frame indices spread evenly over ``T`` frames, first and last included
    (all of them when ``T <= n``). Why one function: the topology, the refinement and its
    bundle adjustment, the second look and the relabelling check each subsample this way,
    and the second look's IK poses must sit on exactly the frames its other parts index."""
    return np.unique(np.linspace(0, T - 1, min(T, n)).astype(np.intp))
