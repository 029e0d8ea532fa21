"""Safety between the commands we receive and what reaches the motors (pure logic, no bus).

Every backend's targets pass through one :class:`JointGuard` per joint group (arm, hand) and side:

* **validation**: wrong shape, NaN or inf -> rejected and counted, the previous target stays;
* **freshness**: a command's age counts from when it *arrived* (not when it was decoded) and from
  its own ``stamp_ns``: one stamped more than ``timeout_s + clock_skew_s`` ago, more than
  ``clock_skew_s`` in the future, or not after the last command taken (a replay, or out of
  order) is rejected. Clock rule: ``stamp_ns`` is the sender's wall clock, and hosts that
  command one another keep their clocks within ``clock_skew_s`` (NTP/PTP on the lab network);
* **watchdog**: no fresh command for ``timeout_s`` -> hold the last applied target (no drift,
  no extrapolation); when commands come back the target *ramps* to them at the velocity cap;
* **speed count**: a command faster than ``v_max`` from the previous one is counted as clamped,
  judged over the time between their *plan stamps* (the instant each sender's speed bound counts
  from) where the sender gives them, else between their arrivals. Arrivals bunch with transport
  and scheduling jitter, which the velocity clamp below absorbs: counted by arrival, a plan that
  keeps to ``v_max`` looked too fast in about 5 % of the arms' commands;
* **velocity clamp**: the applied target moves at most ``v_max_rad_s * dt`` per tick, per joint,
  with ``dt`` capped at ``max_dt_s`` (one nominal tick): a stalled loop resumes where it was,
  one tick's motion at a time, instead of jumping;
* **joint-limit clamp**: the applied target stays inside the model's range (minus a margin);
* **soft start**: after connect (and after an emergency stop is released) the target starts at
  the *measured* position and moves at ``soft_start_scale * v_max`` until it has reached the
  commanded pose once;
* **emergency stop**: hold the measured position, ignore commands until released.
* **measurements**: a non-finite measured position is never a target: a stop then holds the
  last applied target; a start or a release from it is refused (``ValueError``).

Time is passed in (``now_s``, any monotonic clock), so tests drive it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from bunny.arrays import clip
from bunny.messages import Side
from bunny.robots.robotfile import inset_range

Mode = Literal["idle", "soft_start", "tracking", "holding", "estopped"]
Part = Literal["arm", "hand"]


@dataclass(frozen=True)
class JointLimits:
    """Position range and velocity cap of a joint group, one entry per joint."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    v_max_rad_s: np.ndarray

    def __post_init__(self) -> None:
        n = self.lower_rad.shape
        if self.upper_rad.shape != n or self.v_max_rad_s.shape != n or len(n) != 1:
            raise ValueError("limits need three vectors of one length")
        if np.any(self.upper_rad < self.lower_rad) or np.any(self.v_max_rad_s <= 0):
            raise ValueError("need lower <= upper and v_max > 0")

    @property
    def n(self) -> int:
        return int(self.lower_rad.shape[0])

    def shrunk(self, margin_rad: float) -> JointLimits:
        """The range ``margin_rad`` inside each end (never past the middle)."""
        return JointLimits(*inset_range(self.lower_rad, self.upper_rad, margin_rad), self.v_max_rad_s)


@dataclass(frozen=True)
class GuardConfig:
    timeout_s: float = 0.1
    soft_start_scale: float = 1.0 / 3.0
    soft_start_tolerance_rad: float = 0.01
    #: The most two hosts' clocks may differ (a command's stamp against this host's clock).
    clock_skew_s: float = 0.05
    #: The longest tick the velocity clamp grants motion for: the control loop's nominal period.
    max_dt_s: float = 0.005


@dataclass
class JointGuard:
    """Turns a stream of (possibly bad, late or missing) targets into safe applied targets."""

    limits: JointLimits
    config: GuardConfig = field(default_factory=GuardConfig)
    mode: Mode = "idle"
    applied_rad: np.ndarray | None = None
    rejected: dict[str, int] = field(default_factory=dict)
    #: Commands taken but not applied as sent: "limit" (outside the joint range), "speed" (faster
    #: than v_max from the previous command).
    clamped: dict[str, int] = field(default_factory=dict)
    _target_rad: np.ndarray | None = None
    _target_at_s: float = -np.inf
    _last_stamp_ns: int | None = None
    _last_plan_ns: int | None = None

    # -- inputs
    def start(self, measured_rad: np.ndarray) -> None:
        """(Re)start from the measured position: hold it until a command comes, then soft start.
        Raises ValueError (nothing changes) if the measurement is not finite."""
        self.applied_rad = self.limits_clip(self._finite(measured_rad, "start from"))
        self._target_rad = None
        self._target_at_s = -np.inf
        self.mode = "idle"

    def command(self, q_rad: np.ndarray, now_s: float, *, stamp_ns: int | None = None,
                stamp_age_s: float | None = None, plan_stamp_ns: int | None = None) -> str | None:
        """Offer a new target that arrived at ``now_s`` (this clock), stamped ``stamp_ns`` by its
        sender, which is ``stamp_age_s`` old by this host's wall clock, and planned at
        ``plan_stamp_ns`` (the sender's clock). None if taken, else why not (also counted)."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape != (self.limits.n,):
            return self._reject("shape")
        if not np.all(np.isfinite(q)):
            return self._reject("not_finite")
        if self.mode == "estopped":
            return self._reject("estopped")
        if stamp_ns is not None and stamp_age_s is not None:
            if stamp_age_s > self.config.timeout_s + self.config.clock_skew_s:
                return self._reject("stale_stamp")
            if stamp_age_s < -self.config.clock_skew_s:
                return self._reject("future_stamp")
            if self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns:
                return self._reject("replayed")
            self._last_stamp_ns = stamp_ns
        if np.any(q < self.limits.lower_rad) or np.any(q > self.limits.upper_rad):
            self.clamped["limit"] = self.clamped.get("limit", 0) + 1
        if self._target_rad is not None:
            interval_s = now_s - self._target_at_s
            if plan_stamp_ns is not None and self._last_plan_ns is not None and plan_stamp_ns > self._last_plan_ns:
                interval_s = (plan_stamp_ns - self._last_plan_ns) * 1e-9
            if np.any(np.abs(q - self._target_rad) > 1.05 * self.limits.v_max_rad_s * max(interval_s, 0.0)):
                self.clamped["speed"] = self.clamped.get("speed", 0) + 1
        self._last_plan_ns = plan_stamp_ns
        self._target_rad = q.copy()
        self._target_at_s = now_s
        return None

    def estop(self, measured_rad: np.ndarray) -> None:
        """Hold the measured position (the last applied target if the measurement is not
        finite) and ignore commands until :meth:`release`."""
        try:
            self.applied_rad = self.limits_clip(self._finite(measured_rad, "stop at"))
        except ValueError:
            if self.applied_rad is None:
                raise
        self._target_rad = None
        self.mode = "estopped"

    def release(self, measured_rad: np.ndarray) -> None:
        """Leave an emergency stop: soft start again from where the joints are."""
        self.start(measured_rad)

    # -- the tick
    def step(self, now_s: float, dt_s: float) -> np.ndarray:
        """The next applied target (call once per control tick, ``dt_s`` since the last)."""
        if self.applied_rad is None:
            raise RuntimeError("JointGuard.start() was never called")
        if self.mode == "estopped":
            return self.applied_rad.copy()
        target_rad = self._target_rad
        if target_rad is None or now_s - self._target_at_s > self.config.timeout_s:
            if self.mode in ("soft_start", "tracking"):
                self.mode = "holding"
            return self.applied_rad.copy()  # hold: nothing moves without a fresh command
        if self.mode == "idle":
            self.mode = "soft_start"
        elif self.mode == "holding":
            self.mode = "tracking"  # the velocity clamp below is the ramp back
        target = self.limits_clip(target_rad)
        scale = self.config.soft_start_scale if self.mode == "soft_start" else 1.0
        max_step = self.limits.v_max_rad_s * scale * min(max(dt_s, 0.0), self.config.max_dt_s)
        delta = clip(target - self.applied_rad, -max_step, max_step)
        self.applied_rad = self.limits_clip(self.applied_rad + delta)
        if self.mode == "soft_start" \
                and np.all(np.abs(target - self.applied_rad) <= self.config.soft_start_tolerance_rad):
            self.mode = "tracking"
        return self.applied_rad.copy()

    # -- helpers
    def limits_clip(self, q_rad: np.ndarray) -> np.ndarray:
        return clip(q_rad, self.limits.lower_rad, self.limits.upper_rad)

    def _finite(self, measured_rad: np.ndarray, what: str) -> np.ndarray:
        q = np.asarray(measured_rad, dtype=np.float64).copy()
        if q.shape != (self.limits.n,) or not np.all(np.isfinite(q)):
            self._reject("measured_not_finite")
            raise ValueError(f"cannot {what} a measured position that is not finite: {q}")
        return q

    def _reject(self, reason: str) -> str:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return reason


@dataclass
class SideGuards:
    arm: JointGuard
    hand: JointGuard


class SafetyController:
    """The guards of every side, ticked together (what the service's control loop runs).

    ``measured`` arguments map side -> (arm_q_rad (7,), hand_active_q_rad (6,)).
    """

    def __init__(self, limits: dict[Side, tuple[JointLimits, JointLimits]], config: GuardConfig) -> None:
        self.sides = {s: SideGuards(JointGuard(a, config), JointGuard(h, config)) for s, (a, h) in limits.items()}
        self.estopped = False

    def start(self, measured: dict[Side, tuple[np.ndarray, np.ndarray]]) -> None:
        """(Re)start every guard; ValueError, and nothing changes, if a measurement is not finite."""
        for side, (arm_q, hand_q) in measured.items():
            if not (np.all(np.isfinite(arm_q)) and np.all(np.isfinite(hand_q))):
                g = self.sides[side]
                (g.arm if not np.all(np.isfinite(arm_q)) else g.hand)._reject("measured_not_finite")
                raise ValueError(f"the {side} side's measured position is not finite: not started")
        for side, g in self.sides.items():
            g.arm.start(measured[side][0])
            g.hand.start(measured[side][1])
        self.estopped = False

    def estop(self, measured: dict[Side, tuple[np.ndarray, np.ndarray]]) -> None:
        for side, g in self.sides.items():
            g.arm.estop(measured[side][0])
            g.hand.estop(measured[side][1])
        self.estopped = True

    def release(self, measured: dict[Side, tuple[np.ndarray, np.ndarray]]) -> None:
        self.start(measured)

    def tick(self, now_s: float, dt_s: float) -> dict[Side, tuple[np.ndarray, np.ndarray]]:
        """Applied (arm, hand) targets of every side for this tick."""
        return {s: (g.arm.step(now_s, dt_s), g.hand.step(now_s, dt_s)) for s, g in self.sides.items()}

    def clamped(self) -> dict[tuple[Side, Part, str], int]:
        """Counts of commands clamped on the way to the motors, by (side, part, limit or speed)."""
        parts: tuple[Part, ...] = ("arm", "hand")
        return {(side, part, reason): n for side, g in self.sides.items()
                for part, guard in zip(parts, (g.arm, g.hand), strict=True) for reason, n in guard.clamped.items()}
