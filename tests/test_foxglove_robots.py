"""The recorder's Foxglove scene for a robot file's robot: /tf from its URDFs, agreeing with the
simulation, and every scene entity on a frame that /tf publishes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from robot_files import xarm7_leap

from bunny.foxglove import ROBOT_TOPIC, SPHERES_TOPIC, TF_TOPIC, FoxgloveConverter, VizMessage, schema_of
from bunny.frames import quat_to_matrix
from bunny.messages import JointState, TactileFrame
from bunny.robots import ARM_LINK_NAMES, HAND_JOINT_NAMES
from bunny.robots.mjscene import scene_spec
from bunny.robots.robotfile import load_robot
from bunny.service import DEFAULT_ROBOT


def decoded(viz: VizMessage) -> Any:
    """The protobuf message, read back by its own schema (as Foxglove reads it)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    name, _, data = schema_of(viz.schema)
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name)).FromString(viz.data)


def test_tf_of_a_leap_hand_on_an_xarm_agrees_with_the_simulation(tmp_path: Path) -> None:
    robot = load_robot(xarm7_leap(tmp_path))
    conv = FoxgloveConverter(robot=robot)
    spec, names = scene_spec(robot)
    model = spec.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(4)
    side = "left"
    arm, hand = robot.arm[side], robot.hands[side]
    q_arm = rng.uniform(np.maximum(arm.lower_rad, -2), np.minimum(arm.upper_rad, 2))
    q_hand = rng.uniform(hand.lower_rad, hand.upper_rad)
    for joints, values in ((names.arm_joints[side], q_arm), (names.hand_joints[side], q_hand)):
        for j, v in zip(joints, values, strict=True):
            data.qpos[model.joint(j).qposadr[0]] = v
    mujoco.mj_kinematics(model, data)
    msg = JointState(side=side, stamp_ns=1, seq=0, arm_q_rad=q_arm, arm_dq_rad_s=np.zeros(7), arm_effort_nm=np.zeros(7),
                     hand_q_rad=q_hand, hand_dq_rad_s=np.zeros(16), hand_effort=np.zeros(16))
    out = {v.topic: v for v in conv.convert("bunny/robot/left/state", msg, 1)}
    tf = decoded(out[TF_TOPIC])
    by_frame = {t.child_frame_id: t for t in tf.transforms}
    for tip in robot.spec.hands[side].fingertips:  # each fingertip where the simulation has it
        t = by_frame[f"left/hand_{tip}"].translation
        np.testing.assert_allclose([t.x, t.y, t.z], data.body(f"left_hand_{tip}").xpos, atol=1e-9)
    t = by_frame["left/link7"].translation
    np.testing.assert_allclose([t.x, t.y, t.z], data.body("left_link7").xpos, atol=1e-9)
    # Every scene entity (collision spheres, touch, the robot's links) hangs on a frame /tf publishes.
    spheres = decoded(out[SPHERES_TOPIC])
    links = decoded(out[ROBOT_TOPIC])  # the robot drawn from its URDFs: the LEAP hand's meshes, the xArm's shapes
    drawn = {e.frame_id: e for e in links.entities}
    # (the package ships the LEAP hand's collision geometry only: drawn from it, boxes and fingertip meshes)
    assert {"left/link3", "left/hand_palm_lower_left", "left/hand_fingertip"} <= set(drawn)
    assert drawn["left/link3"].cylinders and drawn["left/hand_palm_lower_left"].cubes
    tip = drawn["left/hand_fingertip"].triangles
    assert tip and len(tip[0].points) % 3 == 0 and len(tip[0].points) > 30
    touch = decoded(next(conv.convert("bunny/robot/left/tactile", TactileFrame(
        side=side, stamp_ns=1, seq=0, fsr_counts=np.array([0, 500, 1000, 4095], dtype=np.uint16)), 1)))
    assert len(touch.entities) == 4 and spheres.entities
    for entity in [*spheres.entities, *touch.entities, *links.entities]:
        assert entity.frame_id in by_frame, entity.frame_id


def test_tf_of_the_project_robot_gives_each_link_where_the_simulation_has_it() -> None:
    robot = load_robot(DEFAULT_ROBOT)
    conv = FoxgloveConverter()  # the project's robot: Pinocchio's model, not the robot-file chain
    spec, names = scene_spec(robot)
    model = spec.compile()
    data = mujoco.MjData(model)
    side = "right"
    arm = robot.arm[side]
    q_arm = np.random.default_rng(7).uniform(np.maximum(arm.lower_rad, -2), np.minimum(arm.upper_rad, 2))
    for j, v in zip(names.arm_joints[side], q_arm, strict=True):
        data.qpos[model.joint(j).qposadr[0]] = v
    mujoco.mj_kinematics(model, data)
    n_hand = len(HAND_JOINT_NAMES)
    msg = JointState(side=side, stamp_ns=1, seq=0, arm_q_rad=q_arm, arm_dq_rad_s=np.zeros(7), arm_effort_nm=np.zeros(7),
                     hand_q_rad=np.zeros(n_hand), hand_dq_rad_s=np.zeros(n_hand), hand_effort=np.zeros(n_hand))
    tf = decoded(next(v for v in conv.convert("bunny/robot/right/state", msg, 1) if v.topic == TF_TOPIC))
    by_frame = {t.child_frame_id: t for t in tf.transforms}
    for link in ARM_LINK_NAMES[1:]:
        t = by_frame[f"right/{link}"]
        body = data.body(f"right_{link}")
        np.testing.assert_allclose([t.translation.x, t.translation.y, t.translation.z], body.xpos, atol=1e-6)
        w, x, y, z = t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z
        np.testing.assert_allclose(quat_to_matrix(np.array([w, x, y, z])), body.xmat.reshape(3, 3), atol=1e-6)
