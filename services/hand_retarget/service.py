"""Wiring: hand-tracking frames in, one joint command per hand out, solve-time statistics.

While arm-control's control source says ``policy``, the frames are not followed: each hand
takes policy-runner's ``PolicyTarget`` instead, under the same limits, speed and coupling. When
the operator takes over (the source says ``teleop`` again) retargeting resumes from there.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from bunny import keys
from bunny.bus import Latest, Publisher, Received
from bunny.logs import RateLimiter, fields
from bunny.messages import SIDES, ControlSource, HandJointCommand, HandTrackingFrame, PolicyTarget, Side
from bunny.robots.robotfile import Robot, load_robot
from bunny.service import Service, main
from bunny.stat_names import HandRetargetGauge as Gauge
from bunny.stat_names import per_side
from bunny_services.hand_retarget.config import HandRetargetConfig, HandSpec, hand_spec_from_robot, load_hand_spec
from bunny_services.hand_retarget.retarget import HandChannel


class HandRetarget(Service[HandRetargetConfig]):
    """Retargets the operator's fingers to both robot hands, one solve per hand per frame."""

    name = "hand-retarget"
    config_model = HandRetargetConfig
    runs_any_robot = True

    def start(self) -> None:
        cfg = self.config
        self.channels: dict[Side, HandChannel] = {}
        self.pubs: dict[Side, Publisher[HandJointCommand]] = {}
        self._solve_ms: dict[Side, deque[float]] = {}
        robot = load_robot(cfg.robot)
        for side in SIDES:
            spec, urdf = self._hand(robot, side)
            self.channels[side] = HandChannel(spec, urdf, variant=cfg.variant,
                                              coupling=cfg.coupling, solver=cfg.solver,
                                              max_keypoint_m=cfg.max_keypoint_m)
            self.pubs[side] = self.bus.publisher(keys.HAND_COMMAND(side=side))
            self._solve_ms[side] = deque(maxlen=cfg.stats_window)
        self._limiter = RateLimiter(period_s=2.0)
        self._budget_s = cfg.solve_budget_ms * 1e-3
        self._lock = threading.Lock()
        self._pending: Received[HandTrackingFrame] | None = None
        self._pending_targets: dict[Side, PolicyTarget] = {}
        self._wake = threading.Event()
        self.source: Latest[ControlSource] = self.bus.latest(keys.CONTROL_SOURCE)
        self.bus.subscribe(keys.HAND_FRAMES, self._on_frame)
        for side in SIDES:
            self.bus.subscribe(keys.POLICY_TARGET(side=side), self._on_target)

    def _policy_drives(self) -> bool:
        got = self.source.get()
        return got is not None and got.msg.source == "policy"

    def _on_target(self, received: Received[PolicyTarget]) -> None:
        with self._lock:
            self._pending_targets[received.msg.side] = received.msg
        self._wake.set()

    def _hand(self, robot: Robot, side: Side) -> tuple[HandSpec, str]:
        """The robot file's hand, or the hand file named for the side."""
        if self.config.hands is None:
            return hand_spec_from_robot(robot, side)
        spec, base_dir = load_hand_spec(self.config.hands[side])
        if spec.side != side:
            raise ValueError(f"hand file {self.config.hands[side]} is for the {spec.side} hand, not {side}")
        return spec, spec.model_urdf(base_dir)

    def _on_frame(self, received: Received[HandTrackingFrame]) -> None:
        # Latest wins: the worker solves the newest frame; one it never got to is counted.
        with self._lock:
            if self._pending is not None:
                self.counters.inc("frames/skipped_behind")
            self._pending = received
        self._wake.set()

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self._wake.wait(0.1):
                continue
            with self._lock:
                received, self._pending = self._pending, None
                targets, self._pending_targets = self._pending_targets, {}
                self._wake.clear()
            policy = self._policy_drives()
            if policy:
                for target in targets.values():
                    self._follow(target)
            if received is not None:
                if policy:
                    self.counters.inc("frames/not_followed_policy")
                else:
                    self._process(received)

    def _follow(self, target: PolicyTarget) -> None:
        """One policy target for one hand (a non-finite or wrong-sized one holds, counted)."""
        side = target.side
        if (time.time_ns() - target.obs_stamp_ns) * 1e-9 > self.config.policy_max_target_age_s:
            self.counters.inc(f"{side}/rejected_stale_policy_target")
            return
        out = self.channels[side].step_joints(target.hand_q_active_rad, target.stamp_ns)
        if out.reason is not None:
            self.counters.inc(f"{side}/held_policy_{out.reason}")
            self._warn(f"{side}/held_policy_{out.reason}", side=side, seq=target.seq)
        self.counters.inc(f"{side}/policy_targets")
        if self.channels[side].has_command:
            self.pubs[side].put(HandJointCommand(side=side, stamp_ns=time.time_ns(), plan_stamp_ns=target.stamp_ns,
                                                 source_seq=target.seq, q_active_rad=out.q_active,
                                                 q_full_rad=out.q_full))

    def _process(self, received: Received[HandTrackingFrame]) -> None:
        max_age = self.config.max_frame_age_s
        if max_age is not None and received.age_s > max_age:
            self.counters.inc("rejected/stale_frame")
            self._warn("stale_frame", age_s=round(received.age_s, 3))
            return
        frame = received.msg
        self.counters.inc("frames/processed")
        for side in SIDES:
            channel = self.channels[side]
            out = channel.step_pose(getattr(frame, side), frame.capture_stamp_ns)
            if out.solve_s is not None:
                with self._lock:
                    self._solve_ms[side].append(out.solve_s * 1e3)
                if out.solve_s > self._budget_s:
                    self.counters.inc(f"{side}/solve_over_budget")
            if out.reason is not None:
                what = "solver_failures" if out.reason == "solver_failure" else f"held_{out.reason}"
                self.counters.inc(f"{side}/{what}")
                if out.reason != "untracked":  # tracking loss is normal; the others are not
                    status = out.solution.status if out.solution is not None else None
                    self._warn(f"{side}/{what}", side=side, seq=frame.seq, status=status)
            if not channel.has_command:
                continue  # nothing was ever commanded: nothing to hold
            self.pubs[side].put(HandJointCommand(  # the speed limit counts on the capture stamps
                side=side, stamp_ns=time.time_ns(), plan_stamp_ns=frame.capture_stamp_ns, source_seq=frame.seq,
                q_active_rad=out.q_active, q_full_rad=out.q_full))

    def _warn(self, key: str, **info: object) -> None:
        ok, suppressed = self._limiter.allow(key)
        if ok:
            self.log.warning("%s: holding the last command" if key != "stale_frame" else "%s: frame dropped",
                             key, extra=fields(suppressed=suppressed, **info))

    def gauges(self) -> dict[str, float]:
        g: dict[str, float] = {}
        for side in SIDES:
            with self._lock:  # the stats thread reads while the worker appends
                samples = np.array(self._solve_ms[side])
            if samples.size:
                g[per_side(side, Gauge.SOLVE_MS_P50)] = float(np.percentile(samples, 50))
                g[per_side(side, Gauge.SOLVE_MS_P99)] = float(np.percentile(samples, 99))
                g[f"{side}/solve_ms_max"] = float(samples.max())
        return g


def cli(argv: list[str] | None = None) -> int:
    return main(HandRetarget, argv)
