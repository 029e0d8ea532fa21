"""The hardware backend: per side, one xArm7 (xarm-python-sdk) and one Ability Hand (serial).

Joint ranges come from the robot model (bunny.robots), speed caps from the config. The hand is
exchanged once per :meth:`apply` (positions out; positions, currents and FSR back); its
velocity is the difference of successive replies. A hand that stops answering is reported
(``hand_ok=False``) while the port reconnects; the arm keeps its last safe target.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bunny.messages import Side
from bunny.robots import ARM_JOINT_NAMES, HAND_ACTIVE_JOINT_NAMES, HAND_JOINT_NAMES
from bunny.robots.robotfile import load_robot
from bunny.service import DEFAULT_ROBOT

from ..config import RobotDriverConfig
from ..safety import JointLimits
from .ability_hand import AbilityHand
from .base import (
    Driver,
    DriverError,
    SideLimits,
    SideState,
    SideTargets,
    hand_full_from_active,
    register,
    speed_caps,
)
from .xarm import XArm, _sdk_api


def model_limits(config: RobotDriverConfig) -> SideLimits:
    """Joint ranges of the arm and the hand's active joints from the model; caps from config."""
    from bunny.robots import load_mujoco

    m = load_mujoco("arm_hand", "right")
    arm = np.array([m.joint(n).range for n in ARM_JOINT_NAMES])
    hand = np.array([m.joint(n).range for n in HAND_ACTIVE_JOINT_NAMES])
    arm_v, hand_v = speed_caps(config, load_robot(DEFAULT_ROBOT))
    return SideLimits(JointLimits(arm[:, 0].copy(), arm[:, 1].copy(), arm_v),
                      JointLimits(hand[:, 0].copy(), hand[:, 1].copy(), hand_v))


class HardwareDriver(Driver):
    def __init__(self, config: RobotDriverConfig, *, make_xarm_api: Callable[[str], Any] = _sdk_api,
                 open_serial: Callable[[str, int], Any] | None = None) -> None:
        if config.robot != DEFAULT_ROBOT:
            raise DriverError(f"the hardware backend drives the {DEFAULT_ROBOT} robot only (xArm7 + Ability hands), "
                              f"not robot={config.robot}")
        self.config = config
        self._limits = model_limits(config)
        dt = 1.0 / config.control_hz
        h = config.hand
        self.arms = {s: XArm(config.xarm.ip[s], self._limits.arm, dt, make_xarm_api) for s in config.sides}
        kw = {} if open_serial is None else {"open_serial": open_serial}
        self.hands = {s: AbilityHand(h.port[s], baudrate=h.baudrate, address=h.address,
                                     reply_timeout_s=h.reply_timeout_s, reconnect_period_s=h.reconnect_period_s, **kw)
                      for s in config.sides}
        self._hand_prev: dict[Side, tuple[float, np.ndarray]] = {}
        self._hand_dq: dict[Side, np.ndarray] = {s: np.zeros(10) for s in config.sides}
        self._fsr_new: dict[Side, np.ndarray | None] = {s: None for s in config.sides}
        self._hand_ok: dict[Side, bool] = {s: False for s in config.sides}

    def connect(self) -> None:
        for side in self.config.sides:
            self.arms[side].connect()
            try:
                self.hands[side].connect()
            except Exception as exc:
                raise DriverError(f"{side} hand on {self.hands[side].port}: {exc}") from exc
            # Our reading of the protocol has no read-only query: the first exchange commands the
            # open hand (the conventional safe start), and tells where the hand is.
            reply = None
            for _ in range(5):
                reply = self.hands[side].exchange(np.zeros(6))
                if reply is not None:
                    break
            if reply is None:
                raise DriverError(f"{side} hand on {self.hands[side].port} does not answer")
            self._on_reply(side, reply)

    def limits(self) -> dict[Side, SideLimits]:
        return {s: self._limits for s in self.config.sides}

    def read_state(self) -> dict[Side, SideState]:
        out = {}
        for side in self.config.sides:
            q, dq, eff = self.arms[side].read()
            last = self.hands[side].last
            q_hand = hand_full_from_active(np.radians(last.q_deg)) if last is not None else np.zeros(10)
            cur = np.zeros(10)
            if last is not None:
                for i, name in enumerate(HAND_ACTIVE_JOINT_NAMES):
                    cur[HAND_JOINT_NAMES.index(name)] = last.current_a[i]
            fsr, self._fsr_new[side] = self._fsr_new[side], None
            out[side] = SideState(q, dq, eff, q_hand, self._hand_dq[side], cur, fsr, self._hand_ok[side])
        return out

    def apply(self, targets: dict[Side, SideTargets]) -> None:
        for side, t in targets.items():
            self.arms[side].send(t.arm_q_rad)
            lim = self._limits.hand
            reply = self.hands[side].exchange(np.clip(t.hand_q_rad, lim.lower_rad, lim.upper_rad))
            self._hand_ok[side] = reply is not None
            if reply is not None:
                self._on_reply(side, reply)

    def _on_reply(self, side: Side, reply: Any) -> None:
        now = time.monotonic()
        q = hand_full_from_active(np.radians(reply.q_deg))
        prev = self._hand_prev.get(side)
        if prev is not None and now > prev[0]:
            self._hand_dq[side] = (q - prev[1]) / (now - prev[0])
        self._hand_prev[side] = (now, q)
        self._fsr_new[side] = reply.fsr_counts
        self._hand_ok[side] = True

    def stop(self) -> None:
        for side in self.config.sides:
            self.arms[side].stop()
            last = self.hands[side].last
            if last is not None:  # hold the hand where it is
                self.hands[side].exchange(np.radians(last.q_deg))

    def release(self) -> None:
        for arm in self.arms.values():
            arm.release()

    def disconnect(self) -> None:
        for side in self.config.sides:
            self.arms[side].disconnect()
            self.hands[side].close()

    def gauges(self) -> dict[str, float]:
        g: dict[str, float] = {}
        for side in self.config.sides:
            for k, v in self.hands[side].counts.items():
                g[f"{side}/hand/{k}"] = float(v)
            g[f"{side}/arm/errors"] = float(self.arms[side].errors)
            g[f"{side}/arm/clamped"] = float(self.arms[side].clamped)
        return g


@register("hardware")
def _make(config: RobotDriverConfig) -> Driver:
    return HardwareDriver(config)
