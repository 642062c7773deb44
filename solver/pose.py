"""Result containers of the pose solver: one frame (:class:`PoseFrame`) or a take (:class:`Poses`).

Both hold plain arrays in the skeleton's order (bodies, joints, markers as listed in the
:class:`~solver.skeleton.Skeleton`), in the native frame (right-handed, Z up, metres) unless
``axes`` says otherwise (see :mod:`solver.axes`). Quaternions are unit ``x y z w``, each
body's sign kept from frame to frame (:func:`solver.rotations.continue_signs`; the first
frame a solver returns has ``w >= 0``).

Rotations, with ``R_b`` the world rotation of body ``b`` (``world_from_body``) and ``R0_b``
its rest rotation (the skeleton's ``rest_rotation``; the identity for fitted skeletons):

* ``body_rotations[b] = R_b``.
* ``Q_b = R_b · R0_b⁻¹`` is the body's rotation away from the rest pose, in world axes.
* ``local_rotations[b] = Q_p⁻¹ · Q_b = (R_p · R0_p⁻¹)⁻¹ · (R_b · R0_b⁻¹)`` with ``p`` the
  parent; for a root ``local_rotations[b] = Q_b``. This is the rotation a BVH or a game
  engine applies at the body's joint, in its parent's rest-aligned axes; for fitted skeletons
  (identity rest rotations) it is simply ``R_p⁻¹ · R_b``, the identity in the rest pose.

Flags per body (bit set, ``uint8``):

* :data:`SOLVED_FROM_MARKERS` - two or more of its markers were used.
* :data:`FROM_PRIOR` - at most one marker was usable: the rotation comes from the joints
  to its neighbours and a pull towards the last local rotation its markers determined.
* :data:`OUTLIER_REJECTED` - at least one of its seen markers was rejected as wrong.
* :data:`HELD` - its whole tree had no usable marker: the tree's last pose is repeated
  (NaN before the tree was ever seen); ``FROM_PRIOR`` is set too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

SOLVED_FROM_MARKERS = np.uint8(1)
FROM_PRIOR = np.uint8(2)
OUTLIER_REJECTED = np.uint8(4)
HELD = np.uint8(8)

FLAG_NAMES: dict[str, int] = {
    "solved_from_markers": int(SOLVED_FROM_MARKERS),
    "from_prior": int(FROM_PRIOR),
    "outlier_rejected": int(OUTLIER_REJECTED),
    "held": int(HELD),
}


@dataclass(frozen=True, eq=False)
class PoseFrame:
    """The pose of one frame.

    Attributes
    ----------
    body_positions : (B, 3) world position of each body frame's origin (its proximal joint;
        for a root, its origin), metres.
    body_rotations : (B, 4) world rotation ``R_b`` of each body, ``x y z w``.
    local_rotations : (B, 4) ``Q_parent⁻¹ · Q_b`` (see the module docstring), ``x y z w``.
    joint_positions : (J, 3) world position of every joint, in ``skeleton.joints`` order.
    root_positions : (R, 3) origin of every root body, in ``skeleton.roots`` order.
    err : (B,) RMS residual (metres) of the body's markers that were used; NaN where none was.
    flags : (B,) uint8 bit set (module docstring).
    rejected : (M,) bool, markers seen but rejected as wrong in this frame.
    n_used : number of markers used.
    iterations : Gauss-Newton iterations run.
    """

    body_positions: NDArray[np.float64]
    body_rotations: NDArray[np.float64]
    local_rotations: NDArray[np.float64]
    joint_positions: NDArray[np.float64]
    root_positions: NDArray[np.float64]
    err: NDArray[np.float64]
    flags: NDArray[np.uint8]
    rejected: NDArray[np.bool_]
    n_used: int
    iterations: int

    @property
    def held(self) -> bool:
        """True when no body of any tree was solved from this frame's markers."""
        return bool(np.all(self.flags & HELD))


@dataclass(frozen=True, eq=False)
class Poses:
    """The poses of a take: the :class:`PoseFrame` fields with a leading frame axis ``T``.

    ``frame`` (T,) int64 and ``time`` (T,) float64 seconds identify the frames (``arange`` and
    ``frame / rate`` when the caller gave none); ``axes`` names the axis preset the arrays are
    in (``native`` unless converted with :func:`solver.axes.convert_poses`); ``units`` is
    ``"m"`` or ``"cm"``.
    """

    body_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    root_names: tuple[str, ...]
    marker_labels: tuple[str, ...]
    frame: NDArray[np.int64]
    time: NDArray[np.float64]
    body_positions: NDArray[np.float64]
    body_rotations: NDArray[np.float64]
    local_rotations: NDArray[np.float64]
    joint_positions: NDArray[np.float64]
    root_positions: NDArray[np.float64]
    err: NDArray[np.float64]
    flags: NDArray[np.uint8]
    rejected: NDArray[np.bool_]
    n_used: NDArray[np.int64]
    iterations: NDArray[np.int64]
    axes: str = "native"
    units: str = "m"
    info: dict[str, object] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.body_positions.shape[0])

    def __len__(self) -> int:
        return self.n_frames

    def frame_at(self, t: int) -> PoseFrame:
        """Frame ``t`` as a :class:`PoseFrame` (views, not copies)."""
        return PoseFrame(
            body_positions=self.body_positions[t],
            body_rotations=self.body_rotations[t],
            local_rotations=self.local_rotations[t],
            joint_positions=self.joint_positions[t],
            root_positions=self.root_positions[t],
            err=self.err[t],
            flags=self.flags[t],
            rejected=self.rejected[t],
            n_used=int(self.n_used[t]),
            iterations=int(self.iterations[t]),
        )
