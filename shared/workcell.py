"""The simulated workcell's objects: what each one is (size, mass, contact parameters) and where
it stands, shared by the simulation (robot-driver builds them in MuJoCo) and the task suite
(which places and grasps them). Pure data and numpy: no MuJoCo, no bus.

World frame: the robots' (x forward, y left, z up); the table top is at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bunny.robots.description import FLOOR_Z_M


#: Nominal object positions on the table top (world x, y in m) and yaw (rad); z is set from the
#: object's size so it rests on the table (top at z = 0).
@dataclass(frozen=True)
class ObjectSpec:
    name: str
    xy_m: tuple[float, float]
    half_height_m: float


@dataclass(frozen=True)
class ToySpec:
    """The plush toy: a cylinder body on a flat bottom and a sphere head (ears are visual only).

    Positions are in the toy's body frame, whose origin is ``half_height_m`` above its bottom.
    Its contacts are those of a plush: soft (``solref`` 20 ms time constant, ``solimp`` reaching
    full stiffness over 5 mm of penetration: fingers sink in), with torsional friction (``condim``
    4: the patch a soft body presses resists turning about its normal). Mass: a small plush.
    """

    body_radius_m: float = 0.02  # 4 cm thick: what the Ability hand's fingers close around against the palm
    body_half_m: float = 0.05  # 10 cm body: the hand grips it below the head at its lowest reachable height
    head_radius_m: float = 0.022
    body_mass_kg: float = 0.05  # 65 g in all: a small plush
    head_mass_kg: float = 0.015
    condim: int = 4
    friction: tuple[float, float, float] = (1.0, 0.01, 0.001)
    solref: tuple[float, float] = (0.02, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.8, 0.95, 0.005, 0.5, 2)

    #: The head sits on the body, sunk into it by a quarter of its radius.
    HEAD_SINK = 0.25

    @property
    def half_height_m(self) -> float:
        """Half the toy's height, bottom to the top of its head: the origin's height above its bottom."""
        return (2 * self.body_half_m + (2 - self.HEAD_SINK) * self.head_radius_m) / 2

    @property
    def body_z_m(self) -> float:
        return self.body_half_m - self.half_height_m

    @property
    def head_z_m(self) -> float:
        return 2 * self.body_half_m + (1 - self.HEAD_SINK) * self.head_radius_m - self.half_height_m


TOY = ToySpec()


#: Sliding friction of the hands' geoms: the Ability hand's fingers and palm are silicone-covered
#: (of two geoms of equal priority MuJoCo uses the larger coefficient; objects and table have 1.0).
HAND_FRICTION = 2.0


@dataclass(frozen=True)
class CupSpec:
    """The cup: a tall slim plastic cup (a cylinder), 4.4 cm across, 13 cm tall, 70 g (some contents).

    Its contacts are those of a stiff plastic wall that gives a little: ``solref`` 10 ms time
    constant, ``solimp`` impedance 0.99 at first touch and 0.995 past 2 mm; torsional friction
    (``condim`` 4). A higher geom ``priority`` than everything it touches makes these, not the
    mean with the hand's softer defaults, set every contact of the cup (MuJoCo 3 and 4 alike;
    MuJoCo 4 removed the per-geom ``solmix`` that did this before). A higher-priority geom also
    brings its own friction, so the cup has the hands' silicone friction (:data:`HAND_FRICTION`,
    what the grasp had as the larger of the two); against the table it is 2 instead of 1.
    With MuJoCo's default softness (impedance 0.9-0.95, 20 ms) the squeezed cup sank ~1 cm into
    palm and thumb, and a soft friction constraint lets a loaded contact slip at a speed
    proportional to ``1 - impedance``: under its own weight the cup crept 4 cm in the hand and
    turned 19° in a 4 s carry, then fell out as the hand turned. With these it creeps ~2 mm
    (tests/test_tasks.py; measured 2.0 mm on MuJoCo 3.17 as with ``solmix`` before, 2.1 mm on 4.1).
    """

    radius_m: float = 0.022
    half_height_m: float = 0.065
    mass_kg: float = 0.07
    condim: int = 4
    friction: tuple[float, float, float] = (HAND_FRICTION, 0.01, 0.001)
    solref: tuple[float, float] = (0.01, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.99, 0.995, 0.002, 0.5, 2)
    priority: int = 1


CUP = CupSpec()
CUP_RADIUS_M, CUP_HALF_HEIGHT_M = CUP.radius_m, CUP.half_height_m

OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("box", (0.45, -0.25), 0.025),
    ObjectSpec("cup", (0.50, 0.25), CUP_HALF_HEIGHT_M),
    ObjectSpec("toy", (0.60, 0.0), TOY.half_height_m),
    ObjectSpec("bin", (0.72, 0.20), 0.0),
    ObjectSpec("carton", (0.85, -0.1), 0.06),
)
TABLE_TOP_Z_M = 0.0
#: Where the task suite places, grasps and carries objects (x 0.48-0.65 m, |y| <= 0.28 m, up to
#: ~25 cm above the table top), with a margin: (x, y, z) ranges in world metres.
TASK_AREA_M: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = (
    (0.40, 0.75), (-0.35, 0.35), (TABLE_TOP_Z_M + 0.05, TABLE_TOP_Z_M + 0.30))
BIN_HALF_M = 0.08  # inner half width of the bin
BIN_WALL_M = 0.05  # wall height
BIN_FLOOR_M = 0.01  # floor thickness
CARTON_HALF_M = (0.07, 0.12, 0.06)
TABLE_X_RANGE_M = (0.3, 1.0)


def object_poses(seed: int | None, jitter_m: float = 0.03) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per object: position (3,) and quaternion wxyz (4,) on the table; ``seed`` None = nominal.

    A seed shifts each object by up to ``jitter_m`` in x and y and turns it about z at random,
    always keeping it on the table and the objects apart (nominal spacing >> 2 * jitter).
    """
    rng = None if seed is None else np.random.default_rng(seed)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for obj in OBJECTS:
        xy = np.array(obj.xy_m)
        yaw = 0.0
        if rng is not None:
            xy = xy + rng.uniform(-jitter_m, jitter_m, 2)
            yaw = float(rng.uniform(-np.pi, np.pi))
        pos = np.array([xy[0], xy[1], TABLE_TOP_Z_M + obj.half_height_m])
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        out[obj.name] = (pos, quat)
    return out


#: Object name -> (position (3,), quaternion wxyz (4,)).
Layout = dict[str, tuple[np.ndarray, np.ndarray]]
#: Where objects a layout does not use wait: on the floor behind the robots, apart.
PARKED_X_M, PARKED_Z_M = -0.8, FLOOR_Z_M


def full_layout(layout: Layout) -> Layout:
    """``layout`` plus every other object parked off the table; quaternions normalised.

    Raises:
        ValueError: an unknown name, a non-finite value or a quaternion whose norm is far from 1.
    """
    known = {o.name: o for o in OBJECTS}
    unknown = set(layout) - set(known)
    if unknown:
        raise ValueError(f"unknown objects {sorted(unknown)}; the scene has {sorted(known)}")
    out: Layout = {}
    for k, obj in enumerate(OBJECTS):
        if obj.name in layout:
            pos, quat = (np.asarray(v, dtype=np.float64) for v in layout[obj.name])
            norm = float(np.linalg.norm(quat))
            if pos.shape != (3,) or quat.shape != (4,) or not np.all(np.isfinite(pos)) or not 0.9 < norm < 1.1:
                raise ValueError(f"{obj.name}: a position (3 finite numbers) and a unit quaternion wxyz are needed")
            out[obj.name] = (pos, quat / norm)
        else:
            out[obj.name] = (np.array([PARKED_X_M, 0.3 * k - 0.45, PARKED_Z_M + obj.half_height_m]),
                             np.array([1.0, 0.0, 0.0, 0.0]))
    return out
