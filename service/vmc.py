"""VMC protocol output (Virtual Motion Capture, OSC over UDP): the option PROTOCOL.md
welcomes for avatar tools (VSeeFace, VNyan, Warudo, VirtualMotionCapture, three-vrm).

Per pose, one or more OSC bundles under 1400 bytes holding, in this order:

* ``/VMC/Ext/Root/Pos`` ``"root"`` and ``x y z qx qy qz qw``: the avatar root, at the
  origin, unrotated (the hips carry the performer's placement);
* ``/VMC/Ext/Bone/Pos`` ``name x y z qx qy qz qw`` per humanoid bone (Unity
  ``HumanBodyBones`` names): local position and rotation in the parent bone, relative to
  the avatar's T-pose (:mod:`solver.humanoid`); the hips' position is the performer's,
  in metres;
* ``/VMC/Ext/T`` the source time in seconds, then ``/VMC/Ext/OK`` ``1`` (loaded).

Every value is in Unity's frame (left-handed, Y up, metres: the ``unity`` axis preset),
whatever ``--axes`` the other outputs use, since that is what the VMC protocol is.
A skeleton whose tree is not a humanoid's gets no VMC output; the reason is logged.
"""

from __future__ import annotations

import struct

import numpy as np
from numpy.typing import NDArray
from pythonosc.osc_message_builder import OscMessageBuilder

from service.osc_codec import MAX_BUNDLE_BYTES, pack_bundles
from service.protocol import Pose
from solver.axes import convert_matrices, convert_positions, get_preset
from solver.humanoid import HumanoidMap, tpose_local_rotations
from solver.rotations import matrix_from_quat, quat_from_matrix
from solver.skeleton import Skeleton

ROOT_ADDRESS = "/VMC/Ext/Root/Pos"
BONE_ADDRESS = "/VMC/Ext/Bone/Pos"
TIME_ADDRESS = "/VMC/Ext/T"
OK_ADDRESS = "/VMC/Ext/OK"


def _prefix(address: str, name: str) -> bytes:
    """Address, type tags and the name argument of a ``s fffffff`` message, built once."""
    b = OscMessageBuilder(address=address)
    b.add_arg(name, OscMessageBuilder.ARG_TYPE_STRING)
    for _ in range(7):
        b.add_arg(0.0, OscMessageBuilder.ARG_TYPE_FLOAT)
    return bytes(b.build().dgram[:-28])


def _single(address: str, value: float | int) -> bytes:
    b = OscMessageBuilder(address=address)
    if isinstance(value, int):
        b.add_arg(value, OscMessageBuilder.ARG_TYPE_INT)
    else:
        b.add_arg(float(value), OscMessageBuilder.ARG_TYPE_FLOAT)
    return bytes(b.build().dgram)


class VmcEncoder:
    """Turns poses of one skeleton into VMC bundles (built per skeleton: the humanoid
    mapping and every message's address and type tags are fixed for it)."""

    def __init__(self, skeleton: Skeleton, humanoid: HumanoidMap, axes: str = "native") -> None:
        self.skeleton = skeleton
        self.humanoid = humanoid
        self._axes = get_preset(axes)  # the axes poses arrive in (the service's --axes)
        self._order = humanoid.order
        self._hips = skeleton.body_index[humanoid.roles["Hips"]]
        self._root = _prefix(ROOT_ADDRESS, "root") + struct.pack(">7f", 0, 0, 0, 0, 0, 0, 1)
        self._bones = [_prefix(BONE_ADDRESS, r) for r in self._order]
        offsets = np.stack([humanoid.offsets[r] for r in self._order])
        self._offsets = convert_positions(offsets, "unity")  # (R, 3) Unity metres
        self._ok = _single(OK_ADDRESS, 1)

    def _native(self, pose: Pose) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The pose's body positions and world rotation matrices back in native axes."""
        C, s = self._axes.C, self._axes.scale
        pos = np.asarray(pose.pos, np.float64) @ C / s
        R = C.T @ matrix_from_quat(np.asarray(pose.wrot, np.float64)) @ C
        return pos, R

    def encode(self, pose: Pose, max_bytes: int = MAX_BUNDLE_BYTES) -> list[bytes]:
        """The bundles of one pose; a pose whose hips are NaN (a pose made outside the
        session, which sends unposed bodies at rest) sends none."""
        pos, R = self._native(pose)
        if not np.isfinite(R[self._hips]).all() or not np.isfinite(pos[self._hips]).all():
            return []
        R = np.where(np.isfinite(R), R, np.eye(3))  # a body never seen: left at rest
        local, _ = tpose_local_rotations(self.humanoid, self.skeleton, R)
        q = quat_from_matrix(convert_matrices(local, "unity"))  # (R, 4) x y z w
        p = self._offsets.copy()
        p[0] = convert_positions(pos[self._hips], "unity")
        vals = np.concatenate([p, q], axis=1).astype(">f4")
        msgs = [self._root]
        msgs += [pre + row.tobytes() for pre, row in zip(self._bones, vals, strict=True)]
        msgs.append(_single(TIME_ADDRESS, pose.t_src / 1e9))
        msgs.append(self._ok)
        return pack_bundles(msgs, max_bytes)
