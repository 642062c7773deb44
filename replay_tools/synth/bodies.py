"""Segment trees of the synthetic subjects: geometry, joints and marker placements.

A :class:`Body` is a tree of rigid segments listed parents first. Every segment frame
follows the solver's convention (see :mod:`solver.skeleton`): axes parallel to the world
axes in the rest pose, origin at the segment's proximal joint (the root's origin is the
midpoint of the hip joints for a human, the base of the first rod for the chain). So
``SegmentSpec.origin`` is both the joint's offset in the parent frame and the child's
origin; offsets of the joint in the child frame are zero.

World frame: right-handed, Z up, metres. In the rest pose a human faces +X with its
left side at +Y, arms hanging (palms facing the thighs), legs straight.

Joint angles are intrinsic Euler angles (scipy upper-case sequences) about the segment's
own axes, in radians; the first axis of the sequence is fixed in the parent frame, which is
what makes the hinge axis of a knee or elbow a fixed parent-frame direction (+Y). Limits
are the range a range-of-motion trial sweeps, not the extremes of anatomy: the generator
maps each angle onto its full ``limits`` interval, so a joint always explores the range
it is given here.

The left side is written out; the right side is its mirror image in the sagittal plane
(``y -> -y``; rotations about X and Z change sign, about Y they do not). Marker placements
are then jittered per subject so the two sides (and two subjects) are not exact copies, as
no two real marker placements are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

Vec3 = tuple[float, float, float]
JointKind = Literal["ball", "hinge", "two_axis", "universal"]
Tissue = Literal["bony", "soft", "rigid"]


@dataclass(frozen=True)
class MarkerSpec:
    """A marker as placed on a segment.

    ``offset`` is in the segment frame (metres, from the segment origin). ``tissue`` says
    what the marker sits on: ``bony`` landmarks wobble little, ``soft`` tissue (thigh,
    upper arm, abdomen) a lot, ``rigid`` mounts (the rod chain) not at all; the
    ``realskin`` amplitude draws use it. ``blend_with`` names the neighbouring segment a
    joint-line marker (epicondyles, malleoli, acromion) partly rides on. ``sparse`` marks
    the one or two markers per segment the ``sparse`` case keeps.
    """

    label: str
    offset: Vec3
    tissue: Tissue = "soft"
    blend_with: str | None = None
    sparse: bool = False


@dataclass(frozen=True)
class JointSpec:
    """The joint between a segment and its parent.

    ``seq`` is an intrinsic scipy Euler sequence (``"YXZ"``); ``limits`` gives one
    ``(lo, hi)`` interval in radians per axis of ``seq``; ``neutral`` the angles of the
    ``still`` stance. ``kind`` is descriptive (``hinge`` joints have one large axis,
    the first of ``seq``, and a few degrees on the others).
    """

    name: str
    kind: JointKind
    seq: str
    limits: tuple[tuple[float, float], ...]
    neutral: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.limits) != len(self.seq) or len(self.neutral) != len(self.seq):
            raise ValueError(f"joint {self.name}: one limit and one neutral angle per axis")


@dataclass(frozen=True)
class SegmentSpec:
    """One rigid segment.

    ``origin`` is the rest position of the segment origin (its proximal joint) in the
    parent frame; for a root it is the rest position in the world. ``end`` is an optional
    distal end site (hand tip, toe, head top) in the segment frame, for display and for
    leaf segment lengths; it is not a joint. ``contacts`` are points of the sole (segment
    frame) that must stay above the floor; they belong to the body, not to its markers,
    so a sparser marker set moves exactly the same way.
    """

    name: str
    parent: str | None
    joint: JointSpec | None
    origin: Vec3
    markers: tuple[MarkerSpec, ...] = ()
    end: Vec3 | None = None
    contacts: tuple[Vec3, ...] = ()


@dataclass(frozen=True)
class Body:
    """A segment tree, parents first. ``kind`` selects the root motion (``human``/``free``)."""

    name: str
    kind: Literal["human", "free"]
    segments: tuple[SegmentSpec, ...]

    def __post_init__(self) -> None:
        seen: set[str] = set()
        labels: set[str] = set()
        for s in self.segments:
            if s.name in seen:
                raise ValueError(f"segment {s.name!r} listed twice")
            if (s.parent is None) != (s.joint is None):
                raise ValueError(f"segment {s.name!r}: a joint exactly when it has a parent")
            if s.parent is not None and s.parent not in seen:
                raise ValueError(f"segment {s.name!r}: parent {s.parent!r} not listed before it")
            seen.add(s.name)
            for m in s.markers:
                if m.label in labels:
                    raise ValueError(f"marker {m.label!r} listed twice")
                labels.add(m.label)
        for s in self.segments:
            for m in s.markers:
                if m.blend_with is not None and m.blend_with not in seen:
                    raise ValueError(f"marker {m.label!r} blends with unknown {m.blend_with!r}")

    @property
    def segment_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)

    @property
    def joints(self) -> tuple[JointSpec, ...]:
        return tuple(s.joint for s in self.segments if s.joint is not None)

    @property
    def markers(self) -> tuple[tuple[str, MarkerSpec], ...]:
        """(segment name, marker) for every marker, in segment order."""
        return tuple((s.name, m) for s in self.segments for m in s.markers)

    def prefixed(self, prefix: str) -> Body:
        """The same body with ``prefix`` on every segment, joint and marker name.

        Two subjects in one volume are told apart this way, as a lab's ``Subject:LKNE``
        labels are (the solver never reads names; people reading a report do).
        """

        def p(n: str | None) -> str | None:
            return None if n is None else prefix + n

        segs = []
        for s in self.segments:
            joint = None if s.joint is None else replace(s.joint, name=prefix + s.joint.name)
            markers = tuple(
                replace(m, label=prefix + m.label, blend_with=p(m.blend_with)) for m in s.markers
            )
            segs.append(
                replace(s, name=prefix + s.name, parent=p(s.parent), joint=joint, markers=markers)
            )
        return Body(name=prefix + self.name, kind=self.kind, segments=tuple(segs))

    def sparse(self) -> Body:
        """Only the markers flagged ``sparse`` (one or two per segment)."""
        segs = tuple(
            replace(s, markers=tuple(m for m in s.markers if m.sparse)) for s in self.segments
        )
        return Body(name=self.name + "_sparse", kind=self.kind, segments=segs)


# ---------------------------------------------------------------------- human
def _deg(lo: float, hi: float) -> tuple[float, float]:
    return (math.radians(lo), math.radians(hi))


def _mirror_joint(j: JointSpec, name: str) -> JointSpec:
    """Mirror a left joint to the right: angles about X and Z change sign (and swap ends)."""
    limits = []
    neutral = []
    for axis, (lo, hi), n in zip(j.seq, j.limits, j.neutral, strict=True):
        if axis in "XZ":
            limits.append((-hi, -lo))
            neutral.append(-n)
        else:
            limits.append((lo, hi))
            neutral.append(n)
    return replace(j, name=name, limits=tuple(limits), neutral=tuple(neutral))


def _my(v: Vec3) -> Vec3:
    return (v[0], -v[1], v[2])


# Left-side limb chain of the reference adult (1.75 m). Offsets in metres; each tuple is
# (segment, parent, joint name, kind, limits deg per Y,X,Z, neutral deg, origin, end, markers).
# Markers: (label without side letter, offset, tissue, blend_with (side-less), sparse).
_YXZ = "YXZ"

_LEFT_LIMB: tuple[tuple, ...] = (
    (
        "clavicle",
        "thorax",
        "sternoclavicular",
        "ball",
        ((-10, 10), (-8, 25), (-20, 15)),
        (0, 0, 0),
        (0.060, 0.020, 0.235),
        None,
        (
            ("SHO", (-0.050, 0.165, 0.060), "bony", "upper_arm", True),
            ("CLV", (0.010, 0.075, 0.025), "bony", None, False),
        ),
    ),
    (
        "upper_arm",
        "clavicle",
        "shoulder",
        "ball",
        ((-120, 40), (-10, 100), (-50, 50)),
        (0, 5, 0),
        (-0.060, 0.165, 0.020),
        None,
        (
            ("UPA1", (-0.010, 0.048, -0.110), "soft", None, True),
            ("UPA2", (0.008, 0.046, -0.205), "soft", None, False),
            ("ELB", (0.018, 0.045, -0.300), "bony", "forearm", False),
        ),
    ),
    (
        "forearm",
        "upper_arm",
        "elbow",
        "hinge",
        ((-120, 0), (-3, 3), (-4, 4)),
        (-10, 0, 0),
        (0.0, 0.0, -0.300),
        None,
        (
            ("FRA", (-0.005, 0.042, -0.115), "soft", None, False),
            ("WRA", (0.030, 0.006, -0.245), "bony", None, True),
            ("WRB", (-0.028, 0.010, -0.248), "bony", None, False),
        ),
    ),
    (
        "hand",
        "forearm",
        "wrist",
        "two_axis",
        ((-55, 55), (-15, 25), (-3, 3)),
        (0, 0, 0),
        (0.0, 0.0, -0.250),
        (0.0, 0.0, -0.190),
        (
            ("FIN", (0.010, 0.022, -0.085), "bony", None, True),
            ("MC5", (-0.030, 0.018, -0.070), "bony", None, False),
        ),
    ),
    (
        "thigh",
        "pelvis",
        "hip",
        "ball",
        ((-100, 20), (-15, 40), (-30, 30)),
        (0, 0, 0),
        (0.0, 0.085, 0.0),
        None,
        (
            ("THI1", (0.012, 0.055, -0.130), "soft", None, False),
            ("THI2", (0.018, 0.053, -0.265), "soft", None, True),
            ("KNE", (0.018, 0.050, -0.430), "bony", "shank", True),
        ),
    ),
    (
        "shank",
        "thigh",
        "knee",
        "hinge",
        ((0, 120), (-3, 3), (-5, 5)),
        (5, 0, 0),
        (0.0, -0.005, -0.430),
        None,
        (
            ("FIB", (-0.012, 0.044, -0.045), "bony", None, False),
            ("TIB", (0.018, 0.048, -0.220), "soft", None, True),
            ("ANK", (-0.008, 0.040, -0.422), "bony", "foot", False),
        ),
    ),
    (
        "foot",
        "shank",
        "ankle",
        "two_axis",
        ((-20, 40), (-15, 20), (-5, 5)),
        (0, 0, 0),
        (0.0, 0.0, -0.420),
        (0.170, 0.0, -0.060),
        (
            ("HEE", (-0.060, 0.000, -0.040), "bony", None, True),
            ("TOE", (0.140, 0.005, -0.045), "bony", None, True),
            ("MT5", (0.100, 0.040, -0.050), "bony", None, False),
        ),
    ),
)

_AXIAL: tuple[tuple, ...] = (
    (
        "abdomen",
        "pelvis",
        "lumbar",
        "ball",
        ((-15, 30), (-15, 15), (-15, 15)),
        (0, 0, 0),
        (-0.030, 0.0, 0.100),
        None,
        (
            ("L3", (-0.075, 0.0, 0.085), "soft", None, True),
            ("LABD", (0.105, 0.075, 0.080), "soft", None, False),
            ("RABD", (0.100, -0.080, 0.090), "soft", None, False),
        ),
    ),
    (
        "thorax",
        "abdomen",
        "thoracic",
        "ball",
        ((-10, 20), (-12, 12), (-20, 20)),
        (0, 0, 0),
        (0.0, 0.0, 0.180),
        None,
        (
            ("T10", (-0.090, 0.0, 0.060), "bony", None, False),
            ("C7", (-0.075, 0.0, 0.305), "bony", None, True),
            ("CLAV", (0.090, 0.0, 0.265), "bony", None, False),
            ("STRN", (0.130, 0.0, 0.085), "bony", None, True),
        ),
    ),
    (
        "head",
        "thorax",
        "neck",
        "ball",
        ((-40, 50), (-30, 30), (-60, 60)),
        (0, 0, 0),
        (-0.010, 0.0, 0.300),
        (0.040, 0.0, 0.250),
        (
            ("LFHD", (0.110, 0.050, 0.170), "bony", None, True),
            ("RFHD", (0.110, -0.050, 0.170), "bony", None, False),
            ("LBHD", (-0.060, 0.055, 0.160), "bony", None, False),
            ("RBHD", (-0.060, -0.055, 0.160), "bony", None, True),
        ),
    ),
)

_PELVIS_MARKERS: tuple[tuple, ...] = (
    ("LASI", (0.050, 0.120, 0.070), "bony", None, True),
    ("RASI", (0.050, -0.120, 0.070), "bony", None, True),
    ("LPSI", (-0.120, 0.045, 0.100), "bony", None, False),
    ("RPSI", (-0.120, -0.045, 0.100), "bony", None, False),
)

# Heel, big-toe ball, fifth metatarsal head and toe tip of the left sole, in the foot frame.
_SOLE: tuple[Vec3, ...] = (
    (-0.070, 0.000, -0.065),
    (0.120, -0.020, -0.065),
    (0.100, 0.045, -0.065),
    (0.170, 0.000, -0.065),
)

REFERENCE_HEIGHT = 1.75
"""Standing height (m) of the reference adult the offsets above describe."""

PELVIS_HEIGHT = 0.92
"""Rest height (m) of the hip-joint midpoint of the reference adult."""


def _joint(
    name: str, kind: JointKind, limits: Sequence[tuple[float, float]], neutral: Sequence[float]
) -> JointSpec:
    return JointSpec(
        name=name,
        kind=kind,
        seq=_YXZ,
        limits=tuple(_deg(lo, hi) for lo, hi in limits),
        neutral=tuple(math.radians(n) for n in neutral),
    )


def human_body(
    height: float = REFERENCE_HEIGHT,
    rng: np.random.Generator | None = None,
    segment_jitter: float = 0.03,
    marker_jitter: float = 0.004,
) -> Body:
    """An adult human: 18 segments, 17 joints, 53 markers.

    Segments: pelvis (root), abdomen, thorax, head, and per side clavicle, upper arm,
    forearm, hand, thigh, shank, foot (``_l`` / ``_r``). Joints are named after the
    anatomical joint (``hip_l``, ``knee_l``, ``ankle_l``, ``lumbar``, ``thoracic``,
    ``neck``, ``sternoclavicular_l``, ``shoulder_l``, ``elbow_l``, ``wrist_l``...).
    Marker labels follow a Plug-in-Gait-like lab convention (``LASI``, ``LTHI1``, ``LKNE``,
    ``LANK``, ``C7``...).

    Parameters
    ----------
    height : standing height, metres; every length scales with ``height / 1.75``.
    rng : draws the per-subject variation; ``None`` gives the exact reference geometry.
    segment_jitter : relative s.d. of each segment's length (a person is not a scaled
        mannequin: femur-to-tibia ratios differ). Left and right share the draw and differ
        by a further 0.7% s.d., as real sides do.
    marker_jitter : s.d. (m) of each marker's placement, per axis, so the sides and the
        subjects differ as real placements do. Placements stay 2-6 cm off the bone axis.
    """
    k = height / REFERENCE_HEIGHT

    type_scale: dict[str, float] = {}

    def seg_scale(kind: str) -> float:
        if rng is None:
            return k
        if kind not in type_scale:
            type_scale[kind] = float(
                np.clip(1.0 + segment_jitter * rng.standard_normal(), 0.9, 1.1)
            )
        side = float(np.clip(1.0 + 0.007 * rng.standard_normal(), 0.98, 1.02))
        return k * type_scale[kind] * side

    def mjit(v: Vec3, s: float) -> Vec3:
        if rng is None:
            return (v[0] * s, v[1] * s, v[2] * s)
        d = marker_jitter * rng.standard_normal(3)
        return (v[0] * s + d[0], v[1] * s + d[1], v[2] * s + d[2])

    def markers(
        defs: Sequence[tuple], s: float, side: str = "", mirror: bool = False, sfx: str = ""
    ) -> tuple[MarkerSpec, ...]:
        out = []
        for label, off, tissue, blend, sparse in defs:
            o = _my(off) if mirror else off
            out.append(
                MarkerSpec(
                    label=side + label,
                    offset=mjit(o, s),
                    tissue=tissue,
                    blend_with=None if blend is None else blend + sfx,
                    sparse=sparse,
                )
            )
        return tuple(out)

    segs: list[SegmentSpec] = []
    # A joint's offset is a length of its *parent* segment, so it takes the parent's scale;
    # markers and end sites take their own segment's.
    scales: dict[str, float] = {}
    ps = scales["pelvis"] = seg_scale("pelvis")
    segs.append(
        SegmentSpec(
            name="pelvis",
            parent=None,
            joint=None,
            origin=(0.0, 0.0, PELVIS_HEIGHT * k),
            markers=markers(_PELVIS_MARKERS, ps),
        )
    )
    for name, parent, jname, kind, limits, neutral, origin, end, mdefs in _AXIAL:
        s = scales[name] = seg_scale(name)
        pscale = scales[parent]
        segs.append(
            SegmentSpec(
                name=name,
                parent=parent,
                joint=_joint(jname, kind, limits, neutral),
                origin=(origin[0] * pscale, origin[1] * pscale, origin[2] * pscale),
                markers=markers(mdefs, s),
                end=None if end is None else (end[0] * s, end[1] * s, end[2] * s),
            )
        )
    for side, sfx, mirror in (("L", "_l", False), ("R", "_r", True)):
        for name, parent, jname, kind, limits, neutral, origin, end, mdefs in _LEFT_LIMB:
            s = scales[name + sfx] = seg_scale(name)
            ptag = parent if parent in ("thorax", "pelvis") else parent + sfx
            pscale = scales[ptag]
            o = (origin[0] * pscale, origin[1] * pscale, origin[2] * pscale)
            j = _joint(jname + sfx, kind, limits, neutral)
            if mirror:
                j = _mirror_joint(j, jname + sfx)
            e = None if end is None else (end[0] * s, end[1] * s, end[2] * s)
            segs.append(
                SegmentSpec(
                    name=name + sfx,
                    parent=ptag,
                    joint=j,
                    origin=_my(o) if mirror else o,
                    markers=markers(mdefs, s, side, mirror, sfx),
                    end=None if e is None else (_my(e) if mirror else e),
                    contacts=tuple(
                        _my(c) if mirror else c
                        for c in ((x * s, y * s, z * s) for x, y, z in _SOLE)
                    )
                    if name == "foot"
                    else (),
                )
            )
    return Body(name="human", kind="human", segments=_parents_first(segs))


def _parents_first(segs: list[SegmentSpec]) -> tuple[SegmentSpec, ...]:
    """Order segments so every parent precedes its children (stable otherwise)."""
    placed: list[SegmentSpec] = []
    names: set[str] = set()
    pending = list(segs)
    while pending:
        rest = []
        for s in pending:
            if s.parent is None or s.parent in names:
                placed.append(s)
                names.add(s.name)
            else:
                rest.append(s)
        if len(rest) == len(pending):
            raise ValueError(f"segments with unknown parents: {[s.name for s in rest]}")
        pending = rest
    return tuple(placed)


# ---------------------------------------------------------------------- rod chain
ROD_LENGTHS: tuple[float, float, float] = (0.45, 0.40, 0.35)
"""Lengths (m) of the three rods of the mechanical chain, base first."""


def chain_body(rng: np.random.Generator | None = None) -> Body:
    """The paper's mechanical linkage: three rigid rods joined by universal joints.

    At rest the rods lie end to end along +X at 1 m height. Each universal joint turns
    about the parent's Z then the child's Y (2 DoF, no twist about the rod). The first
    rod's base is the root and moves freely (held in a hand). Four active-LED markers
    per rod (``LED01``...``LED12``) sit on short standoffs 1.5-3 cm off the rod axis at
    different angles, so no rod's markers are collinear (the paper's rods carried LEDs
    on their surface).
    """
    gen = rng if rng is not None else np.random.default_rng(12345)
    segs: list[SegmentSpec] = []
    n = 0
    for i, length in enumerate(ROD_LENGTHS):
        mk = []
        for frac in (0.15, 0.40, 0.65, 0.90):
            n += 1
            ang = gen.uniform(0, 2 * math.pi)
            r = gen.uniform(0.015, 0.030)
            off = (frac * length, r * math.cos(ang), r * math.sin(ang))
            mk.append(
                MarkerSpec(
                    label=f"LED{n:02d}",
                    offset=off,
                    tissue="rigid",
                    sparse=frac in (0.15, 0.65),
                )
            )
        name = f"rod{i + 1}"
        if i == 0:
            segs.append(
                SegmentSpec(
                    name=name,
                    parent=None,
                    joint=None,
                    origin=(0.0, 0.0, 1.0),
                    markers=tuple(mk),
                    end=(length, 0.0, 0.0),
                )
            )
        else:
            segs.append(
                SegmentSpec(
                    name=name,
                    parent=f"rod{i}",
                    joint=JointSpec(
                        name=f"ujoint{i}",
                        kind="universal",
                        seq="ZY",
                        limits=(_deg(-70, 70), _deg(-70, 70)),
                        neutral=(0.0, 0.0),
                    ),
                    origin=(ROD_LENGTHS[i - 1], 0.0, 0.0),
                    markers=tuple(mk),
                    end=(length, 0.0, 0.0),
                )
            )
    return Body(name="chain", kind="free", segments=tuple(segs))
