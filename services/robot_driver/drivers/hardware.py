"""The hardware backend: per side, the arm and the hand the robot file names (``arm.hardware``,
``hands.<side>.hardware``): an xArm7 (xarm-python-sdk) or a UR e-Series arm (ur-rtde), an Ability
Hand (its serial protocol) or a LEAP hand (Dynamixel motors, dynamixel-sdk).

Joint ranges come from the robot (the project's robot: its MuJoCo model, as always), speed caps
from the config or the robot file. The hand is exchanged once per :meth:`apply` (positions out;
positions, currents and, on the Ability hand, FSR back); its velocity is the difference of
successive readings. A hand that stops answering is reported (``hand_ok=False``) while its port
reconnects; the arm keeps its last safe target.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from bunny.messages import Side
from bunny.robots import ARM_JOINT_NAMES, HAND_ACTIVE_JOINT_NAMES, HAND_JOINT_NAMES
from bunny.robots.robotfile import Part, Robot, load_robot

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
from .leap_hand import LeapHand
from .ur import URArm, URInterfaces, _sdk_interfaces
from .xarm import XArm, _sdk_api

ARM_JOINTS = {"xarm": (7,), "ur-rtde": (6,)}


def model_limits(config: RobotDriverConfig, robot: Robot | None = None) -> SideLimits:
    """Joint ranges of the arm and the hand's actuated joints; caps from config (else the robot's).

    The project's robot takes its ranges from its MuJoCo model (what the simulation enforces);
    another robot from its robot file (URDF values unless overridden)."""
    robot = robot or load_robot(config.robot)
    arm_v, hand_v = speed_caps(config, robot)
    if robot.builtin:
        from bunny.robots import load_mujoco

        m = load_mujoco("arm_hand", "right")
        arm = np.array([m.joint(n).range for n in ARM_JOINT_NAMES])
        hand = np.array([m.joint(n).range for n in HAND_ACTIVE_JOINT_NAMES])
        return SideLimits(JointLimits(arm[:, 0].copy(), arm[:, 1].copy(), arm_v),
                          JointLimits(hand[:, 0].copy(), hand[:, 1].copy(), hand_v))
    a, h = robot.arm["right"], robot.hands["right"]
    return SideLimits(JointLimits(a.lower_rad, a.upper_rad, arm_v), JointLimits(h.lower_rad, h.upper_rad, hand_v))


@dataclass(frozen=True)
class HandSample:
    """One hand reading: actuated joints in wire order."""

    q_active_rad: np.ndarray
    current_a: np.ndarray
    fsr_counts: np.ndarray | None  # the Ability hand's 30 FSR; None: a hand without sensors


class HandDevice(Protocol):
    port: str
    counts: dict[str, int]

    def connect(self) -> HandSample: ...
    def exchange(self, q_active_rad: np.ndarray) -> HandSample | None: ...
    def hold(self) -> None: ...
    def close(self) -> None: ...


class _Ability:
    """The Ability hand: one command, one reply."""

    def __init__(self, hand: AbilityHand) -> None:
        self.hand, self.port, self.counts = hand, hand.port, hand.counts

    def connect(self) -> HandSample:
        self.hand.connect()
        # Our reading of the protocol has no read-only query: the first exchange commands the
        # open hand (the conventional safe start), and tells where the hand is.
        for _ in range(5):
            sample = self.exchange(np.zeros(6))
            if sample is not None:
                return sample
        raise DriverError(f"hand on {self.port} does not answer")

    def exchange(self, q_active_rad: np.ndarray) -> HandSample | None:
        r = self.hand.exchange(q_active_rad)
        return None if r is None else HandSample(np.radians(r.q_deg), np.asarray(r.current_a), r.fsr_counts)

    def hold(self) -> None:
        if self.hand.last is not None:
            self.hand.exchange(np.radians(self.hand.last.q_deg))

    def close(self) -> None:
        self.hand.close()


class _Leap:
    """The LEAP hand: a sync write of goal positions, then a sync read of every motor."""

    def __init__(self, hand: LeapHand) -> None:
        self.hand, self.port, self.counts = hand, hand.port, hand.counts

    def connect(self) -> HandSample:
        self.hand.connect()  # reads once: where the hand is (it holds there, torque on)
        r = self.hand.last
        if r is None:
            raise DriverError(f"LEAP hand on {self.port} does not answer")
        return HandSample(r.q_rad, r.current_a, None)

    def exchange(self, q_active_rad: np.ndarray) -> HandSample | None:
        if not self.hand.send(q_active_rad):
            return None
        r = self.hand.read()
        return None if r is None else HandSample(r.q_rad, r.current_a, None)

    def hold(self) -> None:
        self.hand.stop()

    def close(self) -> None:
        self.hand.close()


class HardwareDriver(Driver):
    def __init__(self, config: RobotDriverConfig, *, make_xarm_api: Callable[[str], Any] = _sdk_api,
                 make_ur: Callable[[str], URInterfaces] = _sdk_interfaces,
                 open_serial: Callable[[str, int], Any] | None = None,
                 open_dynamixel: Callable[[str, int], Any] | None = None) -> None:
        self.config = config
        self.robot = robot = load_robot(config.robot)
        self._limits = model_limits(config, robot)
        arm_kind = robot.spec.arm.hardware
        if arm_kind is None:
            raise DriverError(f"the {robot.name} robot ({robot.file}) names no hardware backend for its arm: "
                              f"set arm.hardware to one of {', '.join(ARM_JOINTS)}")
        n_arm = len(robot.arm["right"].joints)
        if n_arm not in ARM_JOINTS[arm_kind]:
            raise DriverError(f"the {robot.name} robot's arm has {n_arm} joints; its hardware {arm_kind} drives "
                              f"{' or '.join(map(str, ARM_JOINTS[arm_kind]))}-joint arms")
        dt = 1.0 / config.control_hz
        self.arms: dict[Side, XArm | URArm] = {
            s: XArm(config.xarm.ip[s], self._limits.arm, dt, make_xarm_api) if arm_kind == "xarm"
            else URArm(config.ur.host[s], self._limits.arm, make_interfaces=make_ur) for s in config.sides}
        self.hands: dict[Side, HandDevice] = {s: self._hand(s, open_serial, open_dynamixel) for s in config.sides}
        parts = {s: robot.hands[s] for s in config.sides}
        self._full = {s: _FullHand(p, robot.builtin) for s, p in parts.items()}
        self._hand_prev: dict[Side, tuple[float, np.ndarray]] = {}
        self._hand_dq: dict[Side, np.ndarray] = {s: np.zeros(self._full[s].n) for s in config.sides}
        self._hand_last: dict[Side, HandSample | None] = {s: None for s in config.sides}
        self._fsr_new: dict[Side, np.ndarray | None] = {s: None for s in config.sides}
        self._hand_ok: dict[Side, bool] = {s: False for s in config.sides}

    def _hand(self, side: Side, open_serial: Callable[[str, int], Any] | None,
              open_dynamixel: Callable[[str, int], Any] | None) -> HandDevice:
        kind = self.robot.spec.hands[side].hardware
        n = len(self.robot.hands[side].joints)
        if kind == "ability":
            if n != len(HAND_ACTIVE_JOINT_NAMES):
                raise DriverError(f"the {self.robot.name} robot's {side} hand has {n} actuated joints; the Ability "
                                  f"hand has {len(HAND_ACTIVE_JOINT_NAMES)}")
            h = self.config.hand
            kw = {} if open_serial is None else {"open_serial": open_serial}
            return _Ability(AbilityHand(h.port[side], baudrate=h.baudrate, address=h.address,
                                        reply_timeout_s=h.reply_timeout_s, reconnect_period_s=h.reconnect_period_s,
                                        **kw))
        if kind == "leap-dynamixel":
            c = self.config.leap
            ids = c.ids if c.ids is not None else list(range(n))
            if len(ids) != n:
                raise DriverError(f"leap.ids lists {len(ids)} motors for the {side} hand's {n} actuated joints")
            return _Leap(LeapHand(c.port[side], ids=ids, baudrate=c.baudrate, current_limit_ma=c.current_limit_ma,
                                  reconnect_period_s=c.reconnect_period_s, open_port=open_dynamixel))
        raise DriverError(f"the {self.robot.name} robot ({self.robot.file}) names no hardware backend for its {side} "
                          f"hand: set hands.{side}.hardware to ability or leap-dynamixel")

    def connect(self) -> None:
        for side in self.config.sides:
            self.arms[side].connect()
            try:
                sample = self.hands[side].connect()
            except Exception as exc:
                raise DriverError(f"{side} hand on {self.hands[side].port}: {exc}") from exc
            self._on_sample(side, sample)

    def limits(self) -> dict[Side, SideLimits]:
        return {s: self._limits for s in self.config.sides}

    def read_state(self) -> dict[Side, SideState]:
        out = {}
        for side in self.config.sides:
            q, dq, eff = self.arms[side].read()
            full, last = self._full[side], self._hand_last[side]
            q_hand = full.q(last.q_active_rad) if last is not None else np.zeros(full.n)
            cur = np.zeros(full.n)
            if last is not None:
                cur[full.active_in_full] = last.current_a
            fsr, self._fsr_new[side] = self._fsr_new[side], None
            out[side] = SideState(q, dq, eff, q_hand, self._hand_dq[side], cur, fsr, self._hand_ok[side],
                                  hand_active_in_full=None if full.builtin else full.active_in_full)
        return out

    def apply(self, targets: dict[Side, SideTargets]) -> None:
        for side, t in targets.items():
            self.arms[side].send(t.arm_q_rad)
            lim = self._limits.hand
            sample = self.hands[side].exchange(np.clip(t.hand_q_rad, lim.lower_rad, lim.upper_rad))
            self._hand_ok[side] = sample is not None
            if sample is not None:
                self._on_sample(side, sample)

    def _on_sample(self, side: Side, sample: HandSample) -> None:
        now = time.monotonic()
        q = self._full[side].q(sample.q_active_rad)
        prev = self._hand_prev.get(side)
        if prev is not None and now > prev[0]:
            self._hand_dq[side] = (q - prev[1]) / (now - prev[0])
        self._hand_prev[side] = (now, q)
        self._hand_last[side] = sample
        self._fsr_new[side] = sample.fsr_counts
        self._hand_ok[side] = True

    def stop(self) -> None:
        for side in self.config.sides:
            self.arms[side].stop()
            self.hands[side].hold()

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
            arm = self.arms[side]
            g[f"{side}/arm/errors"] = float(arm.errors)
            g[f"{side}/arm/clamped"] = float(arm.clamped)
            if isinstance(arm, URArm):
                g[f"{side}/arm/protective_stops"] = float(arm.protective_stops)
                g[f"{side}/arm/servo_commands"] = float(arm.servo_commands)
        return g


class _FullHand:
    """A hand's state over all its joints (passive ones by their mimic law) from the actuated ones."""

    def __init__(self, part: Part, builtin: bool) -> None:
        self.builtin = builtin
        names = list(HAND_JOINT_NAMES) if builtin else list(part.full_joint_names)
        self.n = len(names)
        self.active_in_full = np.array([names.index(n) for n in part.joint_names])
        self._mimics = [(names.index(m.joint), names.index(m.source), m.multiplier, m.offset_rad)
                        for m in part.mimics]

    def q(self, q_active_rad: np.ndarray) -> np.ndarray:
        if self.builtin:
            return hand_full_from_active(q_active_rad)
        full = np.zeros(self.n)
        full[self.active_in_full] = q_active_rad
        for i, src, k, offset in self._mimics:  # in the file's order: a mimic of a mimic follows it
            full[i] = k * full[src] + offset
        return full


@register("hardware")
def _make(config: RobotDriverConfig) -> Driver:
    return HardwareDriver(config)
