"""bonestream solver: the pure numerical core (no I/O, no clocks, no sockets).

Array convention everywhere: marker trajectories are ``float64`` arrays of shape
``(n_frames, n_markers, 3)``, time first, in metres, in the native frame (right-handed,
Z up), NaN where a marker was not seen. Times are seconds; rates are Hz.
"""

from solver.errors import (
    BadInputError,
    NotIdentifiableError,
    SkeletonFileError,
    SolverError,
    TooFewFramesError,
)
from solver.skeleton import Body, Bone, Joint, MarkerModel, Skeleton

__all__ = [
    "BadInputError",
    "Body",
    "Bone",
    "Joint",
    "MarkerModel",
    "NotIdentifiableError",
    "Skeleton",
    "SkeletonFileError",
    "SolverError",
    "TooFewFramesError",
]
