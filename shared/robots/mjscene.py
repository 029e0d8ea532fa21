"""A robot file's bimanual robot as one MuJoCo model, through MuJoCo's own URDF import.

Each URDF is read by MuJoCo (static links kept as bodies, so the flange and fingertip frames stay
addressable; collision geometry only; meshes from the URDF's folder). With ``MjSpec`` attach, each
hand goes onto its arm's flange at the mount, each arm onto the world at its placement, under the
prefixes ``left_`` / ``right_`` (arm names) and ``left_hand_`` / ``right_hand_`` (hand names: an
arm and a hand URDF may share link names). Added: a position servo per commanded joint (the robot
file's gains, the limits' range), the URDF's mimic joints as MuJoCo imports them (equality
constraints), touch sensors (the robot file's, or one per fingertip when it has none), gravity
compensation on the arm links (real arms compensate themselves), and the workcell's table,
pedestal and floor.

The project's own robot (``builtin:`` arm and hands) is not rebuilt here: its scene stays
:func:`bunny.robots.build_mjcf` ``("bimanual")``, number for number.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from bunny.frames import quat_wxyz_from_matrix
from bunny.messages import SIDES, Side

from .description import FLOOR_Z_M, PEDESTAL_GEOM, SCENE_PREFIX, TABLE_GEOM
from .robotfile import HAND_PREFIX, Part, Pose, Robot

#: Robot geoms collide with objects and the table, never with each other (as the generated
#: bimanual model's: arm-control keeps the arms apart; the simulation must not jam them).
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
FINGERTIP_TOUCH_RADIUS_M = 0.012
SENSOR_SITE_RADIUS_M = 0.008


@dataclass(frozen=True)
class SceneNames:
    """Names in the scene, per side, in the robot file's wire order."""

    arm_joints: dict[Side, tuple[str, ...]]
    hand_joints: dict[Side, tuple[str, ...]]  # the actuated ones
    hand_full_joints: dict[Side, tuple[str, ...]]  # every hand joint, passive ones included (URDF order)
    hand_bodies: dict[Side, tuple[str, ...]]  # the hand base first
    actuators: dict[Side, tuple[str, ...]]  # the arm's, then the hand's
    touch_sensors: dict[Side, tuple[str, ...]]
    fingertip_sites: dict[Side, tuple[str, ...]]


def _quat(pose: Pose) -> list[float]:
    return [float(v) for v in quat_wxyz_from_matrix(pose.matrix()[:3, :3])]


def urdf_spec(part: Part) -> mujoco.MjSpec:
    """One URDF through MuJoCo's importer, static links kept, meshes from the URDF's folder."""
    compiler = '<mujoco><compiler fusestatic="false" discardvisual="true" strippath="false" inertiafromgeom="auto"'
    if part.urdf_path is not None:
        compiler += f" meshdir={quoteattr(str(part.urdf_path.parent))}"
    text, n = re.subn(r"(<robot\b[^>]*>)", lambda m: m.group(1) + compiler + "/></mujoco>", part.urdf.text, count=1)
    if n != 1:
        raise ValueError(f"{part.urdf.source}: no <robot> element")
    return mujoco.MjSpec.from_string(text)


def _set_damping(joint: mujoco.MjsJoint, damping: float) -> None:
    try:
        joint.damping = damping  # MuJoCo 3: one coefficient
    except TypeError:
        joint.damping = [damping, 0.0, 0.0]  # MuJoCo 4: the linear term of its damping polynomial


def scene_spec(robot: Robot) -> tuple[mujoco.MjSpec, SceneNames]:
    """The robot's bimanual scene (no task objects: :mod:`bunny_services.robot_driver.scene` adds them)."""
    if robot.builtin:
        return _builtin_scene(robot)
    scene = mujoco.MjSpec()
    scene.modelname = f"bimanual_{robot.name}"
    scene.compiler.degree = False
    scene.option.timestep = 0.002
    scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    scene.visual.global_.offwidth, scene.visual.global_.offheight = 1280, 960
    world = scene.worldbody
    world.add_light(name="top", pos=[0, 0, 2.5], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[0, 0, FLOOR_Z_M], size=[3, 3, 0.05],
                   rgba=[0.5, 0.55, 0.6, 1])
    for name, box in (("table", TABLE_GEOM), ("pedestal", PEDESTAL_GEOM)):
        world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(box.center_m), size=list(box.half_size_m),
                       rgba=[0.6, 0.45, 0.3, 1])
    names: dict[str, dict[Side, tuple[str, ...]]] = {k: {} for k in ("arm_joints", "hand_joints", "actuators",
                                                                     "touch_sensors", "fingertip_sites",
                                                                     "hand_full_joints", "hand_bodies")}
    for side in SIDES:
        for k, v in _attach_side(scene, robot, side).items():
            names[k][side] = v
    return scene, SceneNames(**names)


def _attach_side(scene: mujoco.MjSpec, robot: Robot, side: Side) -> dict[str, tuple[str, ...]]:
    arm_part, hand_part = robot.arm[side], robot.hands[side]
    spec = robot.spec
    arm, hand = urdf_spec(arm_part), urdf_spec(hand_part)
    for body in arm.bodies:  # the arm links, before the hand joins them
        if body.name != "world":
            body.gravcomp = 1.0
    mount = spec.mount[side]
    frame = arm.body(arm_part.tip_link).add_frame(pos=list(mount.xyz_m), quat=_quat(mount))
    frame.attach_body(hand.body(hand_part.base_link), HAND_PREFIX, "")
    place = spec.placement[side]
    prefix = SCENE_PREFIX[side]
    scene.worldbody.add_frame(pos=list(place.xyz_m), quat=_quat(place)).attach_body(
        arm.body(arm_part.base_link), prefix, "")
    for geom in scene.geoms:
        if geom.name not in ("floor", "table", "pedestal"):
            geom.contype, geom.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
    arm_joints = tuple(prefix + n for n in arm_part.joint_names)
    hand_joints = tuple(prefix + HAND_PREFIX + n for n in hand_part.joint_names)
    actuators = []
    for part, joints, gains in ((arm_part, arm_joints, spec.arm.sim), (hand_part, hand_joints, spec.hands[side].sim)):
        kp = np.broadcast_to(np.asarray(gains.kp_nm_per_rad, float), (len(joints),))
        kd = np.broadcast_to(np.asarray(gains.damping_nms_per_rad, float), (len(joints),))
        for limits, name, k, d in zip(part.joints, joints, kp, kd, strict=True):
            joint = scene.joint(name)
            joint.range = [limits.lower_rad, limits.upper_rad]  # the robot file's (overrides included)
            joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            _set_damping(joint, float(d))
            scene.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                               gaintype=mujoco.mjtGain.mjGAIN_FIXED, gainprm=[float(k)] + [0.0] * 9,
                               biastype=mujoco.mjtBias.mjBIAS_AFFINE, biasprm=[0.0, -float(k), 0.0] + [0.0] * 7,
                               ctrlrange=[limits.lower_rad, limits.upper_rad],
                               ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE)
            actuators.append(name)
    hand_spec = spec.hands[side]
    hand_prefix = prefix + HAND_PREFIX
    tips = []
    for tip in hand_spec.fingertips:
        site = scene.body(hand_prefix + tip).add_site(name=f"{hand_prefix}{tip}_site", size=[0.004, 0, 0])
        tips.append(site.name)
    sensors = []
    for sensor, link in hand_spec.sensor_links:
        if sensor is not None:
            site = scene.body(hand_prefix + link).add_site(name=hand_prefix + sensor.name, pos=list(sensor.xyz_m),
                                                           size=[SENSOR_SITE_RADIUS_M, 0, 0])
        else:  # no sensors: each fingertip senses contact
            site = scene.body(hand_prefix + link).add_site(name=f"{hand_prefix}{link}_touch",
                                                           size=[FINGERTIP_TOUCH_RADIUS_M, 0, 0])
        sensors.append(site.name)
    for name in sensors:
        scene.add_sensor(name=name, type=mujoco.mjtSensor.mjSENS_TOUCH, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=name)
    bodies = [b.name for b in scene.bodies if b.name.startswith(hand_prefix)]
    bodies.remove(hand_prefix + hand_part.base_link)
    return {"arm_joints": arm_joints, "hand_joints": hand_joints, "actuators": tuple(actuators),
            "touch_sensors": tuple(sensors), "fingertip_sites": tuple(tips),
            "hand_full_joints": tuple(hand_prefix + n for n in hand_part.full_joint_names),
            "hand_bodies": (hand_prefix + hand_part.base_link, *bodies)}


def _builtin_scene(robot: Robot) -> tuple[mujoco.MjSpec, SceneNames]:
    from . import HAND_LINK_NAMES, build_mjcf

    spec = mujoco.MjSpec.from_string(build_mjcf("bimanual"))
    names: dict[str, dict[Side, tuple[str, ...]]] = {k: {} for k in ("arm_joints", "hand_joints", "actuators",
                                                                     "touch_sensors", "fingertip_sites",
                                                                     "hand_full_joints", "hand_bodies")}
    for side in SIDES:
        p = SCENE_PREFIX[side]
        names["arm_joints"][side] = tuple(p + n for n in robot.arm[side].joint_names)
        names["hand_joints"][side] = tuple(p + n for n in robot.hands[side].joint_names)
        names["actuators"][side] = names["arm_joints"][side] + names["hand_joints"][side]
        names["touch_sensors"][side] = tuple(p + s.name for s in robot.spec.hands[side].touch_sensors)
        names["fingertip_sites"][side] = tuple(p + t for t in robot.spec.hands[side].fingertips)
        names["hand_full_joints"][side] = tuple(p + n for n in robot.hands[side].full_joint_names)
        names["hand_bodies"][side] = tuple(p + n for n in HAND_LINK_NAMES)  # the base first
    return spec, SceneNames(**names)
