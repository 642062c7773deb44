"""Skeletons, motions and markers with known truth for the IK tests and benchmarks.

The markers are generated *from the Skeleton's own model* (plus noise), with a forward
kinematics written independently of :mod:`solver.ik` (a plain loop over bodies): the pose
that produced them is the ground truth of the IK.

Model (see ``solver/skeleton.py``): body ``b`` has world rotation ``R_b = Q_b · R0_b`` with
``Q_b = Q_parent · L_b`` (``L_b`` the local rotation, identity at rest) and origin
``p_b = p_parent + R_parent · offset_in_parent - R_b · offset_in_child``; marker
``x_m = p_b + R_b · offset_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from solver.skeleton import Body, Joint, MarkerModel, Skeleton

F64 = NDArray[np.float64]


# ---------------------------------------------------------------------- skeletons
# (name, parent, joint offset in parent (m), markers [(label, offset)]) - left side and axis;
# the right side mirrors y. Geometry of a 1.75 m adult facing +X, left at +Y, Z up.
_AXIAL = [
    (
        "pelvis",
        None,
        (0.0, 0.0, 0.92),
        [
            ("LASI", (0.05, 0.12, 0.07)),
            ("RASI", (0.05, -0.12, 0.07)),
            ("LPSI", (-0.12, 0.045, 0.10)),
            ("RPSI", (-0.12, -0.045, 0.10)),
        ],
    ),
    (
        "abdomen",
        "pelvis",
        (-0.03, 0.0, 0.10),
        [
            ("L3", (-0.075, 0.0, 0.085)),
            ("LABD", (0.105, 0.075, 0.08)),
            ("RABD", (0.10, -0.08, 0.09)),
        ],
    ),
    (
        "thorax",
        "abdomen",
        (0.0, 0.0, 0.18),
        [
            ("T10", (-0.09, 0.0, 0.06)),
            ("C7", (-0.075, 0.0, 0.305)),
            ("CLAV", (0.09, 0.0, 0.265)),
            ("STRN", (0.13, 0.0, 0.085)),
        ],
    ),
    (
        "head",
        "thorax",
        (-0.01, 0.0, 0.30),
        [
            ("LFHD", (0.11, 0.05, 0.17)),
            ("RFHD", (0.11, -0.05, 0.17)),
            ("LBHD", (-0.06, 0.055, 0.16)),
            ("RBHD", (-0.06, -0.055, 0.16)),
        ],
    ),
]
_LIMB = [
    ("clavicle", "thorax", (0.06, 0.02, 0.235),
     [("SHO", (-0.05, 0.165, 0.06)), ("CLV", (0.01, 0.075, 0.025))]),
    ("upper_arm", "clavicle", (-0.06, 0.165, 0.02),
     [("UPA1", (-0.01, 0.048, -0.11)), ("UPA2", (0.008, 0.046, -0.205)),
      ("ELB", (0.012, 0.045, -0.30))]),
    ("forearm", "upper_arm", (0.0, 0.0, -0.30),
     [("FRA", (-0.005, 0.042, -0.115)), ("WRA", (0.03, 0.006, -0.245)),
      ("WRB", (-0.028, 0.01, -0.248))]),
    ("hand", "forearm", (0.0, 0.0, -0.25),
     [("FIN", (0.01, 0.022, -0.085)), ("MC5", (-0.03, 0.018, -0.07))]),
    ("thigh", "pelvis", (0.0, 0.085, 0.0),
     [("THI1", (0.012, 0.06, -0.13)), ("THI2", (0.02, 0.058, -0.265)),
      ("KNE", (0.012, 0.05, -0.43))]),
    ("shank", "thigh", (0.0, -0.005, -0.43),
     [("FIB", (-0.012, 0.044, -0.045)), ("TIB", (0.018, 0.048, -0.22)),
      ("ANK", (-0.008, 0.04, -0.422))]),
    ("foot", "shank", (0.0, 0.0, -0.42),
     [("HEE", (-0.06, 0.0, -0.04)), ("TOE", (0.14, 0.005, -0.045)),
      ("MT5", (0.10, 0.04, -0.06))]),
]  # fmt: skip


def _rest_positions(
    bodies: list[tuple[str, str | None, tuple[float, ...]]],
    rest: dict[str, F64],
    oc: dict[str, F64],
) -> dict[str, F64]:
    """Rest origins from joint offsets (roots: their given position)."""
    pos: dict[str, F64] = {}
    for name, parent, off in bodies:
        if parent is None:
            pos[name] = np.asarray(off, float)
        else:
            rp = Rotation.from_quat(rest[parent]).as_matrix()
            rb = Rotation.from_quat(rest[name]).as_matrix()
            pos[name] = pos[parent] + rp @ np.asarray(off) - rb @ oc[name]
    return pos


def _build(
    segs: list[tuple[str, str | None, tuple[float, ...], list[tuple[str, tuple[float, ...]]]]],
    sd: float = 0.002,
    rest_rot: dict[str, F64] | None = None,
    offset_in_child: dict[str, F64] | None = None,
    sid: str = "fixture",
) -> Skeleton:
    rest = {s[0]: np.array([0.0, 0.0, 0.0, 1.0]) for s in segs}
    if rest_rot:
        rest.update(rest_rot)
    oc = {s[0]: np.zeros(3) for s in segs}
    if offset_in_child:
        oc.update(offset_in_child)
    pos = _rest_positions([(n, p, o) for n, p, o, _ in segs], rest, oc)
    bodies, joints, markers = [], [], []
    for name, parent, off, mks in segs:
        r0 = Rotation.from_quat(rest[name]).as_matrix()
        # Offsets given in world-aligned rest axes (like the table); store them in the body
        # frame: offset_body = R0^T offset_world (and for the root, relative to its origin).
        bodies.append(
            Body(
                name=name,
                parent=parent,
                markers=tuple(m for m, _ in mks),
                rest_position=tuple(float(v) for v in pos[name]),
                rest_rotation=tuple(float(v) for v in rest[name]),
            )
        )
        if parent is not None:
            rp = Rotation.from_quat(rest[parent]).as_matrix()
            joints.append(
                Joint(
                    name=f"j_{name}",
                    parent=parent,
                    child=name,
                    offset_in_parent=tuple(float(v) for v in rp.T @ np.asarray(off)),
                    offset_in_child=tuple(float(v) for v in oc[name]),
                )
            )
        for label, mo in mks:
            mb = r0.T @ np.asarray(mo)
            markers.append(
                (label, MarkerModel(body=name, offset=tuple(float(v) for v in mb), sd=sd))
            )
    return Skeleton(bodies=tuple(bodies), joints=tuple(joints), markers=tuple(markers), id=sid)


def human_segments(prefix: str = "") -> list:
    """The human table, both sides, parents first, names prefixed."""
    segs = []
    for name, parent, off, mks in _AXIAL:
        segs.append((name, parent, off, mks))
    for side, sfx, sgn in (("L", "_l", 1.0), ("R", "_r", -1.0)):
        for name, parent, off, mks in _LIMB:
            ptag = parent if parent in ("thorax", "pelvis") else parent + sfx
            o = (off[0], sgn * off[1], off[2])
            m2 = [(side + lab, (mo[0], sgn * mo[1], mo[2])) for lab, mo in mks]
            segs.append((name + sfx, ptag, o, m2))

    def pf(n: str | None) -> str | None:
        return None if n is None else prefix + n

    return [(pf(n), pf(p), o, [(prefix + lab, mo) for lab, mo in mk]) for n, p, o, mk in segs]


def human_skeleton(sd: float = 0.002) -> Skeleton:
    """18 bodies, 17 joints, 53 markers (2-4 per body), fitted-skeleton conventions."""
    return _build(human_segments(), sd=sd, sid="human-fixture")


def two_humans_skeleton(sd: float = 0.002) -> Skeleton:
    """A forest: two humans 2 m apart (36 bodies, two roots)."""
    a = human_segments("A:")
    b = human_segments("B:")
    root = b[0]
    b[0] = (root[0], None, (root[2][0], root[2][1] + 2.0, root[2][2]), root[3])
    return _build(a + b, sd=sd, sid="two-humans")


def random_tree_skeleton(
    rng: np.random.Generator,
    n_bodies: int = 7,
    n_roots: int = 1,
    markers: tuple[int, int] = (1, 4),
    general: bool = False,
) -> Skeleton:
    """A random tree (or forest) with random offsets; ``general`` adds non-identity rest
    rotations and non-zero ``offset_in_child`` (representable, not what the fitter makes)."""
    segs = []
    names = [f"b{i}" for i in range(n_bodies)]
    k = 0
    for i, name in enumerate(names):
        if i < n_roots:
            parent = None
            off = tuple(rng.uniform(-1, 1, 3) * [1, 1, 0] + [0, 0, 1.0] + [0, 2.0 * i, 0])
        else:
            parent = names[int(rng.integers(0, i))]
            off = tuple(rng.normal(0, 0.15, 3))
        nm = int(rng.integers(markers[0], markers[1] + 1))
        mks = []
        for _ in range(nm):
            mks.append((f"m{k}", tuple(rng.normal(0, 0.08, 3))))
            k += 1
        segs.append((name, parent, off, mks))
    rest_rot = oc = None
    if general:
        rest_rot = {n: Rotation.random(random_state=rng).as_quat() for n in names}
        oc = {
            n: (rng.normal(0, 0.03, 3) if i >= n_roots else np.zeros(3))
            for i, n in enumerate(names)
        }
    return _build(segs, rest_rot=rest_rot, offset_in_child=oc, sid="random")


# ---------------------------------------------------------------------- motion and markers
@dataclass(frozen=True)
class Truth:
    """Ground truth of a generated take (native frame, metres)."""

    Q: F64  # (T, B, 3, 3) rotation away from rest, world axes
    local: F64  # (T, B, 3, 3) Q_parent^T Q_b
    world: F64  # (T, B, 3, 3) R_b = Q_b R0_b
    origins: F64  # (T, B, 3)
    joints: F64  # (T, J, 3)
    roots: F64  # (T, R, 3)
    markers: F64  # (T, M, 3) noise-free


def random_motion(
    skel: Skeleton, T: int, rng: np.random.Generator, rate: float = 120.0, amp: float = 0.5
) -> tuple[F64, F64]:
    """Smooth random local rotations (T, B, 3) rotvec and root origins (T, R, 3)."""
    B = len(skel.bodies)
    t = np.arange(T) / rate
    rv = np.zeros((T, B, 3))
    for _ in range(3):
        f = rng.uniform(0.1, 1.2, (B, 3))
        ph = rng.uniform(0, 2 * np.pi, (B, 3))
        a = rng.uniform(0.2, 1.0, (B, 3)) * amp / 2
        rv += a * np.sin(2 * np.pi * f * t[:, None, None] + ph)
    roots = np.flatnonzero(np.asarray(skel.parent_index) < 0)
    # Roots turn freely (yaw over the whole circle) and wander.
    yaw = rng.uniform(0, 2 * np.pi, len(roots)) + 0.6 * t[:, None]
    for i, r in enumerate(roots):
        rv[:, r, 2] += yaw[:, i]
    rest = np.asarray(skel.rest_positions)[roots]
    p = (
        rest[None]
        + 0.5
        * np.stack([np.sin(0.3 * t), np.cos(0.2 * t) - 1, 0.05 * np.sin(1.5 * t)], -1)[:, None, :]
    )
    return rv, p


def forward(skel: Skeleton, local_rotvec: F64, root_pos: F64) -> Truth:
    """Independent forward kinematics (loop over bodies) of the skeleton model."""
    T, B, _ = local_rotvec.shape
    L = Rotation.from_rotvec(local_rotvec.reshape(-1, 3)).as_matrix().reshape(T, B, 3, 3)
    par = np.asarray(skel.parent_index)
    r0 = Rotation.from_quat(np.asarray(skel.rest_rotations)).as_matrix()
    Q = np.zeros((T, B, 3, 3))
    world = np.zeros((T, B, 3, 3))
    org = np.zeros((T, B, 3))
    jpos = np.zeros((T, len(skel.joints), 3))
    roots = np.flatnonzero(par < 0)
    for b in range(B):
        if par[b] < 0:
            Q[:, b] = L[:, b]
        else:
            Q[:, b] = Q[:, par[b]] @ L[:, b]
        world[:, b] = Q[:, b] @ r0[b]
        if par[b] < 0:
            org[:, b] = root_pos[:, int(np.flatnonzero(roots == b)[0])]
        else:
            j = int(np.asarray(skel.proximal_joint_index)[b])
            jt = skel.joints[j]
            jw = org[:, par[b]] + world[:, par[b]] @ np.asarray(jt.offset_in_parent)
            org[:, b] = jw - world[:, b] @ np.asarray(jt.offset_in_child)
            jpos[:, j] = jw
    mb = np.asarray(skel.marker_body_index)
    mk = org[:, mb] + np.einsum("tmij,mj->tmi", world[:, mb], np.asarray(skel.marker_offsets))
    Qp = np.where((par < 0)[None, :, None, None], np.eye(3), Q[:, np.maximum(par, 0)])
    local = np.swapaxes(Qp, -1, -2) @ Q
    return Truth(
        Q=Q, local=local, world=world, origins=org, joints=jpos, roots=org[:, roots], markers=mk
    )


def make_take(
    skel: Skeleton,
    T: int = 200,
    seed: int = 0,
    noise: float = 0.001,
    amp: float = 0.5,
    rate: float = 120.0,
) -> tuple[F64, Truth]:
    """Noisy markers (T, M, 3) and the truth that produced them."""
    rng = np.random.default_rng(seed)
    rv, p = random_motion(skel, T, rng, rate=rate, amp=amp)
    truth = forward(skel, rv, p)
    x = truth.markers + rng.normal(0, noise, truth.markers.shape)
    return x, truth


def drop_random(x: F64, frac: float, seed: int = 1) -> F64:
    """A copy with ``frac`` of the marker samples set to NaN at random."""
    rng = np.random.default_rng(seed)
    y = x.copy()
    y[rng.random(x.shape[:2]) < frac] = np.nan
    return y


def corrupt(x: F64, frac: float, seed: int = 2) -> tuple[F64, NDArray[np.bool_]]:
    """Replace ``frac`` of the samples with wrong positions: half label swaps with another
    marker of the same frame, half ghosts 5-30 cm away. Returns the copy and the mask."""
    rng = np.random.default_rng(seed)
    y = x.copy()
    T, M, _ = x.shape
    bad = rng.random((T, M)) < frac
    t_i, m_i = np.nonzero(bad)
    swap = rng.random(len(t_i)) < 0.5
    other = rng.integers(0, M, len(t_i))
    other = np.where(other == m_i, (other + 1) % M, other)
    y[t_i[swap], m_i[swap]] = x[t_i[swap], other[swap]]
    d = rng.normal(size=(int((~swap).sum()), 3))
    d *= (rng.uniform(0.05, 0.30, len(d)) / np.linalg.norm(d, axis=1))[:, None]
    y[t_i[~swap], m_i[~swap]] = x[t_i[~swap], m_i[~swap]] + d
    return y, bad


def limb_markers(skel: Skeleton, bodies: tuple[str, ...]) -> NDArray[np.intp]:
    """Marker columns of the given bodies."""
    names = set(bodies)
    return np.array([i for i, (_, m) in enumerate(skel.markers) if m.body in names], np.intp)
