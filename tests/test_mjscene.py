"""A robot file's simulation scene: MuJoCo's URDF import, hands on flanges, arms at their placement,
agreeing with the kinematics the other services build from the same URDFs."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from robot_files import xarm7_leap
from test_robotfile import user_robot

from bunny.messages import SIDES
from bunny.robots import build_mjcf
from bunny.robots.mjscene import scene_spec
from bunny.robots.robotfile import Robot, load_robot


@pytest.fixture(autouse=True)
def _user_arm_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("USER_ARM_DIR", str(tmp_path))


def pinocchio_tips(robot: Robot, side: str, q_arm: np.ndarray, q_hand: np.ndarray) -> np.ndarray:
    """World fingertip positions: placement . arm FK to the flange . mount . hand FK (mimics on their law)."""
    arm_part, hand_part = robot.arm[side], robot.hands[side]  # type: ignore[index]
    arm = pin.buildModelFromXML(arm_part.urdf.text)
    hand = pin.buildModelFromXML(hand_part.urdf.text)
    qa, qh = pin.neutral(arm), pin.neutral(hand)
    for n, v in zip(arm_part.joint_names, q_arm, strict=True):
        qa[arm.idx_qs[arm.getJointId(n)]] = v
    by_name = dict(zip(hand_part.joint_names, q_hand, strict=True))
    for m in hand_part.mimics:
        by_name[m.joint] = m.multiplier * by_name[m.source] + m.offset_rad
    for n, v in by_name.items():
        qh[hand.idx_qs[hand.getJointId(n)]] = v
    da, dh = arm.createData(), hand.createData()
    pin.framesForwardKinematics(arm, da, qa)
    pin.framesForwardKinematics(hand, dh, qh)
    spec = robot.spec
    T = (pin.SE3(spec.placement[side].matrix()) * da.oMf[arm.getFrameId(arm_part.tip_link)]  # type: ignore[index]
         * pin.SE3(spec.mount[side].matrix()) * dh.oMf[hand.getFrameId(hand_part.base_link)].inverse())  # type: ignore[index]
    return np.array([(T * dh.oMf[hand.getFrameId(t)]).translation for t in spec.hands[side].fingertips])  # type: ignore[index]


@pytest.mark.parametrize("make", [user_robot, xarm7_leap], ids=["user-arm+leap", "xarm7+leap"])
def test_the_scene_puts_every_fingertip_where_the_kinematics_does(make, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    robot = load_robot(make(tmp_path))
    spec, names = scene_spec(robot)
    model = spec.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = {}
        for side in SIDES:
            arm, hand = robot.arm[side], robot.hands[side]
            q[side] = (rng.uniform(np.maximum(arm.lower_rad, -2), np.minimum(arm.upper_rad, 2)),
                       rng.uniform(hand.lower_rad, hand.upper_rad))
            for joints, values in zip((names.arm_joints[side], names.hand_joints[side]), q[side], strict=True):
                for j, v in zip(joints, values, strict=True):
                    data.qpos[model.joint(j).qposadr[0]] = v
        mujoco.mj_kinematics(model, data)
        for side in SIDES:
            sim = np.array([data.site(s).xpos for s in names.fingertip_sites[side]])
            np.testing.assert_allclose(sim, pinocchio_tips(robot, side, *q[side]), atol=1e-9)


def test_the_scene_has_a_servo_per_commanded_joint_and_holds_home(tmp_path: Path) -> None:
    """The xArm7 (its URDF through MuJoCo's importer, not the generated MJCF) with LEAP hands."""
    robot = load_robot(xarm7_leap(tmp_path))
    spec, names = scene_spec(robot)
    model = spec.compile()
    for side in SIDES:
        assert len(names.actuators[side]) == 7 + 16
        assert [model.actuator(a).trnid[0] for a in names.actuators[side]] == \
            [model.joint(j).id for j in names.arm_joints[side] + names.hand_joints[side]]
        hand = robot.hands[side]
        np.testing.assert_allclose([model.actuator(a).ctrlrange for a in names.actuators[side][7:]],
                                   np.stack([hand.lower_rad, hand.upper_rad], axis=1))
        assert len(names.touch_sensors[side]) == 4  # no sensors in the file: one per fingertip
        assert all(model.sensor(s).type == mujoco.mjtSensor.mjSENS_TOUCH for s in names.touch_sensors[side])
    data = mujoco.MjData(model)
    home = robot.spec.arm.home_rad
    for side in SIDES:
        for j, v in zip(names.arm_joints[side], home, strict=True):
            data.qpos[model.joint(j).qposadr[0]] = v
            data.ctrl[model.actuator(j).id] = v
    for _ in range(500):  # 1 s
        mujoco.mj_step(model, data)
    assert data.ncon == 0  # at home nothing touches the table
    for side in SIDES:
        q = [data.qpos[model.joint(j).qposadr[0]] for j in names.arm_joints[side]]
        np.testing.assert_allclose(q, home, atol=0.01)


def test_the_project_robot_keeps_its_generated_scene() -> None:
    spec, names = scene_spec(load_robot("xarm7-ability"))
    assert spec.to_xml() == mujoco.MjSpec.from_string(build_mjcf("bimanual")).to_xml()
    model = spec.compile()
    for side in SIDES:
        assert len(names.touch_sensors[side]) == 30
        for n in (*names.actuators[side], *names.touch_sensors[side], *names.fingertip_sites[side]):
            assert model.actuator(n) if n in names.actuators[side] else True
        for s in names.touch_sensors[side]:
            model.sensor(s)
        for s in names.fingertip_sites[side]:
            model.site(s)


def test_a_urdf_mimic_becomes_a_coupling_in_the_scene(tmp_path: Path) -> None:
    import yaml

    from bunny.robots.robotfile import ROBOTS_DIR

    path = xarm7_leap(tmp_path)
    coupled = tmp_path / "leap_coupled.urdf"
    coupled.write_text((ROBOTS_DIR / "leap_hand/leap_hand_left.urdf").read_text()
                       .replace('<joint name="3" type="revolute">', '<joint name="3" type="revolute">'
                                '<mimic joint="2" multiplier="0.5" offset="0.1"/>')
                       .replace('filename="meshes/', f'filename="{ROBOTS_DIR}/leap_hand/meshes/'))
    data = yaml.safe_load(path.read_text())
    left = data["hands"]["left"]
    left["urdf"], left["joints"] = str(coupled), [j for j in left["joints"] if j != "3"]
    path.write_text(yaml.safe_dump(data))
    spec, names = scene_spec(load_robot(path))
    model = spec.compile()
    assert model.neq == 1 and "left_hand_3" not in names.hand_joints["left"]
    sim = mujoco.MjData(model)
    target = 0.8
    sim.ctrl[model.actuator("left_hand_2").id] = target
    for _ in range(1000):
        mujoco.mj_step(model, sim)
    q2, q3 = (sim.qpos[model.joint(f"left_hand_{n}").qposadr[0]] for n in ("2", "3"))
    assert q2 > 0.3 and q3 == pytest.approx(0.5 * q2 + 0.1, abs=0.02)
