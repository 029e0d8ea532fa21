"""Config of the robot-driver: backend choice, rates, safety limits, simulation and hardware."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from bunny.messages import SIDES, Side, both_sides
from bunny.robots.description import XARM7_TELEOP_V_MAX_RAD_S
from bunny.service import ServiceConfig

HAND_V_MAX_DEFAULT_RAD_S = 6.0
XARM_MAX_SPEED_RAD_S = math.pi  # the real arm's limit (docs/robots.md): no cap may exceed it


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SafetyConfig(_Section):
    command_timeout_s: float = Field(default=0.1, gt=0, description="Older commands -> hold position")
    clock_skew_s: float = Field(default=0.05, ge=0, le=1, description=(
        "How far the commanding hosts' wall clocks may be from this one's (keep them NTP/PTP-synchronised): "
        "a command stamped more than command_timeout_s + this ago, or this far ahead, is rejected"))
    arm_v_max_rad_s: list[float] | None = Field(
        default=None, min_length=6, max_length=7, description="Arm joint speed caps, wire order (None: the robot's; "
        f"the project's robot: {list(XARM7_TELEOP_V_MAX_RAD_S)}, the public Bunny client's)")
    hand_v_max_rad_s: list[float] | None = Field(
        default=None, min_length=1, description="Active hand joints, wire order (None: the robot's; the "
        f"project's robot: {HAND_V_MAX_DEFAULT_RAD_S} each)")
    limit_margin_rad: float = Field(default=0.01, ge=0, le=0.2, description="Stay this far inside joint ranges")
    soft_start_scale: float = Field(default=1 / 3, gt=0, le=1,
                                    description="Speed fraction until the first commanded pose is reached")
    soft_start_tolerance_rad: float = Field(default=0.01, gt=0)

    @field_validator("arm_v_max_rad_s")
    @classmethod
    def _arm_caps(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and any(not 0 < x <= XARM_MAX_SPEED_RAD_S for x in v):
            raise ValueError(f"arm speed caps must be in (0, {XARM_MAX_SPEED_RAD_S:.4f}] rad/s")
        return v

    @field_validator("hand_v_max_rad_s")
    @classmethod
    def _hand_caps(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and any(not 0 < x <= 20 for x in v):
            raise ValueError("hand speed caps must be in (0, 20] rad/s")
        return v


class TouchConfig(_Section):
    """Simulated FSR counts (see touch.py): counts = force_N * counts_per_newton + bias + drift + noise."""

    counts_per_newton: float = Field(default=400.0, gt=0)
    bias_counts_max: float = Field(default=0.0, ge=0, le=4095)
    drift_counts_per_sqrt_s: float = Field(default=0.0, ge=0)
    noise_counts: float = Field(default=0.0, ge=0)
    seed: int = Field(default=0, ge=0)


class CameraConfig(_Section):
    enabled: bool = False
    names: list[str] = Field(default_factory=lambda: ["front", "top"])
    rate_hz: float = Field(default=10.0, gt=0, le=60)
    width_px: int = Field(default=320, gt=0, le=1280)
    height_px: int = Field(default=240, gt=0, le=960)
    jpeg_quality: int = Field(default=80, ge=10, le=95)
    gl: Literal["egl", "osmesa"] = "egl"


class SimConfig(_Section):
    realtime: bool = Field(default=True, description="Pace physics with the wall clock (False: step on demand)")
    viewer: bool | Literal["auto"] = Field(default="auto",
                                           description="auto: the interactive viewer only when $DISPLAY is set")
    home_q_rad: list[float] | None = Field(default=None, min_length=6, max_length=7,
                                           description="Arm pose after a reset (None: the robot file's home)")
    object_seed: int | None = Field(default=None, ge=0, description="Object placement at start (None: nominal)")
    scene_hz: float = Field(default=50.0, ge=0, le=500, description="SceneState (objects, ee frames) rate; 0: off")
    max_catchup_steps: int = Field(default=50, ge=1, description="After a stall, drop time beyond this many steps")
    touch: TouchConfig = Field(default_factory=TouchConfig)
    cameras: CameraConfig = Field(default_factory=CameraConfig)


class XArmConfig(_Section):
    ip: dict[Side, str] = Field(default_factory=lambda: both_sides("192.168.1.208", "192.168.1.206"))
    connect_timeout_s: float = Field(default=5.0, gt=0)


class AbilityHandConfig(_Section):
    port: dict[Side, str] = Field(default_factory=lambda: both_sides("/dev/ttyUSB1", "/dev/ttyUSB0"))
    baudrate: int = 460800
    address: int = Field(default=0x50, ge=0, le=255)
    reply_timeout_s: float = Field(default=0.02, gt=0, description="Wait this long for a reply per command")
    reconnect_period_s: float = Field(default=0.5, gt=0)


class URConfig(_Section):
    """Universal Robots arms (the robot file's ``arm.hardware: ur-rtde``): ur-rtde's RTDE, script and
    dashboard ports of each controller."""

    host: dict[Side, str] = Field(default_factory=lambda: both_sides("192.168.1.102", "192.168.1.101"))


class LeapHandConfig(_Section):
    """LEAP hands (``hands.<side>.hardware: leap-dynamixel``): Dynamixel motors on one USB adapter per hand."""

    port: dict[Side, str] = Field(default_factory=lambda: both_sides("/dev/ttyUSB1", "/dev/ttyUSB0"))
    baudrate: int = Field(default=4_000_000, gt=0)
    ids: list[int] | None = Field(default=None, description="Motor id of each actuated joint, wire order "
                                  "(None: 0, 1, 2, ...)")
    current_limit_ma: float = Field(default=350.0, gt=0, le=1750, description="Current-based position "
                                    "control: the motors' goal current (the LEAP hand's usual 350 mA)")
    reconnect_period_s: float = Field(default=0.5, gt=0)


class RobotDriverConfig(ServiceConfig):
    backend: str = Field(default="mujoco", description="mujoco (simulation) or hardware (the robot file's "
                         "arm and hand backends: xArm7, UR e-Series, Ability hand, LEAP hand)")
    sides: list[Side] = Field(default_factory=lambda: list(SIDES), min_length=1, max_length=2)
    control_hz: float = Field(default=200.0, ge=50, le=1000, description="Safety filter and command rate")
    apply_on_arrival: bool = Field(
        default=True, description="a new command passes the safety filter and goes to the motors as it arrives "
        "(else at the next control tick: up to 1/control_hz later)")
    state_hz: float = Field(default=100.0, gt=0, description="Joint states and applied commands")
    tactile_hz: float = Field(default=100.0, gt=0)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    xarm: XArmConfig = Field(default_factory=XArmConfig)
    hand: AbilityHandConfig = Field(default_factory=AbilityHandConfig)
    ur: URConfig = Field(default_factory=URConfig)
    leap: LeapHandConfig = Field(default_factory=LeapHandConfig)

    @model_validator(mode="after")
    def _rates(self) -> RobotDriverConfig:
        if len(set(self.sides)) != len(self.sides):
            raise ValueError("sides must not repeat")
        if self.state_hz > self.control_hz or self.tactile_hz > self.control_hz:
            raise ValueError("state_hz and tactile_hz cannot exceed control_hz")
        return self
