"""The one driver interface every backend implements, and the registry that picks one by name.

A driver moves both sides (arm + hand per side). The service calls, from one thread:
``connect()`` once, then per control tick ``apply(targets)`` (already clamped by the safety
layer) and ``read_state()``, ``stop()`` on an emergency stop, ``disconnect()`` at the end.
Units: radians, rad/s; the joints are the robot file's: an arm's in wire order, a hand's targets
its actuated joints in wire order, its state all its joints, passive ones included (the Ability
hand: :data:`bunny.robots.HAND_ACTIVE_JOINT_NAMES`, :data:`bunny.robots.HAND_JOINT_NAMES`).
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bunny.errors import BunnyError
from bunny.messages import Side
from bunny.robots.description import XARM7_TELEOP_V_MAX_RAD_S
from bunny.robots.robotfile import Robot
from bunny.service import DEFAULT_ROBOT
from bunny.workcell import Layout

from ..config import HAND_V_MAX_DEFAULT_RAD_S, RobotDriverConfig
from ..safety import JointLimits


class DriverError(BunnyError, RuntimeError):
    """A backend cannot do what was asked (connect, talk to a device)."""


class Reopener:
    """Reopens a device's failed port at most every ``period_s``: a pulled cable costs the control
    loop one failed open per period, not one per tick."""

    def __init__(self, what: str, period_s: float, log: logging.Logger) -> None:
        self.what = what
        self.period_s = period_s
        self._log = log
        self._next_s = 0.0

    def failed(self) -> None:
        """The port just failed (and was closed): wait a period before the first try."""
        self._next_s = time.monotonic() + self.period_s

    def attempt(self, open_port: Callable[[], None], counts: dict[str, int], reopened: str = "reconnected") -> bool:
        """Try ``open_port`` if a period has passed since the last try; True once it opened."""
        now = time.monotonic()
        if now < self._next_s:
            return False
        self._next_s = now + self.period_s
        try:
            open_port()
        except Exception as exc:
            self._log.debug("%s not back yet: %s", self.what, exc)
            return False
        counts["reconnects"] += 1
        self._log.info("%s %s", self.what, reopened)
        return True


@dataclass(frozen=True)
class SideState:
    """What one side measures."""

    arm_q_rad: np.ndarray  # (arm joints,) wire order
    arm_dq_rad_s: np.ndarray
    arm_effort_nm: np.ndarray
    hand_q_rad: np.ndarray  # (hand joints,) all of them, passive ones included (the Ability's: HAND_JOINT_NAMES)
    hand_dq_rad_s: np.ndarray
    hand_effort: np.ndarray  # Nm in simulation, A on the real hand
    fsr_counts: np.ndarray | None  # (sensors,) uint16 0..4095, wire order; None: no new reading
    hand_ok: bool = True  # False while the hand is unreachable (values are the last known)
    #: Where the actuated joints (wire order) are in ``hand_q_rad`` (None: the Ability hand's).
    hand_active_in_full: np.ndarray | None = None

    @property
    def hand_active_q_rad(self) -> np.ndarray:
        if self.hand_active_in_full is not None:
            return self.hand_q_rad[self.hand_active_in_full]
        from bunny.robots import HAND_ACTIVE_JOINT_NAMES, HAND_JOINT_NAMES

        return self.hand_q_rad[[HAND_JOINT_NAMES.index(n) for n in HAND_ACTIVE_JOINT_NAMES]]


@dataclass(frozen=True)
class SideTargets:
    arm_q_rad: np.ndarray  # (arm joints,) wire order
    hand_q_rad: np.ndarray  # (actuated hand joints,) wire order


@dataclass(frozen=True)
class SideLimits:
    arm: JointLimits
    hand: JointLimits


class Driver(ABC):
    """A robot backend (both sides)."""

    #: True when the backend can be reset and have its objects placed (simulation only).
    can_reset: bool = False

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def limits(self) -> dict[Side, SideLimits]:
        """Joint ranges (from the model or the device) and velocity caps of each side."""

    @abstractmethod
    def read_state(self) -> dict[Side, SideState]: ...

    @abstractmethod
    def apply(self, targets: dict[Side, SideTargets]) -> None: ...

    @abstractmethod
    def stop(self) -> None:
        """Emergency stop: stop all motion now (hold where the joints are)."""

    def release(self) -> None:  # noqa: B027 (optional hook)
        """Make the robot movable again after :meth:`stop` (default: nothing to do)."""

    @abstractmethod
    def disconnect(self) -> None: ...

    def reset(self, seed: int | None, layout: Layout | None = None) -> None:
        """Put the simulated objects back: by ``seed`` (None: nominal), or where ``layout`` says."""
        raise DriverError(f"{type(self).__name__} cannot reset (simulation only)")

    def gauges(self) -> dict[str, float]:
        return {}


def speed_caps(config: RobotDriverConfig, robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(arm, hand) joint speed caps, wire order: the config's, else the robot's: the project's robot
    keeps the public Bunny client's arm caps and 6 rad/s on the hand; another robot gets its robot
    file's velocity limits (set teleoperation caps there, as ``velocity_rad_s`` overrides)."""
    s = config.safety
    default = robot.name == DEFAULT_ROBOT
    arm = s.arm_v_max_rad_s if s.arm_v_max_rad_s is not None else (
        XARM7_TELEOP_V_MAX_RAD_S if default else [j.velocity_rad_s for j in robot.arm["right"].joints])
    hand = s.hand_v_max_rad_s if s.hand_v_max_rad_s is not None else (
        [HAND_V_MAX_DEFAULT_RAD_S] * len(robot.hands["right"].joints) if default
        else [j.velocity_rad_s for j in robot.hands["right"].joints])
    if len(arm) != len(robot.arm["right"].joints) or len(hand) != len(robot.hands["right"].joints):
        raise DriverError(f"safety speed caps: {len(arm)} arm and {len(hand)} hand values for the {robot.name} robot's "
                          f"{len(robot.arm['right'].joints)} and {len(robot.hands['right'].joints)} joints")
    return np.array(arm, dtype=float), np.array(hand, dtype=float)


#: A backend is built from the service's whole config (it reads its own section of it).
Factory = Callable[[RobotDriverConfig], Driver]
_REGISTRY: dict[str, Factory] = {}


def register(name: str) -> Callable[[Factory], Factory]:
    """Class decorator: make a backend available as ``backend: <name>`` in the config."""

    def add(factory: Factory) -> Factory:
        _REGISTRY[name] = factory
        return factory

    return add


def backend_names() -> tuple[str, ...]:
    _load_builtin()
    return tuple(sorted(_REGISTRY))


def create(name: str, config: RobotDriverConfig) -> Driver:
    """The backend registered as ``name``, built from the service config."""
    _load_builtin()
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise DriverError(f"unknown backend {name!r} (known: {', '.join(sorted(_REGISTRY))})") from None
    return factory(config)


def _load_builtin() -> None:
    # Imported lazily: the hardware backends import their SDKs only when registered.
    from . import hardware, mujoco_sim  # noqa: F401


def hand_full_from_active(q_active_rad: np.ndarray) -> np.ndarray:
    """All 10 hand joints (HAND_JOINT_NAMES order) from the 6 active ones (wire order), the
    passive PIP joints from the model's linear coupling (what the simulation's equality enforces)."""
    from bunny.robots import HAND_ACTIVE_JOINT_NAMES, HAND_JOINT_NAMES, pip_linear_joint

    full = np.zeros(len(HAND_JOINT_NAMES))
    for i, name in enumerate(HAND_ACTIVE_JOINT_NAMES):
        full[HAND_JOINT_NAMES.index(name)] = q_active_rad[i]
    for finger in ("index", "middle", "ring", "pinky"):
        full[HAND_JOINT_NAMES.index(f"{finger}_q2")] = float(
            pip_linear_joint(full[HAND_JOINT_NAMES.index(f"{finger}_q1")]))
    return full
