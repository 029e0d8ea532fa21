"""arm-control on robots from robot files: the chain, frames and spheres from the URDFs (any axis,
6 or 7 joints), the adjacency rule from the URDF's tree, and a safe step towards a target."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from robot_files import xarm7_leap
from test_robotfile import user_robot

from bunny.robots.robotfile import Pose, Robot, load_robot
from bunny_services.arm_control.config import ArmControlConfig
from bunny_services.arm_control.controller import ArmController
from bunny_services.arm_control.kinematics import ArmKinematics, load_arm_model

DT = 1 / 90


@pytest.fixture(autouse=True)
def _user_arm_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("USER_ARM_DIR", str(tmp_path))


def ee_by_pinocchio(robot: Robot, side: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_ee, J world-aligned at the ee) from Pinocchio on the arm URDF, then the file's frames."""
    arm = robot.arm[side]  # type: ignore[index]
    model = pin.buildModelFromXML(arm.urdf.text)
    data = model.createData()
    qf = pin.neutral(model)
    idx = [model.idx_qs[model.getJointId(n)] for n in arm.joint_names]
    qf[idx] = q
    pin.framesForwardKinematics(model, data, qf)
    T_flange_ee = robot.spec.mount[side].matrix() @ Pose(  # type: ignore[index]
        rpy_rad=robot.spec.hands[side].operator_frame_rpy_rad).matrix()  # type: ignore[index]
    fid = model.addFrame(pin.Frame("ee", model.frames[model.getFrameId(arm.tip_link)].parentJoint,
                                   model.getFrameId(arm.tip_link),
                                   model.frames[model.getFrameId(arm.tip_link)].placement * pin.SE3(T_flange_ee),
                                   pin.FrameType.OP_FRAME))
    data = model.createData()
    J = pin.computeFrameJacobian(model, data, qf, fid, pin.LOCAL_WORLD_ALIGNED)[:, [model.idx_vs[model.getJointId(n)]
                                                                                   for n in arm.joint_names]]
    T_world_root = robot.spec.placement[side].matrix()  # type: ignore[index]
    T = T_world_root @ data.oMf[fid].homogeneous
    J_world = np.vstack([T_world_root[:3, :3] @ J[:3], T_world_root[:3, :3] @ J[3:]])
    return T, J_world


def test_a_six_joint_arm_from_its_urdf_has_the_kinematics_pinocchio_gives(tmp_path: Path) -> None:
    robot = load_robot(user_robot(tmp_path))
    for side in ("left", "right"):
        model = load_arm_model(side, robot=robot)
        assert model.n_joints == 6 and model.joint_names == ("j1", "j2", "j3", "j4", "j5", "j6")
        kin = ArmKinematics(model)
        rng = np.random.default_rng(2)
        for _ in range(10):
            q = rng.uniform(-2.5, 2.5, 6)
            T, J = ee_by_pinocchio(robot, side, q)
            np.testing.assert_allclose(kin.T_world_ee(q), T, atol=1e-9)
            np.testing.assert_allclose(kin.jac(q), J, atol=1e-9)
        # The hand rides on the flange's body (tool0 is welded to link6); the base only turns.
        assert model.hand_body == "link6" and model.wrist_body == "link5"
        assert "base_link" in model.fixed_height_links and "link1" in model.fixed_height_links  # j1 is vertical
        hand = [s for s in model.spheres if s.body == "link6"]
        assert hand and all(s.joint == 6 for s in hand)
        # The adjacency rule from the URDF's tree: no pair within a body or across one joint.
        tree = model.body_tree
        for i, j in model.self_pairs:
            a, b = tree[model.spheres[i].body], tree[model.spheres[j].body]
            assert a[0] != b[0] and a[1] != b[0] and b[1] != a[0]


def test_the_project_robot_keeps_its_hand_placed_model() -> None:
    import hashlib

    from bunny_services.arm_control.objective import hash_model

    digests = []
    for model in (load_arm_model("left"), load_arm_model("left", robot=load_robot("xarm7-ability"))):
        h = hashlib.sha256()
        hash_model(h, model)  # every number the generated solvers depend on
        digests.append(h.hexdigest())
    assert digests[0] == digests[1]


def test_arm_control_steps_a_robot_file_arm_safely_towards_a_target(tmp_path: Path) -> None:
    """The xArm7 with LEAP hands (generated spheres), the right one carrying a pod on its palm so the
    two arms' sphere lists differ: every step inside limits and speed caps, every check above its
    margin, and the ee converges to a target 10 cm away."""
    import yaml

    from bunny.robots.robotfile import ROBOTS_DIR

    path = xarm7_leap(tmp_path)
    wide = tmp_path / "leap_right_wide.urdf"
    wide.write_text((ROBOTS_DIR / "leap_hand/leap_hand_right.urdf").read_text()
                    .replace('</robot>', '<link name="pod"><collision><geometry><box size="0.03 0.06 0.04"/></geometry>'
                             '</collision></link><joint name="pod_fixed" type="fixed"><parent link="palm_lower"/>'
                             '<child link="pod"/><origin xyz="-0.03 0.03 0.02"/></joint></robot>')
                    .replace('filename="meshes/', f'filename="{ROBOTS_DIR}/leap_hand/meshes/'))
    data = yaml.safe_load(path.read_text())
    data["hands"]["right"]["urdf"] = str(wide)
    path.write_text(yaml.safe_dump(data))
    cfg = ArmControlConfig.model_validate({"robot": str(path), "solver": {"codegen": False}})
    arms = {s: ArmController(s, cfg) for s in ("left", "right")}
    assert len(arms["left"].models.fine.model.spheres) != len(arms["right"].models.fine.model.spheres)
    robot = load_robot(path)
    q = {s: np.array(robot.spec.arm.home_rad) for s in arms}
    goal = {}
    for s, ctl in arms.items():
        T = ctl.models.fine.T_world_ee(q[s])
        T[:3, 3] += [0.1, 0.0, -0.05]
        goal[s] = T
    for _ in range(240):
        for s, ctl in arms.items():
            other = "right" if s == "left" else "left"
            step = ctl.step(q[s], goal[s], dt_s=DT, q_other=q[other])
            m, sf = ctl.models.fine.model, cfg.safety
            assert np.all(step.q_rad >= m.q_min_rad) and np.all(step.q_rad <= m.q_max_rad)
            assert np.all(np.abs(step.q_rad - q[s]) <= sf.plan_speed_fraction * ctl.v_max * DT + 1e-12)
            assert step.checks.self_m >= sf.margin_m and step.checks.env_m >= sf.env_margin_m
            q[s] = step.q_rad
    for s, ctl in arms.items():
        np.testing.assert_allclose(ctl.models.fine.T_world_ee(q[s])[:3, 3], goal[s][:3, 3], atol=0.01)
        np.testing.assert_allclose(ctl.v_max, [j.velocity_rad_s for j in robot.arm[s].joints])  # the file's
