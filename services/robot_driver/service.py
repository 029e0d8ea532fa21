"""Wiring: commands from the bus through the safety layer to the backend; states, touch and
applied commands back onto the bus; reset and emergency stop as requests."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from bunny import keys
from bunny.bus import Bus, Latest, Publisher, Received
from bunny.logs import RateLimiter
from bunny.loop import RateLoop
from bunny.messages import (
    SIDES,
    ArmJointCommand,
    BodyPose,
    CameraFrame,
    CommandReply,
    EmergencyStop,
    EmergencyStopRequest,
    HandJointCommand,
    JointState,
    ReleaseRequest,
    ResetRequest,
    SceneState,
    Side,
    TactileFrame,
)
from bunny.service import Service, main
from bunny.stat_names import RobotDriverGauge, clamped
from bunny_services.robot_driver.config import RobotDriverConfig
from bunny_services.robot_driver.drivers import base as drivers
from bunny_services.robot_driver.drivers.base import (
    Driver,
    SideState,
    SideTargets,
    hand_full_from_active,
)
from bunny_services.robot_driver.safety import GuardConfig, SafetyController

Measured = dict[Side, tuple[np.ndarray, np.ndarray]]


def measured(states: dict[Side, SideState]) -> Measured:
    return {s: (st.arm_q_rad, st.hand_active_q_rad) for s, st in states.items()}


class RobotDriver(Service[RobotDriverConfig]):
    """Applies arm and hand joint commands safely (MuJoCo or hardware); publishes joint states and touch."""

    name = "robot-driver"
    config_model = RobotDriverConfig
    runs_any_robot = True

    def __init__(self, config: RobotDriverConfig, bus: Bus) -> None:
        super().__init__(config, bus)
        self._connected = False  # close() disconnects only a driver that connected
        #: Since when a side's measurement has not been finite (None: it is).
        self._bad_since_s: dict[Side, float | None] = {}

    def start(self) -> None:
        cfg = self.config
        self._lock = threading.Lock()  # the control loop and the request handlers share driver + safety
        self._limiter = RateLimiter(period_s=1.0)
        self.driver: Driver = drivers.create(cfg.backend, cfg)
        self.sides: tuple[Side, ...] = tuple(s for s in SIDES if s in cfg.sides)
        self._camera_pubs: dict[str, Publisher[CameraFrame]] = {}
        self._camera_seq = 0
        if cfg.backend == "mujoco" and cfg.sim.cameras.enabled:
            self._camera_pubs = {n: self.bus.publisher(keys.CAMERA(name=n))
                                 for n in cfg.sim.cameras.names}
            self.driver.on_frame = self._on_frame  # type: ignore[attr-defined]
        self.driver.connect()
        self._connected = True
        margin = cfg.safety.limit_margin_rad
        limits = {s: (lim.arm.shrunk(margin), lim.hand.shrunk(margin)) for s, lim in self.driver.limits().items()}
        s = cfg.safety
        self.safety = SafetyController(limits, GuardConfig(s.command_timeout_s, s.soft_start_scale,
                                                           s.soft_start_tolerance_rad, s.clock_skew_s,
                                                           max_dt_s=1.0 / cfg.control_hz))
        self.safety.start(measured(self.driver.read_state()))
        # Commands wake the control loop: applied as they arrive, not up to a tick later.
        self._arrived: threading.Event | None = threading.Event() if cfg.apply_on_arrival else None
        self._arm_in: dict[Side, Latest[ArmJointCommand]] = {}
        self._hand_in: dict[Side, Latest[HandJointCommand]] = {}
        self._seen: dict[str, Received[Any] | None] = {}
        self._source_seq: dict[str, int] = {}
        self._pub_state: dict[Side, Publisher[JointState]] = {}
        self._pub_arm: dict[Side, Publisher[ArmJointCommand]] = {}
        self._pub_hand: dict[Side, Publisher[HandJointCommand]] = {}
        self._pub_touch: dict[Side, Publisher[TactileFrame]] = {}
        for side in self.sides:
            self._arm_in[side] = self.bus.latest(keys.ARM_COMMAND(side=side), wake=self._arrived)
            self._hand_in[side] = self.bus.latest(keys.HAND_COMMAND(side=side), wake=self._arrived)
            self._pub_state[side] = self.bus.publisher(keys.JOINT_STATE(side=side))
            self._pub_arm[side] = self.bus.publisher(keys.APPLIED_ARM(side=side))
            self._pub_hand[side] = self.bus.publisher(keys.APPLIED_HAND(side=side))
            self._pub_touch[side] = self.bus.publisher(keys.TACTILE(side=side))
        self._seq = {"state": 0, "touch": 0, "scene": 0}
        self._pub_scene: Publisher[SceneState] | None = None
        if hasattr(self.driver, "scene_state") and cfg.sim.scene_hz > 0:
            self._pub_scene = self.bus.publisher(keys.SIM_SCENE)
        self.bus.serve(keys.RESET_RPC, self._on_reset)
        self.bus.serve(keys.ESTOP_RPC, self._on_estop)
        self.bus.serve(keys.RELEASE_RPC, self._on_release)
        self.bus.subscribe(keys.ESTOP, self._on_published_estop)

    # ------------------------------------------------------------------ the control loop
    def run(self, stop: threading.Event) -> None:
        cfg = self.config
        loop = RateLoop(cfg.control_hz)
        self.loops["control"] = loop
        state_every = max(1, round(cfg.control_hz / cfg.state_hz))
        touch_every = max(1, round(cfg.control_hz / cfg.tactile_hz))
        scene_every = max(1, round(cfg.control_hz / cfg.sim.scene_hz)) if self._pub_scene else 0
        tick, last_s = 0, None
        parts = {f"{side}/{part}" for side in self.sides for part in ("arm", "hand")}
        sent_since_tick: set[str] = set()  # parts whose applied target went out on arrival since the last state tick
        try:
            while loop.wait(stop, wake=self._arrived):
                now_s = time.monotonic()
                woken = loop.woken  # early, for a command: apply it; states wait for the tick
                arrived = self._receive_commands()  # decoded outside the lock the e-stop needs
                with self._lock:
                    new_command = self._take_commands(arrived, now_s)  # which side/part got a new command
                    if woken and not new_command:
                        continue  # nothing new was accepted (a duplicate or a rejection)
                    dt_s = 1.0 / cfg.control_hz if last_s is None else now_s - last_s
                    last_s = now_s
                    applied = self.safety.tick(now_s, dt_s)
                    self.driver.apply({s: SideTargets(*applied[s]) for s in self.sides})
                    publish_state = not woken and tick % state_every == 0
                    publish_touch = not woken and tick % touch_every == 0
                    states = self.driver.read_state() if (publish_state or publish_touch) else None
                # A newly applied command goes out at once (its stamp is when it reached the
                # motors). At a state tick, a part's applied target goes out only if none did on
                # arrival since the last tick: each stream at ~state_hz, not state_hz plus the
                # command rate (at 90 Hz commands, half the driver's messages).
                if publish_state:
                    self._publish_applied(applied, time.time_ns(), new_command | (parts - sent_since_tick))
                    sent_since_tick = set()
                elif new_command:
                    self._publish_applied(applied, time.time_ns(), new_command)
                    sent_since_tick |= new_command
                if woken:
                    continue
                if states is not None:
                    self._publish(self._finite(states, now_s), publish_state, publish_touch)
                if self._pub_scene is not None and tick % scene_every == 0:
                    self._publish_scene(self._pub_scene)
                tick += 1
        finally:
            self._emergency_stop("service stopping")

    def _receive_commands(self) -> dict[str, Received[ArmJointCommand] | Received[HandJointCommand] | None]:
        """The newest command of every ``side/part``, decoded (this is where decoding happens)."""
        out: dict[str, Received[ArmJointCommand] | Received[HandJointCommand] | None] = {}
        for side in self.sides:
            out[f"{side}/arm"] = self._arm_in[side].get()
            out[f"{side}/hand"] = self._hand_in[side].get()
        return out

    def _take_commands(self, arrived: dict[str, Received[ArmJointCommand] | Received[HandJointCommand] | None],
                       now_s: float) -> set[str]:
        """Feed new commands to the safety layer; the ``side/part`` keys of those accepted."""
        accepted: set[str] = set()
        for side in self.sides:
            for part, guard in (("arm", self.safety.sides[side].arm), ("hand", self.safety.sides[side].hand)):
                key = f"{side}/{part}"
                received = arrived[key]
                if received is None or received is self._seen.get(key):
                    continue
                self._seen[key] = received
                msg = received.msg
                q = msg.q_rad if isinstance(msg, ArmJointCommand) else msg.q_active_rad
                now_ns = time.time_ns()
                waited_s = max(0.0, (now_ns - received.received_ns) * 1e-9)  # since it arrived
                reason = "side_mismatch" if msg.side != side else guard.command(
                    q, now_s - waited_s, stamp_ns=msg.stamp_ns, stamp_age_s=(now_ns - msg.stamp_ns) * 1e-9,
                    plan_stamp_ns=msg.plan_stamp_ns or None)
                if reason is not None:
                    self._rejected(key, reason)
                else:
                    self._source_seq[key] = msg.source_seq
                    accepted.add(key)
        return accepted

    def _rejected(self, key: str, reason: str) -> None:
        name = f"rejected/{key}/{reason}"
        self.counters.inc(name)
        ok, suppressed = self._limiter.allow(name)
        if ok and reason != "estopped":
            self.log.warning("command rejected: %s (%s), %d more suppressed", key, reason, suppressed)

    def _publish_applied(self, applied: Measured, stamp_ns: int, only: set[str]) -> None:
        """The applied targets of ``only`` the ``side/part`` keys named."""
        for side in self.sides:
            arm_q, hand_q = applied[side]
            if f"{side}/arm" in only:
                self._pub_arm[side].put(ArmJointCommand(side=side, stamp_ns=stamp_ns, q_rad=arm_q,
                                                        source_seq=self._source_seq.get(f"{side}/arm", -1)))
            if f"{side}/hand" in only:
                self._pub_hand[side].put(HandJointCommand(side=side, stamp_ns=stamp_ns, q_active_rad=hand_q,
                                                          q_full_rad=hand_full_from_active(hand_q),
                                                          source_seq=self._source_seq.get(f"{side}/hand", -1)))

    def _finite(self, states: dict[Side, SideState], now_s: float) -> dict[Side, SideState]:
        """The sides whose measurements are finite. Another side's are counted and never
        forwarded; one that stays so past the command timeout stops the robot (its guards then
        hold their last applied targets)."""
        out = {}
        for side, st in states.items():
            if all(np.all(np.isfinite(a)) for a in (st.arm_q_rad, st.arm_dq_rad_s, st.arm_effort_nm,
                                                     st.hand_q_rad, st.hand_dq_rad_s, st.hand_effort)):
                self._bad_since_s[side] = None
                out[side] = st
                continue
            self.counters.inc(f"measured/not_finite/{side}")
            since = self._bad_since_s.get(side)
            if since is None:
                self._bad_since_s[side] = now_s
                self.log.error("%s: a measurement is not finite: not published", side)
            elif now_s - since > self.config.safety.command_timeout_s and not self.safety.estopped:
                self._emergency_stop(f"the {side} side's measurements are not finite")
        return out

    def _publish(self, states: dict[Side, SideState], state: bool, touch: bool) -> None:
        stamp_ns = time.time_ns()
        for side, st in states.items():
            if state:
                self._pub_state[side].put(JointState(
                    side=side, stamp_ns=stamp_ns, seq=self._seq["state"],
                    arm_q_rad=st.arm_q_rad, arm_dq_rad_s=st.arm_dq_rad_s, arm_effort_nm=st.arm_effort_nm,
                    hand_q_rad=st.hand_q_rad, hand_dq_rad_s=st.hand_dq_rad_s, hand_effort=st.hand_effort))
            if touch and st.fsr_counts is not None:
                self._pub_touch[side].put(TactileFrame(side=side, stamp_ns=stamp_ns, seq=self._seq["touch"],
                                                       fsr_counts=st.fsr_counts))
        if state:
            self._seq["state"] += 1
        if touch:
            self._seq["touch"] += 1
        ok = len(states) == len(self.sides) and all(st.hand_ok for st in states.values()) and not self.safety.estopped
        self.state = "running" if ok else "degraded"

    def _publish_scene(self, pub: Publisher[SceneState]) -> None:
        sim_t, names, T = self.driver.scene_state()  # type: ignore[attr-defined]
        bodies = [BodyPose(name=n, T_world_body=T[i]) for i, n in enumerate(names)]
        pub.put(SceneState(stamp_ns=time.time_ns(), seq=self._seq["scene"], sim_time_s=sim_t,
                                       bodies=bodies))
        self._seq["scene"] += 1

    # ------------------------------------------------------------------ requests
    def _on_estop(self, req: EmergencyStopRequest) -> CommandReply:
        if req.release:  # never on the key everyone may use: the secure variant lets all stop, few release
            return CommandReply(ok=False, detail=f"not released: a release is its own request, "
                                                 f"{keys.RELEASE_RPC.key} (bunny release)")
        self._emergency_stop(req.reason)
        return CommandReply(ok=True, detail="stopped: holding; bunny release to resume")

    def _on_release(self, req: ReleaseRequest) -> CommandReply:
        with self._lock:
            m = measured(self.driver.read_state())
            if not all(np.all(np.isfinite(a)) and np.all(np.isfinite(h)) for a, h in m.values()):
                return CommandReply(ok=False, detail="not released: a measured position is not finite")
            self.driver.release()
            self.safety.release(m)
        self.log.warning("emergency stop released: %s", req.reason)
        self.counters.inc("estop/released")
        return CommandReply(ok=True, detail="released: soft start to the next command")

    def _on_published_estop(self, r: Received[EmergencyStop]) -> None:
        self.counters.inc("estop/published")
        self._emergency_stop(f"published: {r.msg.reason}")

    def _emergency_stop(self, reason: str) -> None:
        if not self._connected:
            return
        with self._lock:
            self.driver.stop()
            self.safety.estop(measured(self.driver.read_state()))
        self.counters.inc("estop")
        self.state = "degraded"
        self.log.warning("emergency stop: %s", reason)

    def _on_reset(self, req: ResetRequest) -> CommandReply:
        if not self.driver.can_reset:
            return CommandReply(ok=False, detail=f"backend {self.config.backend} cannot reset (simulation only)")
        with self._lock:
            layout = None if req.layout is None else {p.name: (p.pos_m, p.quat_wxyz) for p in req.layout}
            try:
                self.driver.reset(req.seed, layout)
            except ValueError as exc:  # an invalid layout: nothing was reset
                return CommandReply(ok=False, detail=str(exc))
            m = measured(self.driver.read_state())
            self.safety.estop(m) if self.safety.estopped else self.safety.start(m)
        self.counters.inc("reset")
        how = f"seed {req.seed}" if req.layout is None else f"a layout of {len(req.layout)} objects"
        return CommandReply(ok=True, detail=f"reset, objects from {how}")

    def _on_frame(self, camera: str, stamp_ns: int, jpeg: bytes, width_px: int, height_px: int) -> None:
        self._camera_pubs[camera].put(CameraFrame(camera=camera, stamp_ns=stamp_ns, seq=self._camera_seq,
                                                  encoding="jpeg", width_px=width_px, height_px=height_px, data=jpeg))
        self._camera_seq += 1

    # ------------------------------------------------------------------ health
    def gauges(self) -> dict[str, float]:
        g = dict(self.driver.gauges())
        g[RobotDriverGauge.ESTOPPED.value] = float(self.safety.estopped)
        g |= {clamped(side, part, reason): float(n) for (side, part, reason), n in self.safety.clamped().items()}
        for side, guards in self.safety.sides.items():
            g[f"{side}/arm/holding"] = float(guards.arm.mode in ("holding", "idle", "estopped"))
        return g

    def close(self) -> None:
        if self._connected:
            self._connected = False
            self.driver.disconnect()


def cli(argv: list[str] | None = None) -> int:
    return main(RobotDriver, argv)
