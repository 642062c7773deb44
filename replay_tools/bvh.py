"""BVH export of a skeleton and its solved poses (Biovision hierarchy, as animation tools read it).

Conventions of the file we write (and why):

* **Axes**: the ``yup`` preset by default (right-handed, Y up: ``(x, y, z)_native ->
  (x, z, -y)``), which Blender, MotionBuilder, Maya and most BVH readers assume. Any preset
  of :mod:`solver.axes` can be asked for; left-handed ones make a file few tools read right.
* **Units**: centimetres by default (``units="cm"``), the common mocap BVH unit; ``"m"``
  writes metres. Rotations are in degrees.
* **Hierarchy**: one BVH joint per body, placed at the body's proximal joint (a root at its
  origin); ``OFFSET`` is the rest-pose vector from the parent's joint, rest frames aligned
  with the axes (so the rest pose is all-zero channels). A leaf gets an ``End Site`` at the
  centroid of its markers (rest pose), or a zero offset when it has none.
* **Channels**: ``Xposition Yposition Zposition`` then rotations on roots, rotations only
  elsewhere. Rotation order ``ZXY`` by default: channels ``Zrotation Xrotation Yrotation``
  meaning the intrinsic product ``R = Rz · Rx · Ry`` (the BVH reading: the first listed
  channel is the outermost). Each channel is unwrapped over time (no 360 degree jumps).
  Root ``OFFSET`` is zero, so readers that add the offset to the position channels and
  readers that replace it agree.
* **Two performers (a forest)**: ``forest="virtual_root"`` (default) adds a ``ROOT world``
  at the origin with zero channels and writes every performer's root below it as a
  ``JOINT`` with position channels; ``forest="first"`` writes the first tree only.
* **Frames without a pose** (NaN: a tree never seen yet) repeat the nearest solved frame;
  with no solved frame at all they hold the rest pose at the origin.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from replay_tools.atomic import atomic_write_bytes
from replay_tools.errors import ReaderError
from solver.axes import convert_quaternions, get_preset
from solver.pose import Poses
from solver.rotations import matrix_from_quat
from solver.skeleton import Skeleton

F64 = NDArray[np.float64]
_UNITS = {"m": 1.0, "cm": 100.0}


@dataclass(frozen=True)
class _Node:
    name: str  # BVH name (sanitised, unique)
    body: int  # body index, -1 for the virtual root
    parent: int  # index into the node list, -1 for the ROOT
    offset: F64  # (3,) native metres, rest
    end_site: F64 | None  # (3,) native metres, for leaves
    positions: bool  # has position channels


def _sanitise(names: Sequence[str]) -> list[str]:
    out: list[str] = []
    seen: set[str] = set()
    for n in names:
        s = re.sub(r"[^A-Za-z0-9_:.\-]", "_", n) or "joint"
        base, k = s, 1
        while s in seen:
            k += 1
            s = f"{base}_{k}"
        seen.add(s)
        out.append(s)
    return out


def _hierarchy(skel: Skeleton, forest: str) -> list[_Node]:
    """Nodes in depth-first order (the order BVH lists channels in)."""
    par = np.asarray(skel.parent_index)
    rest = matrix_from_quat(np.asarray(skel.rest_rotations))
    B = len(skel.bodies)
    jp = np.zeros((B, 3))
    jc = np.zeros((B, 3))
    for b, j in enumerate(np.asarray(skel.proximal_joint_index)):
        if j >= 0:
            jt = skel.joints[j]
            jp[b] = rest[par[b]] @ np.asarray(jt.offset_in_parent)
            jc[b] = rest[b] @ np.asarray(jt.offset_in_child)
    mb = np.asarray(skel.marker_body_index)
    u = np.einsum("mij,mj->mi", rest[mb], np.asarray(skel.marker_offsets)) if len(mb) else None
    names = _sanitise(skel.body_names)
    roots = [int(b) for b in np.flatnonzero(par < 0)]
    if forest not in ("virtual_root", "first"):
        raise ValueError(f"forest must be 'virtual_root' or 'first', got {forest!r}")
    virtual = forest == "virtual_root" and len(roots) > 1
    if not virtual:
        roots = roots[:1]
    nodes: list[_Node] = []
    if virtual:
        vname = "world"
        while vname in names:
            vname += "_"
        nodes.append(_Node(vname, -1, -1, np.zeros(3), None, True))

    def visit(b: int, parent_node: int) -> None:
        kids = [int(c) for c in np.flatnonzero(par == b)]
        end = None
        if not kids:
            own = np.flatnonzero(mb == b)
            end = (u[own].mean(0) if u is not None and own.size else np.zeros(3)) - jc[b]
        offset = np.zeros(3) if par[b] < 0 else jp[b] - jc[par[b]]
        nodes.append(_Node(names[b], b, parent_node, offset, end, par[b] < 0))
        me = len(nodes) - 1
        for c in kids:
            visit(c, me)

    for r in roots:
        visit(r, 0 if virtual else -1)
    return nodes


def _fill_missing(a: F64) -> F64:
    """Frames with NaN take the nearest earlier solved frame (then the nearest later one)."""
    ok = ~np.isnan(a.reshape(len(a), -1)).any(-1)
    if ok.all() or not ok.any():
        return a
    idx = np.where(ok, np.arange(len(a)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.flatnonzero(ok)[0])
    idx[idx < 0] = first
    return a[idx]


def write_bvh(
    path: str | os.PathLike[str],
    skeleton: Skeleton,
    poses: Poses,
    *,
    rate: float | None = None,
    axes: str = "yup",
    units: str = "cm",
    order: str = "ZXY",
    forest: str = "virtual_root",
    precision: int = 6,
) -> Path:
    """Write ``poses`` (native frame, as :class:`~solver.ik.PoseSolver` gives them) as BVH.

    Parameters
    ----------
    rate : frames per second for ``Frame Time``; default from ``poses.time``.
    axes, units : output frame and units (see the module docstring).
    order : rotation channel order, a permutation of ``XYZ`` (intrinsic, BVH reading).
    forest : ``virtual_root`` or ``first`` (several roots).
    """
    if poses.axes != "native" or poses.units != "m":
        raise ValueError("write_bvh wants native poses (metres); it converts them itself")
    if poses.body_names != skeleton.body_names:
        raise ReaderError("poses and skeleton disagree on the bodies; was it solved with it?")
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"order must be a permutation of XYZ, got {order!r}")
    if units not in _UNITS:
        raise ValueError(f"units must be 'm' or 'cm', got {units!r}")
    preset = get_preset(axes)
    scale = _UNITS[units]
    T = poses.n_frames
    if rate is None:
        dt = np.diff(poses.time)
        rate = 1.0 / float(np.median(dt)) if dt.size and np.median(dt) > 0 else 120.0
    nodes = _hierarchy(skeleton, forest)
    conv = (scale * preset.C).T  # positions: the preset's axes, in the BVH unit

    def pos(p: F64) -> F64:
        return np.asarray(p, np.float64) @ conv

    local = _fill_missing(np.asarray(poses.local_rotations, np.float64))
    roots_p = _fill_missing(np.asarray(poses.body_positions, np.float64))
    local = np.where(np.isnan(local), [0.0, 0.0, 0.0, 1.0], local)
    roots_p = np.where(np.isnan(roots_p), 0.0, roots_p)

    # Hierarchy text.
    lines = ["HIERARCHY"]
    rot_ch = " ".join(f"{a}rotation" for a in order)
    children: dict[int, list[int]] = {}
    for i, nd in enumerate(nodes):
        children.setdefault(nd.parent, []).append(i)
    fmt = f"{{:.{precision}f}}"

    def vec(v: F64) -> str:
        return " ".join(fmt.format(float(c) + 0.0) for c in v)

    def emit(i: int, depth: int) -> None:
        nd = nodes[i]
        pad = "  " * depth
        kind = "ROOT" if nd.parent < 0 else "JOINT"
        lines.append(f"{pad}{kind} {nd.name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {vec(pos(nd.offset))}")
        if nd.positions:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rot_ch}")
        else:
            lines.append(f"{pad}  CHANNELS 3 {rot_ch}")
        for c in children.get(i, []):
            emit(c, depth + 1)
        if nd.end_site is not None:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {vec(pos(nd.end_site))}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    emit(0, 0)

    # Motion: per node (depth-first) its channels, all frames at once.
    cols: list[F64] = []
    for nd in nodes:
        if nd.body < 0:
            cols.append(np.zeros((T, 6)))
            continue
        q = convert_quaternions(local[:, nd.body], preset)
        eul = Rotation.from_quat(q).as_euler(order, degrees=True) if T else np.zeros((0, 3))
        eul = np.degrees(np.unwrap(np.radians(eul), axis=0))
        if nd.positions:
            cols.append(pos(roots_p[:, nd.body]))
        cols.append(eul)
    motion = np.concatenate(cols, axis=1) if cols else np.zeros((T, 0))
    lines.append("MOTION")
    lines.append(f"Frames: {T}")
    lines.append(f"Frame Time: {1.0 / rate:.8f}")
    text = "\n".join(lines) + "\n"
    if T:
        buf = []
        row_fmt = " ".join([fmt] * motion.shape[1])
        motion = motion + 0.0  # no "-0.000000"
        for row in motion:
            buf.append(row_fmt.format(*row.tolist()))
        text += "\n".join(buf) + "\n"
    p = Path(path)
    atomic_write_bytes(p, text.encode("ascii", errors="replace"))
    return p


def bvh_joint_names(skeleton: Skeleton, forest: str = "virtual_root") -> list[str]:
    """BVH joint names in file order (``world`` first for a virtual root)."""
    return [nd.name for nd in _hierarchy(skeleton, forest)]


def bvh_node_bodies(skeleton: Skeleton, forest: str = "virtual_root") -> list[int]:
    """Body index of each BVH joint in file order (-1 for the virtual root)."""
    return [nd.body for nd in _hierarchy(skeleton, forest)]
