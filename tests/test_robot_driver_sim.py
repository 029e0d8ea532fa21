"""robot-driver MuJoCo backend: tracking, touch on a scripted grasp, watchdog hold and resume,
object placement and the offscreen cameras. Physics is stepped on demand (simulated time), the
safety layer in between as in the service."""

from __future__ import annotations

import io
import itertools

import mujoco
import numpy as np
import pytest

from bunny import workcell
from bunny.robots import ARM_JOINT_NAMES, R_HANDBASE_EE, build_mjcf, scene_names
from bunny_services.robot_driver import scene
from bunny_services.robot_driver.config import RobotDriverConfig
from bunny_services.robot_driver.drivers.base import SideTargets
from bunny_services.robot_driver.drivers.mujoco_sim import MujocoSim
from bunny_services.robot_driver.safety import GuardConfig, SafetyController
from bunny_services.robot_driver.service import measured

CONTROL_DT = 0.005
DIGITS = ("index", "middle", "ring", "pinky", "thumb")


@pytest.fixture
def sim() -> MujocoSim:
    s = MujocoSim(RobotDriverConfig(sim={"realtime": False, "viewer": False}))
    s.connect()
    yield s
    s.disconnect()


class Loop:
    """What the service's control loop does, in simulated time."""

    def __init__(self, sim: MujocoSim) -> None:
        self.sim = sim
        cfg = sim.config.safety
        lim = {s: (v.arm.shrunk(cfg.limit_margin_rad), v.hand.shrunk(cfg.limit_margin_rad))
               for s, v in sim.limits().items()}
        self.safety = SafetyController(lim, GuardConfig(cfg.command_timeout_s))
        self.safety.start(measured(sim.read_state()))
        self.applied: list[dict[str, tuple[np.ndarray, np.ndarray]]] = []

    def tick(self, arm: dict[str, np.ndarray] | None = None, hand: dict[str, np.ndarray] | None = None) -> None:
        now = self.sim.time_s
        for side, q in (arm or {}).items():
            self.safety.sides[side].arm.command(q, now)
        for side, q in (hand or {}).items():
            self.safety.sides[side].hand.command(q, now)
        applied = self.safety.tick(now, CONTROL_DT)
        self.sim.apply({s: SideTargets(*a) for s, a in applied.items()})
        self.applied.append(applied)
        self.sim.advance(CONTROL_DT)


def test_scene_has_both_arms_hands_objects_cameras_and_30_touch_sensors_per_hand(sim: MujocoSim) -> None:
    m = sim.model
    assert m.nu == 26 and m.ncam == 2 and m.opt.timestep <= 0.002  # physics >= 500 Hz
    for obj in ("box", "cup", "toy", "bin", "carton"):
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(obj).id and "ear" not in m.geom(g).name]
        assert geoms and all(m.geom_contype[g] == 1 and m.geom_conaffinity[g] == 1 for g in geoms)
    ears = [g for g in range(m.ngeom) if "toy_ear" in m.geom(g).name]
    assert ears and all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in ears)  # visual only
    touch = [i for i in range(m.nsensor) if m.sensor_type[i] == mujoco.mjtSensor.mjSENS_TOUCH]
    assert len(touch) == 60
    assert m.neq == 8  # the four-bar coupling of 4 fingers x 2 hands


def test_a_commanded_joint_trajectory_is_tracked_within_one_degree(sim: MujocoSim) -> None:
    loop = Loop(sim)
    home = sim.home_q_rad.copy()
    amp = np.array([0.3, 0.25, 0.3, 0.3, 0.4, 0.3, 0.5])
    hand_final = np.array([0.8, 0.6, 0.4, 0.2, 0.7, -0.9])
    for k in range(round(4.0 / CONTROL_DT)):
        t = k * CONTROL_DT
        a = min(t / 2.0, 1.0)  # slow ramp well under the speed caps, then hold
        loop.tick({s: home + a * amp for s in ("left", "right")}, {s: a * hand_final for s in ("left", "right")})
    for _ in range(round(1.0 / CONTROL_DT)):
        loop.tick({s: home + amp for s in ("left", "right")}, {s: hand_final for s in ("left", "right")})
    state = sim.read_state()
    for side in ("left", "right"):
        arm_err = np.degrees(np.abs(state[side].arm_q_rad - (home + amp)))
        hand_err = np.degrees(np.abs(state[side].hand_active_q_rad - hand_final))
        assert arm_err.max() <= 1.0, (side, arm_err)
        assert hand_err.max() <= 1.0, (side, hand_err)
        # the coupling: each PIP follows its MCP by the model's linear law (within the solver's softness)
        q = state[side].hand_q_rad
        for i in (2, 4, 6, 8):
            assert abs(q[i + 1] - 1.05851325 * q[i]) < 0.02


# ---------------------------------------------------------------------------- grasp
def solve_ik(model: mujoco.MjModel, side: str, q0: np.ndarray, body: str, p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Damped least squares on one arm for a body pose (test helper)."""
    d = mujoco.MjData(model)
    joints = [model.joint(n) for n in scene_names(side, ARM_JOINT_NAMES)]
    qadr = [j.qposadr[0] for j in joints]
    dadr = [j.dofadr[0] for j in joints]
    rng = np.array([j.range for j in joints])
    q, bid = np.array(q0, float), model.body(body).id
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _ in range(200):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        Rb = d.xmat[bid].reshape(3, 3)
        e = np.r_[p - d.xpos[bid], 0.5 * sum(np.cross(Rb[:, i], R[:, i]) for i in range(3))]
        if np.linalg.norm(e) < 1e-7:
            break
        mujoco.mj_jacBody(model, d, jp, jr, bid)
        J = np.r_[jp[:, dadr], jr[:, dadr]]
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e), rng[:, 0] + 0.02, rng[:, 1] - 0.02)
    assert np.linalg.norm(e) < 2e-3
    return q


def contacts_of(sim: MujocoSim, body: str) -> set[str]:
    m, d = sim.model, sim.data
    out = set()
    for c in d.contact[: d.ncon]:
        b1, b2 = m.body(m.geom_bodyid[c.geom1]).name, m.body(m.geom_bodyid[c.geom2]).name
        if body in (b1, b2):
            out.add(b2 if b1 == body else b1)
    return out


def test_a_scripted_grasp_of_the_box_gives_touch_on_the_fingers_that_touch_it_only(sim: MujocoSim) -> None:
    m, d = sim.model, sim.data
    box = d.body("box").xpos.copy()
    # Palm down over the box, fingers pointing forward (+x): hand x = -y, y = -z, z = +x (world).
    R = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])
    p_base = box - R @ np.array([-0.025, 0.039, 0.10])  # the box under the palm and index/middle
    home = sim.home_q_rad.copy()
    waypoints = [home]
    for dz in (0.3, 0.15, 0.06, 0.0):  # above the box, then straight down
        waypoints.append(solve_ik(m, "right", waypoints[-1], "right_base",
                                  p_base + np.array([-0.05 * (dz > 0), 0, dz]), R))
    left = SideTargets(home, np.zeros(6))
    before = sim.read_state()["right"].fsr_counts
    assert before.max() == 0
    for qa, qb in itertools.pairwise(waypoints):
        for a in np.linspace(0, 1, 40):
            sim.apply({"right": SideTargets(qa + a * (qb - qa), np.zeros(6)), "left": left})
            sim.advance(0.02)
    assert np.linalg.norm(d.body("box").xpos - box) < 0.005  # the approach did not knock it
    close = np.array([1.3, 1.3, 1.2, 1.2, 1.0, -0.5])  # all fingers close; the pinky misses the box
    for a in np.linspace(0, 1, 50):
        sim.apply({"right": SideTargets(waypoints[-1], a * close), "left": left})
        sim.advance(0.02)
    sim.advance(0.5)
    counts = sim.read_state()["right"].fsr_counts.reshape(5, 6)
    touching = contacts_of(sim, "box")
    per_digit = dict(zip(DIGITS, counts.max(axis=1), strict=True))
    assert max(per_digit["index"], per_digit["middle"]) > 100, (per_digit, touching)  # the box is under them
    assert "right_pinky_L2" not in touching and per_digit["pinky"] == 0, (per_digit, touching)
    for digit, c in per_digit.items():  # a reading only where that digit's distal link touches the box
        if c > 0:
            assert f"right_{digit}_L2" in touching, (digit, per_digit, touching)
    assert not any(b.startswith("right_") and b.endswith("L2") for b in contacts_of(sim, "world"))
    assert sim.read_state()["left"].fsr_counts.max() == 0  # the other hand touches nothing


def test_the_plush_toy_is_light_soft_and_a_side_grasp_lifts_it_and_holds_it_while_carried(sim: MujocoSim) -> None:
    """The pick-place operator's grasp, without the pipeline: the palm beside the toy's body,
    the thumb swung out behind it; fingers and thumb close together; lift 15 cm, carry 25 cm."""
    m, d = sim.model, sim.data
    toy_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("toy").id and m.geom_contype[g]]
    assert 0.05 <= m.body("toy").mass[0] <= 0.15  # a small plush, not a feather
    assert all(m.geom_solref[g][0] >= 0.01 and m.geom_condim[g] >= 4 for g in toy_geoms)  # soft, torsion
    p_toy = np.array([0.6, -0.25, workcell.TOY.half_height_m])
    sim.reset(None, workcell.full_layout({"toy": (p_toy, np.array([np.cos(0.35), 0, 0, np.sin(0.35)]))}))
    # ee: palm facing +y, fingers forward; the ee frame is the hand base turned by R_HANDBASE_EE
    R_ee = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    R_base = R_ee @ np.array(R_HANDBASE_EE).T
    grasp = p_toy + np.array([-0.112, -(workcell.TOY.body_radius_m + 0.017), 0.08 - p_toy[2]])
    home = sim.home_q_rad.copy()
    left = SideTargets(home, np.zeros(6))
    thumb_out = np.array([0.1, 0.1, 0.1, 0.0, 0.0, -1.73])  # fingers open, thumb out of the palm
    grip = np.array([1.0, 0.95, 1.0, 1.14, 0.76, -1.74])  # what hand-retarget makes of the operator's grip

    def go(p: np.ndarray, hand_from: np.ndarray, hand_to: np.ndarray, duration_s: float, q: np.ndarray) -> np.ndarray:
        q1 = solve_ik(m, "right", q, "right_base", p, R_base)
        for a in np.linspace(0, 1, round(duration_s / 0.02)):
            a = a * a * (3 - 2 * a)
            sim.apply({"right": SideTargets(q + a * (q1 - q), hand_from + a * (hand_to - hand_from)), "left": left})
            sim.advance(0.02)
        return q1

    q = home
    for offset in ([-0.02, -0.09, 0.06], [-0.02, -0.09, 0], [0, 0, 0]):  # beside it, down, slide in sideways
        q = go(grasp + np.array(offset), thumb_out, thumb_out, 1.0, q)
    sim.advance(0.3)
    assert np.linalg.norm(d.body("toy").xpos - p_toy) < 0.01  # the approach did not knock it
    q = go(grasp, thumb_out, grip, 1.0, q)
    q = go(grasp + np.array([0, 0, 0.15]), grip, grip, 1.5, q)
    q = go(grasp + np.array([-0.1, 0.25, 0.15]), grip, grip, 3.0, q)
    sim.advance(0.5)
    toy = d.body("toy").xpos
    ee = d.body("right_base").xpos
    assert toy[2] > p_toy[2] + 0.12, toy  # lifted and still up after the carry
    assert np.linalg.norm(toy - (ee - (grasp - p_toy))) < 0.05  # in the hand (closing moves it ~3 cm), no slip
    assert {"right_base", "right_thumb_L2"} <= contacts_of(sim, "toy")  # held between palm, thumb, fingers
    assert any(f"right_{f}_L2" in contacts_of(sim, "toy") for f in ("index", "middle", "ring", "pinky"))


def test_touch_zones_reach_past_the_distal_capsule_surface_once() -> None:
    spec = mujoco.MjSpec.from_string(build_mjcf("bimanual"))
    first = scene.fit_touch_zones(spec)
    again = scene.fit_touch_zones(spec)
    assert first >= 48 and again == 0  # idempotent: a second pass changes nothing


# ---------------------------------------------------------------------------- watchdog
def test_when_commands_stop_the_arms_hold_within_100_ms_and_resume_without_a_step(sim: MujocoSim) -> None:
    loop = Loop(sim)
    home = sim.home_q_rad.copy()
    sides = ("left", "right")
    for _ in range(round(2.0 / CONTROL_DT)):  # soft start to home + offset
        loop.tick({s: home + 0.1 for s in sides})
    t_move = sim.time_s
    while sim.time_s - t_move < 1.0:  # a moving stream: ~0.5 rad/s on every joint
        t = sim.time_s - t_move
        loop.tick({s: home + 0.1 + 0.5 * t for s in sides})
    t_stop = sim.time_s
    velocities, positions = [], []
    while sim.time_s - t_stop < 0.6:  # silence
        loop.tick()
        st = sim.read_state()
        velocities.append((sim.time_s - t_stop, max(np.abs(st[s].arm_dq_rad_s).max() for s in sides)))
        positions.append(np.r_[st["left"].arm_q_rad, st["right"].arm_q_rad])
    moving = velocities[0][1]
    after_100ms = max(v for t, v in velocities if t >= 0.1)
    after_200ms = max(v for t, v in velocities if t >= 0.2)
    assert moving > 0.3  # it was moving at ~0.5 rad/s
    assert after_100ms < 0.1 * moving and after_100ms < 0.05, after_100ms  # measured: 0.49 -> 0.035 rad/s
    assert after_200ms < 0.005, after_200ms  # and still within 200 ms
    drift = np.abs(positions[-1] - positions[round(0.2 / CONTROL_DT)]).max()
    assert drift < 1e-3  # no drift while holding
    assert all(g.arm.mode == "holding" for g in loop.safety.sides.values())
    # commands resume 0.8 rad away: the applied target ramps at the velocity cap
    n0 = len(loop.applied)
    v_max = sim.limits()["right"].arm.v_max_rad_s
    for _ in range(round(1.0 / CONTROL_DT)):
        loop.tick({s: home - 0.2 for s in sides})
        st = sim.read_state()
        for s in sides:
            # the servo lags, then overshoots the ramp by up to ~22 % (measured) for a moment
            assert np.all(np.abs(st[s].arm_dq_rad_s) <= np.minimum(v_max * 1.3, np.pi))
    applied = np.array([[a[s][0] for s in sides] for a in loop.applied[n0 - 1:]])
    steps = np.abs(np.diff(applied, axis=0))
    assert np.all(steps <= v_max * CONTROL_DT + 1e-9)
    assert steps.max() > 0.9 * v_max.min() * CONTROL_DT  # it did move, at the cap


# ---------------------------------------------------------------------------- reset, objects
def test_reset_places_objects_from_the_seed_on_the_table(sim: MujocoSim) -> None:
    sim.reset(seed=5)
    a = {n: sim.data.body(n).xpos.copy() for n in ("box", "cup", "toy", "bin", "carton")}
    sim.advance(0.5)  # they rest on the table (z = 0 top), not fall through or fly away
    for n, p in a.items():
        now = sim.data.body(n).xpos
        assert np.linalg.norm(now - p) < 0.01 and now[2] >= -1e-3, n
    sim.reset(seed=5)
    assert all(np.allclose(sim.data.body(n).xpos, p) for n, p in a.items())
    sim.reset(seed=6)
    assert not np.allclose(sim.data.body("box").xpos, a["box"])
    nominal = workcell.object_poses(None)["box"][0]
    sim.reset(None)
    assert np.allclose(sim.data.body("box").xpos, nominal)


def test_a_layout_places_the_objects_it_names_and_parks_the_others_off_the_table(sim: MujocoSim) -> None:
    q_yaw = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])
    on_table = [0.5, -0.2, workcell.TOY.half_height_m]
    sim.reset(seed=None, layout=workcell.full_layout({"toy": (np.array(on_table), 1.05 * q_yaw)}))
    sim.advance(0.3)
    assert np.linalg.norm(sim.data.body("toy").xpos - on_table) < 0.005  # it stands on its flat bottom
    assert np.allclose(sim.data.body("toy").xquat, q_yaw, atol=1e-3)  # normalised
    for name in ("box", "cup", "bin", "carton"):
        assert sim.data.body(name).xpos[2] < -0.5, name  # on the floor behind the robots
    with pytest.raises(ValueError):
        workcell.full_layout({"piano": (np.zeros(3), np.array([1.0, 0, 0, 0]))})
    with pytest.raises(ValueError):
        workcell.full_layout({"toy": (np.array([0.5, 0.0, np.nan]), np.array([1.0, 0, 0, 0]))})


def test_the_scene_state_gives_objects_and_the_ee_frames_arm_control_targets(sim: MujocoSim) -> None:
    from bunny_services.arm_control.kinematics import ArmKinematics, load_arm_model

    sim.reset(seed=1)
    _t, names, T = sim.scene_state()
    assert set(names) == {o.name for o in workcell.OBJECTS} | {"left_ee", "right_ee"} and T.shape == (len(names), 4, 4)
    assert np.allclose(T[names.index("box")][:3, 3], sim.data.body("box").xpos)
    for side in ("left", "right"):
        q = sim.read_state()[side].arm_q_rad
        assert np.allclose(T[names.index(f"{side}_ee")], ArmKinematics(load_arm_model(side)).T_world_ee(q), atol=1e-9)


# ---------------------------------------------------------------------------- cameras
def test_offscreen_cameras_render_front_and_top_views_as_jpeg(sim: MujocoSim) -> None:
    from PIL import Image

    from bunny_services.robot_driver.camera import CameraRenderer, RenderError, encode_jpeg

    try:
        renderer = CameraRenderer(sim.model, 160, 120, "egl")
    except RenderError as exc:
        try:
            renderer = CameraRenderer(sim.model, 160, 120, "osmesa")
        except RenderError:
            pytest.skip(f"no offscreen GL backend (EGL or OSMesa) on this machine: {exc}")
    try:
        images = {}
        for name in scene.CAMERA_NAMES:
            renderer.update(sim.data, name)
            rgb = renderer.render()
            assert rgb.shape == (120, 160, 3) and rgb.std() > 5  # a picture, not a blank frame
            jpeg = encode_jpeg(rgb, 80)
            assert jpeg[:2] == b"\xff\xd8"
            images[name] = np.asarray(Image.open(io.BytesIO(jpeg)))
        assert np.abs(images["front"].astype(int) - images["top"].astype(int)).mean() > 5  # two views
    finally:
        renderer.close()


def test_a_robot_file_robot_is_simulated_with_its_joints_sensors_and_limits(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The xArm7 with LEAP hands (its makers' URDFs): 7 arm and 16 hand joints in the robot file's
    wire order, a touch sensor per fingertip, the URDF's limits and velocities, tracked commands, the
    ee frame turned to the operator's axes. Nothing of the Ability hand is assumed."""
    from robot_files import xarm7_leap

    from bunny.robots.robotfile import Pose, load_robot

    path = xarm7_leap(tmp_path)
    robot = load_robot(path)
    sim = MujocoSim(RobotDriverConfig(robot=str(path), sim={"realtime": False, "viewer": False}))
    sim.connect()
    try:
        limits = sim.limits()["right"]
        leap = robot.hands["right"]
        np.testing.assert_allclose(limits.hand.lower_rad, leap.lower_rad)
        np.testing.assert_allclose(limits.hand.v_max_rad_s, [j.velocity_rad_s for j in leap.joints])  # the URDF's
        np.testing.assert_allclose(limits.arm.v_max_rad_s, [j.velocity_rad_s for j in robot.arm["right"].joints])
        st = sim.read_state()["left"]
        assert st.arm_q_rad.shape == (7,) and st.hand_q_rad.shape == (16,) and st.fsr_counts.shape == (4,)
        np.testing.assert_allclose(st.arm_q_rad, robot.spec.arm.home_rad, atol=1e-9)
        loop = Loop(sim)
        target = {s: np.clip(np.full(16, 0.6), h.lower_rad + 0.02, h.upper_rad - 0.02)  # (the left thumb mirrors)
                  for s, h in robot.hands.items()}
        arm_target = sim.home_q_rad + 0.1
        for _ in range(round(2.0 / CONTROL_DT)):
            loop.tick({s: arm_target for s in ("left", "right")}, target)
        for side, st in sim.read_state().items():
            np.testing.assert_allclose(st.arm_q_rad, arm_target, atol=np.radians(1))
            np.testing.assert_allclose(st.hand_q_rad, target[side], atol=0.05)  # no passive joints: full = actuated
        _, names, T = sim.scene_state()
        T_ee = T[names.index("right_ee")]
        base = sim.model.body("right_hand_base")
        R_op = Pose(rpy_rad=robot.spec.hands["right"].operator_frame_rpy_rad).matrix()[:3, :3]
        np.testing.assert_allclose(T_ee[:3, :3], sim.data.xmat[base.id].reshape(3, 3) @ R_op, atol=1e-9)
    finally:
        sim.disconnect()
