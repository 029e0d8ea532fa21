"""The simulated task suite: reproducible layouts, a watching operator, success checks, ``bunny eval``."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from robot_files import xarm7_leap
from test_robot_driver_sim import contacts_of, solve_ik

from bunny.frames import world_wrist_from_avp_anchor
from bunny.human_hand import THUMB
from bunny.messages import SIDES
from bunny.robots import R_HANDBASE_EE
from bunny.robots.robotfile import load_robot
from bunny.workcell import BIN_HALF_M, HAND_FRICTION, OBJECTS, TOY, full_layout
from bunny_services.robot_driver.config import RobotDriverConfig
from bunny_services.robot_driver.drivers.base import SideTargets
from bunny_services.robot_driver.drivers.mujoco_sim import MujocoSim
from bunny_services.tools.eval.operator import R_PALM_IN, REST, ScriptedOperator, World
from bunny_services.tools.eval.suite import (
    CUP_GRASP_M,
    CUP_HALF_HEIGHT_M,
    GRIP,
    HOLD_BIN_M,
    POUR_TILT_RAD,
    TASKS,
    TOY_GRASP_M,
    TOY_HALF_HEIGHT_M,
    Grasp,
    Task,
)
from bunny_services.tools.visionpro_sim.scripts import PALM_DOWN

HOME_EE = {"left": np.array([0.30, 0.40, 0.50]), "right": np.array([0.30, -0.40, 0.50])}


def _pose(p: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if R is None else R
    T[:3, 3] = p
    return T


def _world(t: float, ee: dict[str, np.ndarray], layout: dict) -> World:
    bodies = {n: _pose(p) for n, (p, _q) in layout.items()}
    bodies |= {f"{s}_ee": ee[s] for s in SIDES}
    return World(t, bodies)


def test_layouts_are_reproducible_by_seed_on_the_table_and_apart() -> None:
    for task in TASKS.values():
        a, b, c = task.layout_for(3), task.layout_for(3), task.layout_for(4)
        assert all(np.array_equal(a[n][0], b[n][0]) for n in a)  # same seed, same scene
        assert any(not np.allclose(a[n][0], c[n][0]) for n in a)  # another seed moves something
        full_layout(a)  # names the scene knows, unit quaternions
        for n, (p, q) in a.items():
            assert 0.3 < p[0] < 1.0 and abs(p[1]) < 0.5 and p[2] >= 0, (task.name, n, p)
            assert abs(np.linalg.norm(q) - 1) < 1e-9
        pts = [p[:2] for p, _ in a.values()]
        assert all(np.linalg.norm(x - y) > 0.12 for i, x in enumerate(pts) for y in pts[i + 1:])


def test_objects_a_layout_does_not_name_are_parked_off_the_table() -> None:
    layout = full_layout(TASKS["lift-box"].layout_for(0))
    assert set(layout) == {o.name for o in OBJECTS}
    for name, (p, _q) in layout.items():
        assert (p[2] < -0.5) == (name != "carton"), name


def _following_robot(task: Task, layout: dict, offset_m: dict[str, np.ndarray] | None = None,
                     ) -> Iterator[tuple[ScriptedOperator, dict[str, np.ndarray]]]:
    """Plays ``task`` to a robot whose ee follows the operator's wrist motion one to one since the
    engage pose (what arm-control does once engaged), ``offset_m`` added per side; yields the
    operator and the ee poses every 1/90 s until the script finishes (at most 60 s)."""
    op = ScriptedOperator(tremor_mm=0.0)
    ee = {s: _pose(HOME_EE[s]) for s in SIDES}
    op.observe(_world(0.0, ee, layout))
    op.at(0.0, 0.0)
    op.play(task.steps())
    t = 0.0
    while not op.finished.is_set() and t < 60:
        t += 1 / 90
        scene = op.at(t, 0.0)
        for s in SIDES:
            T_w = world_wrist_from_avp_anchor(scene.hand(s).T_avp_wrist, s)
            p = HOME_EE[s] + (T_w[:3, 3] - REST[s]) + (offset_m or {}).get(s, 0.0)
            ee[s] = _pose(p, T_w[:3, :3] @ PALM_DOWN.T)
        op.observe(_world(t, ee, layout))
        yield op, ee


def test_the_operator_moves_a_robot_that_follows_it_through_every_step_to_each_goal() -> None:
    """A robot that maps the operator's wrist motion one to one (what arm-control does once
    engaged) ends each step within tolerance of the step's goal, and the script finishes."""
    task = TASKS["pick-place"]
    layout = task.layout_for(0)
    errors = []
    for op, ee in _following_robot(task, layout):
        if op.step_name == "grasp":
            errors.append(np.linalg.norm(ee["right"][:3, 3] - (layout["toy"][0] + TOY_GRASP_M)))
    assert op.finished.is_set(), op.step_name
    assert [n for n, _ in op.step_log] == [s.name for s in task.steps()]
    assert errors and min(errors) < 0.01  # it got the hand to the grasp pose (sway and tremor aside)


def test_a_step_waits_for_the_sides_it_moves_not_for_a_hand_resting_off_its_goal() -> None:
    """In the pour the left hand holds the bin while the right reaches: a left hand resting a few
    centimetres off its goal (on the bin's rim, beyond what the operator's correction makes up) does not
    hold up the right's steps."""
    task = TASKS["pour"]
    for op, _ee in _following_robot(task, task.layout_for(0), {"left": np.array([0.0, 0.0, 0.07])}):
        if op.step_name == "grasp":  # (the left hand stays 7 cm up)
            break
    steps = {s.name: s for s in task.steps()}
    took = {a: tb - ta for (a, ta), (_, tb) in zip(op.step_log, op.step_log[1:], strict=False)}
    for name in ("reach", "descend"):  # the right's: the move, then a few ticks to within tolerance
        assert took[name] < steps[name].move_s + steps[name].hold_s + 0.5, (name, took[name])
    assert took["hold over"] > steps["hold over"].move_s + steps["hold over"].timeout_s  # the left's own step waits


def test_the_hand_comes_down_beside_the_toy_and_slides_in_sideways_palm_in_with_the_thumb_out() -> None:
    """The side grasp's approach: the operator turns palm in high above, comes down beside the toy
    (its fingers and swung-out thumb clear of the body) and only then slides in; the thumb is out of
    the palm before the fingers close, and the grasp closes fingers and bends the thumb together."""
    layout = TASKS["pick-place"].layout_for(0)
    toy = layout["toy"][0]
    w = _world(0.0, {s: _pose(HOME_EE[s]) for s in SIDES}, layout)
    steps = {s.name: s for s in TASKS["pick-place"].steps()}
    goals = {n: steps[n].goals(w)["right"] for n in ("reach", "descend", "approach", "grasp")}
    for g in goals.values():
        assert np.allclose(g.R, R_PALM_IN["right"])
    top = toy[2] + TOY_HALF_HEIGHT_M
    assert goals["reach"].p_m[2] - 0.05 > top  # the palm's lower edge above the head while it turns
    aside = goals["descend"].p_m - goals["approach"].p_m
    assert abs(aside[2]) < 1e-9 and aside[1] < -0.08  # down beside it, then in sideways at grasp height
    # the swung-out thumb reaches ~8.4 cm out of the palm: from the descend point it ends short of the toy
    assert goals["descend"].p_m[1] + 0.084 < toy[1] - TOY.body_radius_m
    assert np.allclose(goals["approach"].p_m, toy + TOY_GRASP_M)
    for n in ("reach", "descend", "approach"):  # fingers open, thumb abducted out of the palm
        assert np.all(goals[n].fingers[1:] < 0.05) and goals[n].fingers[THUMB, 1] > np.radians(80), n
    grip = goals["grasp"].fingers
    assert np.all(grip[1:, 0] > np.radians(30)) and grip[THUMB, 0] > np.radians(45)  # fingers and thumb close


def test_a_robot_files_grasp_places_the_hand_and_shapes_the_grip_per_hand(tmp_path: Path) -> None:
    """The project's robot file names no grasp and gets the Ability hand's; another hand's file moves
    the grasp pose (depth along the fingers, gap off the palm, height) and the operator's fingers,
    and the success check knows where that hand holds the toy."""
    assert np.allclose(Grasp.of(load_robot("xarm7-ability")).toy_m, TOY_GRASP_M)
    assert np.allclose(Grasp.of(load_robot("xarm7-ability")).grip, GRIP)
    import yaml

    path = xarm7_leap(tmp_path)
    data = yaml.safe_load(path.read_text())
    data["hands"]["right"]["grasp"] = {"depth_m": 0.115, "palm_gap_m": 0.039, "height_m": 0.08, "approach_m": 0.06,
                                       "approach_thumb_deg": [0, 0, 0, 0]}
    path.write_text(yaml.safe_dump(data))
    leap = Grasp.of(load_robot(path))
    assert np.all(leap.approach[THUMB] == 0.0)  # its thumb comes in the palm's plane
    assert np.allclose(leap.grip, GRIP)  # what the file leaves out is the default
    layout = TASKS["pick-place"].layout_for(0)
    toy = layout["toy"][0]
    w = _world(0.0, {s: _pose(HOME_EE[s]) for s in SIDES}, layout)
    steps = {s.name: s for s in TASKS["pick-place"].steps(leap)}
    at = steps["approach"].goals(w)["right"]
    assert np.allclose(at.p_m - toy, [-0.115, -(TOY.body_radius_m + 0.039), 0.08 - TOY_HALF_HEIGHT_M])
    assert np.allclose(steps["descend"].goals(w)["right"].p_m - at.p_m, [-0.02, -0.06, 0.0])
    bin_p = layout["bin"][0]
    inside = {**layout, "toy": (bin_p + np.array([0.0, 0.0, 0.01 + TOY_HALF_HEIGHT_M]), layout["toy"][1])}
    held = {**{s: _pose(HOME_EE[s]) for s in SIDES}, "right": _pose(inside["toy"][0] + leap.toy_m)}
    start = _world(0.0, {s: _pose(HOME_EE[s]) for s in SIDES}, layout)
    assert not TASKS["pick-place"].success(_world(1.0, held, inside), start, leap)  # still in the LEAP hand
    let_go = {**held, "right": _pose(inside["toy"][0] + leap.toy_m + [0.0, -0.07, 0.0])}
    assert TASKS["pick-place"].success(_world(1.0, let_go, inside), start, leap)


def test_toy_in_bin_needs_the_toy_inside_resting_and_let_go() -> None:
    task = TASKS["pick-place"]
    layout = task.layout_for(0)
    bin_p = layout["bin"][0]
    far_ee = {s: _pose(HOME_EE[s]) for s in SIDES}
    inside = {**layout, "toy": (bin_p + np.array([0.0, 0.0, 0.01 + TOY_HALF_HEIGHT_M]), layout["toy"][1])}
    start = _world(0.0, far_ee, layout)
    assert task.success(_world(1.0, far_ee, inside), start)
    outside = {**layout, "toy": (bin_p + np.array([BIN_HALF_M + 0.05, 0.0, TOY_HALF_HEIGHT_M]), layout["toy"][1])}
    assert not task.success(_world(1.0, far_ee, outside), start)
    held_ee = {**far_ee, "right": _pose(inside["toy"][0] + TOY_GRASP_M)}
    assert not task.success(_world(1.0, held_ee, inside), start)  # still in the hand
    assert not task.success(start, start)


def test_pour_needs_the_cup_tipped_with_its_mouth_over_the_held_bin() -> None:
    task = TASKS["pour"]
    layout = task.layout_for(0)
    bin_p = layout["bin"][0]
    start_ee = {s: _pose(HOME_EE[s]) for s in SIDES}
    start = _world(0.0, start_ee, layout)
    held = {**start_ee, "left": _pose(bin_p + HOLD_BIN_M)}

    def world(mouth: np.ndarray, tilt_rad: float, ee: dict, bin_shift=(0.0, 0.0, 0.0)) -> World:
        """The cup tipped ``tilt_rad`` towards +y (its body z axis along its axis), mouth at ``mouth``."""
        R = np.array([[1.0, 0, 0], [0, np.cos(tilt_rad), -np.sin(tilt_rad)], [0, np.sin(tilt_rad), np.cos(tilt_rad)]]).T
        lay = {**layout, "bin": (bin_p + np.array(bin_shift), layout["bin"][1])}
        w = _world(1.0, ee, lay)
        w.bodies["cup"] = _pose(mouth - CUP_HALF_HEIGHT_M * R[:, 2], R)
        return w

    over = bin_p + np.array([0.0, 0.0, 0.11])
    assert task.success(world(over, np.radians(120), held), start)
    assert not task.success(world(over, np.radians(60), held), start)  # not tipped out
    assert not task.success(world(over + np.array([0, 0.15, 0]), np.radians(120), held), start)  # beside the bin
    assert not task.success(world(over, np.radians(120), start_ee), start)  # nobody holds the bin
    assert not task.success(world(over, np.radians(120), held, (0.05, 0, 0)), start)  # the bin slid away


def test_the_cup_is_stiff_and_the_side_grasp_holds_it_through_the_carry_and_the_pour() -> None:
    """The pour operator's grasp, without the pipeline: the side grasp closes on the cup, lifts it
    15 cm, carries it 35 cm and turns the hand over 120° about the fingers' axis; the cup stays
    where the grasp put it in the hand (no creep under its weight, no turning) and is tipped out."""
    sim = MujocoSim(RobotDriverConfig(sim={"realtime": False, "viewer": False}))
    sim.connect()
    try:
        m, d = sim.model, sim.data
        cup = m.geom("cup")
        assert 0.02 <= m.body("cup").mass[0] <= 0.2  # a plastic cup, a little in it
        assert cup.solimp[1] >= 0.99  # stiff
        assert cup.priority[0] > max(m.geom_priority[m.geom_bodyid != m.body("cup").id])  # its softness, not a mean
        p_cup = np.array([0.62, -0.25, CUP_HALF_HEIGHT_M])
        sim.reset(None, full_layout({"cup": (p_cup, np.array([1.0, 0, 0, 0]))}))
        R_ee = R_PALM_IN["right"]
        to_base = np.array(R_HANDBASE_EE).T  # the ee frame is the hand base turned by R_HANDBASE_EE
        grasp = p_cup + CUP_GRASP_M
        home = sim.home_q_rad.copy()
        left = SideTargets(home, np.zeros(6))
        thumb_out = np.array([0.1, 0.1, 0.1, 0.0, 0.0, -1.73])  # fingers open, thumb out of the palm
        grip = np.array([1.0, 0.95, 1.0, 1.14, 0.76, -1.74])  # what hand-retarget makes of GRIP
        q = home

        def go(p: np.ndarray, R: np.ndarray, hand_from: np.ndarray, hand_to: np.ndarray,
               duration_s: float) -> np.ndarray:
            q1 = solve_ik(m, "right", q, "right_base", p, R @ to_base)
            for a in np.linspace(0, 1, round(duration_s / 0.02)):
                a = a * a * (3 - 2 * a)
                sim.apply({"right": SideTargets(q + a * (q1 - q), hand_from + a * (hand_to - hand_from)),
                           "left": left})
                sim.advance(0.02)
            return q1

        def in_hand() -> tuple[np.ndarray, np.ndarray]:
            """The cup's centre and axis in the ee frame."""
            R = d.body("right_base").xmat.reshape(3, 3) @ np.array(R_HANDBASE_EE)
            return R.T @ (d.body("cup").xpos - d.body("right_base").xpos), R.T @ d.body("cup").xmat.reshape(3, 3)[:, 2]

        for offset in ([-0.02, -0.09, 0.12], [-0.02, -0.09, 0], [0, 0, 0]):  # beside it, down, slide in
            q = go(grasp + np.array(offset), R_ee, thumb_out, thumb_out, 1.0)
        q = go(grasp, R_ee, thumb_out, grip, 1.0)
        q = go(grasp + np.array([0, 0, 0.15]), R_ee, grip, grip, 1.5)
        p0, axis0 = in_hand()
        assert d.body("cup").xpos[2] > p_cup[2] + 0.13  # lifted
        assert {"right_base", "right_thumb_L2"} <= contacts_of(sim, "cup")  # between palm, thumb, fingers
        for c in d.contact[: d.ncon]:  # every contact of the cup is as stiff as the cup, and as grippy as the hand
            if cup.id in (c.geom1, c.geom2):
                np.testing.assert_allclose(c.solimp, cup.solimp)
                np.testing.assert_allclose(c.solref, cup.solref)
                assert c.friction[0] == HAND_FRICTION
        q = go(grasp + np.array([-0.12, 0.3, 0.15]), R_ee, grip, grip, 4.0)  # carry it 32 cm
        sim.advance(1.0)
        p1, axis1 = in_hand()
        # (with MuJoCo's default contact softness: moved 40 mm in the hand and turned 19°, then fell out)
        assert np.linalg.norm(p1 - p0) < 0.005, (p0, p1)  # measured 2 mm
        assert axis1 @ axis0 > np.cos(np.radians(5))
        c, s = np.cos(-POUR_TILT_RAD), np.sin(-POUR_TILT_RAD)
        turned = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]]) @ R_ee
        q = go(grasp + np.array([-0.12, 0.3, 0.2]), turned, grip, grip, 2.5)  # pour
        sim.advance(1.5)
        p2, axis2 = in_hand()
        tilt = np.degrees(np.arccos(d.body("cup").xmat.reshape(3, 3)[2, 2]))
        assert tilt > 95, tilt  # tipped out
        assert np.linalg.norm(p2 - p0) < 0.008 and axis2 @ axis0 > np.cos(np.radians(5)), (p0, p2)
    finally:
        sim.disconnect()


@pytest.mark.slow
def test_bunny_eval_runs_one_trial_through_the_pipeline_and_records_it(tmp_path: Path) -> None:
    """The fast subset of the suite: one trial of one task, every service a process."""
    out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "eval", "--tasks", "lift-box", "--trials", "1",
                          "--systems", "ours", "--no-codegen", "--json", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    (trial,) = result["trials"]
    assert trial["task"] == "lift-box" and trial["seed"] == 0
    assert [s for s, _t in trial["steps"]] == [s.name for s in TASKS["lift-box"].steps()]  # played to the end
    assert trial["ep_len"] > 0 and trial["duration_s"] > 5
    assert np.isfinite(trial["min_sphere_m"]) and trial["min_sphere_m"] > 0
    (row,) = result["tasks"]
    assert row["success"] == int(trial["success"]) and row["seeds"] == [0]
    with open(trial["recording"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic for c in summary.channels.values()}
    assert {"/bunny/sim/scene", "/bunny/vision/hands", "/bunny/robot/left/applied/arm"} <= topics


def test_set_for_adds_a_setting_on_top_of_each_systems_own(tmp_path: Path) -> None:
    """``bunny eval --set-for``: compare one setting side by side; the system's own settings stay
    and the added one comes after them (the last of a key wins)."""
    from bunny_services.tools.eval.evaluate import Pipeline, parse_sets

    sets = parse_sets(["arm-control:safety.plan_speed_fraction=0.9"])
    for system in ("ours", "baseline"):
        pipe = Pipeline(system, tmp_path, codegen=False, extra_sets=sets)
        (arm,) = [c.spec.command for c in pipe.supervisor._children if c.spec.name == "arm-control"]
        values = [a for a in arm if a.startswith("safety.plan_speed_fraction=")]
        assert values[-1] == "safety.plan_speed_fraction=0.9"
        assert ("safety.plan_speed_fraction=1" in values) == (system == "baseline")  # its own, still there
        assert any(a == "solver.kind=dls" for a in arm) == (system == "baseline")
