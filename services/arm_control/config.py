"""Config of arm-control. Every weight, limit and threshold with its unit (README.md explains them).

Cost terms (``Σ`` of squared residuals, dimensionless "cost units"):

    L = w_pos·|p_ee − p_t|² + w_rot·θ²  (θ: angle of R_tᵀR_ee; exactly 4·w_rot·sin²(θ/2))
      + w_smooth·|q − q_prev|²
      + w_col·Σ_pairs max(0, d_act − d_ij)²        (self and arm-arm sphere pairs; hand-hand on fine spheres)
      + w_env·Σ_spheres max(0, d_act_env − sdf_j)² (table, pedestal, floor; d_act_env = env_margin + env_activation)
      + w_sin·a·max(0, 1 − m(q)/λ)²                 (m = √det(JJᵀ), a = 1 iff σ_min(J(q_prev)) < s_low)
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from bunny.messages import InitMode
from bunny.robots.description import XARM7_TELEOP_V_MAX_RAD_S
from bunny.service import ServiceConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Weights(_Strict):
    """Objective weights; the cost is dimensionless, so each weight carries 1/(unit of its residual)²."""

    pos_per_m2: float = Field(default=1000.0, ge=0, description="w_pos [1/m²]: 1 cm error costs 0.1")
    rot_per_rad2: float = Field(default=100.0, ge=0, description="w_rot [1/rad²]: 0.1 rad (5.7°) costs 1 (≈ 3 cm)")
    smooth_per_rad2: float = Field(default=2.5, ge=0, description="w_smooth [1/rad²] on q − q_prev: damping, "
                                   "as DLS's λ² = 0.05² m²/rad² is at w_pos (2.5 = 1000 × 0.0025)")
    col_per_m2: float = Field(default=1.0e4, ge=0, description="w_col [1/m²] on sphere-pair hinge depth")
    env_per_m2: float = Field(default=1.0e4, ge=0, description="w_env [1/m²] on sphere-obstacle hinge depth")
    sin: float = Field(default=10.0, ge=0, description="w_sin [1] on the manipulability hinge (0 … 1)")
    # The paper's forms (IPOPT only): L_ik = β_pos|Δp| + β_rot·θ, L_col = β_col / (Σ dist + ε)
    paper_pos_per_m: float = Field(default=30.0, ge=0, description="β_pos [1/m] of the paper's L_ik")
    paper_rot_per_rad: float = Field(default=3.0, ge=0, description="β_rot [1/rad] of the paper's L_ik")
    paper_col_m: float = Field(default=0.05, ge=0, description="β_col [m] of the paper's L_col")
    paper_col_eps_m: float = Field(default=1e-3, gt=0, description="ε [m] of the paper's L_col")


class Terms(_Strict):
    """Which terms the optimisation carries (structure: changing one builds another solver)."""

    collision: bool = Field(default=True, description="self and arm-arm sphere pairs")
    environment: bool = Field(default=True, description="table, pedestal and floor")
    singularity: bool = True
    ik_form: Literal["squared", "paper"] = "squared"
    collision_form: Literal["hinge", "paper"] = "hinge"


class Safety(_Strict):
    """Hard limits every commanded q satisfies (checked after the solver, whatever it returned)."""

    margin_m: float = Field(default=0.01, ge=0, description="min surface distance of any checked sphere pair "
                            "/ sphere-obstacle [m]")
    activation_m: float = Field(default=0.05, gt=0, description="hinge starts this far beyond the margin [m]")
    # Two hands pass or hold one object: the hand's coarse cost spheres (up to 7 cm) would hold it
    # ~12 cm from the other arm, so its hinge is shorter; the two hands' hinge is on their fine
    # spheres (the filter's) and shorter still: the solver stops the hands about where it starts.
    hand_margin_m: float = Field(default=0.015, ge=0, description="min surface distance between the two hands' "
                                 "fine spheres [m]")
    hand_activation_m: float = Field(default=0.01, gt=0, description="hinge of a hand with the other arm's links "
                                     "starts this far beyond margin_m [m]")
    hands_activation_m: float = Field(default=0.003, gt=0, description="hinge between the two hands' fine "
                                      "spheres starts this far beyond hand_margin_m [m]")
    # Grasping happens at the table: a wide hinge there would hold the hand centimetres above it.
    env_margin_m: float = Field(default=0.005, ge=0, description="min surface distance of any moving sphere "
                                "to table, pedestal, floor [m]")
    env_activation_m: float = Field(default=0.01, gt=0, description="environment hinge starts "
                                    "this far beyond env_margin_m [m]")
    s_low: float = Field(default=0.05, gt=0, description="σ_min(J) below which the singularity term is on "
                         "[m/rad, mixed]")
    manipulability_lambda: float = Field(default=0.01, gt=0, description="λ: m = √det(JJᵀ) at which the hinge vanishes")
    sigma_floor: float = Field(default=0.02, ge=0, description="hard floor on σ_min(J) when the singularity term is on")
    v_max_rad_s: list[float] | None = Field(
        default=None, min_length=6, max_length=7, description="per-joint speed cap [rad/s]: |Δq| ≤ v_max·dt each "
        f"tick (None: the robot's: the project's {list(XARM7_TELEOP_V_MAX_RAD_S)}, the public Bunny client's; "
        "another robot's robot file velocity limits)")
    dt_s: float = Field(default=1 / 90, gt=0, le=0.1, description="nominal tick [s] (one hand-tracking frame)")
    dt_max_s: float = Field(default=1 / 30, gt=0, le=0.2, description="a longer gap between frames "
                            "still moves only v_max·dt_max [s]")
    limit_inset_rad: float = Field(default=0.01, ge=0, description="stay this far inside "
                                   "the model's joint limits [rad]")
    plan_speed_fraction: float = Field(default=0.85, gt=0, le=1, description="steps are bounded by this share "
                                       "of v_max: the robot-driver flags a command faster than v_max by its arrival, "
                                       "and commands arrive with jitter (the baseline, as the public code: 1)")
    startup_speed_scale: float = Field(default=1 / 3, gt=0, le=1, description="v_max factor "
                                       "until the arm has reached the operator")
    reached_pos_m: float = Field(default=0.02, gt=0, description="start-up ends when within this position error [m] …")
    reached_rot_rad: float = Field(default=0.1, gt=0, description="… and this orientation error [rad]")
    filter_steps: int = Field(default=6, ge=1, le=20, description="back-off steps "
                              "along q_prev → q_solver when a check fails")


class SolverConfig(_Strict):
    kind: Literal["gauss_newton", "ipopt", "dls"] = Field(
        default="gauss_newton", description="gauss_newton: sqpmethod + qrqp with a Gauss-Newton Hessian; "
        "dls: the baseline of the public code (one damped-least-squares IK step per frame, no collision or "
        "singularity handling, no safety filter; joint and speed bounds only)")
    dls_damping: float = Field(default=0.05, gt=0, description="λ of dls: dq = Jᵀ(JJᵀ + λ²I)⁻¹ e")
    dls_rot_weight_m: float = Field(default=0.1, gt=0, description="dls: metres one radian "
                                    "of orientation error counts as")
    codegen: bool = Field(default=True, description="generate C and compile it once (cached): "
                          "gauss_newton the whole solver, ipopt its callbacks; no compiler: uncompiled")
    background_build: bool = Field(default=True, description="a solver not yet in the cache is compiled "
                                   "in a background thread while the uncompiled one runs "
                                   "(false: start once it is compiled)")
    goal_speed_m_s: float | None = Field(default=0.25, gt=0, description="in free space (no hinge active), "
                                         "each frame's goal is the pose on the way from the current ee to the target "
                                         "no further than this speed allows [m/s] (None: no cap)")
    goal_rot_speed_rad_s: float | None = Field(default=0.8, gt=0, description="… and this turning speed [rad/s]")
    goal_rot_speed_max_rad_s: float | None = Field(default=1.5, gt=0, description="the turning speed rises "
                                                   "from goal_rot_speed_rad_s up to this where the joints' bounds "
                                                   "leave room this tick once the travel has its share [rad/s] "
                                                   "(None: it does not)")
    goal_coupled: bool = Field(default=False, description="true: the smaller of the two fractions of the way "
                               "applies to both (the hand keeps the operator's coordination, but a wide turn "
                               "holds the hand's travel back to the turn's pace); false: each its own, "
                               "except near the other arm (within the solver's hinge against it), where "
                               "they stay coupled")
    max_iter: int = Field(default=10, ge=1, le=200)
    tol: float = Field(default=1e-6, gt=0)
    cache_dir: str | None = Field(default=None, description="compiled solvers "
                                  "(default $BUNNY_CACHE_DIR/arm-control or ~/.cache/bunny/arm-control)")


class Teleop(_Strict):
    """Human-to-robot mapping: initialisation, clutch, filtering, jump rejection."""

    auto_init_mode: InitMode | None = Field(default="align_separately", description="initialise at start "
                                            "without a request (None: wait for one)")
    motion_scale: float = Field(default=1.0, gt=0, le=5, description="robot metres per operator metre "
                                "(an init request overrides)")
    stable_hold_s: float = Field(default=1.0, ge=0, description="hold the hands still this long to engage [s]")
    stable_radius_m: float = Field(default=0.03, gt=0, description="… within this distance of where they started [m]")
    filter_pos_alpha: float = Field(default=0.4, gt=0, le=1, description="wrist position low-pass per frame (1 = off)")
    filter_rot_alpha: float = Field(default=0.4, gt=0, le=1, description="wrist rotation slerp per frame (1 = off)")
    jump_m: float = Field(default=0.15, gt=0, description="a wrist moving more than this in one frame is a jump [m] …")
    jump_rad: float = Field(default=1.0, gt=0, description="… or rotating more than this [rad]")
    jump_confirm_frames: int = Field(default=10, ge=1, description="a jumped wrist that stays put "
                                     "this many frames is re-anchored (no robot jump)")
    stale_after_s: float = Field(default=0.2, gt=0, description="no new frame for this long: both arms hold [s]")
    max_frame_age_s: float = Field(default=0.5, gt=0, description="frames captured longer ago "
                                   "than this are dropped [s]")


class PolicyInput(_Strict):
    """A policy's joint targets (policy-runner's), followed while the control source is ``policy``."""

    max_target_age_s: float = Field(default=0.3, gt=0, description="targets inferred from an observation "
                                    "older than this are dropped [s]")
    stale_after_s: float = Field(default=0.3, gt=0, description="no new target for this long: both arms hold [s]")


class ArmControlConfig(ServiceConfig):
    weights: Weights = Field(default_factory=Weights)
    terms: Terms = Field(default_factory=Terms)
    safety: Safety = Field(default_factory=Safety)
    solver: SolverConfig = Field(default_factory=SolverConfig)
    teleop: Teleop = Field(default_factory=Teleop)
    policy: PolicyInput = Field(default_factory=PolicyInput)
    hold_publish_hz: float = Field(default=30.0, gt=0, description="rate of hold commands while not following [Hz]")
    loop_hz: float = Field(default=100.0, gt=0, description="rate of the staleness and hold checks "
                           "(frames are solved as they arrive) [Hz]")
    state_resync_rad: float = Field(default=0.2, gt=0, description="measured q this far from the last command: "
                                    "restart from measured [rad]")
    require_other_arm: bool = Field(default=True, description="an arm only moves once "
                                    "the other arm's q is known (arm-arm checks)")

    @model_validator(mode="after")
    def _paper_forms_need_ipopt(self) -> ArmControlConfig:
        if self.solver.kind != "ipopt" and "paper" in (self.terms.ik_form, self.terms.collision_form):
            raise ValueError("the paper's ik_form/collision_form need solver.kind=ipopt")
        return self
