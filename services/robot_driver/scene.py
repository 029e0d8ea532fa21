"""The simulated workcell: the generated bimanual robots plus graspable objects and cameras.

Pure MuJoCo (no bus). The robot part comes from :func:`bunny.robots.build_mjcf` unchanged; this
module adds, with ``mujoco.MjSpec``: a box, a cup (cylinder), a soft toy (a small "bunny" of
ellipsoids with soft contacts), each on a free joint, and the two cameras of the paper (front,
top). Object geoms use contype = conaffinity = 1, so they collide with the robot geoms
(contype 2, conaffinity 1), the table and each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from bunny.robots import FSR_SITE_NAMES, build_mjcf, scene_names

DIGITS: tuple[str, ...] = ("index", "middle", "ring", "pinky", "thumb")  # FSR wire order

#: Nominal object positions on the table top (world x, y in m) and yaw (rad); z is set from the
#: object's size so it rests on the table (top at z = 0).
@dataclass(frozen=True)
class ObjectSpec:
    name: str
    xy_m: tuple[float, float]
    half_height_m: float


OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("box", (0.45, -0.25), 0.025),
    ObjectSpec("cup", (0.50, 0.25), 0.05),
    ObjectSpec("toy", (0.60, 0.0), 0.03),
)
TABLE_TOP_Z_M = 0.0
TABLE_X_RANGE_M = (0.3, 1.0)
CAMERA_NAMES: tuple[str, ...] = ("front", "top")


def _add_object_geoms(body: mujoco.MjsBody, name: str) -> None:
    common = {"contype": 1, "conaffinity": 1, "condim": 4, "friction": [1.0, 0.01, 0.001]}
    if name == "box":  # a 5 cm cube, 100 g
        body.add_geom(name="box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.025, 0.025],
                      mass=0.1, rgba=[0.85, 0.2, 0.2, 1], **common)
    elif name == "cup":  # 6 cm diameter, 10 cm tall, 80 g
        body.add_geom(name="cup", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.03, 0.05, 0],
                      mass=0.08, rgba=[0.2, 0.45, 0.85, 1], **common)
    elif name == "toy":  # a plush bunny: body, head, two ears; soft, damped contacts
        soft = {**common, "solref": [0.02, 1.0], "solimp": [0.8, 0.95, 0.005, 0.5, 2]}
        pink = [0.95, 0.7, 0.8, 1]
        body.add_geom(name="toy_body", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=[0.035, 0.03, 0.03],
                      pos=[0, 0, 0], mass=0.03, rgba=pink, **soft)
        body.add_geom(name="toy_head", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0],
                      pos=[0.03, 0, 0.03], mass=0.01, rgba=pink, **soft)
        for i, y in enumerate((-0.01, 0.01)):
            body.add_geom(name=f"toy_ear{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0.012, 0],
                          pos=[0.028, y, 0.062], mass=0.002, rgba=pink, **soft)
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
    assert len(FSR_SITE_NAMES) == 30
    return resized


def build_scene_spec(touch_margin_m: float = 0.002) -> mujoco.MjSpec:
    """The bimanual robots, table, objects (free joints ``<name>_free``), cameras, touch zones."""
    spec = mujoco.MjSpec.from_string(build_mjcf("bimanual"))
    fit_touch_zones(spec, touch_margin_m)
    world = spec.worldbody
    for obj in OBJECTS:
        body = world.add_body(name=obj.name, pos=[*obj.xy_m, TABLE_TOP_Z_M + obj.half_height_m])
        body.add_freejoint(name=f"{obj.name}_free")
        _add_object_geoms(body, obj.name)
    # The paper's two views. A camera looks along its -z; xyaxes give its image x and y axes.
    world.add_camera(name="front", pos=[1.65, 0.0, 0.55], xyaxes=[0, 1, 0, -0.35, 0, 1], fovy=50)
    world.add_camera(name="top", pos=[0.55, 0.0, 1.4], xyaxes=[0, 1, 0, -1, 0, 0], fovy=60)
    world.add_light(name="fill", pos=[1.2, 0, 1.5], dir=[-0.5, 0, -1], diffuse=[0.4, 0.4, 0.4])
    return spec


def build_scene(touch_margin_m: float = 0.002) -> mujoco.MjModel:
    return build_scene_spec(touch_margin_m).compile()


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


def place_objects(model: mujoco.MjModel, data: mujoco.MjData,
                  poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Write object poses into ``data.qpos`` (and zero their velocities)."""
    for name, (pos, quat) in poses.items():
        joint = model.joint(f"{name}_free")
        a, v = joint.qposadr[0], joint.dofadr[0]
        data.qpos[a:a + 3] = pos
        data.qpos[a + 3:a + 7] = quat
        data.qvel[v:v + 6] = 0.0
