"""Humanoid roles for a fitted skeleton, and its poses as T-pose-relative bone rotations.

Why: avatar tools (VMC receivers, game-engine humanoid rigs) drive a standard humanoid
skeleton (Unity's ``HumanBodyBones``: ``Hips``, ``LeftUpperLeg``, ...) with each bone's
rotation *relative to a T-pose* in which all bones' local rotations are the identity. The
fit knows neither names nor a T-pose: its bodies are ``b0, b1, ...`` and its rotations are
relative to a rest pose taken from the take (about the median posture: standing, arms
down). This module finds which body plays which humanoid role from the tree's shape and
the rest pose, and the fixed rotation from the T-pose to the rest pose of each bone, so
that ``world rotation (rest-relative) x correction`` is the bone's T-pose-relative world
rotation.

How the roles are found (no template, no labels needed): the rest pose is one moment of
a range-of-motion take (a hand can be above the head, a knee raised), so the roles rest on
what does not move, the tree and the bone lengths (:func:`_find_limbs`):

* every pair of branch bodies (three neighbours or more) is tried as hips and chest; the
  hips' two longest other branches are the legs, the chest's two longest the arms and its
  next the neck and head; the pair kept has the longest legs, longer than the arms, and a
  head shorter than the arms; where no pair qualifies, one arm may branch off the spine
  body just under the chest if the legs and the arms each match in length (within 20 %);
* chains are named in order from the hips: the spine bodies up to and including the chest
  are ``Spine, Chest, UpperChest``; a neck-head chain of two bodies or more starts with
  ``Neck`` and ends with ``Head``; arms are ``Shoulder, UpperArm, LowerArm, Hand`` from
  four bodies up, ``UpperArm, LowerArm, Hand`` below (a walk's rigid one-body arm is an
  upper arm); legs ``UpperLeg, LowerLeg, Foot, Toes``;
* left and right come from the marker labels when they say so (``LKNE``/``RKNE``,
  ``LeftFoot``, ``A:LTHI``; a prefix every label shares is the subject's and is skipped),
  otherwise from the rest pose: the feet point forward (their markers lie ahead of the
  ankles), and left is ``up x forward``.

The T-pose (Unity's convention, in the native frame): the avatar faces ``+y`` turned to
the performer's forward at rest, spine and head up, arms out sideways, legs down, feet
forward. Each bone's correction is the heading turn followed by the smallest rotation
taking its T-pose direction onto its direction at rest (proximal joint to the next joint of
its chain, or to its markers for a hand); hips, feet, toes and head take the heading only
(their rest direction from markers says more about marker placement than about the bone).
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from solver.errors import BadInputError
from solver.skeleton import Skeleton

Array = NDArray[np.float64]

UP = np.array([0.0, 0.0, 1.0])
AVATAR_FORWARD = np.array([0.0, 1.0, 0.0])  # Unity +Z in the native frame (axes "unity")
AVATAR_LEFT = np.array([-1.0, 0.0, 0.0])  # Unity -X

SPINE_ROLES = ("Spine", "Chest", "UpperChest")
ARM_ROLES = ("Shoulder", "UpperArm", "LowerArm", "Hand")
LEG_ROLES = ("UpperLeg", "LowerLeg", "Foot", "Toes")
HEADING_ONLY = {"Hips", "Head", "LeftFoot", "RightFoot", "LeftToes", "RightToes"}

# Unity's humanoid hierarchy: a role's parent is the first of these that is present (the
# nearest ancestor the avatar has)
_TRUNK = ("UpperChest", "Chest", "Spine", "Hips")
UNITY_PARENTS: dict[str, tuple[str, ...]] = {
    "Spine": ("Hips",),
    "Chest": ("Spine", "Hips"),
    "UpperChest": ("Chest", "Spine", "Hips"),
    "Neck": _TRUNK,
    "Head": ("Neck", *_TRUNK),
    **{
        f"{s}{r}": p
        for s in ("Left", "Right")
        for r, p in (
            ("Shoulder", _TRUNK),
            ("UpperArm", (f"{s}Shoulder", *_TRUNK)),
            ("LowerArm", (f"{s}UpperArm", f"{s}Shoulder", *_TRUNK)),
            ("Hand", (f"{s}LowerArm", f"{s}UpperArm", f"{s}Shoulder", *_TRUNK)),
            ("UpperLeg", ("Hips",)),
            ("LowerLeg", (f"{s}UpperLeg", "Hips")),
            ("Foot", (f"{s}LowerLeg", f"{s}UpperLeg", "Hips")),
            ("Toes", (f"{s}Foot", f"{s}LowerLeg", f"{s}UpperLeg", "Hips")),
        )
    },
}


class NotHumanoidError(BadInputError):
    """The skeleton's tree does not have a humanoid's shape (says why)."""


@dataclass(frozen=True)
class HumanoidMap:
    """Which body plays which role, and the T-pose -> rest correction of each role."""

    roles: Mapping[str, str]  # role -> body name, in Unity's parents-first order
    parents: Mapping[str, str | None]  # role -> its parent role (None for Hips)
    corrections: Mapping[str, Array]  # role -> (3, 3) native rotation, T-pose -> rest
    offsets: Mapping[str, Array]  # role -> (3,) rest offset from its parent, in its parent's
    # T-pose frame (native axes); the hips' is its rest position
    forward: Array  # (3,) horizontal unit vector the performer faces at rest
    sides_from: str  # "labels" or "geometry"

    @property
    def order(self) -> tuple[str, ...]:
        return tuple(self.roles)


def map_humanoid(skel: Skeleton) -> HumanoidMap:
    """Roles and T-pose corrections for ``skel`` (module docstring); raises
    :class:`NotHumanoidError` naming what is missing when the tree is not a humanoid's."""
    names = skel.body_names
    B = len(names)
    par = skel.parent_index
    adj: list[list[int]] = [[] for _ in range(B)]
    for b, p in enumerate(par):
        if p >= 0:
            adj[b].append(int(p))
            adj[int(p)].append(b)
    origin = np.asarray(skel.rest_positions, np.float64)
    centroid = _marker_centroids(skel, origin)
    try:
        limbs = _find_limbs(adj, origin, centroid)
    except NotHumanoidError as first:
        # The arms may leave the trunk from two bodies (numediart, rolling: an acromion
        # marker that rode with its upper arm put that shoulder one body further out);
        # only a bilaterally matched shape is taken then, or the first error stands.
        try:
            limbs = _find_limbs(adj, origin, centroid, along_spine=True)
        except NotHumanoidError:
            raise first from None
    return _mapped(skel, adj, origin, centroid, limbs)


Limbs = tuple[int, int, list[list[int]], list[list[int]], list[int]]


def _mapped(
    skel: Skeleton, adj: list[list[int]], origin: Array, centroid: Array, limbs: Limbs
) -> HumanoidMap:
    """The roles, corrections and offsets once the limbs are found."""
    names = skel.body_names
    hips, chest, legs, arms, neck = limbs
    spine = _path(adj, hips, chest)[1:]
    feet = [c[-1] for c in legs]
    forward, sides_from, left_leg, left_arm = _sides(skel, legs, arms, feet, hips, centroid)
    roles: dict[str, int] = {"Hips": hips}
    for i, b in enumerate(spine[: len(SPINE_ROLES)]):
        roles[SPINE_ROLES[i]] = b
    if len(neck) >= 2:
        roles["Neck"] = neck[0]
    roles["Head"] = neck[-1]
    for k, chain in enumerate(arms):
        side = "Left" if k == left_arm else "Right"
        # a short chain is named from the shoulder joint out (a rigid one-body arm of a
        # walk is an upper arm); four bodies or more start with the shoulder girdle, and
        # the last is the hand
        if len(chain) >= 4:
            roles |= {side + r: b for r, b in zip(ARM_ROLES[:3], chain[:3], strict=True)}
            roles[side + "Hand"] = chain[-1]
        else:
            roles |= {side + r: b for r, b in zip(ARM_ROLES[1:], chain, strict=False)}
    for k, chain in enumerate(legs):
        side = "Left" if k == left_leg else "Right"
        for r, b in zip(LEG_ROLES, chain, strict=False):
            roles[side + r] = b
    order = [r for r in ("Hips", *UNITY_PARENTS) if r in roles]
    parents: dict[str, str | None] = {"Hips": None}
    for r in order[1:]:
        parents[r] = next(p for p in UNITY_PARENTS[r] if p in roles)
    heading = _heading(forward)
    corr: dict[str, Array] = {}
    for r in order:
        b = roles[r]
        if r in HEADING_ONLY:
            corr[r] = heading
            continue
        nxt = _next_in_chain(r, roles)
        d = (origin[roles[nxt]] if nxt else centroid[b]) - origin[b]
        corr[r] = _swing(heading @ _tpose_direction(r), d) @ heading
    offsets = {"Hips": origin[hips].copy()}
    for r in order[1:]:
        p = parents[r]
        assert p is not None
        offsets[r] = corr[p].T @ (origin[roles[r]] - origin[roles[p]])
    return HumanoidMap(
        roles={r: names[roles[r]] for r in order},
        parents=parents,
        corrections=corr,
        offsets=offsets,
        forward=forward,
        sides_from=sides_from,
    )


def tpose_local_rotations(hm: HumanoidMap, skel: Skeleton, world: Array) -> tuple[Array, Array]:
    """T-pose-relative rotations of each role: ``(local (..., R, 3, 3), world (..., R, 3, 3))``.

    ``world`` (..., B, 3, 3) are the bodies' world rotations away from the rest pose
    (``Pose.wrot`` as matrices, native axes). A role's world rotation is its body's times
    its correction; its local rotation is its parent role's world inverse times its own
    (the hips' local is its world). Applied down Unity's hierarchy from a T-pose avatar,
    the locals put every bone along its body's current direction.
    """
    order = hm.order
    idx = [skel.body_index[hm.roles[r]] for r in order]
    C = np.stack([hm.corrections[r] for r in order])
    W = np.asarray(world, np.float64)[..., idx, :, :] @ C
    pos = {r: k for k, r in enumerate(order)}
    pidx = [pos[p] if (p := hm.parents[r]) is not None else -1 for r in order]
    Wp = np.where(
        (np.array(pidx) >= 0)[:, None, None], W[..., np.maximum(pidx, 0), :, :], np.eye(3)
    )
    return np.swapaxes(Wp, -1, -2) @ W, W


def _find_limbs(
    adj: list[list[int]], origin: Array, centroid: Array, along_spine: bool = False
) -> Limbs:
    """(hips, chest, two leg chains, two arm chains, neck-head chain), each chain from the
    body next to its branch point out to its end.

    See the module docstring: every pair of branch bodies is tried as hips and chest, and
    the pair with the longest legs, longer than the arms, and a head shorter than the arms
    is kept. Lengths are rest joint to joint, then to the end body's markers: bone lengths,
    the same in any pose. With ``along_spine`` one arm may branch off the spine body just
    below the chest; then the two legs and the two arms must each match in length within
    :data:`MATCHED_LIMBS` (a performer is bilateral: what else fits is a wrong shape).
    """
    B = len(adj)
    hubs = [b for b in range(B) if len(adj[b]) >= 3]
    tree = _components(adj)  # two performers are two trees: one is mapped
    best: tuple[float, tuple[int, int, list[list[int]], list[list[int]], list[int]]] | None = None
    for h in hubs:
        for c in hubs:
            if c == h or tree[c] != tree[h]:
                continue
            toward = _path(adj, h, c)
            down = [_limb(adj, h, v, origin, centroid) for v in adj[h] if v != toward[1]]
            up = [_limb(adj, c, v, origin, centroid) for v in adj[c] if v != toward[-2]]
            down.sort(key=lambda x: -x[0])
            up.sort(key=lambda x: -x[0])
            if along_spine:
                if len(down) < 2 or len(up) != 2 or len(toward) < 3:
                    continue
                below = toward[-2]  # the spine body under the chest
                side = [
                    _limb(adj, below, v, origin, centroid)
                    for v in adj[below]
                    if v not in (toward[-3], c)
                ]
                if len(side) != 1:
                    continue
                legs, arms, head = down[:2], sorted([up[0], side[0]], key=lambda x: -x[0]), up[1]
                ratio = min(legs[1][0] / max(legs[0][0], 1e-9), arms[1][0] / max(arms[0][0], 1e-9))
                if ratio < MATCHED_LIMBS:
                    continue
            else:
                if len(down) < 2 or len(up) < 3:
                    continue
                legs, arms, head = down[:2], up[:2], up[2]
            if min(x[0] for x in legs) <= max(x[0] for x in arms) or head[0] >= arms[1][0]:
                continue
            score = sum(x[0] for x in legs)
            if best is None or score > best[0]:
                best = (score, (h, c, [x[1] for x in legs], [x[1] for x in arms], head[1]))
    if best is None:
        raise NotHumanoidError(
            f"no humanoid shape in the tree of {B} bodies: it needs a hips body with two "
            "legs and a chest body with two shorter arms and a still shorter head"
            + ("" if len(hubs) >= 2 else f" ({len(hubs)} body with three neighbours or more)")
        )
    return best[1]


MATCHED_LIMBS = 0.8
"""Shorter over longer leg, and arm, that a shape whose arms leave the trunk from two
bodies must reach to be taken as a humanoid's (fitted left and right limbs differ by a
few per cent)."""


def _components(adj: list[list[int]]) -> list[int]:
    """The tree each body belongs to (an index per body)."""
    comp = [-1] * len(adj)
    for start in range(len(adj)):
        if comp[start] >= 0:
            continue
        comp[start] = start
        q = deque([start])
        while q:
            u = q.popleft()
            for v in adj[u]:
                if comp[v] < 0:
                    comp[v] = start
                    q.append(v)
    return comp


def _limb(
    adj: list[list[int]], at: int, first: int, origin: Array, centroid: Array
) -> tuple[float, list[int]]:
    """The longest chain (metres, rest joint to joint, then to the end body's markers) from
    ``at`` into the branch starting with ``first``; returns (length, bodies)."""
    best: tuple[float, list[int]] = (-1.0, [])
    stack = [(first, at, float(np.linalg.norm(origin[first] - origin[at])), [first])]
    while stack:
        u, came, length, chain = stack.pop()
        nxt = [v for v in adj[u] if v != came]
        if not nxt:
            total = length + float(np.linalg.norm(centroid[u] - origin[u]))
            if total > best[0]:
                best = (total, chain)
        for v in nxt:
            stack.append((v, u, length + float(np.linalg.norm(origin[v] - origin[u])), [*chain, v]))
    return best


def _marker_centroids(skel: Skeleton, origin: Array) -> Array:
    """(B, 3) rest-pose centroid of each body's markers (its origin where it has none)."""
    out = origin.copy()
    mb = skel.marker_body_index
    world = origin[mb] + np.asarray(skel.marker_offsets, np.float64)
    for b in range(len(origin)):
        sel = mb == b
        if sel.any():
            out[b] = world[sel].mean(axis=0)
    return out


def _path(adj: list[list[int]], a: int, b: int) -> list[int]:
    """Bodies from ``a`` to ``b`` along the tree (both included)."""
    prev = {a: -1}
    q = deque([a])
    while q:
        u = q.popleft()
        if u == b:
            break
        for v in adj[u]:
            if v not in prev:
                prev[v] = u
                q.append(v)
    if b not in prev:
        raise NotHumanoidError("the feet, hands and head are not in one tree")
    out = [b]
    while out[-1] != a:
        out.append(prev[out[-1]])
    return out[::-1]


def _side_vote(labels: Sequence[str]) -> int:
    """+1 if the labels say left, -1 right, 0 undecided. ``LKNE``, ``L_knee``, ``LeftFoot``
    and ``A:LTHI`` say left; ``Lumbar`` and ``LowerBack`` say nothing (an ``L`` then a
    lower-case letter is a word, not a side)."""
    score = 0
    for lab in labels:
        base = lab.rsplit(":", 1)[-1]
        word = base.lower()
        if word.startswith(("left", "l_")):
            score += 1
        elif word.startswith(("right", "r_")):
            score -= 1
        elif base[:1] in ("L", "R") and len(base) > 1 and not base[1].islower():
            score += 1 if base[0] == "L" else -1
    return int(np.sign(score))


def _sides(
    skel: Skeleton,
    legs: list[list[int]],
    arms: list[list[int]],
    feet: list[int],
    hips: int,
    centroid: Array,
) -> tuple[Array, str, int, int]:
    """(forward, "labels"|"geometry", index of the left leg, index of the left arm)."""
    names = skel.body_names
    bodies = {b.name: b for b in skel.bodies}

    # a prefix every label shares is the subject's, not a side (numediart's "LR_TH1" is
    # subject "L", right thigh)
    every = [m.rsplit(":", 1)[-1] for m in skel.marker_labels]
    cut = len(os.path.commonprefix(every)) if len(every) > 1 else 0  # noqa: RUF071

    def vote(chain: list[int]) -> int:
        return _side_vote(
            [m.rsplit(":", 1)[-1][cut:] for b in chain for m in bodies[names[b]].markers]
        )

    legv, armv = [vote(c) for c in legs], [vote(c) for c in arms]
    origin = np.asarray(skel.rest_positions, np.float64)
    if legv[0] * legv[1] == -1 and armv[0] * armv[1] == -1:
        left_leg, left_arm = (0 if legv[0] > 0 else 1), (0 if armv[0] > 0 else 1)
        lateral = centroid[legs[left_leg]].mean(0) - centroid[legs[1 - left_leg]].mean(0)
        forward = _horizontal(np.cross(lateral, UP))
        return forward, "labels", left_leg, left_arm
    toe = np.sum([_horizontal(centroid[f] - origin[f], unit=False) for f in feet], axis=0)
    if np.linalg.norm(toe) < 0.01:
        raise NotHumanoidError(
            "left and right cannot be told: the labels do not say and the feet's markers "
            "do not lie ahead of the ankles"
        )
    forward = _horizontal(toe)
    left = np.cross(UP, forward)
    side = [float(np.dot(centroid[c].mean(0) - centroid[hips], left)) for c in legs]
    aside = [float(np.dot(centroid[c].mean(0) - centroid[hips], left)) for c in arms]
    return forward, "geometry", int(np.argmax(side)), int(np.argmax(aside))


def _horizontal(v: Array, unit: bool = True) -> Array:
    h = np.array([v[0], v[1], 0.0])
    n = float(np.linalg.norm(h))
    return h / n if unit and n > 0 else h


def _heading(forward: Array) -> Array:
    """Rotation about ``UP`` taking the avatar's forward onto ``forward``."""
    return _swing(AVATAR_FORWARD, forward)


def _tpose_direction(role: str) -> Array:
    if role.startswith("Left") and any(role.endswith(r) for r in ARM_ROLES):
        return AVATAR_LEFT
    if role.startswith("Right") and any(role.endswith(r) for r in ARM_ROLES):
        return -AVATAR_LEFT
    if any(role.endswith(r) for r in ("UpperLeg", "LowerLeg")):
        return -UP
    if any(role.endswith(r) for r in ("Foot", "Toes")):
        return AVATAR_FORWARD
    return UP


def _next_in_chain(role: str, roles: Mapping[str, int]) -> str | None:
    """The role whose proximal joint ends this role's bone (None for a chain's end)."""
    chains = [
        ("Spine", "Chest", "UpperChest", "Neck", "Head"),
        *(tuple(s + r for r in ARM_ROLES) for s in ("Left", "Right")),
        *(tuple(s + r for r in LEG_ROLES) for s in ("Left", "Right")),
    ]
    for chain in chains:
        if role in chain:
            rest = [r for r in chain[chain.index(role) + 1 :] if r in roles]
            return rest[0] if rest else None
    return None


def _swing(a: Array, b: Array) -> Array:
    """The smallest rotation taking direction ``a`` onto direction ``b`` (3x3)."""
    a = a / np.linalg.norm(a)
    nb = float(np.linalg.norm(b))
    if nb == 0:
        return np.eye(3)
    b = b / nb
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, UP if abs(a[2]) < 0.9 else AVATAR_FORWARD)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)
