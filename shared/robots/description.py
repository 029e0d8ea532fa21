"""The single source of truth for every robot model: typed, frozen data.

Everything the MJCF and URDF generators emit comes from here, so the two formats carry the
identical numbers. Units are in the field names (``_m``, ``_rad``, ``_kg``...); every
position is expressed in the frame of the body that owns it, every rotation is a unit
quaternion ``(w, x, y, z)``. Every joint is a hinge about its body's local z axis.

Sources (the figures and where they are published: ``docs/robots.md``):

* xArm7: UFactory's DH table, as the MJCF chain of the reference table (quats normalised here),
  published joint ranges and link masses. Link geometry (capsules) is our own estimate from
  the real arm's size.
* Ability Hand (large): PSYONIC's public URDF origins (rpy converted with
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``), the newer PIP convention (q2 origin yaw 0.766 rad,
  ``q2 = 1.05851325 * q1``), the published FSR positions. Link masses and geometry are estimates.

Conventions worth knowing:

* The hand's ``base`` is fixed at ``link7``'s origin with the identity rotation (as in PSYONIC's
  own xArm7 model; the public Bunny code used an ``ee_link`` 0.018 m along link7's z instead).
* The left hand mirrors the right about the base's x = 0 plane; finger and thumb link frames are
  mirrored by flipping their local z (joint axes keep the same sign of flexion), so local geometry
  of the left links is the right one with z negated. The tips are kept exactly as published.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, TypedDict

import numpy as np

from bunny.frames import IDENTITY_QUAT, Quat, Vec3, quat_from_rpy, quat_normalized
from bunny.messages import SIDES, Side

# --------------------------------------------------------------------------------------
# The data model
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Origin:
    """A frame relative to its parent: translation (m) and rotation (unit quaternion w, x, y, z)."""

    pos_m: Vec3 = (0.0, 0.0, 0.0)
    quat_wxyz: Quat = IDENTITY_QUAT


@dataclass(frozen=True)
class Mimic:
    """``q_this = multiplier * q_joint + offset`` (joint coordinates, radians)."""

    joint: str
    multiplier: float
    offset: float = 0.0


@dataclass(frozen=True)
class Joint:
    """A hinge about the owning body's local z axis, located at the body's origin."""

    name: str
    range_rad: tuple[float, float]
    effort_limit_nm: float
    velocity_limit_rad_s: float
    armature_kgm2: float = 0.0
    damping_nms_per_rad: float = 0.0
    mimic: Mimic | None = None


@dataclass(frozen=True)
class Capsule:
    """A capsule between two points of the body frame (also the axis of its collision spheres)."""

    from_m: Vec3
    to_m: Vec3
    radius_m: float


@dataclass(frozen=True)
class Box:
    center_m: Vec3
    half_size_m: Vec3


@dataclass(frozen=True)
class Ball:
    """A sphere geom (named Ball to keep it apart from collision spheres)."""

    center_m: Vec3
    radius_m: float


Geom = Capsule | Box | Ball


@dataclass(frozen=True)
class Site:
    """A named frame on a body (orientation = the body's): fingertips and FSR sensors.

    URDF gets a massless fixed child link of the same name, so Pinocchio has the same frame.
    """

    name: str
    pos_m: Vec3
    kind: Literal["tip", "fsr"]
    size_m: float = 0.004


@dataclass(frozen=True)
class Inertial:
    """Mass, centre of mass (body frame) and inertia about the com (axes of the body frame)."""

    mass_kg: float
    com_m: Vec3
    # (ixx, iyy, izz, ixy, ixz, iyz), kg m^2: MuJoCo's fullinertia order
    inertia_kgm2: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class Body:
    """A rigid link. ``origin`` is its frame in the parent's frame; ``joint`` None = welded."""

    name: str
    parent: str | None
    origin: Origin
    joint: Joint | None
    inertial: Inertial
    geoms: tuple[Geom, ...]
    sites: tuple[Site, ...] = ()
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)


@dataclass(frozen=True)
class Actuator:
    """A position servo on a joint (MuJoCo ``<position>``)."""

    joint: str
    kp_nm_per_rad: float


@dataclass(frozen=True)
class Robot:
    """A kinematic tree; ``bodies`` is topologically ordered (a parent before its children)."""

    name: str
    bodies: tuple[Body, ...]
    actuators: tuple[Actuator, ...] = ()

    def body(self, name: str) -> Body:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(name)

    @property
    def root(self) -> Body:
        return self.bodies[0]

    def children(self, name: str) -> tuple[Body, ...]:
        return tuple(b for b in self.bodies if b.parent == name)

    @property
    def joints(self) -> tuple[Joint, ...]:
        return tuple(b.joint for b in self.bodies if b.joint is not None)

    @property
    def sites(self) -> tuple[Site, ...]:
        return tuple(s for b in self.bodies for s in b.sites)

    def prefixed(self, prefix: str) -> Robot:
        """The same robot with ``prefix`` on every body, joint, site and actuator name."""
        if not prefix:
            return self

        def p(n: str | None) -> str | None:
            return None if n is None else prefix + n

        bodies = []
        for b in self.bodies:
            j = b.joint
            if j is not None:
                mimic = None if j.mimic is None else replace(j.mimic, joint=prefix + j.mimic.joint)
                j = replace(j, name=prefix + j.name, mimic=mimic)
            sites = tuple(replace(s, name=prefix + s.name) for s in b.sites)
            bodies.append(replace(b, name=prefix + b.name, parent=p(b.parent), joint=j, sites=sites))
        acts = tuple(replace(a, joint=prefix + a.joint) for a in self.actuators)
        return Robot(prefix + self.name, tuple(bodies), acts)


@dataclass(frozen=True)
class Placement:
    """A robot placed in the world: its root body's frame in the world frame."""

    prefix: str
    robot: Robot
    base_pose: Origin


@dataclass(frozen=True)
class Scene:
    """Robots plus static world geometry (world frame: z up, +x towards the table)."""

    name: str
    placements: tuple[Placement, ...]
    static_geoms: tuple[tuple[str, Geom], ...] = field(default=())
    floor_z_m: float = 0.0

    def robots(self) -> tuple[Robot, ...]:
        return tuple(p.robot.prefixed(p.prefix) for p in self.placements)


# --------------------------------------------------------------------------------------
# Inertia estimates from the primitive geoms (uniform density)
# --------------------------------------------------------------------------------------


def _geom_volume(g: Geom) -> float:
    if isinstance(g, Capsule):
        length = float(np.linalg.norm(np.subtract(g.to_m, g.from_m)))
        return math.pi * g.radius_m**2 * length + 4.0 / 3.0 * math.pi * g.radius_m**3
    if isinstance(g, Box):
        hx, hy, hz = g.half_size_m
        return 8.0 * hx * hy * hz
    return 4.0 / 3.0 * math.pi * g.radius_m**3


def _geom_center(g: Geom) -> np.ndarray:
    if isinstance(g, Capsule):
        return (np.array(g.from_m) + np.array(g.to_m)) / 2
    return np.array(g.center_m)


def _geom_inertia_about_center(g: Geom, m: float) -> np.ndarray:
    if isinstance(g, Capsule):  # as a solid cylinder of the capsule's length plus one radius
        axis = np.subtract(g.to_m, g.from_m)
        length = float(np.linalg.norm(axis))
        u = axis / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
        r = g.radius_m
        ell = length + r
        i_axis = 0.5 * m * r * r
        i_perp = m * (3 * r * r + ell * ell) / 12.0
        uu = np.outer(u, u)
        return i_perp * (np.eye(3) - uu) + i_axis * uu
    if isinstance(g, Box):
        a, b, c = (2 * h for h in g.half_size_m)
        return np.diag([m * (b * b + c * c), m * (a * a + c * c), m * (a * a + b * b)]) / 12.0
    return np.eye(3) * 0.4 * m * g.radius_m**2


def inertial_from_geoms(mass_kg: float, geoms: Sequence[Geom]) -> Inertial:
    """Uniform-density inertial of the union of ``geoms`` (overlaps counted twice; an estimate)."""
    vols = np.array([_geom_volume(g) for g in geoms])
    masses = mass_kg * vols / vols.sum()
    centers = np.array([_geom_center(g) for g in geoms])
    com = (masses[:, None] * centers).sum(axis=0) / mass_kg
    inertia = np.zeros((3, 3))
    for g, m, c in zip(geoms, masses, centers, strict=True):
        d = c - com
        inertia += _geom_inertia_about_center(g, m) + m * (d @ d * np.eye(3) - np.outer(d, d))
    ixx, iyy, izz = (float(inertia[i, i]) for i in range(3))
    com_t = (float(com[0]), float(com[1]), float(com[2]))
    return Inertial(
        float(mass_kg),
        com_t,
        (ixx, iyy, izz, float(inertia[0, 1]), float(inertia[0, 2]), float(inertia[1, 2])),
    )


# --------------------------------------------------------------------------------------
# xArm7
# --------------------------------------------------------------------------------------

ARM_JOINT_NAMES: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
ARM_LINK_NAMES: tuple[str, ...] = ("link_base", *(f"link{i}" for i in range(1, 8)))

TWO_PI_PUBLISHED = 6.28319  # UFactory's published "±2π" limit, kept verbatim

# (body, pos in parent (m), quat w x y z unnormalised as published, joint range (rad))
XARM7_DH_MJCF_TABLE: tuple[tuple[str, Vec3, Quat, tuple[float, float]], ...] = (
    ("link1", (0.0, 0.0, 0.267), (1.0, 0.0, 0.0, 0.0), (-TWO_PI_PUBLISHED, TWO_PI_PUBLISHED)),
    ("link2", (0.0, 0.0, 0.0), (1.0, -1.0, 0.0, 0.0), (-2.059, 2.0944)),
    ("link3", (0.0, -0.293, 0.0), (1.0, 1.0, 0.0, 0.0), (-TWO_PI_PUBLISHED, TWO_PI_PUBLISHED)),
    ("link4", (0.0525, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (-0.19198, 3.927)),
    ("link5", (0.0775, -0.3425, 0.0), (1.0, 1.0, 0.0, 0.0), (-TWO_PI_PUBLISHED, TWO_PI_PUBLISHED)),
    ("link6", (0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (-1.69297, 3.14159)),
    ("link7", (0.076, 0.097, 0.0), (1.0, -1.0, 0.0, 0.0), (-TWO_PI_PUBLISHED, TWO_PI_PUBLISHED)),
)

XARM7_MASSES_KG: dict[str, float] = dict(
    zip(ARM_LINK_NAMES, (0.886, 2.382, 1.869, 1.638, 1.727, 1.320, 1.325, 0.17), strict=True)
)

# Collision/visual capsules per link, in the link frame (our estimate of the real arm's hull;
# at q = 0: base column, shoulder, upper arm up to the elbow, forearm hanging down, wrist, flange).
XARM7_CAPSULES: dict[str, tuple[Capsule, ...]] = {
    "link_base": (Capsule((0.0, 0.0, 0.06), (0.0, 0.0, 0.10), 0.06),),
    "link1": (Capsule((0.0, 0.0, -0.10), (0.0, 0.0, 0.0), 0.06),),
    "link2": (Capsule((0.0, 0.0, 0.0), (0.0, -0.12, 0.0), 0.055),),
    "link3": (Capsule((0.0, 0.0, -0.14), (0.0, 0.0, 0.0), 0.05),),
    "link4": (
        Capsule((0.0, 0.0, 0.0), (0.0775, 0.0, 0.0), 0.05),
        Capsule((0.0775, 0.0, 0.0), (0.0775, -0.16, 0.0), 0.04),
    ),
    "link5": (Capsule((0.0, 0.0, -0.16), (0.0, 0.0, -0.06), 0.04),),
    "link6": (
        Capsule((0.0, 0.0, 0.0), (0.076, 0.0, 0.0), 0.045),
        Capsule((0.076, 0.0, 0.0), (0.076, 0.05, 0.0), 0.045),
    ),
    "link7": (Capsule((0.0, 0.0, -0.035), (0.0, 0.0, -0.015), 0.04),),
}

# Position servo gains and joint dynamics (estimates; the real arm is a stiff position servo).
XARM7_KP: tuple[float, ...] = (2000.0, 2000.0, 1500.0, 1500.0, 800.0, 800.0, 400.0)
XARM7_DAMPING: tuple[float, ...] = (80.0, 80.0, 60.0, 60.0, 30.0, 30.0, 15.0)
XARM7_EFFORT_NM: tuple[float, ...] = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0, 20.0)  # estimates
XARM7_MAX_SPEED_RAD_S = math.pi  # 180 deg/s
#: The teleoperation speed caps of the public Bunny client (rad/s, joint1..joint7): arm-control plans
#: within them and robot-driver enforces them, for the project's robot.
XARM7_TELEOP_V_MAX_RAD_S: tuple[float, ...] = (0.8, 0.8, 0.8, 0.8, 1.0, 1.0, 1.5)
XARM7_ARMATURE_KGM2 = 0.1


def xarm7() -> Robot:
    """The xArm7 arm, root ``link_base``, joints ``joint1..joint7``."""
    bodies = [
        Body(
            "link_base",
            None,
            Origin(),
            None,
            inertial_from_geoms(XARM7_MASSES_KG["link_base"], XARM7_CAPSULES["link_base"]),
            XARM7_CAPSULES["link_base"],
            rgba=(0.9, 0.9, 0.9, 1.0),
        )
    ]
    parent = "link_base"
    for i, (name, pos, quat, rng) in enumerate(XARM7_DH_MJCF_TABLE):
        joint = Joint(
            ARM_JOINT_NAMES[i],
            rng,
            effort_limit_nm=XARM7_EFFORT_NM[i],
            velocity_limit_rad_s=XARM7_MAX_SPEED_RAD_S,
            armature_kgm2=XARM7_ARMATURE_KGM2,
            damping_nms_per_rad=XARM7_DAMPING[i],
        )
        caps = XARM7_CAPSULES[name]
        bodies.append(
            Body(
                name,
                parent,
                Origin(pos, quat_normalized(quat)),
                joint,
                inertial_from_geoms(XARM7_MASSES_KG[name], caps),
                caps,
                rgba=(0.9, 0.9, 0.9, 1.0) if i % 2 else (0.75, 0.75, 0.78, 1.0),
            )
        )
        parent = name
    acts = tuple(Actuator(j, kp) for j, kp in zip(ARM_JOINT_NAMES, XARM7_KP, strict=True))
    return Robot("xarm7", tuple(bodies), acts)


# --------------------------------------------------------------------------------------
# Ability Hand (large)
# --------------------------------------------------------------------------------------

FINGERS: tuple[str, ...] = ("index", "middle", "ring", "pinky")
FSR_DIGITS: tuple[str, ...] = (*FINGERS, "thumb")  # wire order of the sensor groups

# Joint order of the hand models (MuJoCo qpos order): thumb first, then each finger q1, q2.
HAND_JOINT_NAMES: tuple[str, ...] = (
    "thumb_q1",
    "thumb_q2",
    *(f"{f}_q{k}" for f in FINGERS for k in (1, 2)),
)
# Actuated joints in the real hand's wire order: index, middle, ring, pinky, thumb flexor, rotator.
HAND_ACTIVE_JOINT_NAMES: tuple[str, ...] = (
    "index_q1",
    "middle_q1",
    "ring_q1",
    "pinky_q1",
    "thumb_q2",
    "thumb_q1",
)
HAND_LINK_NAMES: tuple[str, ...] = (
    "base",
    "thumb_L1",
    "thumb_L2",
    *(f"{f}_L{k}" for f in FINGERS for k in (1, 2)),
)
FINGERTIP_NAMES: tuple[str, ...] = tuple(f"{d}_tip" for d in FSR_DIGITS)
FSR_SITE_NAMES: tuple[str, ...] = tuple(f"{d}_fsr{k}" for d in FSR_DIGITS for k in range(6))

PIP_MULTIPLIER = 1.05851325  # q2_joint = PIP_MULTIPLIER * q1 (newer PSYONIC convention)
PIP_ORIGIN_YAW_RAD = 0.766

# finger q1 origins in base: xyz (m), rpy (rad), PSYONIC URDF
_FINGER_Q1_ORIGINS: dict[Side, dict[str, tuple[Vec3, Vec3]]] = {
    "right": {
        "index": ((-0.028, -0.009, 0.096), (1.672, -1.317, -1.790)),
        "middle": ((-0.008, -0.012, 0.099), (1.513, -1.322, -1.558)),
        "ring": ((0.012, -0.010, 0.097), (1.361, -1.315, -1.330)),
        "pinky": ((0.031, -0.007, 0.091), (1.410, -1.315, -1.313)),
    },
    "left": {
        "index": ((0.028, -0.009, 0.096), (1.470, -1.317, -1.352)),
        "middle": ((0.008, -0.012, 0.099), (1.629, -1.322, -1.583)),
        "ring": ((-0.012, -0.010, 0.097), (1.780, -1.315, -1.811)),
        "pinky": ((-0.031, -0.007, 0.091), (1.731, -1.315, -1.828)),
    },
}
FINGER_Q2_POS_M: Vec3 = (0.038472723, 0.003257695, 0.0)  # in *_L1
FINGER_TIP_POS_M: Vec3 = (0.0315541, -0.01044, 0.00014)  # in *_L2, both sides as published

class _ThumbFrames(TypedDict):
    q1: tuple[Vec3, Vec3]  # (position, rpy) of the q1 joint frame
    q2: tuple[Vec3, Vec3]
    tip: Vec3


def _scaled(v: Vec3, k: float) -> Vec3:
    return (k * v[0], k * v[1], k * v[2])


_THUMB: dict[Side, _ThumbFrames] = {
    "right": {
        "q1": (
            (-0.0240476665, 0.00378124745, 0.03232964923),
            (-0.01675973, -0.08689062, -2.95079797),
        ),
        "q2": ((0.0278283501, 0.0, 0.0147507), (1.832595715, 0.0, 0.0)),
        "tip": (0.05200122724, 0.02800869333, 0.00698483578),
    },
    "left": {
        "q1": (
            (0.0240476665, 0.00378124745, 0.03232964923),
            (-3.1250458, -0.08693131, -0.1883423),
        ),
        "q2": ((0.0278283501, 0.0, -0.0147507), (4.450589593, 0.0, 0.0)),
        "tip": (0.0520012259, 0.0280086971, -0.000884835778),
    },
}

# Right-hand FSR positions (m) in *_L2 (fingers, all four alike) and thumb_L2. Index 5 of the
# fingers faces the fingertip. Thumb index 5 is NOT published: our estimate is the centroid of
# sensors 0-2 plus half the step from the proximal pair (3, 4) to the distal row (0-2), the same
# layout as the fingers' sensor 5 (i.e. further towards the tip).
_FINGER_FSR_PUBLISHED: tuple[Vec3, ...] = (
    (0.02936, -0.01697, -0.00435),
    (0.02961, -0.01394, 0.0),
    (0.02936, -0.01697, 0.00435),
    (0.01472, -0.01100, -0.00435),
    (0.01472, -0.01099, 0.00435),
    (0.03704, -0.01785, 0.0),
)
_THUMB_FSR_PUBLISHED: tuple[Vec3, ...] = (
    (0.04747, 0.01988, -0.001239),
    (0.04721, 0.02124, 0.006439),
    (0.04896, 0.01654, 0.01241),
    (0.03739, 0.01536, -0.001289),
    (0.03888, 0.01200, 0.01244),
)


def _thumb_fsr5_estimate() -> Vec3:
    distal = np.mean(np.array(_THUMB_FSR_PUBLISHED[:3]), axis=0)
    proximal = np.mean(np.array(_THUMB_FSR_PUBLISHED[3:5]), axis=0)
    p = distal + 0.5 * (distal - proximal)
    return (round(float(p[0]), 5), round(float(p[1]), 5), round(float(p[2]), 5))


def _onto_flexion_side(points: tuple[Vec3, ...], axis_from: Vec3, axis_to: Vec3, tip: Vec3) -> tuple[Vec3, ...]:
    """Reflect sensor positions about the distal link's axis onto the side the digit closes to.

    The published FSR positions lie on the back of our distal links (the side opposite to
    where positive flexion moves the tip) for every digit: the sources' link frames differ in
    the sign of that axis. Sensors sit on the finger pads, so each offset from the capsule axis
    that points away from the flexion direction ``u`` is mirrored (``p - 2 ((p - c) . u) u``).
    """
    c, tip_v = np.array(axis_from), np.array(tip)
    axis = np.array(axis_to) - c
    axis /= np.linalg.norm(axis)
    flex = np.cross([0.0, 0.0, 1.0], tip_v)  # tip velocity of a positive rotation about local z
    u = flex - (flex @ axis) * axis
    u /= np.linalg.norm(u)
    out = []
    for p in points:
        v = np.array(p)
        along_u = (v - c) @ u
        if along_u < 0:
            v = v - 2 * along_u * u
        out.append((round(float(v[0]), 6), round(float(v[1]), 6), round(float(v[2]), 6)))
    return tuple(out)


THUMB_FSR_POS_M: tuple[Vec3, ...] = _onto_flexion_side(
    (*_THUMB_FSR_PUBLISHED, _thumb_fsr5_estimate()),
    _scaled(_THUMB["right"]["tip"], 0.2), _THUMB["right"]["tip"], _THUMB["right"]["tip"])

# Geometry (right hand, link frames). Fingers ~9 mm radius (clear of each other at q = 0);
# the thumb L2 capsule starts 20 % along so it does not touch the palm at rest.
FINGER_RADIUS_M = 0.009
THUMB_RADIUS_M = 0.0115
_PALM_HALF_M: Vec3 = (0.042, 0.016, 0.046)
_PALM_CENTER_M: Vec3 = (0.0, -0.004, 0.048)
_FINGER_L2_CAPSULE = Capsule((0.0, 0.0, 0.0), (0.0315541, -0.0124, 0.0), FINGER_RADIUS_M)
# Right-hand finger FSR positions (m) in *_L2 (all four fingers alike), on the pad side.
FINGER_FSR_POS_M: tuple[Vec3, ...] = _onto_flexion_side(
    _FINGER_FSR_PUBLISHED, _FINGER_L2_CAPSULE.from_m, _FINGER_L2_CAPSULE.to_m, FINGER_TIP_POS_M)

# Masses (kg): estimates summing to ~0.49 kg (published weight of the large hand).
HAND_MASSES_KG: dict[str, float] = {
    "base": 0.375,
    "thumb_L1": 0.02,
    "thumb_L2": 0.015,
    **{f"{f}_L1": 0.012 for f in FINGERS},
    **{f"{f}_L2": 0.008 for f in FINGERS},
}
# 2 Nm/rad let grasped objects slip out in simulation (docs/robots.md: stiffen the position control)
HAND_KP_NM_PER_RAD = 4.0
HAND_ARMATURE_KGM2 = 1e-3
HAND_DAMPING = 0.05
HAND_EFFORT_NM = 1.0  # estimate
HAND_MAX_SPEED_RAD_S = 8.0  # estimate (full closure in ~0.2 s)


def _mirror_z(v: Vec3) -> Vec3:
    return (v[0], v[1], -v[2])


def _mirror_x(v: Vec3) -> Vec3:
    return (-v[0], v[1], v[2])


def _mirror_geom(g: Geom, f: Callable[[Vec3], Vec3]) -> Geom:
    if isinstance(g, Capsule):
        return Capsule(f(g.from_m), f(g.to_m), g.radius_m)
    if isinstance(g, Box):
        return Box(f(g.center_m), g.half_size_m)
    return Ball(f(g.center_m), g.radius_m)


def _palm_geoms() -> tuple[Geom, ...]:
    return (Box(_PALM_CENTER_M, _PALM_HALF_M),)


def _hand_joint(name: str, rng: tuple[float, float], mimic: Mimic | None = None) -> Joint:
    return Joint(
        name,
        rng,
        effort_limit_nm=HAND_EFFORT_NM,
        velocity_limit_rad_s=HAND_MAX_SPEED_RAD_S,
        armature_kgm2=HAND_ARMATURE_KGM2,
        damping_nms_per_rad=HAND_DAMPING,
        mimic=mimic,
    )


FINGER_Q1_RANGE_RAD = (0.0, 1.74)
FINGER_Q2_RANGE_RAD = (0.0, 1.844)
THUMB_Q1_RANGE_RAD = (-1.74, 0.0)
THUMB_Q2_RANGE_RAD = (0.0, 1.74)


def ability_hand(side: Side = "right") -> Robot:
    """The PSYONIC Ability Hand (large), root ``base``; 10 joints in :data:`HAND_JOINT_NAMES`."""
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")
    local = (lambda v: v) if side == "right" else _mirror_z  # finger/thumb link frames
    palm = (lambda v: v) if side == "right" else _mirror_x  # base frame
    skin = (0.25, 0.25, 0.28, 1.0)
    shell = (0.1, 0.1, 0.1, 1.0)

    def body(name: str, parent: str | None, origin: Origin, joint: Joint | None, geoms: Sequence[Geom],
             sites: Sequence[Site] = (), rgba: tuple[float, float, float, float] = skin) -> Body:
        return Body(
            name,
            parent,
            origin,
            joint,
            inertial_from_geoms(HAND_MASSES_KG[name], geoms),
            tuple(geoms),
            tuple(sites),
            rgba,
        )

    bodies = [
        body("base", None, Origin(), None, [_mirror_geom(g, palm) for g in _palm_geoms()], rgba=shell)
    ]

    th = _THUMB[side]
    q1_pos, q1_rpy = th["q1"]
    q2_pos, q2_rpy = th["q2"]
    thumb_l1_cap = Capsule((0.0, 0.0, 0.0), (0.0278283501, 0.0, 0.0147507), THUMB_RADIUS_M)
    tip_r = _THUMB["right"]["tip"]
    thumb_l2_cap = Capsule(_scaled(tip_r, 0.2), tip_r, THUMB_RADIUS_M)
    bodies.append(
        body(
            "thumb_L1",
            "base",
            Origin(q1_pos, quat_from_rpy(*q1_rpy)),
            _hand_joint("thumb_q1", THUMB_Q1_RANGE_RAD),
            [_mirror_geom(thumb_l1_cap, local)],
        )
    )
    thumb_sites = [Site("thumb_tip", th["tip"], "tip", 0.005)] + [
        Site(f"thumb_fsr{k}", local(p), "fsr") for k, p in enumerate(THUMB_FSR_POS_M)
    ]
    bodies.append(
        body(
            "thumb_L2",
            "thumb_L1",
            Origin(q2_pos, quat_from_rpy(*q2_rpy)),
            _hand_joint("thumb_q2", THUMB_Q2_RANGE_RAD),
            [_mirror_geom(thumb_l2_cap, local)],
            thumb_sites,
        )
    )

    l1_cap = Capsule((0.0, 0.0, 0.0), FINGER_Q2_POS_M, FINGER_RADIUS_M)
    for f in FINGERS:
        pos, rpy = _FINGER_Q1_ORIGINS[side][f]
        bodies.append(
            body(
                f"{f}_L1",
                "base",
                Origin(pos, quat_from_rpy(*rpy)),
                _hand_joint(f"{f}_q1", FINGER_Q1_RANGE_RAD),
                [_mirror_geom(l1_cap, local)],
            )
        )
        sites = [Site(f"{f}_tip", FINGER_TIP_POS_M, "tip", 0.005)] + [
            Site(f"{f}_fsr{k}", local(p), "fsr") for k, p in enumerate(FINGER_FSR_POS_M)
        ]
        mimic = Mimic(f"{f}_q1", PIP_MULTIPLIER, 0.0)
        bodies.append(
            body(
                f"{f}_L2",
                f"{f}_L1",
                Origin(FINGER_Q2_POS_M, quat_from_rpy(0.0, 0.0, PIP_ORIGIN_YAW_RAD)),
                _hand_joint(f"{f}_q2", FINGER_Q2_RANGE_RAD, mimic),
                [_mirror_geom(_FINGER_L2_CAPSULE, local)],
                sites,
            )
        )
    acts = tuple(Actuator(j, HAND_KP_NM_PER_RAD) for j in HAND_ACTIVE_JOINT_NAMES)
    return Robot(f"ability_hand_{side}", tuple(bodies), acts)


# --------------------------------------------------------------------------------------
# Assemblies
# --------------------------------------------------------------------------------------

# The hand's base sits at link7's origin, identity rotation (PSYONIC's own xArm7 model).
HAND_MOUNT_PARENT = "link7"
HAND_MOUNT_POSE = Origin()


def arm_hand(side: Side = "right") -> Robot:
    """xArm7 carrying the ``side`` Ability Hand (hand ``base`` welded to ``link7``)."""
    arm, hand = xarm7(), ability_hand(side)
    base = replace(hand.root, parent=HAND_MOUNT_PARENT, origin=HAND_MOUNT_POSE)
    return Robot(
        f"xarm7_ability_{side}",
        (*arm.bodies, base, *hand.bodies[1:]),
        (*arm.actuators, *hand.actuators),
    )


# World frame of the bimanual scene: z up, both arms face +x; left arm at y = +0.4 m.
BIMANUAL_BASE_POS_M: dict[Side, Vec3] = {"left": (0.0, 0.4, 0.0), "right": (0.0, -0.4, 0.0)}
#: The ee frame (what arm-control targets, aligned with the operator's wrist frame: x out of the
#: palm, z towards the fingers) in the hand's ``base`` link frame: the rotation matrix, by rows.
R_HANDBASE_EE: tuple[Vec3, Vec3, Vec3] = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
SCENE_PREFIX: dict[Side, str] = {"left": "left_", "right": "right_"}
#: Links that move only about the vertical axis on the pedestal (their height is fixed): the
#: collision checks against the world and the other arm leave their spheres out.
FIXED_HEIGHT_LINKS: tuple[str, ...] = ("link_base", "link1")
# Table: top surface at z = 0 (the arm bases' height), from x = 0.3 m to 1.0 m, 1.5 m wide;
# the arms stand on a pedestal whose top is also at z = 0; the floor is 0.75 m below.
TABLE_TOP_Z_M = 0.0
FLOOR_Z_M = -0.75
TABLE_GEOM = Box((0.65, 0.0, TABLE_TOP_Z_M - 0.025), (0.35, 0.75, 0.025))
PEDESTAL_GEOM = Box((0.0, 0.0, (TABLE_TOP_Z_M + FLOOR_Z_M) / 2), (0.12, 0.55, -FLOOR_Z_M / 2))


def bimanual() -> Scene:
    """Two xArm7 + Ability hand assemblies (prefixes ``left_``/``right_``) and a table."""
    return Scene(
        "bimanual_xarm7_ability",
        tuple(
            Placement(SCENE_PREFIX[s], arm_hand(s), Origin(BIMANUAL_BASE_POS_M[s]))
            for s in ("left", "right")
        ),
        (("table", TABLE_GEOM), ("pedestal", PEDESTAL_GEOM)),
        FLOOR_Z_M,
    )


ModelName = Literal["arm", "hand", "arm_hand", "bimanual"]
MODEL_NAMES: tuple[str, ...] = ("arm", "hand", "arm_hand", "bimanual")


def robot(model: str, side: Side = "right") -> Robot:
    """The description of a single-tree model: ``arm``, ``hand`` or ``arm_hand``."""
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")
    if model == "arm":
        return xarm7()
    if model == "hand":
        return ability_hand(side)
    if model == "arm_hand":
        return arm_hand(side)
    raise ValueError(f"unknown single-tree model {model!r} (arm, hand, arm_hand)")


def all_names(robots: Iterable[Robot]) -> list[str]:
    """Every body, joint and site name (for uniqueness checks)."""
    out: list[str] = []
    for r in robots:
        for b in r.bodies:
            out.append(b.name)
            if b.joint is not None:
                out.append(b.joint.name)
            out.extend(s.name for s in b.sites)
    return out
