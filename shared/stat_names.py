"""Names in ``ServiceStats`` (its ``counters`` and ``gauges``) that programs other than the
service itself read: bunny demo, bunny eval, bunny monitor, the tests. Declared once and used on
both sides, so a renamed counter fails at import instead of reading as a silent 0.

Per-side names are ``<side>/<name>`` (:func:`per_side`); the bus counts per key,
``<what>/<key>`` (:func:`per_key`). A service's private counters (one-off rejection reasons and
the like) stay plain strings in that service.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal, get_args

from bunny.messages import Side


def per_side(side: Side, name: StrEnum) -> str:
    return f"{side}/{name}"


class BusCounter(StrEnum):
    """Counted by :class:`bunny.bus.Bus` for every key (:func:`per_key`)."""

    SENT = "sent"
    RECEIVED = "received"
    REJECTED = "rejected"  # a payload that did not decode (or was not the key's type)
    CALLBACK_ERROR = "callback_error"
    HANDLER_ERROR = "handler_error"


def per_key(what: BusCounter, key: str) -> str:
    return f"{what}/{key}"


class ArmControlCounter(StrEnum):
    """arm-control's per-side counters."""

    HOLD = "hold"  # a command that holds the last pose (no target, stale frames)
    UNDRIVEN_HOLD = "hold/undriven"  # a hold of a side the driving policy sends nothing for (one-handed)
    SAFETY_BACKOFF = "safety_backoff"  # a step shortened by the collision / singularity checks
    REJECTED_SOLUTION = "rejected_solution"  # a solver result the checks refused
    RESYNC_TO_MEASURED = "resync_to_measured"  # the robot was elsewhere: restarted from it
    STALE_POLICY_TARGET = "rejected/stale_policy_target"  # a policy target from too old an observation
    REJECTED_POLICY_TARGET = "rejected/policy_target"  # a policy target not finite or of the wrong size
    POLICY_CLIPPED = "policy/clipped"  # a policy target outside the joint range or this tick's speed


#: arm-control's safety-filter checks, by which a shortened step says what refused it.
SafetyCheck = Literal["self", "other", "env", "hand", "sigma"]
SAFETY_CHECKS: tuple[SafetyCheck, ...] = get_args(SafetyCheck)


def safety_backoff_by(side: Side, check: SafetyCheck) -> str:
    """arm-control's per-side count of back-offs whose whole step ``check`` refused."""
    return f"{side}/{ArmControlCounter.SAFETY_BACKOFF}_by/{check}"


class ArmControlGauge(StrEnum):
    """arm-control's gauges: ENGAGED for both arms, the others per side."""

    ENGAGED = "engaged"
    SOLVE_MS_P50 = "solve_ms_p50"
    SOLVE_MS_P99 = "solve_ms_p99"
    POS_ERR_M = "pos_err_m"
    ROT_ERR_RAD = "rot_err_rad"
    MIN_SPHERE_DIST_M = "min_sphere_dist_m"
    SIGMA_MIN = "sigma_min"
    #: 1 once the arm runs its compiled solver (a new robot's compile in the background for minutes).
    SOLVER_COMPILED = "solver_compiled"
    #: 1 while its compiled solver is being built in the background (the uncompiled one runs).
    SOLVER_BUILDING = "solver_building"


class HandRetargetGauge(StrEnum):
    """hand-retarget's per-side gauges."""

    SOLVE_MS_P50 = "solve_ms_p50"
    SOLVE_MS_P99 = "solve_ms_p99"


class HapticsGauge(StrEnum):
    """haptics-driver's per-side gauges (the glove boards)."""

    BOARD_CONNECTED = "board_connected"
    BOARD_FRAMES_BAD = "board_frames_bad"


class RobotDriverGauge(StrEnum):
    ESTOPPED = "estopped"


def clamped(side: Side, part: str, reason: str) -> str:
    """robot-driver's gauge of commands clamped on the way to the motors: ``part`` arm or hand,
    ``reason`` limit or speed."""
    return f"clamped/{side}/{part}/{reason}"


def is_arm_clamp(name: str) -> bool:
    """Whether a robot-driver gauge name is one of the arms' clamp counts."""
    parts = name.split("/")
    return len(parts) == 4 and parts[0] == "clamped" and parts[2] == "arm"
