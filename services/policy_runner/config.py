"""Config of policy-runner (every setting with its unit and default)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from bunny.service import ServiceConfig


class PolicyRunnerConfig(ServiceConfig):
    policy: str = Field(default="", description="a LeRobot checkpoint directory (a training run's output, a "
                        "checkpoint, or its pretrained_model/), or module:attribute of a Python policy")
    name: str = Field(default="", description="the name it drives under (arm-control's control source); '': "
                      "the policy's own (a LeRobot checkpoint's: its training run's folder)")
    policy_python: str | None = Field(default=None, description="the Python that runs a LeRobot checkpoint "
                                      "(one with lerobot and torch; None: this one)")
    device: str = Field(default="cpu", description="torch device of a LeRobot policy")
    torch_threads: int = Field(default=1, ge=0, description="torch's CPU threads for a LeRobot policy (0: "
                               "torch's default, one per core: on a small machine they contend with the "
                               "pipeline's own processes)")
    fps: float | None = Field(default=None, gt=0, le=200, description="inference rate [Hz] (None: the "
                              "policy's, i.e. its training dataset's)")
    publish_hz: float = Field(default=50.0, gt=0, le=500, description="each step's targets are sent again at "
                              "this rate until the next (arm-control credits a command with one frame's motion) [Hz]")
    chunking: Literal["ensemble", "receding"] = Field(default="ensemble", description="ensemble: ask every "
                                                      "step, ACT's temporal ensemble; receding: run "
                                                      "n_action_steps of a chunk, then ask again")
    ensemble_m: float = Field(default=0.01, ge=0, description="ACT's ensemble weight exp(-m i), i = 0 the oldest")
    n_action_steps: int = Field(default=8, ge=1, description="receding: actions run from each chunk")
    start: bool = Field(default=True, description="ask arm-control to let the policy drive once it is loaded "
                        "(else: bunny policy start)")
    max_obs_age_s: float = Field(default=0.2, gt=0, description="an observation whose joint state is older "
                                 "than this is not inferred on: hold [s]")
    inference_timeout_s: float = Field(default=1.0, gt=0, description="a step whose inference takes longer "
                                       "holds (counted) [s]")
    limit_tolerance_rad: float = Field(default=0.05, ge=0, description="targets this far outside a joint's "
                                       "range are clipped; farther, the step holds (counted) [rad]")
    record_task: str = Field(default="", description="record each rollout as an episode of this task, tagged "
                             "policy:<name> ('': record nothing of its own)")
