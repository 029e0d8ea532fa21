"""MuJoCo backend (the default): the robot file's two arms and hands, a table with objects, touch sensors.

Physics runs in its own thread at the model's timestep (2 ms: 500 Hz) paced by the wall clock
(``sim.realtime``), or on demand through :meth:`MujocoSim.advance` (tests, benchmarks).
Position actuators hold the targets; the four-bar PIP coupling is the model's joint equality.
Touch sensors (MuJoCo ``<touch>``, normal force in N at each FSR site) become 12-bit counts
(:mod:`..touch`). Optional cameras render offscreen in a thread of their own.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable

import mujoco
import numpy as np

from bunny import workcell
from bunny.messages import SIDES, Side
from bunny.robots.mjscene import SceneNames
from bunny.robots.robotfile import Pose, Robot, load_robot

from .. import scene as scn
from ..config import RobotDriverConfig, SimConfig
from ..safety import JointLimits
from ..touch import FsrModel, FsrParams
from .base import Driver, DriverError, SideLimits, SideState, SideTargets, register, speed_caps

log = logging.getLogger("bunny.robot-driver.sim")

#: on_frame(camera, stamp_ns, jpeg, width_px, height_px)
FrameSink = Callable[[str, int, bytes, int, int], None]


class _SideIndex:
    """Addresses of one side's joints, actuators and sensors in the compiled scene (the robot file's
    wire order; a hand's state is all its joints, passive ones included)."""

    def __init__(self, model: mujoco.MjModel, names: SceneNames, side: Side) -> None:
        def joints(scene_joints: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
            js = [model.joint(n) for n in scene_joints]
            return (np.array([j.qposadr[0] for j in js]), np.array([j.dofadr[0] for j in js]))

        arm, hand, full = names.arm_joints[side], names.hand_joints[side], names.hand_full_joints[side]
        self.arm_qpos, self.arm_dof = joints(arm)
        self.hand_qpos, self.hand_dof = joints(full)
        self.active_in_full = np.array([full.index(n) for n in hand])
        self.arm_ctrl = np.array([model.actuator(n).id for n in arm])
        self.hand_ctrl = np.array([model.actuator(n).id for n in hand])
        self.arm_range = np.array([model.joint(n).range for n in arm])
        self.hand_range = np.array([model.joint(n).range for n in hand])
        sensors = [model.sensor(n) for n in names.touch_sensors[side]]
        if any(s.type[0] != mujoco.mjtSensor.mjSENS_TOUCH for s in sensors):
            raise DriverError("FSR sensors of the scene are not touch sensors")
        self.fsr_adr = np.array([s.adr[0] for s in sensors], dtype=int)


class MujocoSim(Driver):
    can_reset = True

    def __init__(self, config: RobotDriverConfig, *, on_frame: FrameSink | None = None) -> None:
        self.config = config
        self.sim: SimConfig = config.sim
        self.robot: Robot = load_robot(config.robot)
        #: Where a reset puts the arms: the config's, else the robot file's.
        self.home_q_rad = np.array(self.sim.home_q_rad if self.sim.home_q_rad is not None
                                   else self.robot.spec.arm.home_rad)
        self.on_frame = on_frame
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._fsr: dict[Side, FsrModel] = {}
        self._fsr_time_s = 0.0
        self._idx: dict[Side, _SideIndex] = {}
        # pacing statistics (physics thread)
        self.steps = 0
        self.dropped_steps = 0
        self._wall_t0: float | None = None
        self._sim_t0 = 0.0
        self.camera_error: str | None = None
        self.frames_rendered = 0

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> None:
        spec, names = scn.build_scene_spec(self.robot)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._idx = {s: _SideIndex(self.model, names, s) for s in SIDES}
        if len(self.home_q_rad) != len(self._idx["right"].arm_qpos):
            raise DriverError(f"sim.home_q_rad has {len(self.home_q_rad)} values for the "
                              f"{len(self._idx['right'].arm_qpos)} joints of the {self.robot.name} arm")
        # scene state: each object's body frame; each side's ee frame = its hand base, turned to the
        # operator's hand frame (x out of the palm, z towards the fingers)
        ee = {f"{s}_ee": names.hand_bodies[s][0] for s in SIDES}
        R_ee = {f"{s}_ee": Pose(rpy_rad=self.robot.spec.hands[s].operator_frame_rpy_rad).matrix()[:3, :3]
                for s in SIDES}
        scene_objects = [o.name for o in workcell.OBJECTS] + list(ee)
        self._scene_names = tuple(scene_objects)
        self._scene_bodies = np.array([self.model.body(ee.get(n, n)).id for n in scene_objects])
        self._scene_R_body_frame = np.stack([R_ee.get(n, np.eye(3)) for n in scene_objects])
        t = self.sim.touch
        self._fsr = {s: FsrModel(FsrParams(t.counts_per_newton, t.bias_counts_max, t.drift_counts_per_sqrt_s,
                                           t.noise_counts, t.seed + i), n=len(self._idx[s].fsr_adr))
                     for i, s in enumerate(SIDES)}
        self.reset(self.sim.object_seed)
        self._stop.clear()
        if self.sim.realtime:
            self._spawn(self._physics_loop, "sim-physics")
        if self.sim.cameras.enabled:
            self._spawn(self._camera_loop, "sim-cameras")
        if self.sim.viewer is True or (self.sim.viewer == "auto" and os.environ.get("DISPLAY")):
            self._spawn(self._viewer_loop, "sim-viewer")

    def disconnect(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    # ------------------------------------------------------------------ the interface
    def limits(self) -> dict[Side, SideLimits]:
        arm_v, hand_v = speed_caps(self.config, self.robot)
        out = {}
        for side in self.config.sides:
            i = self._idx[side]
            out[side] = SideLimits(
                JointLimits(i.arm_range[:, 0].copy(), i.arm_range[:, 1].copy(), arm_v),
                JointLimits(i.hand_range[:, 0].copy(), i.hand_range[:, 1].copy(), hand_v),
            )
        return out

    def read_state(self) -> dict[Side, SideState]:
        _, d = self._md()
        with self.lock:
            sim_t = float(d.time)
            qpos, qvel = d.qpos.copy(), d.qvel.copy()
            qfrc = d.qfrc_actuator.copy()  # actuator torque per dof (Nm)
            sens = d.sensordata.copy()
        dt = max(0.0, sim_t - self._fsr_time_s)
        self._fsr_time_s = sim_t
        out = {}
        for side in self.config.sides:
            i = self._idx[side]
            out[side] = SideState(
                arm_q_rad=qpos[i.arm_qpos], arm_dq_rad_s=qvel[i.arm_dof], arm_effort_nm=qfrc[i.arm_dof],
                hand_q_rad=qpos[i.hand_qpos], hand_dq_rad_s=qvel[i.hand_dof], hand_effort=qfrc[i.hand_dof],
                fsr_counts=self._fsr[side].counts(sens[i.fsr_adr], dt), hand_active_in_full=i.active_in_full,
            )
        return out

    def apply(self, targets: dict[Side, SideTargets]) -> None:
        _, d = self._md()
        with self.lock:
            for side, t in targets.items():
                i = self._idx[side]
                d.ctrl[i.arm_ctrl] = t.arm_q_rad
                d.ctrl[i.hand_ctrl] = t.hand_q_rad

    def stop(self) -> None:
        """Hold every joint where it is (both sides, whatever the config's sides)."""
        _, d = self._md()
        with self.lock:
            for i in self._idx.values():
                d.ctrl[i.arm_ctrl] = d.qpos[i.arm_qpos]
                d.ctrl[i.hand_ctrl] = np.clip(d.qpos[i.hand_qpos][i.active_in_full], i.hand_range[:, 0],
                                              i.hand_range[:, 1])

    def reset(self, seed: int | None, layout: workcell.Layout | None = None) -> None:
        """Robots to the home pose (hands open), objects placed from ``seed`` (None: nominal), or
        as ``layout`` says (objects it does not name are put away off the table).

        Raises:
            ValueError: an invalid layout (checked before anything changes).
        """
        m, d = self._md()
        poses = workcell.object_poses(seed) if layout is None else workcell.full_layout(layout)
        with self.lock:
            mujoco.mj_resetData(m, d)
            home = self.home_q_rad
            for i in self._idx.values():
                d.qpos[i.arm_qpos] = np.clip(home, i.arm_range[:, 0], i.arm_range[:, 1])
                d.ctrl[i.arm_ctrl] = d.qpos[i.arm_qpos]
                d.ctrl[i.hand_ctrl] = np.clip(0.0, i.hand_range[:, 0], i.hand_range[:, 1])
            scn.place_objects(m, d, poses)
            mujoco.mj_forward(m, d)
            self._fsr_time_s = 0.0
            self._sim_t0, self._wall_t0 = 0.0, None  # re-anchor real-time pacing

    def scene_state(self) -> tuple[float, tuple[str, ...], np.ndarray]:
        """(sim time s, names, (n, 4, 4) world poses) of the objects and both arms' ee frames."""
        _, d = self._md()
        with self.lock:
            sim_t = float(d.time)
            pos, mat = d.xpos[self._scene_bodies].copy(), d.xmat[self._scene_bodies].copy()
        T = np.tile(np.eye(4), (len(self._scene_bodies), 1, 1))
        T[:, :3, :3] = mat.reshape(-1, 3, 3) @ self._scene_R_body_frame
        T[:, :3, 3] = pos
        return sim_t, self._scene_names, T

    def gauges(self) -> dict[str, float]:
        g = {"sim/steps": float(self.steps), "sim/dropped_steps": float(self.dropped_steps),
             "sim/realtime_factor": self.realtime_factor()}
        if self.sim.cameras.enabled:
            g["sim/frames_rendered"] = float(self.frames_rendered)
        return g

    # ------------------------------------------------------------------ stepping
    def advance(self, duration_s: float) -> None:
        """Step the physics for ``duration_s`` of simulated time now (on-demand mode)."""
        m, d = self._md()
        n = max(1, round(duration_s / m.opt.timestep))
        with self.lock:
            for _ in range(n):
                mujoco.mj_step(m, d)
        self.steps += n

    @property
    def time_s(self) -> float:
        return float(self._md()[1].time)

    def realtime_factor(self) -> float:
        """Simulated time / wall time since the last (re)anchor of the physics thread."""
        if self._wall_t0 is None:
            return 0.0
        wall = time.monotonic() - self._wall_t0
        return (self.time_s - self._sim_t0) / wall if wall > 0 else 0.0

    def _physics_loop(self) -> None:
        m, d = self._md()
        dt = m.opt.timestep
        while not self._stop.is_set():
            now = time.monotonic()
            with self.lock:  # reset() re-anchors under the lock: read the anchor once per round
                if self._wall_t0 is None:
                    self._wall_t0, self._sim_t0 = now, float(d.time)
                n = int((self._sim_t0 + (now - self._wall_t0) - float(d.time)) / dt)  # steps behind the clock
                if n > self.sim.max_catchup_steps:  # stalled (debugger, overloaded machine): drop time
                    self.dropped_steps += n - self.sim.max_catchup_steps
                    self._sim_t0 -= (n - self.sim.max_catchup_steps) * dt
                    n = self.sim.max_catchup_steps
                wall_t0, sim_t0 = self._wall_t0, self._sim_t0
            if n > 0:
                with self.lock:
                    for _ in range(n):
                        mujoco.mj_step(m, d)
                self.steps += n
            # sleep to the next step's due time
            ahead = float(d.time) + dt - (sim_t0 + (time.monotonic() - wall_t0))
            if ahead > 0:
                self._stop.wait(ahead)

    def _camera_loop(self) -> None:
        from ..camera import CameraRenderer, RenderError, encode_jpeg

        c = self.sim.cameras
        m, d = self._md()
        try:
            renderer = CameraRenderer(m, c.width_px, c.height_px, c.gl)
        except RenderError as exc:
            self.camera_error = str(exc)
            log.error("cameras disabled: %s", exc)
            return
        try:
            period = 1.0 / c.rate_hz
            next_t = time.monotonic()
            while not self._stop.wait(max(0.0, next_t - time.monotonic())):
                next_t += period
                for name in c.names:
                    with self.lock:
                        renderer.update(d, name)
                        stamp_ns = time.time_ns()
                    jpeg = encode_jpeg(renderer.render(), c.jpeg_quality)
                    self.frames_rendered += 1
                    if self.on_frame is not None:
                        self.on_frame(name, stamp_ns, jpeg, c.width_px, c.height_px)
        finally:
            renderer.close()

    def _viewer_loop(self) -> None:
        try:
            import mujoco.viewer

            m, d = self._md()
            with mujoco.viewer.launch_passive(m, d) as viewer:
                while viewer.is_running() and not self._stop.wait(1 / 60):
                    with self.lock:
                        viewer.sync()
        except Exception as exc:  # no display after all: stay headless
            log.warning("viewer unavailable: %s", exc)

    def _md(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        if self.model is None or self.data is None:
            raise DriverError("simulation not connected")
        return self.model, self.data


@register("mujoco")
def _make(config: RobotDriverConfig) -> Driver:
    return MujocoSim(config)
