"""The simulated workcell: the robot file's bimanual robot plus graspable objects and cameras.

Pure MuJoCo (no bus). The robot comes from the robot file (:mod:`bunny.robots.mjscene`; the
project's robot is :func:`bunny.robots.build_mjcf` unchanged); this module adds, with
``mujoco.MjSpec``, the objects :mod:`bunny.workcell` describes: a box, a plastic cup (a cylinder,
stiff contacts, ``CUP``), a soft toy (a slim plush "bunny": a cylinder body, a sphere head, visual
ears; soft contacts, ``TOY``), a bin, a carton, each on a free joint, and the two cameras of the
paper (front, top). Object geoms use contype = conaffinity = 1, so they collide with the robot
geoms (contype 2, conaffinity 1), the table and each other.
"""

from __future__ import annotations

import mujoco
import numpy as np

from bunny.messages import SIDES
from bunny.robots import scene_names
from bunny.robots.mjscene import SceneNames, scene_spec
from bunny.robots.robotfile import Robot, load_robot
from bunny.service import DEFAULT_ROBOT
from bunny.workcell import (
    BIN_FLOOR_M,
    BIN_HALF_M,
    BIN_WALL_M,
    CARTON_HALF_M,
    CUP,
    HAND_FRICTION,
    OBJECTS,
    TABLE_TOP_Z_M,
    TOY,
)

DIGITS: tuple[str, ...] = ("index", "middle", "ring", "pinky", "thumb")  # FSR wire order
CAMERA_NAMES: tuple[str, ...] = ("front", "top")


def _add_object_geoms(body: mujoco.MjsBody, name: str) -> None:
    common = {"contype": 1, "conaffinity": 1, "condim": 4, "friction": [1.0, 0.01, 0.001]}
    if name == "box":  # a 5 cm cube, 100 g
        body.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.025, 0.025],
                      mass=0.1, rgba=[0.85, 0.2, 0.2, 1], **common)
    elif name == "cup":  # a tall slim plastic cup (the side grasp closes on it): stiff contacts, :data:`CUP`
        c = CUP
        body.add_geom(name="cup", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[c.radius_m, c.half_height_m, 0],
                      mass=c.mass_kg, rgba=[0.2, 0.45, 0.85, 1],
                      **{**common, "condim": c.condim, "friction": list(c.friction), "solref": list(c.solref),
                         "solimp": list(c.solimp), "priority": c.priority})
    elif name == "toy":  # a sitting plush bunny: a soft body the hand can wrap, a head, floppy ears
        t = TOY
        soft = {**common, "condim": t.condim, "friction": list(t.friction), "solref": list(t.solref),
                "solimp": list(t.solimp)}
        pink = [0.95, 0.7, 0.8, 1]
        # the body centre is the body frame's origin lifted so it sits on a flat bottom
        body.add_geom(name="toy_body", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[t.body_radius_m, t.body_half_m, 0],
                      pos=[0, 0, t.body_z_m], mass=t.body_mass_kg, rgba=pink, **soft)
        body.add_geom(name="toy_head", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[t.head_radius_m, 0, 0],
                      pos=[0.004, 0, t.head_z_m], mass=t.head_mass_kg, rgba=pink, **soft)
        for i, y in enumerate((-0.4 * t.head_radius_m, 0.4 * t.head_radius_m)):  # floppy: they show, never collide
            body.add_geom(name=f"toy_ear{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0.02, 0],
                          pos=[0.0, y, t.head_z_m + t.head_radius_m + 0.015], mass=0.002, rgba=pink,
                          contype=0, conaffinity=0)
    elif name == "carton":  # a light 14 x 24 x 12 cm box: lifted by squeezing it between both hands
        body.add_geom(name="carton", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(CARTON_HALF_M), mass=0.15,
                      rgba=[0.8, 0.65, 0.4, 1], **common)
    elif name == "bin":  # an open box, 16 x 16 cm inside, 5 cm walls, 300 g: the place target
        wall = {**common, "rgba": [0.55, 0.4, 0.25, 1], "mass": 0.06}
        body.add_geom(name="bin_floor", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[BIN_HALF_M + 0.005, BIN_HALF_M + 0.005, BIN_FLOOR_M / 2],
                      pos=[0, 0, BIN_FLOOR_M / 2], **wall)
        for k, (x, y, hx, hy) in enumerate(((BIN_HALF_M, 0, 0.005, BIN_HALF_M), (-BIN_HALF_M, 0, 0.005, BIN_HALF_M),
                                            (0, BIN_HALF_M, BIN_HALF_M, 0.005), (0, -BIN_HALF_M, BIN_HALF_M, 0.005))):
            body.add_geom(name=f"bin_wall{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, BIN_WALL_M / 2],
                          pos=[x, y, BIN_WALL_M / 2], **wall)
    else:  # pragma: no cover
        raise ValueError(name)


def fit_touch_zones(spec: mujoco.MjSpec, margin_m: float = 0.002) -> int:
    """Grow every FSR site so its touch zone reaches ``margin_m`` past the distal capsule surface.

    A MuJoCo touch sensor only counts contacts whose point lies inside its site, and the
    published sensor positions sit a few mm inside our capsules (the real fingers are not
    capsules). Positions stay as the shared model has them (on the finger pads). Idempotent;
    returns how many sites were enlarged.
    """
    model = spec.compile()
    resized = 0
    for side in ("left", "right"):
        prefix = scene_names(side, ("",))[0]
        for digit in DIGITS:
            body = model.body(f"{prefix}{digit}_L2")
            geom = next(g for g in range(model.ngeom) if model.geom_bodyid[g] == body.id)
            radius = float(model.geom_size[geom, 0])
            half_len = float(model.geom_size[geom, 1])
            centre = model.geom_pos[geom].copy()
            axis = np.zeros(9)
            mujoco.mju_quat2Mat(axis, model.geom_quat[geom])
            axis = axis.reshape(3, 3)[:, 2]
            for k in range(6):
                site = spec.site(f"{prefix}{digit}_fsr{k}")
                pos = np.array(site.pos, dtype=np.float64)
                t = np.clip((pos - centre) @ axis, -half_len, half_len)
                depth = radius - float(np.linalg.norm(pos - (centre + t * axis)))
                size = max(float(site.size[0]), depth + margin_m)
                if size > site.size[0] + 1e-9:
                    resized += 1
                site.size = [size, 0.0, 0.0]
    return resized


def build_scene_spec(robot: Robot | None = None, touch_margin_m: float = 0.002) -> tuple[mujoco.MjSpec, SceneNames]:
    """The robot (default: the project's), table, objects (free joints ``<name>_free``), cameras, and
    the names of the robot's joints, actuators and sensors in it."""
    robot = robot if robot is not None else load_robot(DEFAULT_ROBOT)
    spec, names = scene_spec(robot)
    if robot.builtin:
        fit_touch_zones(spec, touch_margin_m)  # the generated Ability hands' FSR sites
    hand_bodies = {n for s in SIDES for n in names.hand_bodies[s]}
    for geom in spec.geoms:
        if geom.parent.name in hand_bodies:
            geom.friction = [HAND_FRICTION, *geom.friction[1:]]
    world = spec.worldbody
    for obj in OBJECTS:
        body = world.add_body(name=obj.name, pos=[*obj.xy_m, TABLE_TOP_Z_M + obj.half_height_m])
        body.add_freejoint(name=f"{obj.name}_free")
        _add_object_geoms(body, obj.name)
    # The paper's two views. A camera looks along its -z; xyaxes give its image x and y axes.
    world.add_camera(name="front", pos=[1.65, 0.0, 0.55], xyaxes=[0, 1, 0, -0.35, 0, 1], fovy=50)
    world.add_camera(name="top", pos=[0.55, 0.0, 1.4], xyaxes=[0, 1, 0, -1, 0, 0], fovy=60)
    world.add_light(name="fill", pos=[1.2, 0, 1.5], dir=[-0.5, 0, -1], diffuse=[0.4, 0.4, 0.4])
    return spec, names


def build_scene(robot: Robot | None = None, touch_margin_m: float = 0.002) -> mujoco.MjModel:
    return build_scene_spec(robot, touch_margin_m)[0].compile()


def place_objects(model: mujoco.MjModel, data: mujoco.MjData,
                  poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Write object poses into ``data.qpos`` (and zero their velocities)."""
    for name, (pos, quat) in poses.items():
        joint = model.joint(f"{name}_free")
        a, v = joint.qposadr[0], joint.dofadr[0]
        data.qpos[a:a + 3] = pos
        data.qpos[a + 3:a + 7] = quat
        data.qvel[v:v + 6] = 0.0
