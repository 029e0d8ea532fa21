"""Config of haptics-driver (every setting with its unit and default)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from bunny.messages import SIDES, Side, both_sides
from bunny.robots.robotfile import GLOVE_FINGERS
from bunny.service import ServiceConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class MotorConfig(_Strict):
    name: str
    sensors: list[int] | None = Field(default=None, description="Touch sensor indices (TactileFrame order) felt "
                                      "by this motor; None: the robot file's for the finger of this name "
                                      "(none: the motor stays off)")


def _default_motors() -> list[MotorConfig]:
    # The firmware's pin order: thumb 3, index 5, middle 6, ring 9, pinky 10 (firmware/README.md).
    return [MotorConfig(name=f) for f in GLOVE_FINGERS]


class BoardConfig(_Strict):
    port: str | None = Field(default=None, description="serial device or pyserial URL; "
                             "None: no board, commands only published")
    baud: int = Field(default=115200, gt=0)


class GroupConfig(_Strict):
    name: str
    joints: list[str] = Field(min_length=1, description="Hand joints (the robot file's names) the group's "
                              "baseline depends on")
    sensors: list[int] = Field(min_length=1)


class CalibrationConfig(_Strict):
    directory: str = Field(default="~/.local/share/bunny/haptics-calibration",
                           description="one JSON file per hand: <directory>/<side>.json")
    on_start: Literal["run", "load"] = Field(
        default="run", description="run: calibrate at every start (the paper); load: use the saved file, run if none")
    duration_s: float = Field(default=3.0, gt=0, description="no-contact recording time; "
                              "move the fingers, touch nothing")
    min_samples: int = Field(default=50, ge=2, description="recording continues past duration_s until this many")
    bin_rad: float = Field(default=0.05, gt=0, description="cell size of the joint-space baseline table")
    groups: list[GroupConfig] | None = Field(default=None, description="None: one per glove finger of the "
                                             "robot file's haptics mapping")


class ProcessingConfig(_Strict):
    lowpass_cutoff_hz: float = Field(default=10.0, gt=0)
    threshold_counts: float = Field(default=30.0, ge=0, description="activation threshold floor T, "
                                    "counts above baseline")
    threshold_noise_k: float = Field(default=4.0, ge=0, description="T is at least k x the calibration noise")
    full_scale_counts: float = Field(default=1000.0, ge=0, description="M = max(max(v), this); "
                                     "0: the paper's relative scaling")
    reduce: Literal["max", "mean"] = "max"


class HapticsDriverConfig(ServiceConfig):
    sides: list[Side] = Field(default_factory=lambda: list(SIDES), min_length=1)
    rate_hz: float = Field(default=100.0, ge=100.0, le=1000.0, description="frames to each board per second")
    stale_after_s: float = Field(default=0.1, gt=0, description="tactile or joint input older than this: motors 0")
    reconnect_s: float = Field(default=0.5, gt=0, description="retry period of a missing serial port")
    boards: dict[Side, BoardConfig] = Field(default_factory=lambda: both_sides(BoardConfig(), BoardConfig()))
    motors: list[MotorConfig] = Field(default_factory=_default_motors, min_length=1, max_length=16)
    processing: ProcessingConfig = Field(default_factory=ProcessingConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
