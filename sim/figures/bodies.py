"""Body plans: the humanoid and the quadruped, their parts, proportions and named poses.

World frame at rest: z up, the figure faces -y, its left side is +x. Joint angles follow
`sim.figures.rig_model` (XYZ extrinsic Euler, radians, in the rest axes at the joint). With
that frame, at rest:

* a rotation about +x turns downward bones backwards (+y) and upward bones forwards (-y);
* a rotation about +y turns a downward bone towards -x (the figure's right).

The humanoid is 300 mm tall at rest (an A-pose, arms 30 degrees from the body so that they
touch nothing). The quadruped (a dog) is about 185 mm tall and 270 mm long. Each body's
curve skeleton has one end per limb tip: humanoid 5 (head, two hands, two feet), quadruped 6
(head, tail, four paws).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from sim.figures.errors import FigureError
from sim.figures.rig_model import JointTree


@dataclass(frozen=True)
class ConeSpec:
    """A round cone around the bone ``start -> end`` with radii at both ends, mm."""

    start: str
    end: str
    r_start: float
    r_end: float


@dataclass(frozen=True)
class EllipsoidSpec:
    """An ellipsoid carried by ``joint``: rest centre and semi-axes along x, y, z, mm."""

    joint: str
    centre: tuple[float, float, float]
    semi_axes: tuple[float, float, float]


@dataclass(frozen=True)
class ProportionSpec:
    """What a proportion factor scales.

    ``joints``: joints whose offset from their parent is scaled (along ``axes`` only);
    ``ellipsoid_axes``: ellipsoids (by carrying joint) whose semi-axes along ``axes`` scale;
    ``radii``: whether all radii scale, and the semi-axes of all ellipsoids along
    ``cross_axes`` (girth: the cross-section, not the length of the body).
    """

    joints: tuple[str, ...] = ()
    axes: tuple[int, ...] = (0, 1, 2)
    ellipsoids: tuple[str, ...] = ()
    radii: bool = False
    cross_axes: tuple[int, ...] = (0, 1, 2)


@dataclass(frozen=True)
class ReachSpec:
    """A loop pose solved by inverse kinematics (`sim.figures.reach`), for any proportions.

    The rotations of ``joints`` about the rest axis ``axis`` (0 = x, 1 = y, 2 = z) are solved
    so that joint ``end`` lies at ``target`` and its parent ``end``'s parent lies behind it
    along ``approach``; ``target`` (fractions of the semi-axes) and ``approach`` (a unit
    vector) are given in the frame of the ellipsoid carried by ``anchor``. ``guess`` holds the
    starting angles, radians.
    """

    joints: tuple[str, ...]
    axis: int
    end: str
    anchor: str
    target: tuple[float, float, float]
    approach: tuple[float, float, float]
    guess: tuple[float, ...]


@dataclass(frozen=True)
class BodyPlan:
    """Everything that defines one kind of figure.

    Attributes
    ----------
    name : str
    joints : list of (name, parent name or None, rest xyz in mm)
    cones, ellipsoids : the body parts
    blend_mm : smooth-union blend width, mm
    poses : pose name -> {joint name: (rx, ry, rz) radians}
    loops : pose name -> skeleton edges (joint name pairs) closing a loop in that pose
    reaches : pose name -> joint angles solved on top of the pose's angles
    proportions : factor name -> what it scales
    """

    name: str
    joints: tuple[tuple[str, str | None, tuple[float, float, float]], ...]
    cones: tuple[ConeSpec, ...]
    ellipsoids: tuple[EllipsoidSpec, ...]
    blend_mm: float
    poses: Mapping[str, Mapping[str, tuple[float, float, float]]]
    loops: Mapping[str, tuple[tuple[str, str], ...]] = field(default_factory=dict)
    reaches: Mapping[str, ReachSpec] = field(default_factory=dict)
    proportions: Mapping[str, ProportionSpec] = field(default_factory=dict)

    def tree(self) -> JointTree:
        """The joint hierarchy at rest with the default proportions."""
        names = tuple(j[0] for j in self.joints)
        parents = np.array([-1 if p is None else names.index(p) for _, p, _ in self.joints])
        rest = np.array([xyz for _, _, xyz in self.joints], dtype=float)
        return JointTree(names=names, parents=parents, rest=rest)


PROPORTION_RANGE = (0.5, 2.0)


def scaled_plan(
    plan: BodyPlan, factors: Mapping[str, float] | None
) -> tuple[JointTree, list[ConeSpec], list[EllipsoidSpec]]:
    """Apply proportion factors to a body plan.

    Parameters
    ----------
    plan : BodyPlan
    factors : mapping factor name -> float in [0.5, 2], or None for the default body

    Returns
    -------
    tree : JointTree with the scaled rest positions (mm)
    cones, ellipsoids : the parts with scaled radii, semi-axes and centres
    """
    tree = plan.tree()
    factors = dict(factors or {})
    offset_scale = np.ones((len(tree.names), 3))
    ellipsoid_scale = {e.joint: np.ones(3) for e in plan.ellipsoids}
    radius_scale = 1.0
    cross_scale = np.ones(3)
    for key, value in factors.items():
        if key not in plan.proportions:
            raise FigureError(
                f"{plan.name}: unknown proportion {key!r}; known: {', '.join(plan.proportions)}"
            )
        value = float(value)
        if not PROPORTION_RANGE[0] <= value <= PROPORTION_RANGE[1]:
            raise FigureError(
                f"{plan.name}: proportion {key}={value} is outside {list(PROPORTION_RANGE)}"
            )
        spec = plan.proportions[key]
        for name in spec.joints:
            offset_scale[tree.index(name), list(spec.axes)] *= value
        for name in spec.ellipsoids:
            ellipsoid_scale[name][list(spec.axes)] *= value
        if spec.radii:
            radius_scale *= value
            cross_scale[list(spec.cross_axes)] *= value
    rest = tree.rest.copy()
    for j, p in enumerate(tree.parents):
        if p >= 0:
            rest[j] = rest[p] + offset_scale[j] * (tree.rest[j] - tree.rest[p])
    cones = [
        ConeSpec(c.start, c.end, c.r_start * radius_scale, c.r_end * radius_scale)
        for c in plan.cones
    ]
    ellipsoids = []
    for e in plan.ellipsoids:
        j = tree.index(e.joint)
        s = ellipsoid_scale[e.joint] * cross_scale
        # The centre keeps its offset from the carrying joint, stretched like the ellipsoid.
        centre = rest[j] + ellipsoid_scale[e.joint] * (np.array(e.centre) - tree.rest[j])
        ellipsoids.append(EllipsoidSpec(e.joint, tuple(centre), tuple(s * np.array(e.semi_axes))))
    return JointTree(names=tree.names, parents=tree.parents, rest=rest), cones, ellipsoids


def _mirror(items: list[tuple[str, str | None, tuple[float, float, float]]]):
    """Left joints (x > 0, names ``l_*``), then their right mirror images (``r_*``).

    The parent of a left joint is a left joint listed before it or a centre joint, so parents
    still come before their children."""
    right = []
    for name, parent, (x, y, z) in items:
        rp = parent if parent is None or not parent.startswith("l_") else "r_" + parent[2:]
        right.append(("r_" + name[2:], rp, (-x, y, z)))
    return list(items) + right


def _mirror_cones(cones: list[ConeSpec]) -> list[ConeSpec]:
    def r(n: str) -> str:
        return "r_" + n[2:] if n.startswith("l_") else n

    return cones + [ConeSpec(r(c.start), r(c.end), c.r_start, c.r_end) for c in cones]


def _mirror_angles(angles: dict[str, tuple[float, float, float]]) -> dict:
    """The same pose on both sides: a mirror in x flips the sign of the y and z angles."""
    out = dict(angles)
    for name, (rx, ry, rz) in angles.items():
        if name.startswith("l_"):
            out["r_" + name[2:]] = (rx, -ry, -rz)
    return out


# --- humanoid -------------------------------------------------------------------------------

_ARM = np.array([np.sin(np.radians(30.0)), 0.0, -np.cos(np.radians(30.0))])
_SHOULDER = np.array([34.0, 0.0, 240.0])
_ELBOW = _SHOULDER + 56.0 * _ARM
_WRIST = _ELBOW + 44.0 * _ARM
_HAND = _WRIST + 26.0 * _ARM

_HUMANOID_LEFT = [
    ("l_shoulder", "chest", tuple(_SHOULDER)),
    ("l_elbow", "l_shoulder", tuple(_ELBOW)),
    ("l_wrist", "l_elbow", tuple(_WRIST)),
    ("l_hand_end", "l_wrist", tuple(_HAND)),
    ("l_hip", "pelvis", (17.0, 0.0, 150.0)),
    ("l_knee", "l_hip", (17.0, -1.0, 82.0)),
    ("l_ankle", "l_knee", (17.0, 0.0, 14.0)),
    ("l_foot_end", "l_ankle", (17.0, -30.0, 6.0)),
]
_HUMANOID_JOINTS = tuple(
    [
        ("pelvis", None, (0.0, 0.0, 160.0)),
        ("spine", "pelvis", (0.0, 0.0, 190.0)),
        ("chest", "spine", (0.0, 0.0, 222.0)),
        ("neck", "chest", (0.0, 0.0, 252.0)),
        ("head", "neck", (0.0, 0.0, 263.0)),
        ("head_end", "head", (0.0, -2.0, 288.0)),
    ]
    + _mirror(_HUMANOID_LEFT)
)

_HUMANOID_CONES = tuple(
    [
        # the spine core keeps the torso in one piece whatever the ellipsoids do
        ConeSpec("pelvis", "spine", 13.0, 12.0),
        ConeSpec("spine", "chest", 12.0, 14.0),
        ConeSpec("chest", "neck", 9.0, 7.0),
        ConeSpec("neck", "head", 7.0, 8.0),
    ]
    + _mirror_cones(
        [
            ConeSpec("chest", "l_shoulder", 10.0, 8.0),
            ConeSpec("l_shoulder", "l_elbow", 7.5, 5.5),
            ConeSpec("l_elbow", "l_wrist", 5.5, 4.2),
            ConeSpec("l_wrist", "l_hand_end", 4.5, 5.0),
            ConeSpec("pelvis", "l_hip", 12.0, 11.0),
            ConeSpec("l_hip", "l_knee", 11.0, 7.5),
            ConeSpec("l_knee", "l_ankle", 7.5, 5.0),
            ConeSpec("l_ankle", "l_foot_end", 6.5, 5.0),
        ]
    )
)

_HUMANOID_ELLIPSOIDS = (
    EllipsoidSpec("pelvis", (0.0, 0.0, 160.0), (27.0, 16.0, 17.0)),
    EllipsoidSpec("spine", (0.0, 0.0, 194.0), (23.0, 14.0, 20.0)),
    EllipsoidSpec("chest", (0.0, 0.0, 228.0), (29.0, 16.0, 22.0)),
    EllipsoidSpec("head", (0.0, -2.0, 279.0), (16.0, 18.0, 21.0)),
)

_HUMANOID_POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "rest": {},
    "tpose": _mirror_angles({"l_shoulder": (0.0, -1.047, 0.0)}),
    "walk": {
        "l_hip": (-0.35, 0.0, 0.0),
        "l_knee": (0.15, 0.0, 0.0),
        "l_ankle": (0.2, 0.0, 0.0),
        "r_hip": (0.3, 0.0, 0.0),
        "r_knee": (0.55, 0.0, 0.0),
        "r_ankle": (-0.3, 0.0, 0.0),
        "l_shoulder": (0.3, 0.0, 0.0),
        "l_elbow": (-0.25, 0.0, 0.0),
        "r_shoulder": (-0.35, 0.0, 0.0),
        "r_elbow": (-0.4, 0.0, 0.0),
        "spine": (0.0, 0.0, 0.08),
    },
    "wave": {
        "r_shoulder": (0.0, 1.85, 0.0),
        "r_elbow": (0.0, 0.75, 0.0),
        "r_wrist": (0.0, 0.3, 0.0),
        "head": (0.0, 0.15, 0.0),
    },
    # Left arm akimbo, solved by `HUMANOID.reaches` (see there).
    "hand_on_hip": {},
    "crouch": {
        "spine": (0.25, 0.0, 0.0),
        "chest": (0.15, 0.0, 0.0),
        "l_hip": (-1.2, 0.0, 0.0),
        "l_knee": (1.9, 0.0, 0.0),
        "l_ankle": (-0.7, 0.0, 0.0),
        "r_hip": (-1.2, 0.0, 0.0),
        "r_knee": (1.9, 0.0, 0.0),
        "r_ankle": (-0.7, 0.0, 0.0),
        "l_shoulder": (-0.6, 0.0, 0.0),
        "r_shoulder": (-0.6, 0.0, 0.0),
        "head": (-0.3, 0.0, 0.0),
    },
    # The neck bent sideways and forward, the arms half raised to the sides: the only pose in
    # which the neck joint itself turns (joint detection needs every joint to move once).
    "nod": {
        "neck": (0.35, 0.45, 0.0),
        "l_shoulder": (0.0, -0.5, 0.0),
        "r_shoulder": (0.0, 0.5, 0.0),
    },
}

HUMANOID = BodyPlan(
    name="humanoid",
    joints=_HUMANOID_JOINTS,
    cones=_HUMANOID_CONES,
    ellipsoids=_HUMANOID_ELLIPSOIDS,
    blend_mm=3.0,
    poses=_HUMANOID_POSES,
    loops={"hand_on_hip": (("l_hand_end", "l_hip"),)},
    # The arm stays in the xz plane (rotations about y); the hand end goes 3 mm inside the
    # left side of the pelvis ellipsoid at its mid-height, the hand pointing in and down, so
    # the arm and the torso enclose a hole (genus 1) whatever the proportions. With the
    # default body the angles are about (-0.383, 1.731, 0.103).
    reaches={
        "hand_on_hip": ReachSpec(
            joints=("l_shoulder", "l_elbow", "l_wrist"),
            axis=1,
            end="l_hand_end",
            anchor="pelvis",
            target=(0.89, 0.0, 0.0),
            approach=(-0.8, 0.0, -0.6),
            guess=(-0.4, 1.7, 0.1),
        )
    },
    proportions={
        "arm_length": ProportionSpec(
            joints=("l_elbow", "l_wrist", "l_hand_end", "r_elbow", "r_wrist", "r_hand_end")
        ),
        "leg_length": ProportionSpec(joints=("l_knee", "l_ankle", "r_knee", "r_ankle")),
        "torso_length": ProportionSpec(
            joints=("spine", "chest", "neck"), axes=(2,), ellipsoids=("spine", "chest")
        ),
        "head_size": ProportionSpec(joints=("head_end",), ellipsoids=("head",)),
        "girth": ProportionSpec(
            joints=("l_shoulder", "r_shoulder", "l_hip", "r_hip"), axes=(0,), radii=True
        ),
    },
)

# --- quadruped (a dog) ------------------------------------------------------------------

_QUADRUPED_LEFT = [
    ("l_shoulder", "chest", (19.0, -58.0, 108.0)),
    ("l_elbow", "l_shoulder", (19.0, -52.0, 68.0)),
    ("l_wrist", "l_elbow", (19.0, -56.0, 26.0)),
    ("l_fore_end", "l_wrist", (19.0, -70.0, 7.0)),
    ("l_hip", "hips", (19.0, 62.0, 108.0)),
    ("l_knee", "l_hip", (19.0, 46.0, 70.0)),
    ("l_hock", "l_knee", (19.0, 68.0, 34.0)),
    ("l_hind_end", "l_hock", (19.0, 56.0, 7.0)),
]
_QUADRUPED_JOINTS = tuple(
    [
        ("hips", None, (0.0, 60.0, 120.0)),
        ("spine", "hips", (0.0, 5.0, 124.0)),
        ("chest", "spine", (0.0, -50.0, 126.0)),
        ("neck", "chest", (0.0, -78.0, 142.0)),
        ("head", "neck", (0.0, -96.0, 172.0)),
        ("head_end", "head", (0.0, -128.0, 166.0)),
        ("tail1", "hips", (0.0, 88.0, 128.0)),
        ("tail2", "tail1", (0.0, 112.0, 146.0)),
        ("tail_end", "tail2", (0.0, 132.0, 168.0)),
    ]
    + _mirror(_QUADRUPED_LEFT)
)
_QUADRUPED_CONES = tuple(
    [
        ConeSpec("hips", "spine", 17.0, 16.0),
        ConeSpec("spine", "chest", 16.0, 18.0),
        ConeSpec("chest", "neck", 16.0, 12.0),
        ConeSpec("neck", "head", 12.0, 10.0),
        ConeSpec("head", "head_end", 10.0, 6.5),
        ConeSpec("hips", "tail1", 7.0, 6.0),
        ConeSpec("tail1", "tail2", 5.5, 4.5),
        ConeSpec("tail2", "tail_end", 4.5, 3.5),
    ]
    + _mirror_cones(
        [
            ConeSpec("chest", "l_shoulder", 11.0, 10.0),
            ConeSpec("l_shoulder", "l_elbow", 9.0, 7.0),
            ConeSpec("l_elbow", "l_wrist", 6.5, 5.0),
            ConeSpec("l_wrist", "l_fore_end", 5.5, 6.0),
            ConeSpec("hips", "l_hip", 12.0, 11.0),
            ConeSpec("l_hip", "l_knee", 11.0, 7.5),
            ConeSpec("l_knee", "l_hock", 7.0, 5.0),
            ConeSpec("l_hock", "l_hind_end", 5.0, 6.0),
        ]
    )
)
_QUADRUPED_ELLIPSOIDS = (
    EllipsoidSpec("chest", (0.0, -42.0, 124.0), (25.0, 38.0, 30.0)),
    EllipsoidSpec("spine", (0.0, 10.0, 120.0), (21.0, 38.0, 25.0)),
    EllipsoidSpec("hips", (0.0, 58.0, 124.0), (22.0, 28.0, 25.0)),
    EllipsoidSpec("head", (0.0, -102.0, 172.0), (14.0, 20.0, 14.0)),
)
_QUADRUPED_POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "rest": {},
    # diagonal pairs: left fore and right hind reach forward, the others push back
    "walk": {
        "l_shoulder": (-0.35, 0.0, 0.0),
        "l_elbow": (0.25, 0.0, 0.0),
        "l_wrist": (0.1, 0.0, 0.0),
        "r_shoulder": (0.3, 0.0, 0.0),
        "r_elbow": (-0.1, 0.0, 0.0),
        "r_wrist": (-0.6, 0.0, 0.0),
        "r_hip": (-0.35, 0.0, 0.0),
        "r_knee": (0.2, 0.0, 0.0),
        "r_hock": (0.15, 0.0, 0.0),
        "l_hip": (0.3, 0.0, 0.0),
        "l_knee": (0.35, 0.0, 0.0),
        "l_hock": (-0.5, 0.0, 0.0),
        "neck": (0.1, 0.0, 0.0),
        "tail1": (0.0, 0.0, 0.3),
    },
    "head_down": {"neck": (0.8, 0.0, 0.0), "head": (0.1, 0.0, 0.0)},
    "head_turn": {"neck": (0.0, 0.0, 0.7), "head": (0.0, 0.0, 0.3)},
    "tail_up": {"tail1": (0.6, 0.0, 0.0), "tail2": (0.4, 0.0, 0.0)},
    "paw_raise": {
        "l_shoulder": (-0.9, 0.0, 0.0),
        "l_elbow": (1.3, 0.0, 0.0),
        "l_wrist": (0.4, 0.0, 0.0),
    },
}

QUADRUPED = BodyPlan(
    name="quadruped",
    joints=_QUADRUPED_JOINTS,
    cones=_QUADRUPED_CONES,
    ellipsoids=_QUADRUPED_ELLIPSOIDS,
    blend_mm=3.0,
    poses=_QUADRUPED_POSES,
    proportions={
        "leg_length": ProportionSpec(
            joints=("l_elbow", "l_wrist", "r_elbow", "r_wrist", "l_knee", "l_hock", "r_knee", "r_hock")
        ),
        "body_length": ProportionSpec(
            joints=("spine", "chest"), axes=(1,), ellipsoids=("chest", "spine", "hips")
        ),
        "neck_length": ProportionSpec(joints=("neck", "head")),
        "tail_length": ProportionSpec(joints=("tail2", "tail_end")),
        "girth": ProportionSpec(
            joints=("l_shoulder", "r_shoulder", "l_hip", "r_hip"),
            axes=(0,),
            radii=True,
            cross_axes=(0, 2),
        ),
    },
)

BODIES: dict[str, BodyPlan] = {"humanoid": HUMANOID, "quadruped": QUADRUPED}
