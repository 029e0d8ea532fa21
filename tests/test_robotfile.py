"""The robot file: a robot as data, validated against the URDFs it names, every problem with its line."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bunny.robots import (
    ARM_JOINT_NAMES,
    BIMANUAL_BASE_POS_M,
    FINGERTIP_NAMES,
    FSR_SITE_NAMES,
    HAND_ACTIVE_JOINT_NAMES,
    R_HANDBASE_EE,
)
from bunny.robots import description as d
from bunny.robots.robotcheck import check, cli, render
from bunny.robots.robotfile import ROBOTS_DIR, RobotFileError, load_robot, parse_urdf, shipped_robots

LEAP_DIR = ROBOTS_DIR / "leap_hand"


def serial_arm_urdf(joints: int = 6, branch: bool = False, limits: bool = True) -> str:
    """A user's arm: ``joints`` revolute joints in a chain base_link -> link1 ... -> tool0 (fixed)."""
    links = ["base_link"] + [f"link{i}" for i in range(1, joints + 1)] + ["tool0"]
    out = ['<?xml version="1.0"?>', '<robot name="user_arm">']
    out += [f'  <link name="{n}"><collision><origin xyz="0 0 0.1"/><geometry><cylinder radius="0.04" length="0.2"/>'
            '</geometry></collision></link>' for n in links]  # each link above its joint
    for i in range(1, joints + 1):
        limit = '<limit lower="-3.0" upper="3.0" velocity="2.0" effort="50"/>' if limits else ""
        out.append(f'  <joint name="j{i}" type="revolute"><parent link="{links[i - 1]}"/><child link="{links[i]}"/>'
                   f'<origin xyz="0 0 {0.1 if i % 2 else 0.0}" rpy="{1.5708 if i % 2 == 0 else 0} 0 0"/>'
                   f'<axis xyz="0 0 1"/>{limit}</joint>')
    out.append(f'  <joint name="flange" type="fixed"><parent link="{links[-2]}"/><child link="tool0"/>'
               '<origin xyz="0 0 0.08"/></joint>')
    if branch:
        out.append('  <link name="camera"/>')
        out.append('  <joint name="camera_pan" type="revolute"><parent link="link2"/><child link="camera"/>'
                   '<axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/></joint>')
    out.append("</robot>")
    return "\n".join(out) + "\n"


def _leap_hand(side: str, **extra: str) -> str:
    tips = "[thumb_tip_head, index_tip_head, middle_tip_head, ring_tip_head]"
    fields = {"urdf": f"{LEAP_DIR}/leap_hand_{side}.urdf", "base_link": "base", "fingertips": tips,
              "operator_frame_rpy_rad": "[0, 0, 0]", "scale": "1.3",
              "sim": "{kp_nm_per_rad: 3.0, damping_nms_per_rad: 0.1}",
              "vectors": "\n" + "".join(f"      - {{human_origin: 0, human_task: {h}, robot_origin: base, "
                                        f"robot_task: {t}}}\n"
                                        for h, t in ((4, "thumb_tip_head"), (8, "index_tip_head")))}
    fields.update(extra)
    return f"  {side}:\n" + "".join(f"    {k}: {v}\n" if not v.startswith("\n") else f"    {k}:{v}"
                                    for k, v in fields.items())


def user_robot(tmp_path: Path, arm: str | None = None, arm_fields: str = "", hand_right: dict[str, str] | None = None,
               top: str = "") -> Path:
    """A robot file for a 6-joint user arm (its URDF under $USER_ARM_DIR) with the shipped LEAP hands."""
    (tmp_path / "user_arm.urdf").write_text(arm if arm is not None else serial_arm_urdf())
    text = textwrap.dedent("""\
        format: 1
        name: user-leap
        arm:
          urdf: ${USER_ARM_DIR}/user_arm.urdf
          base_link: base_link
          flange_link: tool0
          home_rad: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # straight up, clear of the table
          sim: {kp_nm_per_rad: 1000.0, damping_nms_per_rad: 20.0}
        """) + arm_fields + "hands:\n" + _leap_hand("right", **(hand_right or {})) + _leap_hand("left") + \
        textwrap.dedent("""\
        mount: {right: {rpy_rad: [0, 1.5708, 0]}, left: {rpy_rad: [0, 1.5708, 0]}}
        placement:
          right: {xyz_m: [0.0, -0.4, 0.0]}
          left: {xyz_m: [0.0, 0.4, 0.0]}
        """) + top
    path = tmp_path / "user.yaml"
    path.write_text(text)
    return path


def line_of(path: Path, needle: str) -> int:
    return next(i for i, line in enumerate(path.read_text().splitlines(), 1) if needle in line)


def problems(path: Path) -> list[str]:
    with pytest.raises(RobotFileError) as info:
        load_robot(path)
    return [str(p) for p in info.value.problems]


@pytest.fixture(autouse=True)
def _user_arm_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("USER_ARM_DIR", str(tmp_path))


def test_the_project_robot_is_a_robot_file_with_the_description_numbers() -> None:
    r = load_robot("xarm7-ability")
    assert r.arm["right"].joint_names == ARM_JOINT_NAMES
    arm = d.xarm7()
    for j, body in zip(r.arm["left"].joints, [b for b in arm.bodies if b.joint], strict=True):
        assert (j.lower_rad, j.upper_rad) == body.joint.range_rad
        assert j.velocity_rad_s == body.joint.velocity_limit_rad_s
    assert list(r.spec.arm.sim.kp_nm_per_rad) == list(d.XARM7_KP)  # type: ignore[arg-type]
    assert list(r.spec.arm.sim.damping_nms_per_rad) == list(d.XARM7_DAMPING)  # type: ignore[arg-type]
    for side in ("left", "right"):
        hand, spec = r.hands[side], r.spec.hands[side]
        assert hand.joint_names == HAND_ACTIVE_JOINT_NAMES
        assert {m.joint: (m.source, m.multiplier, m.law) for m in hand.mimics} == {
            f"{f}_q2": (f"{f}_q1", d.PIP_MULTIPLIER, "ability_pip") for f in ("index", "middle", "ring", "pinky")}
        assert sorted(spec.fingertips) == sorted(FINGERTIP_NAMES)
        assert tuple(s.link_name for s in spec.touch_sensors) == FSR_SITE_NAMES
        np.testing.assert_allclose(r.spec.mount[side].matrix(), np.eye(4))
        np.testing.assert_allclose(r.spec.placement[side].xyz_m, BIMANUAL_BASE_POS_M[side])
        # The operator frame in the hand base is the ee frame arm-control targets.
        op = r.spec.hands[side].operator_frame_rpy_rad
        from bunny.robots.robotfile import Pose

        np.testing.assert_allclose(Pose(rpy_rad=op).matrix()[:3, :3], np.array(R_HANDBASE_EE), atol=1e-12)


def test_the_project_robot_home_is_where_robot_driver_always_started() -> None:
    from bunny_services.robot_driver.config import RobotDriverConfig
    from bunny_services.robot_driver.drivers.mujoco_sim import MujocoSim

    home = [0.0, -0.6, 0.0, 0.9, 0.0, 1.5, 0.0]  # robot-driver's own default before robot files
    assert load_robot("xarm7-ability").spec.arm.home_rad == home
    assert MujocoSim(RobotDriverConfig()).home_q_rad.tolist() == home


def test_a_user_arm_and_the_leap_hand_load_from_their_urdfs(tmp_path: Path) -> None:
    r = load_robot(user_robot(tmp_path))
    arm = r.arm["right"]
    assert arm.joint_names == ("j1", "j2", "j3", "j4", "j5", "j6")  # the chain's order, base to flange
    assert (arm.joints[0].lower_rad, arm.joints[0].upper_rad, arm.joints[0].velocity_rad_s) == (-3.0, 3.0, 2.0)
    assert arm.urdf_path == tmp_path / "user_arm.urdf"  # ${USER_ARM_DIR} expanded
    leap = r.hands["left"]
    assert leap.joint_names == tuple(str(i) for i in range(16)) and leap.mimics == ()
    assert leap.joints[1].upper_rad == 2.23 and leap.joints[1].velocity_rad_s == 8.48  # the URDF's


def test_limit_overrides_replace_the_urdfs(tmp_path: Path) -> None:
    path = user_robot(tmp_path, arm_fields="  limits: {j2: {lower_rad: -1.0, velocity_rad_s: 1.0}}\n")
    j2 = load_robot(path).arm["right"].joints[1]
    assert (j2.lower_rad, j2.upper_rad, j2.velocity_rad_s) == (-1.0, 3.0, 1.0)


def test_check_reports_joints_spheres_and_reach(tmp_path: Path) -> None:
    report = check(load_robot(user_robot(tmp_path)), spheres=False)
    assert [row["joint"] for row in report.parts["arm"]["joints"]] == ["j1", "j2", "j3", "j4", "j5", "j6"]
    assert report.parts["hand right"]["open_hand_ratio"] == pytest.approx(1.26, abs=0.05)
    assert len(report.reach) == 2 and all(len(r.reached) == 168 for r in report.reach)
    assert 0.0 <= report.reach_either <= 1.0
    glove = report.parts["hand right"]["glove"]  # the LEAP's four fingertips, the pinky motor unfed
    assert list(glove) == ["thumb", "index", "middle", "ring"] and glove["index"]["sensors"] == ["index_tip_head"]
    text = render(report)
    assert "j6" in text and "touch sensors: none" in text and "either" in text
    assert "glove motors <- sensors (calibrated by joints): thumb <- 1 (12, 13, 14, 15)" in text


def test_the_fitted_spheres_variant_is_the_project_robot_but_for_its_spheres() -> None:
    """The task suite's measurement of fitted spheres on the project's robot (benchmarks/robots):
    the same file but for the spheres, with the speed caps the project's robot gets by name."""
    from bunny.robots.description import XARM7_TELEOP_V_MAX_RAD_S

    fitted = load_robot(Path(__file__).parents[1] / "benchmarks/robots/xarm7_ability_fitted.yaml")
    project = load_robot("xarm7-ability")
    assert fitted.builtin and not fitted.placed_spheres and project.placed_spheres
    assert [j.velocity_rad_s for j in fitted.arm["right"].joints] == list(XARM7_TELEOP_V_MAX_RAD_S)
    assert all(j.velocity_rad_s == 6.0 for s in ("left", "right") for j in fitted.hands[s].joints)
    same = {"arm", "hands", "mount", "placement"}
    a, b = fitted.spec.model_dump(include=same), project.spec.model_dump(include=same)
    for dump in (a, b):
        dump["arm"].pop("limits")
        for h in dump["hands"].values():
            h.pop("limits")
    assert a == b


def test_the_shipped_robots_reach_the_task_area() -> None:
    """The project's robot, as placed, reaches (nearly) all of the task suite's area between its arms."""
    report = check(load_robot("xarm7-ability"), spheres=False)
    assert report.reach_either >= 0.95 and not report.warnings
    assert all(r.share > 0.6 for r in report.reach)


def test_mimic_joints_come_from_the_urdf_and_are_not_commanded(tmp_path: Path) -> None:
    text = (LEAP_DIR / "leap_hand_right.urdf").read_text()
    # The LEAP hand with its fingertip joint coupled to the one before it (as a linkage would).
    text = text.replace('<joint name="3" type="revolute">', '<joint name="3" type="revolute">'
                        '<mimic joint="2" multiplier="0.5" offset="0.1"/>')
    hand_urdf = tmp_path / "leap_coupled.urdf"
    hand_urdf.write_text(text.replace('filename="meshes/', f'filename="{LEAP_DIR}/meshes/'))
    r = load_robot(user_robot(tmp_path, hand_right={"urdf": str(hand_urdf)}))
    hand = r.hands["right"]
    assert "3" not in hand.joint_names and len(hand.joint_names) == 15
    (m,) = hand.mimics
    assert (m.joint, m.source, m.multiplier, m.offset_rad, m.law) == ("3", "2", 0.5, 0.1, "linear")


# ---------------------------------------------------------------------------- bad input

def test_a_missing_link_names_the_line_and_the_valid_links(tmp_path: Path) -> None:
    path = user_robot(tmp_path, hand_right={"fingertips": "[thumb_tip_head, pinky_tip_head]"})
    (p,) = problems(path)
    assert p.startswith(f"{path}:{line_of(path, 'pinky_tip_head')}: hands.right.fingertips[1]: ")
    assert "'pinky_tip_head' is not a link of the hand" in p and "index_tip_head" in p


def test_a_flange_that_is_not_a_link(tmp_path: Path) -> None:
    path = user_robot(tmp_path)
    path.write_text(path.read_text().replace("flange_link: tool0", "flange_link: tool_0"))
    (p,) = problems(path)
    assert f":{line_of(path, 'flange_link')}: arm.flange_link: 'tool_0' is not a link of user_arm.urdf" in p
    assert "tool0" in p


def test_a_urdf_that_does_not_parse(tmp_path: Path) -> None:
    path = user_robot(tmp_path, arm=serial_arm_urdf()[:-20])
    (p,) = problems(path)
    assert f":{line_of(path, 'user_arm.urdf')}: arm.urdf: " in p and "not a URDF" in p and "line" in p


def test_an_arm_that_is_not_serial(tmp_path: Path) -> None:
    (p,) = problems(user_robot(tmp_path, arm=serial_arm_urdf(branch=True)))
    assert "not a serial arm: movable joints off the base_link -> tool0 chain: camera_pan" in p


def test_an_arm_of_five_joints(tmp_path: Path) -> None:
    path = user_robot(tmp_path, arm=serial_arm_urdf(joints=5))
    ps = problems(path)
    assert any("has 5 movable joints" in p and "an arm has 6 or 7" in p for p in ps)
    assert any("arm.home_rad: has 6 values for 5 joints" in p for p in ps)


def test_joints_without_limits(tmp_path: Path) -> None:
    ps = problems(user_robot(tmp_path, arm=serial_arm_urdf(limits=False)))
    assert len(ps) == 12  # position and velocity, each of six joints
    assert "joint j1 (revolute, line" in ps[0] and "has no position limits: give lower_rad and upper_rad" in ps[0]


def test_an_empty_range_and_a_home_outside_it(tmp_path: Path) -> None:
    path = user_robot(tmp_path, arm_fields="  limits: {j2: {lower_rad: 1.0, upper_rad: 1.0}}\n")
    ps = problems(path)
    assert any(f":{line_of(path, 'j2:')}: arm.limits.j2: joint j2: empty range [1.0, 1.0] rad" in p for p in ps)
    assert any("arm.home_rad[1]: j2: 0.0 rad is outside [1.0, 1.0]" in p for p in ps)


def test_a_mimic_that_points_nowhere(tmp_path: Path) -> None:
    path = user_robot(tmp_path, hand_right={
        "joints": '["0", "1", "2", "4", "5", "6", "7", "8", "9", "10", "11", "12", "13", "14", "15"]',
        "mimic": "[{joint: '3', source: '16', multiplier: 1.0}]"})
    (p,) = problems(path)
    assert f":{line_of(path, 'mimic:')}: hands.right.mimic[0]: mimic 3 follows '16', which is not an actuated" in p


def test_a_wire_order_that_misses_a_joint(tmp_path: Path) -> None:
    (p,) = problems(user_robot(tmp_path, hand_right={"joints": '["0", "1"]'}))
    assert "hands.right.joints: must name the hand's actuated joints once each: 0, 1, 2" in p


def test_an_unknown_key_and_a_missing_side(tmp_path: Path) -> None:
    path = user_robot(tmp_path, top="gripper: robotiq\n")
    path.write_text(path.read_text().replace("  left: {xyz_m: [0.0, 0.4, 0.0]}\n", ""))
    ps = problems(path)
    assert any(f":{line_of(path, 'gripper')}: gripper: Extra inputs are not permitted" in p for p in ps)
    assert any(f":{line_of(path, 'placement:')}: placement: Value error, needs both sides; missing left" in p
               for p in ps)


def test_an_unset_variable_says_what_to_set(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = user_robot(tmp_path)
    monkeypatch.delenv("USER_ARM_DIR")
    (p,) = problems(path)
    assert f":{line_of(path, 'urdf: ${USER_ARM_DIR}')}: arm.urdf: " in p
    assert "environment variable USER_ARM_DIR is not set" in p


def test_not_yaml_and_not_a_robot(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("format: 1\nname: [unclosed\n")
    (p,) = problems(bad)
    assert p.startswith(f"{bad}:") and "not YAML" in p
    with pytest.raises(RobotFileError, match=r"no such robot file or shipped robot; shipped: .*xarm7-ability"):
        load_robot("ur10-shadow")


def test_urdf_tables_keep_lines() -> None:
    t = parse_urdf(serial_arm_urdf(), "user_arm.urdf")
    assert t.joint("j3").line == 2 + 8 + 3  # the header (2 lines), 8 links, then the joints in order
    assert t.path("base_link", "tool0") is not None and t.path("tool0", "base_link") is None


# ---------------------------------------------------------------------------- the command line

def test_bunny_robots_check_prints_the_robot_or_every_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                              ) -> None:
    good = user_robot(tmp_path)
    assert cli(["check", str(good), "--no-spheres", "--no-reach", "--json"]) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["name"] == "user-leap" and len(body["parts"]["hand left"]["joints"]) == 16
    good.write_text(good.read_text().replace("base_link: base\n", "base_link: palm\n"))
    assert cli(["check", str(good)]) == 1
    err = capsys.readouterr().err
    assert "hands.right.base_link: 'palm' is not a link" in err and "hands.left.base_link" in err
    assert "2 problem(s)" in err


def test_bunny_robots_list_shows_which_load(capsys: pytest.CaptureFixture[str]) -> None:
    assert set(shipped_robots()) == {"xarm7-ability", "ur5e-leap", "xarm7-inspire"}
    assert cli(["list"]) == 0
    out = capsys.readouterr().out
    assert "xarm7-ability    ok" in out


def test_the_shipped_leap_hand_is_its_makers_with_its_licence() -> None:
    assert "Permission is hereby granted" in (LEAP_DIR / "LICENSE.txt").read_text()
    for side in ("left", "right"):
        t = parse_urdf((LEAP_DIR / f"leap_hand_{side}.urdf").read_text(), side)
        assert sum(j.movable for j in t.joints) == 16


def test_a_service_that_does_not_read_robot_files_refuses_another_robot(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """Rather than run the xArm7 while told to run another robot, a service that knows only the
    project's robot exits 2 before anything starts (every shipped service now reads robot files)."""
    from bunny.service import Service, ServiceConfig, main
    from bunny_services.registry import SERVICES
    from bunny_services.tools.group import service_class

    class FixedRobot(Service[ServiceConfig]):
        name = "fixed-robot"
        config_model = ServiceConfig

    assert main(FixedRobot, ["--robot", str(user_robot(tmp_path)), "--print-config"]) == 2
    assert "fixed-robot runs the xarm7-ability robot only (it does not read robot files yet)" in \
        capsys.readouterr().err
    assert all(service_class(s.name).runs_any_robot for s in SERVICES if s.name != "router")


