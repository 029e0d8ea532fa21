"""Config of hand-retarget: the service settings and the per-hand model files (``hands/*.yaml``).

A hand is described entirely by its YAML file (:class:`HandSpec`): the robot model, joint and
link names, which passive joints follow which active ones and by what law, the keypoint vectors
(human indices in the 21-point MANO layout, robot frame names), scale, weights, the fixed
rotation from the operator hand frame to the robot hand's base frame, and the output filter. A
new hand needs a new file, no code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from bunny.messages import Side
from bunny.robots.robotfile import Pose, Robot
from bunny.service import ServiceConfig

HANDS_DIR = Path(__file__).with_name("hands")

#: Optimisation variants. ``reduced``: only the active joints are variables, passive ones follow
#: their coupling (the paper's Eq. 2-3, the default). ``free``: every joint is a variable and the
#: coupling is ignored (no loop handling). ``constrained``: every joint is a variable and the
#: coupling is an equality constraint. The last two exist for the benchmark.
Variant = Literal["reduced", "free", "constrained"]
CouplingLaw = Literal["linear", "exact"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModelSource(_Strict):
    """Where the kinematic model comes from: a bunny.robots model or a URDF file."""

    builtin: Literal["hand"] | None = Field(default=None, description="bunny.robots URDF model name "
                                            "(side from the hand)")
    urdf: str | None = Field(default=None, description="URDF file; relative paths are relative to the hand file")

    @model_validator(mode="after")
    def _exactly_one(self) -> ModelSource:
        if (self.builtin is None) == (self.urdf is None):
            raise ValueError("model needs exactly one of 'builtin' or 'urdf'")
        return self


class PassiveJoint(_Strict):
    """A joint driven by one active joint: ``q = multiplier * q_source + offset_rad`` (linear law)
    or, with ``exact_law``, a named exact law (``ability_pip``: the Ability hand's four-bar)."""

    joint: str
    source: str
    multiplier: float = 1.0
    offset_rad: float = 0.0
    exact_law: Literal["ability_pip"] | None = None


class KeypointVector(_Strict):
    """One vector ``task - origin``: human keypoint indices (MANO-21) and robot frame names."""

    human_origin: int = Field(ge=0, lt=21)
    human_task: int = Field(ge=0, lt=21)
    robot_origin: str
    robot_task: str
    weight: float = Field(default=1.0, gt=0)


class FilterSpec(_Strict):
    """Output smoothing and rate limiting (applied to the active joints)."""

    alpha: float = Field(default=0.4, gt=0, le=1, description="Low-pass weight of the new solution (1: no filter)")
    max_speed_rad_s: float = Field(default=6.0, gt=0, description="Largest commanded joint speed")
    max_dt_s: float = Field(default=0.05, gt=0, description="Longest frame gap the speed limit credits")
    limit_inset_rad: float = Field(default=0.01, ge=0, le=0.2, description="Commands stay this far inside the "
                                   "active joints' limits: the robot-driver's margin, so it clamps none of them")


class HandSpec(_Strict):
    """Everything hand-retarget knows about one robot hand."""

    name: str
    side: Side
    model: ModelSource
    active_joints: list[str] = Field(min_length=1, description="Optimised joints, in command order (q_active_rad)")
    full_joints: list[str] = Field(min_length=1, description="All joints, in the order of q_full_rad")
    passive_joints: list[PassiveJoint] = Field(default_factory=list)
    coupling: CouplingLaw = "exact"
    vectors: list[KeypointVector] = Field(min_length=1)
    scale: float = Field(default=1.0, gt=0, description="alpha of Eq. 1: human vectors are multiplied by it")
    smoothness_weight: float = Field(default=1e-4, ge=0, description="beta of Eq. 1 (m^2 per rad^2): "
                                     "weight of |q - q_previous|^2")
    R_robot_operator: list[list[float]] = Field(description="Rows of the rotation: "
                                                "operator hand frame -> robot base frame")
    filter: FilterSpec = Field(default_factory=FilterSpec)

    @field_validator("R_robot_operator")
    @classmethod
    def _rotation(cls, R: list[list[float]]) -> list[list[float]]:
        a = np.asarray(R, dtype=float)
        if a.shape != (3, 3) or not np.allclose(a @ a.T, np.eye(3), atol=1e-6) or np.linalg.det(a) < 0.999:
            raise ValueError("R_robot_operator must be a 3x3 proper rotation")
        return R

    @model_validator(mode="after")
    def _joints_consistent(self) -> HandSpec:
        passive = [p.joint for p in self.passive_joints]
        if len(set(self.active_joints)) != len(self.active_joints):
            raise ValueError("active_joints has duplicates")
        if sorted(self.full_joints) != sorted(self.active_joints + passive):
            raise ValueError("full_joints must be exactly active_joints + passive joints")
        for p in self.passive_joints:  # (with coupling "exact", a joint without exact_law stays linear)
            if p.source not in self.active_joints:
                raise ValueError(f"passive joint {p.joint}: source {p.source} is not an active joint")
        return self

    def model_urdf(self, base_dir: Path) -> str:
        """The URDF text of the model."""
        if self.model.builtin is not None:
            from bunny.robots import build_urdf

            return build_urdf(self.model.builtin, self.side)
        path = Path(self.model.urdf or "")
        return (path if path.is_absolute() else base_dir / path).read_text()


def load_hand_spec(path: str | Path) -> tuple[HandSpec, Path]:
    """Read a hand file (a bare name like ``right_ability.yaml`` means the shipped one)."""
    p = Path(path)
    if not p.is_absolute() and not p.exists():
        p = HANDS_DIR / p
    try:
        data = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read hand file {p}: {exc}") from exc
    return HandSpec.model_validate(data), p.parent


#: The output filter of a hand from a robot file: the shipped Ability files' (the robot file says
#: nothing of filtering), its speed bound capped by the slowest joint's velocity limit.
ROBOT_FILTER = FilterSpec(alpha=0.5, max_speed_rad_s=6.0, max_dt_s=0.05)


def hand_spec_from_robot(robot: Robot, side: Side) -> tuple[HandSpec, str]:
    """The ``side`` hand of a robot file as a hand spec, and its URDF text: the actuated joints in
    wire order, the passive ones from the mimics (a named law stays exact), the vectors, the scale
    and the operator frame as the robot file gives them."""
    part, hand = robot.hands[side], robot.spec.hands[side]
    R = np.round(Pose(rpy_rad=hand.operator_frame_rpy_rad).matrix()[:3, :3], 12) + 0.0  # exact 0 and 1
    spec = HandSpec(
        name=f"{robot.name}_{side}", side=side,
        model=ModelSource(builtin="hand") if part.urdf_path is None else ModelSource(urdf=str(part.urdf_path)),
        active_joints=list(part.joint_names),
        full_joints=list(part.full_joint_names),
        passive_joints=[PassiveJoint(joint=m.joint, source=m.source, multiplier=m.multiplier, offset_rad=m.offset_rad,
                                     exact_law="ability_pip" if m.law == "ability_pip" else None)
                        for m in part.mimics],
        coupling="exact",
        vectors=[KeypointVector(**v.model_dump()) for v in hand.vectors],
        scale=hand.scale,
        R_robot_operator=R.tolist(),
        filter=ROBOT_FILTER.model_copy(update={"max_speed_rad_s": min(ROBOT_FILTER.max_speed_rad_s,
                                                                      *(j.velocity_rad_s for j in part.joints))}),
    )
    return spec, part.urdf.text


class SolverSpec(_Strict):
    """NLopt settings (per frame)."""

    algorithm: Literal["slsqp", "lbfgs", "mma"] = "slsqp"
    objective_scale: float = Field(default=100.0, gt=0, description="The solver minimises this times Eq. 1 (m^2): "
                                   "~1/(finger lever)^2 makes the Hessian O(1)")
    max_evaluations: int = Field(default=100, gt=0)
    ftol_abs: float = Field(default=1e-12, gt=0, description="Stop when the scaled objective changes less")
    ftol_rel: float = Field(default=1e-3, ge=0, description="Stop when the objective changes less, relatively (0: off)")
    xtol_abs_rad: float = Field(default=1e-4, gt=0, description="Stop when no joint moves more (rad)")
    constraint_tol: float = Field(default=1e-7, gt=0, description="Equality tolerance (constrained variant)")
    codegen: bool = Field(default=True, description="The reduced objective as generated C, compiled once per "
                          "machine (~0.3 s of gcc on first use); false, or no C compiler: in Python, the "
                          "same values, ~4x slower per solve")
    cache_dir: str | None = Field(default=None, description="Compiled objectives (default: "
                                  "$BUNNY_CACHE_DIR/hand-retarget, else ~/.cache/bunny/hand-retarget)")


class HandRetargetConfig(ServiceConfig):
    hands: dict[Side, str] | None = Field(
        default=None, description="Hand file per side (bare names: the shipped files in hands/, e.g. "
        "right_ability_pinch.yaml); default: the robot file's hands")
    variant: Variant = "reduced"
    coupling: CouplingLaw | None = Field(default=None, description="Override every hand's coupling law")
    solver: SolverSpec = Field(default_factory=SolverSpec)
    max_frame_age_s: float | None = Field(default=0.25, gt=0, description="Older frames are dropped (None: no check)")
    policy_max_target_age_s: float = Field(default=0.3, gt=0, description="policy targets inferred from an "
                                           "observation older than this are dropped [s]")
    max_keypoint_m: float = Field(default=0.5, gt=0, description="Keypoints farther from the wrist "
                                  "are rejected as garbage")
    solve_budget_ms: float = Field(default=1000 / 90, gt=0, description="A solve longer than this is counted "
                                   "({side}/solve_over_budget)")
    stats_window: int = Field(default=2000, gt=10, description="Solve times kept for the p50/p99 gauges")
