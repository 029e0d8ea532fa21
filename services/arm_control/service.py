"""Wiring: hand-tracking frames (or a policy's joint targets) and joint states in, arm joint commands out,
init/clutch/source requests, the control source out.

The control source says who drives: ``teleop`` (the operator's wrists, the default) or ``policy``
(policy-runner's ``PolicyTarget``, through the same safety filter as a solved step). A source
request switches it; the operator's clutch, while a policy drives, takes over at once: the
policy's targets are ignored from then on and teleop resumes, re-anchored, from where the arms are.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Collection, Sequence

import numpy as np

from bunny import keys
from bunny.bus import Latest, Publisher
from bunny.messages import (
    SIDES,
    ArmInitRequest,
    ArmJointCommand,
    ClutchRequest,
    CommandReply,
    ControlSource,
    ControlSourceName,
    HandTrackingFrame,
    JointState,
    PolicyTarget,
    Side,
    SourceRequest,
)
from bunny.service import Service, main
from bunny.stat_names import ArmControlCounter as Count
from bunny.stat_names import ArmControlGauge as Gauge
from bunny.stat_names import per_side, safety_backoff_by
from bunny_services.arm_control.config import ArmControlConfig
from bunny_services.arm_control.controller import ArmController, ArmStep
from bunny_services.arm_control.teleop import TeleopMapper

OTHER: dict[Side, Side] = {"left": "right", "right": "left"}


class ArmControl(Service[ArmControlConfig]):
    """Operator wrist poses -> joint commands for both arms of the robot file (IK + collision + singularity)."""

    name = "arm-control"
    config_model = ArmControlConfig
    runs_any_robot = True

    def start(self) -> None:
        cfg = self.config
        self._lock = threading.Lock()
        self.controllers = {s: ArmController(s, cfg) for s in SIDES}  # builds/loads the solvers
        self.teleop = TeleopMapper(cfg.teleop)
        self.pubs: dict[Side, Publisher[ArmJointCommand]] = {
            s: self.bus.publisher(keys.ARM_COMMAND(side=s)) for s in SIDES}
        self._frame_arrived = threading.Event()  # wakes the loop: a frame is solved as it arrives
        self.frames: Latest[HandTrackingFrame] = self.bus.latest(keys.HAND_FRAMES, wake=self._frame_arrived)
        self.states: dict[Side, Latest[JointState]] = {
            s: self.bus.latest(keys.JOINT_STATE(side=s)) for s in SIDES}
        self.targets: dict[Side, Latest[PolicyTarget]] = {
            s: self.bus.latest(keys.POLICY_TARGET(side=s), wake=self._frame_arrived) for s in SIDES}
        self.source_pub = self.bus.publisher(keys.CONTROL_SOURCE)
        self.source: ControlSourceName = "teleop"
        self.policy_name, self._source_reason, self._source_changes = "", "start", 0
        self._last_source_pub_s = 0.0
        self._last_target_seq: dict[Side, int | None] = {s: None for s in SIDES}
        self._last_target_s: dict[Side, float] = {s: 0.0 for s in SIDES}
        self._policy_drove: set[Side] = set()  # the sides the driving policy has sent a target for
        self.bus.serve(keys.ARM_INIT_RPC, self._on_init)
        self.bus.serve(keys.CLUTCH_RPC, self._on_clutch)
        self.bus.serve(keys.SOURCE_RPC, self._on_source)
        self.q_cmd: dict[Side, np.ndarray | None] = {s: None for s in SIDES}
        self._last_cmd_s: dict[Side, float] = {s: 0.0 for s in SIDES}
        # Each command carries its tick's wall clock as its plan stamp: a step is bounded by
        # v_max over the time between ticks, so these stamps show the motion as planned (the
        # right arm's solve after the left's, or a slow solve, shortens only the send stamps).
        self._tick_s, self._tick_ns = 0.0, 0
        self._last_plan_ns: dict[Side, int] = {s: 0 for s in SIDES}
        self._last_seq: int | None = None
        self._last_frame_s = 0.0
        self._last_hold_s = 0.0
        self._solve_ms: dict[Side, deque[float]] = {s: deque(maxlen=512) for s in SIDES}
        self._last_step: dict[Side, ArmStep | None] = {s: None for s in SIDES}
        self._last_solved: dict[Side, ArmStep | None] = {s: None for s in SIDES}

    # -- requests (Zenoh threads)
    def _on_init(self, req: ArmInitRequest) -> CommandReply:
        with self._lock:
            self.teleop.request_init(req.mode, req.motion_scale)
        self.counters.inc("requests/init")
        return CommandReply(ok=True, detail=f"{req.mode}: hold both hands still for "
                                             f"{self.config.teleop.stable_hold_s:g} s to engage")

    def _on_clutch(self, req: ClutchRequest) -> CommandReply:
        with self._lock:
            took_over = self.source == "policy"
            if took_over:  # the operator takes over from the policy, at once
                self._set_source("teleop", "", "operator clutch")
                self.counters.inc("source/taken_over")
            state = self.teleop.set_clutch(req.engaged)
        self.counters.inc("requests/clutch")
        return CommandReply(ok=True, detail=f"{state} (taken over from the policy)" if took_over else state)

    def _on_source(self, req: SourceRequest) -> CommandReply:
        if req.source == "policy" and not req.policy:
            return CommandReply(ok=False, detail="source policy needs the policy's name")
        with self._lock:
            self._set_source(req.source, req.policy if req.source == "policy" else "", "request")
        self.counters.inc("requests/source")
        return CommandReply(ok=True, detail=f"{req.source}" + (f" ({req.policy})" if req.policy else ""))

    def _set_source(self, source: ControlSourceName, policy: str, reason: str) -> None:
        """(Under the lock.) A policy starts from where the arms are; teleop re-anchors where it left them."""
        if (source, policy) == (self.source, self.policy_name):
            return
        if source == "teleop":
            self.teleop.reanchor_all()
        else:
            self._last_target_seq = {s: t.msg.seq if (t := self.targets[s].get()) else None for s in SIDES}
            self._last_target_s = dict.fromkeys(SIDES, time.monotonic())
            self._policy_drove = set()
        self.source, self.policy_name, self._source_reason = source, policy, reason
        self._source_changes += 1
        self.log.info("control source: %s%s (%s)", source, f" {policy}" if policy else "", reason)
        self._publish_source()

    def _publish_source(self) -> None:
        self._last_source_pub_s = time.monotonic()
        self.source_pub.put(ControlSource(stamp_ns=time.time_ns(), source=self.source, policy=self.policy_name,
                                          reason=self._source_reason, changes=self._source_changes))

    # -- the loop
    def run(self, stop: threading.Event) -> None:
        from bunny.loop import RateLoop

        loop = RateLoop(self.config.loop_hz)
        self.loops["control"] = loop
        while loop.wait(stop, wake=self._frame_arrived):
            got = self.frames.get()
            now = self._tick_s = time.monotonic()
            self._tick_ns = time.time_ns()
            if now - self._last_source_pub_s >= 1.0:
                with self._lock:
                    self._publish_source()
            if self.source == "policy":
                if got is not None:
                    self._last_seq = got.msg.seq  # frames meanwhile are not followed, nor later replayed
                self._follow_policy(now)
                continue
            if got is not None and got.msg.seq != self._last_seq:
                self._last_seq = got.msg.seq
                age_s = (time.time_ns() - got.msg.capture_stamp_ns) * 1e-9
                if age_s > self.config.teleop.max_frame_age_s:
                    self.counters.inc("rejected/stale_frame")
                else:
                    self._last_frame_s = now
                    self._on_frame(got.msg, now)
                    # the measured states after the commands are out (decoding them took ~0.1 ms
                    # of every frame's latency before): a resync applies from the next frame
                    self._sync_states()
                    continue
            self._sync_states()
            if now - self._last_frame_s > self.config.teleop.stale_after_s and \
                    now - self._last_hold_s >= 1.0 / self.config.hold_publish_hz:
                self._last_hold_s = now
                self._publish_hold(-1)

    def _follow_policy(self, now: float) -> None:
        """Step each side towards its new policy target; hold a side while none comes for it (a
        one-handed policy drives one side: the other holds where it is)."""
        fresh: set[Side] = set()
        for s in SIDES:
            got = self.targets[s].get()
            if got is None or got.msg.seq == self._last_target_seq[s]:
                continue
            self._last_target_seq[s] = got.msg.seq
            target = got.msg
            age_s = (time.time_ns() - target.obs_stamp_ns) * 1e-9
            if age_s > self.config.policy.max_target_age_s:
                self.counters.inc(per_side(s, Count.STALE_POLICY_TARGET))
                continue
            q_prev, q_other = self.q_cmd[s], self.q_cmd[OTHER[s]]
            if q_prev is None or (q_other is None and self.config.require_other_arm):
                self.counters.inc("hold/no_joint_state")
                continue
            dt = now - self._last_cmd_s[s] if self._last_cmd_s[s] else self.config.safety.dt_s
            step = self.controllers[s].step_joints(q_prev, target.arm_q_rad, dt_s=dt, q_other=q_other)
            if step.notes and step.notes[0].startswith("target not"):
                self.counters.inc(per_side(s, Count.REJECTED_POLICY_TARGET))
            elif step.backoff < 1.0:
                self._count_backoff(s, step)
            if "clipped" in step.notes:
                self.counters.inc(per_side(s, Count.POLICY_CLIPPED))
            fresh.add(s)
            self._command(s, step, now, target.seq)
        self._sync_states()
        for s in fresh:
            self._last_target_s[s] = now
        self._policy_drove |= fresh
        stale = [s for s in SIDES if now - self._last_target_s[s] > self.config.policy.stale_after_s]
        if stale and now - self._last_hold_s >= 1.0 / self.config.hold_publish_hz:
            self._last_hold_s = now
            # a side it has never driven while the other runs is a one-handed policy's: held, not a fault
            undriven = {s for s in stale if s not in self._policy_drove and self._policy_drove}
            self._publish_hold(-1, stale, undriven)

    def _count_backoff(self, s: Side, step: ArmStep) -> None:
        """A step the safety filter shortened, and the check that refused the whole of it."""
        self.counters.inc(per_side(s, Count.SAFETY_BACKOFF))
        if step.refused_by is not None:
            self.counters.inc(safety_backoff_by(s, step.refused_by))

    def _sync_states(self) -> None:
        for s in SIDES:
            st = self.states[s].get()
            if st is None:
                continue
            q_meas = st.msg.arm_q_rad
            if self.q_cmd[s] is None:
                self.q_cmd[s] = q_meas.copy()
                self.log.info("%s arm: starting from the measured state", s)
            elif np.max(np.abs(q_meas - self.q_cmd[s])) > self.config.state_resync_rad:
                # the robot is not where we commanded it (clamped, blocked, moved by hand): restart there
                self.q_cmd[s] = q_meas.copy()
                self.counters.inc(per_side(s, Count.RESYNC_TO_MEASURED))

    def _publish_hold(self, seq: int, sides: Sequence[Side] = SIDES,
                      undriven: Collection[Side] = ()) -> None:
        """Hold ``sides`` where they were commanded; ``undriven`` ones are counted apart."""
        for s in sides:
            q = self.q_cmd[s]
            if q is not None:
                self._last_cmd_s[s] = self._tick_s  # the next step's speed bound counts from here
                self.pubs[s].put(ArmJointCommand(side=s, stamp_ns=time.time_ns(), plan_stamp_ns=self._plan_ns(s),
                                                 source_seq=seq, q_rad=q))
                self.counters.inc(per_side(s, Count.UNDRIVEN_HOLD if s in undriven else Count.HOLD))

    def _plan_ns(self, s: Side) -> int:
        """This tick's plan stamp for side ``s``, strictly after its last one."""
        stamp = max(self._tick_ns or time.time_ns(), self._last_plan_ns[s] + 1)
        self._last_plan_ns[s] = stamp
        return stamp

    def _on_frame(self, frame: HandTrackingFrame, now: float) -> None:
        q = {s: v for s in SIDES if (v := self.q_cmd[s]) is not None}
        if len(q) < len(SIDES):
            self.counters.inc("hold/no_joint_state")
            return
        ee = {s: self.controllers[s].measure.T_world_ee(v) for s, v in q.items()}
        wrists = {s: (getattr(frame, s).T_world_wrist if getattr(frame, s).tracked else None) for s in SIDES}
        with self._lock:
            out = self.teleop.update(now, wrists, ee)
        for ev in out.events:
            self.log.info("%s", ev)
            self.counters.inc(f"events/{ev.kind}")
        for s in SIDES:
            q_prev = q[s]  # this side's command is still the one of the frame before
            q_other = self.q_cmd[OTHER[s]]  # the other's may be this frame's already
            target = out.targets[s]
            dt = now - self._last_cmd_s[s] if self._last_cmd_s[s] else self.config.safety.dt_s
            ctl = self.controllers[s]
            if target is None:
                step = ctl.hold(q_prev, q_other)
                self.counters.inc(per_side(s, Count.HOLD))
            else:
                step = ctl.step(q_prev, target, dt_s=dt, q_other=q_other, startup=out.startup[s])
                if step.solve is not None:
                    self._solve_ms[s].append(step.solve.solve_s * 1e3)
                    self._last_solved[s] = step
                if step.rejected_solution:
                    self.counters.inc(per_side(s, Count.REJECTED_SOLUTION))
                if step.backoff < 1.0:
                    self._count_backoff(s, step)
                sf = self.config.safety
                if out.startup[s] and step.pos_err_m < sf.reached_pos_m and step.rot_err_rad < sf.reached_rot_rad:
                    with self._lock:
                        self.teleop.mark_reached(s)
            self._command(s, step, now, frame.seq)

    def _command(self, s: Side, step: ArmStep, now: float, source_seq: int) -> None:
        """Publish a step as this side's command; it is the command the next step starts from."""
        self._last_step[s] = step
        self.q_cmd[s] = step.q_rad
        self._last_cmd_s[s] = now
        self.pubs[s].put(ArmJointCommand(side=s, stamp_ns=time.time_ns(), plan_stamp_ns=self._plan_ns(s),
                                         source_seq=source_seq, q_rad=step.q_rad))

    def gauges(self) -> dict[str, float]:
        g: dict[str, float] = {Gauge.ENGAGED.value: float(self.teleop.state == "engaged"),
                               "source_policy": float(self.source == "policy")}
        for s in SIDES:
            ctl = self.controllers[s]
            g[per_side(s, Gauge.SOLVER_COMPILED)] = float(ctl.compiled)
            g[per_side(s, Gauge.SOLVER_BUILDING)] = float(ctl.building)
            ms = np.asarray(self._solve_ms[s], float)
            if ms.size:
                g[per_side(s, Gauge.SOLVE_MS_P50)] = float(np.percentile(ms, 50))
                g[per_side(s, Gauge.SOLVE_MS_P99)] = float(np.percentile(ms, 99))
            st = self._last_step[s]
            if st is not None:
                g[per_side(s, Gauge.MIN_SPHERE_DIST_M)] = (st.checks.min_sphere_m if np.isfinite(st.checks.min_sphere_m)
                                                           else -1.0)
                g[per_side(s, Gauge.SIGMA_MIN)] = st.checks.sigma_min
                g[f"{s}/active_terms"] = float(st.active_pairs) + float(st.sin_active)
                g[f"{s}/sin_active"] = float(st.sin_active)
                g[f"{s}/startup"] = float(self.teleop.startup[s])
            solved = self._last_solved[s]
            if solved is not None and solved.solve is not None:
                g[f"{s}/iterations"] = float(solved.solve.iterations)
                g[f"{s}/backoff"] = solved.backoff
                g[per_side(s, Gauge.POS_ERR_M)] = solved.pos_err_m
                g[per_side(s, Gauge.ROT_ERR_RAD)] = solved.rot_err_rad
        return g


def cli(argv: list[str] | None = None) -> int:
    return main(ArmControl, argv)
