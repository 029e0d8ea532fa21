"""``bunny robots list`` and ``bunny robots check NAME_OR_FILE``: the robot files, and what one holds.

``check`` loads a robot file against its URDFs (every problem, with its line, exit 1), then
prints the joints and limits of the arm and hands, the mimic laws, fingertips, sensors and
retargeting vectors; the simulation scene (compiled, its servos holding home for 1 s); the
collision spheres fitted to the URDFs' collision geometry (:mod:`bunny.robots.spheregen`,
cached); and a reachability summary: of a grid over the workcell's task area (where the task
suite moves objects, 5-30 cm above the table), the share the hand's grasp centre (halfway from
its base to the open fingertips) reaches by position IK from each arm, as placed.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bunny.human_hand import joint_poses, open_hand
from bunny.messages import SIDES, Side
from bunny.workcell import TASK_AREA_M

from . import chain
from .robotfile import Part, Robot, RobotFileError, haptic_fingers, load_robot, shipped_robots
from .spheregen import FitSettings, SphereFitError, fit_part_cached, fit_settings

#: How far the IK may end from a grid point and still count it reached.
REACH_TOLERANCE_M = 0.01


@dataclass
class SphereSummary:
    part: str
    spheres: int
    links: int
    links_covered: int
    worst_gap_m: float
    cached: bool


@dataclass
class Reach:
    side: str
    reached: list[bool]  # per task-area point
    home_grasp_world_m: list[float]

    @property
    def share(self) -> float:
        return sum(self.reached) / len(self.reached) if self.reached else 0.0


@dataclass
class SceneSummary:
    """The simulation scene (:mod:`bunny.robots.mjscene`) after 1 s of its servos holding home."""

    nq: int
    actuators: int
    couplings: int
    touch_sensors: int
    stable: bool
    home_drift_rad: float  # the arms' largest joint error
    contacts: int  # robot contacts at home (with the table, the pedestal, the floor)


def scene_summary(robot: Robot, seconds: float = 1.0) -> SceneSummary:
    import mujoco

    from .mjscene import scene_spec

    spec, names = scene_spec(robot)
    model = spec.compile()
    data = mujoco.MjData(model)
    for side in SIDES:
        for joint, q in zip(names.arm_joints[side], robot.spec.arm.home_rad, strict=True):
            data.qpos[model.joint(joint).qposadr[0]] = q
            data.ctrl[model.actuator(joint).id] = q
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    stable = bool(np.all(np.isfinite(data.qpos)))
    drift = max(abs(data.qpos[model.joint(j).qposadr[0]] - q) for side in SIDES
                for j, q in zip(names.arm_joints[side], robot.spec.arm.home_rad, strict=True))
    return SceneSummary(model.nq, model.nu, model.neq, sum(len(v) for v in names.touch_sensors.values()), stable,
                        float(drift) if stable else float("inf"), int(data.ncon))


@dataclass
class CheckReport:
    name: str
    file: str
    parts: dict[str, dict[str, Any]] = field(default_factory=dict)
    spheres: list[SphereSummary] = field(default_factory=list)
    reach: list[Reach] = field(default_factory=list)
    reach_either: float = 0.0  # share of the task area that at least one arm reaches
    scene: SceneSummary | None = None
    warnings: list[str] = field(default_factory=list)


def task_area_grid() -> np.ndarray:
    """(168, 3) world points over the workcell's task area."""
    (x0, x1), (y0, y1), (z0, z1) = TASK_AREA_M
    return np.array([(x, y, z) for x in np.linspace(x0, x1, 6) for y in np.linspace(y0, y1, 7)
                     for z in np.linspace(z0, z1, 4)])


def _part_table(part: Part, home: list[float] | None = None) -> dict[str, Any]:
    rows = []
    for i, j in enumerate(part.joints):
        row = {"joint": j.name, "lower_rad": j.lower_rad, "upper_rad": j.upper_rad,
               "velocity_rad_s": j.velocity_rad_s}
        if home is not None:
            row["home_rad"] = home[i]
        rows.append(row)
    return {"urdf": part.urdf.source, "base_link": part.base_link, "tip_link": part.tip_link, "joints": rows,
            "mimic": [m.model_dump() for m in part.mimics]}


def _pinocchio(part: Part) -> Any:
    import pinocchio as pin

    return pin.buildModelFromXML(part.urdf.text)


def grasp_centre(robot: Robot, side: Side) -> np.ndarray:
    """Where the hand grasps, in its base frame: halfway from the base to its open fingertips' centroid."""
    import pinocchio as pin

    part = robot.hands[side]
    model = _pinocchio(part)
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.clip(pin.neutral(model), model.lowerPositionLimit,
                                                     model.upperPositionLimit))
    base = data.oMf[model.getFrameId(part.base_link)]
    tips = [base.actInv(data.oMf[model.getFrameId(t)]).translation for t in robot.spec.hands[side].fingertips]
    return np.asarray(np.mean(tips, axis=0) / 2)


def arm_reach(robot: Robot, side: Side, grid: np.ndarray, seeds: int = 4, iterations: int = 80,
              rng: np.random.Generator | None = None) -> Reach:
    """Position IK of the hand's grasp centre (damped least squares, joint limits clamped) for each point."""
    import pinocchio as pin

    part, spec = robot.arm[side], robot.spec
    model = _pinocchio(part)
    flange = model.getFrameId(part.tip_link)
    T_flange_grasp = pin.SE3(spec.mount[side].matrix()) * pin.SE3(np.eye(3), grasp_centre(robot, side))
    fr = model.frames[flange]
    hand = model.addFrame(pin.Frame("bunny_grasp_centre", fr.parentJoint, flange, fr.placement * T_flange_grasp,
                                    pin.FrameType.OP_FRAME))
    data = model.createData()
    T_world_root = chain.T_world_root(robot, side, model)  # (the placement is the base link's)
    R_wb, p_wb = T_world_root[:3, :3], T_world_root[:3, 3]
    idx = [model.idx_qs[model.getJointId(n)] for n in part.joint_names]
    lo, hi = part.lower_rad, part.upper_rad
    rng = rng if rng is not None else np.random.default_rng(0)

    def q_full(q: np.ndarray) -> np.ndarray:
        full = pin.neutral(model)
        full[idx] = q
        return full

    def hand_pos(q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(model, data, q_full(q))
        return np.asarray(R_wb @ data.oMf[hand].translation + p_wb)

    home = np.array(spec.arm.home_rad)
    starts = [home] + [rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi)) for _ in range(seeds - 1)]
    reached = []
    for target in grid:
        target_base = R_wb.T @ (target - p_wb)
        for q0 in starts:
            q = q0.copy()
            for _ in range(iterations):
                full = q_full(q)
                pin.computeJointJacobians(model, data, full)
                pin.framesForwardKinematics(model, data, full)
                err = target_base - data.oMf[hand].translation
                if np.linalg.norm(err) < REACH_TOLERANCE_M / 2:
                    break
                J = pin.getFrameJacobian(model, data, hand, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3, idx]
                q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), err), lo, hi)
            if np.linalg.norm(hand_pos(q) - target) < REACH_TOLERANCE_M:
                break
        reached.append(bool(np.linalg.norm(hand_pos(q) - target) < REACH_TOLERANCE_M))
    return Reach(side, reached, [round(float(v), 4) for v in hand_pos(home)])


def open_hand_ratio(robot: Robot, side: Side) -> float:
    """Mean robot / human length of the retargeting vectors, both hands open (robot at q = 0, clipped)."""
    import pinocchio as pin

    from bunny.frames import mano21

    part, spec = robot.hands[side], robot.spec.hands[side]
    model = _pinocchio(part)
    data = model.createData()
    q = np.clip(pin.neutral(model), model.lowerPositionLimit, model.upperPositionLimit)
    pin.framesForwardKinematics(model, data, q)
    human = mano21(joint_poses(open_hand(), side)[:, :3, 3])
    ratios = []
    for v in spec.vectors:
        at = {n: data.oMf[model.getFrameId(n)].translation for n in (v.robot_origin, v.robot_task)}
        robot_v = at[v.robot_task] - at[v.robot_origin]
        human_v = human[v.human_task] - human[v.human_origin]
        ratios.append(np.linalg.norm(robot_v) / max(float(np.linalg.norm(human_v)), 1e-9))
    return float(np.mean(ratios))


def _spheres(part: Part, label: str, settings: FitSettings) -> SphereSummary:
    spheres, fits, cached = fit_part_cached(part, settings)
    return SphereSummary(label, len(spheres), len(fits), sum(f.covered for f in fits),
                         max((f.worst_gap_m for f in fits), default=0.0), cached)


def check(robot: Robot, spheres: bool = True, reach: bool = True) -> CheckReport:
    spec = robot.spec
    out = CheckReport(spec.name, str(robot.file))
    out.parts["arm"] = _part_table(robot.arm["right"], spec.arm.home_rad)
    out.parts["arm"]["hardware"] = spec.arm.hardware
    for side in SIDES:
        table = _part_table(robot.hands[side])
        h = spec.hands[side]
        names, joints = h.sensor_names, robot.hands[side].full_joint_names
        glove = {f.finger: {"sensors": [names[i] for i in f.sensors], "joints": [joints[j] for j in f.joints]}
                 for f in haptic_fingers(robot, side)}
        table.update(fingertips=h.fingertips, touch_sensors=[s.name for s in h.touch_sensors],
                     vectors=[v.model_dump() for v in h.vectors], scale=h.scale, glove=glove, hardware=h.hardware)
        ratio = open_hand_ratio(robot, side)
        table["open_hand_ratio"] = round(ratio, 3)
        if not 0.67 <= h.scale / ratio <= 1.5:
            out.warnings.append(f"hands.{side}.scale {h.scale} is far from the open-hand length ratio "
                                f"robot/human {ratio:.2f}: the retargeted hand may not open or close fully")
        out.parts[f"hand {side}"] = table
    if spheres:
        settings = fit_settings(robot)
        parts = [("arm", robot.arm["right"])] + [(f"hand {s}", robot.hands[s]) for s in SIDES]
        for label, part in parts:
            try:
                out.spheres.append(_spheres(part, label, settings))
            except SphereFitError as exc:
                out.warnings.append(f"{label}: no collision spheres: {exc}")
    out.scene = scene_summary(robot)
    if not out.scene.stable or out.scene.home_drift_rad > 0.05:
        out.warnings.append("the simulated arms do not hold home (sim gains: raise damping, or kp for heavy links)")
    if out.scene.contacts:
        out.warnings.append(f"at home the robot touches the workcell ({out.scene.contacts} contacts): check home_rad, "
                            "placement and mount")
    if reach:
        grid = task_area_grid()
        out.reach = [arm_reach(robot, side, grid) for side in SIDES]
        out.reach_either = float(np.mean(np.any([r.reached for r in out.reach], axis=0)))
        if out.reach_either < 0.9:
            out.warnings.append(f"the arms reach {out.reach_either:.0%} of the task area between them: check the "
                                "placement and the mount")
    return out


def render(report: CheckReport) -> str:
    lines = [f"robot {report.name} ({report.file})"]
    for label, part in report.parts.items():
        lines.append(f"\n{label}: {part['urdf']}  base {part['base_link']}"
                     + (f" -> flange {part['tip_link']}" if part.get("tip_link") else "")
                     + f"  hardware {part.get('hardware') or 'none (simulation only)'}")
        lines.append(f"  {'joint':<28} {'lower':>8} {'upper':>8} {'vel':>6}" + ("   home" if label == "arm" else ""))
        for row in part["joints"]:
            home = f" {row['home_rad']:>7.3f}" if "home_rad" in row else ""
            lines.append(f"  {row['joint']:<28} {row['lower_rad']:>8.3f} {row['upper_rad']:>8.3f} "
                         f"{row['velocity_rad_s']:>6.2f}{home}")
        for m in part["mimic"]:
            sign = "-" if m["offset_rad"] < 0 else "+"
            law = "the Ability four-bar" if m["law"] == "ability_pip" else \
                f"{m['multiplier']:g} * q {sign} {abs(m['offset_rad']):g} rad"
            lines.append(f"  mimic {m['joint']} <- {m['source']}: {law}")
        if "fingertips" in part:
            sensors = part["touch_sensors"]
            lines.append(f"  fingertips: {', '.join(part['fingertips'])}")
            lines.append(f"  touch sensors: {len(sensors)}" if sensors else
                         "  touch sensors: none (in simulation the fingertips sense contact)")
            lines.append(f"  vectors: {len(part['vectors'])}, scale {part['scale']:g} "
                         f"(open-hand length ratio robot/human {part['open_hand_ratio']:.2f})")
            fed = ", ".join(f"{finger} <- {len(g['sensors'])} ({', '.join(g['joints'])})"
                            for finger, g in part["glove"].items())
            lines.append(f"  glove motors <- sensors (calibrated by joints): {fed or 'none'}")
    if report.spheres:
        lines.append("\ncollision spheres (fitted to the collision geometry):")
        for s in report.spheres:
            lines.append(f"  {s.part:<11} {s.spheres:>4} spheres on {s.links} links, {s.links_covered} covered, "
                         f"worst gap {1000 * s.worst_gap_m:.1f} mm{' (cached)' if s.cached else ''}")
    if (sc := report.scene) is not None:
        lines.append(f"\nsimulation: nq {sc.nq}, {sc.actuators} servos, {sc.couplings} couplings, "
                     f"{sc.touch_sensors} touch sensors; 1 s holding home: "
                     + (f"largest arm joint error {sc.home_drift_rad:.4f} rad, {sc.contacts} contacts"
                        if sc.stable else "DIVERGED"))
    if report.reach:
        lines.append(f"\nreach (the hand's grasp centre, position IK within {1000 * REACH_TOLERANCE_M:.0f} mm, "
                     "over the task area):")
        for r in report.reach:
            lines.append(f"  {r.side:<6} {sum(r.reached)}/{len(r.reached)} points ({r.share:.0%}); "
                         f"grasp centre at home {r.home_grasp_world_m} m (world)")
        lines.append(f"  either {report.reach_either:.0%}")
    for w in report.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines) + "\n"


def _list() -> int:
    for name, path in shipped_robots().items():
        try:
            robot = load_robot(path)
            state = f"ok  {robot.spec.description}"
        except RobotFileError as exc:
            state = f"needs setup: {exc.problems[0].message}"
        print(f"{name:<16} {state}")
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bunny robots", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the shipped robot files, and whether each one loads here")
    c = sub.add_parser("check", help="load a robot file and print what it holds, or every problem")
    c.add_argument("robot", help="a shipped robot's name or a robot file")
    c.add_argument("--no-spheres", action="store_true", help="skip the collision-sphere fit")
    c.add_argument("--no-reach", action="store_true", help="skip the reachability summary")
    c.add_argument("--json", action="store_true", help="the report as JSON")
    args = parser.parse_args(argv)
    if args.command == "list":
        return _list()
    try:
        robot = load_robot(args.robot)
    except RobotFileError as exc:
        for p in exc.problems:
            print(p, file=sys.stderr)
        print(f"{len(exc.problems)} problem(s)", file=sys.stderr)
        return 1
    report = check(robot, spheres=not args.no_spheres, reach=not args.no_reach)
    if args.json:
        body = asdict(report)
        for r, d in zip(report.reach, body["reach"], strict=True):
            d["share"] = r.share
        print(json.dumps(body, indent=2))
    else:
        print(render(report), end="")
    return 0
