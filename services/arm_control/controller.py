"""One arm per tick: bounds, the solver, then a safety filter that every commanded q passes.

    ctl = ArmController.build("left", config)              # cached models and solvers
    step = ctl.step(q_prev, T_world_target, dt_s=1/90, other=other_arm_q_or_None, startup=True)
    step.q_rad       # within limits, |Δq| ≤ v_max·dt, sphere distances ≥ margin, σ_min ≥ floor

The optimiser works on a coarse sphere set (a few enclosing spheres per link) for speed; the
filter checks the fine set (every sphere of ``spheres.yaml``, fingers at the open pose) and
backs off along ``q_prev → q_solver`` until every check passes. ``q_prev`` itself passes by
induction; where it does not (a start in violation) a move is accepted only if it makes no
violated quantity worse.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bunny.arrays import clip
from bunny.frames import rotation_angle, rotation_axis_angle, slerp
from bunny.messages import Side
from bunny.robots.description import XARM7_TELEOP_V_MAX_RAD_S
from bunny.robots.robotfile import load_robot
from bunny.robots.spheres import STRUCTURAL_PAIR_M
from bunny.service import DEFAULT_ROBOT
from bunny.stat_names import SafetyCheck

from .checks import Measure, Measurement, coarse_on_hand, on_hand
from .config import ArmControlConfig, SolverConfig, Terms
from .kinematics import (
    ArmKinematics,
    ArmModel,
    coarse_model,
    load_arm_model,
    prune_structural_pairs,
    sigma_min,
)
from .objective import ProblemSpec, build_problem, pack_params
from .solver import CODEGEN_VERSION, NlpSolver, SolveOutput

#: Coarse pairs that never come closer than this are left out of the optimisation (speed).
COARSE_NEVER_CLOSE_M = 0.2
#: Damping of the least-squares estimate of a turn's joint rates (rad/s per m/s or rad/s): keeps
#: it bounded near a singularity, where the estimate says little room is left.
TURN_ROOM_DAMPING = 0.01
#: The other hand's fine spheres the hand-to-hand hinge sees: those nearest this hand at the
#: tick's start. A tick moves a hand a few millimetres, so the nearest few are the ones a step can
#: bring within the margin; all of them (28-46 a hand) would be ~1,000-2,000 pairs in the solver.
HAND_HINGE_SPHERES = 8
#: The hinge's pairs cost ~0.3 ms a solve (~1.5x the residuals): a second solver has them, used
#: while the hands are within this much of its activation at the tick's start (two arms close
#: at most ~2 cm a tick at v_max).
HANDS_NEAR_SLACK_M = 0.05


class _SharedKinematics(ArmKinematics):
    """Coarse spheres on the fine model's joint symbol (one expression graph per arm)."""

    def __init__(self, fine: ArmKinematics, model: ArmModel) -> None:
        self.model = model
        self.q_sym = fine.q_sym
        self._frames = fine._frames
        self.R_ee, self.p_ee, self.J = fine.R_ee, fine.p_ee, fine.J
        self.fk, self.jacobian = fine.fk, fine.jacobian
        self.radii_m = np.array([s.radius_m for s in model.spheres])
        self.sphere_centers = self.spheres_expr(fine.q_sym)
        import casadi as ca

        self.spheres = ca.Function("coarse_spheres", [fine.q_sym], [self.sphere_centers])


@dataclass(frozen=True)
class ArmModels:
    side: Side
    fine: ArmKinematics  # the check set
    coarse: ArmKinematics  # the cost set
    moving_fine: np.ndarray  # indices of fine spheres that are checked against the world / other arm
    moving_coarse: np.ndarray


@functools.cache
def arm_models(side: Side, robot: str = DEFAULT_ROBOT) -> ArmModels:
    """Kinematics and sphere sets of one arm of a robot (built once per process, ~1 s)."""
    fine0 = ArmKinematics(load_arm_model(side, robot=load_robot(robot)))
    fine = ArmKinematics(prune_structural_pairs(fine0, never_apart_m=STRUCTURAL_PAIR_M))
    c0 = _SharedKinematics(fine, coarse_model(fine.model))
    coarse = _SharedKinematics(fine, prune_structural_pairs(
        c0, never_apart_m=STRUCTURAL_PAIR_M, never_close_m=COARSE_NEVER_CLOSE_M))
    fixed_height = fine.model.fixed_height_links
    mf = np.array([i for i, s in enumerate(fine.model.spheres) if s.link not in fixed_height])
    mc = np.array([i for i, s in enumerate(coarse.model.spheres) if s.link not in fixed_height])
    return ArmModels(side, fine, coarse, mf, mc)


_SOLVERS: dict[tuple, NlpSolver] = {}


def get_solver(side: Side, terms: Terms, solver: SolverConfig, robot: str = DEFAULT_ROBOT,
               hands: bool = False, build_after: threading.Thread | None = None) -> tuple[NlpSolver, ProblemSpec]:
    """The solver of this structure, built once per process (and compiled once per machine).
    ``hands``: with the hand-to-hand hinge (hinge collision form only). ``build_after``: a
    background build waits for that one."""
    models = arm_models(side, robot)
    other = arm_models("right" if side == "left" else "left", robot)
    other_hand = () if robot == DEFAULT_ROBOT or not terms.collision else tuple(coarse_on_hand(other).tolist())
    n_other_hand = min(HAND_HINGE_SPHERES, len(hand_spheres(other))) if hands and has_hands_hinge(terms) else 0
    spec = ProblemSpec(side, terms.collision, terms.environment, terms.singularity, terms.ik_form,
                       terms.collision_form, n_other=len(other.coarse.model.spheres) if terms.collision else 0,
                       other_hand=other_hand, n_other_hand=n_other_hand)
    opts: dict[str, Any] = {"kind": solver.kind, "max_iter": solver.max_iter, "tol": solver.tol}
    key = (spec, solver.kind, solver.max_iter, solver.tol, solver.codegen, solver.cache_dir, robot)
    # what the compiled library depends on (CODEGEN_VERSION: the objective's form and parameters)
    # (IPOPT's own options are runtime settings: its compiled callbacks depend on the problem only)
    extra: dict[str, Any] = ({**opts, "objective": CODEGEN_VERSION} if solver.kind == "gauss_newton"
                             else {"kind": "ipopt", "callbacks": CODEGEN_VERSION})
    if key not in _SOLVERS:
        from pathlib import Path

        prob = build_problem(models.fine, models.coarse, spec)
        extra["problem"] = prob.fingerprint()
        _SOLVERS[key] = NlpSolver(prob, **opts, codegen=solver.codegen,
                                  cache_dir=Path(solver.cache_dir) if solver.cache_dir else None,
                                  key=spec.key(models.coarse.model, extra), background=solver.background_build,
                                  build_after=build_after)
    return _SOLVERS[key], spec


def _coarse_activations(models: ArmModels, other: ArmModels, act_m: float, act_hand_m: float) -> np.ndarray:
    """(moving coarse spheres, the other arm's coarse ones): where the solver's hinge against the
    other arm starts for each pair (arm to arm, a hand to the other's arm; -inf: hand to hand,
    which the coarse spheres leave to the fine ones), as in the objective."""
    hands = coarse_on_hand(models)[models.moving_coarse][:, None].astype(int) + coarse_on_hand(other)[None, :]
    return np.where(hands == 0, act_m, np.where(hands == 1, act_hand_m, -np.inf))


def has_hands_hinge(terms: Terms) -> bool:
    return terms.collision and terms.collision_form == "hinge"


def hand_spheres(models: ArmModels) -> np.ndarray:
    """Indices of the fine spheres on the hand."""
    return np.flatnonzero(on_hand(models))


@functools.cache
def get_measure(side: Side, codegen: bool, cache_dir: str | None, robot: str = DEFAULT_ROBOT) -> Measure:
    """The safety filter's compiled measurements of one arm, built once per process."""
    from pathlib import Path

    other = None if robot == DEFAULT_ROBOT else arm_models("right" if side == "left" else "left", robot)
    return Measure.build(arm_models(side, robot), codegen=codegen, cache_dir=Path(cache_dir) if cache_dir else None,
                         other=other)


@dataclass(frozen=True)
class Checks:
    """What the safety filter measures at one q."""

    self_m: float  # min surface distance over checked self pairs
    other_m: float  # min surface distance to the other arm, hand-to-hand pairs apart (inf if none)
    env_m: float  # min surface distance to table, pedestal, floor
    sigma_min: float
    hand_m: float = float("inf")  # min surface distance between the two hands (inf if none)

    @property
    def min_sphere_m(self) -> float:
        return min(self.self_m, self.other_m, self.env_m, self.hand_m)


@dataclass(frozen=True)
class ArmStep:
    q_rad: np.ndarray
    solve: SolveOutput | None  # None: no solve (hold)
    checks: Checks
    backoff: float  # fraction of the solver's step that was kept (1: all of it)
    sin_active: bool
    active_pairs: int  # fine pairs/obstacles within margin + activation
    pos_err_m: float
    rot_err_rad: float
    rejected_solution: bool = False
    notes: tuple[str, ...] = field(default_factory=tuple)
    #: the check that refused the solver's whole step, None if none did
    refused_by: SafetyCheck | None = None
    #: solved with the hand-to-hand hinge (the hands were near at the tick's start)
    hands_hinge: bool = False


class ArmController:
    """Solve and filter one arm. Pure logic: numpy in, numpy out."""

    def __init__(self, side: Side, config: ArmControlConfig) -> None:
        self.side = side
        self.config = config
        self.models = arm_models(side, config.robot)
        self.dls = config.solver.kind == "dls"
        if not self.dls:
            self.solver, self.spec = get_solver(side, config.terms, config.solver, config.robot)
            #: the same problem with the hand-to-hand hinge, for ticks that start with the hands near
            #: (built after the main one: most ticks need that one, and two builds per arm at once
            #: on 2 cores held a new robot's pipeline uncompiled for over 14 min)
            self.solver_hands: tuple[NlpSolver, ProblemSpec] | None = (
                get_solver(side, config.terms, config.solver, config.robot, hands=True,
                           build_after=self.solver.builder)
                if has_hands_hinge(config.terms) else None)
        m = self.models.fine.model
        s = config.safety
        self.q_lo = m.q_min_rad + s.limit_inset_rad
        self.q_hi = m.q_max_rad - s.limit_inset_rad
        self.v_max = np.asarray(s.v_max_rad_s if s.v_max_rad_s is not None else
                                (XARM7_TELEOP_V_MAX_RAD_S if config.robot == DEFAULT_ROBOT else m.v_limit_rad_s), float)
        if self.v_max.shape != (m.n_joints,):
            raise ValueError(f"safety.v_max_rad_s has {len(self.v_max)} values for the {m.n_joints} arm joints")
        sc = config.solver
        self.measure = get_measure(side, sc.codegen, sc.cache_dir, config.robot)
        self._other_measure = get_measure("right" if side == "left" else "left", sc.codegen, sc.cache_dir,
                                          config.robot)
        self._act_m, self._act_env_m = s.margin_m + s.activation_m, s.env_margin_m + s.env_activation_m
        self._act_hand_m = s.margin_m + s.hand_activation_m
        self._act_hands_m = s.hand_margin_m + s.hands_activation_m
        self._hands_near_m = self._act_hands_m + HANDS_NEAR_SLACK_M
        self._my_hand = hand_spheres(self.models)
        other = arm_models("right" if side == "left" else "left", config.robot)
        self._other_hand = hand_spheres(other)
        self._coarse_act_other = _coarse_activations(self.models, other, self._act_m, self._act_hand_m)
        self._last_sigma: tuple[bytes, float] | None = None  # (J's bytes, its σ_min)

    @property
    def solvers(self) -> tuple[NlpSolver, ...]:
        """Every solver a step may call (none for DLS)."""
        if self.dls:
            return ()
        return (self.solver,) + ((self.solver_hands[0],) if self.solver_hands is not None else ())

    @property
    def compiled(self) -> bool:
        """Every solver compiled (DLS: nothing to compile)."""
        return all(s.compiled for s in self.solvers)

    @property
    def building(self) -> bool:
        """A background build still running."""
        return any(s.builder is not None and s.builder.is_alive() for s in self.solvers)

    # -- geometry of the other arm, as this arm sees it
    def other_spheres(self, q_other: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(fine (n, 4), coarse (k, 4)) world spheres x, y, z, r of the other arm at ``q_other``."""
        if q_other is None:
            return None, None
        return self._other_measure.spheres(q_other)

    def nearest_other_hand(self, fine_world: np.ndarray, other_fine: np.ndarray | None, k: int) -> np.ndarray | None:
        """(k, 4): the other hand's ``k`` fine spheres nearest this hand, given this arm's world fine
        spheres (n, 4) (None: no other arm)."""
        if other_fine is None or k == 0:
            return None
        mine = fine_world[self._my_hand]
        theirs = other_fine[self._other_hand]
        d = np.linalg.norm(mine[:, None, :3] - theirs[None, :, :3], axis=-1) - mine[:, None, 3] - theirs[None, :, 3]
        return theirs[np.argsort(d.min(axis=0), kind="stable")[:k]]

    def checks(self, q: np.ndarray, other_fine: np.ndarray | None) -> tuple[Checks, int]:
        c, active, _ = self._checks(q, other_fine)
        return c, active

    def _checks(self, q: np.ndarray, other_fine: np.ndarray | None) -> tuple[Checks, int, np.ndarray]:
        """The checks at ``q``, the pairs within activation and ``T_world_ee`` (one compiled call)."""
        c, m = self._measured(q, other_fine)
        return c, m.active, m.T_world_ee

    def _measured(self, q: np.ndarray, other_fine: np.ndarray | None) -> tuple[Checks, Measurement]:
        m = self.measure(q, other_fine, self._act_m, self._act_env_m)
        return Checks(m.self_m, m.other_m, m.env_m, self._sigma_min(m.J), m.hand_m), m

    def _sigma_min(self, J: np.ndarray) -> float:
        """σ_min of J, remembered for the last J: a frame's command is where the next frame starts."""
        key = J.tobytes()
        if self._last_sigma is None or self._last_sigma[0] != key:
            self._last_sigma = (key, sigma_min(J))
        return self._last_sigma[1]

    def _acceptable(self, c: Checks, c_prev: Checks) -> bool:
        return self._refusal(c, c_prev) is None

    def _refusal(self, c: Checks, c_prev: Checks) -> SafetyCheck | None:
        """The first check that refuses ``c`` after ``c_prev``, or None."""
        s = self.config.safety
        eps = 1e-9
        checks: tuple[tuple[SafetyCheck, float, float, float], ...] = (
            ("self", c.self_m, c_prev.self_m, s.margin_m),
            ("other", c.other_m, c_prev.other_m, s.margin_m),
            ("env", c.env_m, c_prev.env_m, s.env_margin_m),
            ("hand", c.hand_m, c_prev.hand_m, s.hand_margin_m))
        for name, now, before, floor in checks:
            if not (now >= floor or now >= before - eps):  # below the floor and not improving (or NaN)
                return name
        if self.config.terms.singularity and not (
                c.sigma_min >= s.sigma_floor or c.sigma_min >= c_prev.sigma_min - eps):
            return "sigma"
        return None

    def _tick_s(self, dt_s: float) -> float:
        """The time a step may use: since the last command, capped at ``dt_max_s``."""
        return min(max(dt_s, 0.0), self.config.safety.dt_max_s)

    def bounds(self, q_prev: np.ndarray, dt_s: float, startup: bool) -> tuple[np.ndarray, np.ndarray]:
        s = self.config.safety
        dq = s.plan_speed_fraction * self.v_max * self._tick_s(dt_s) * (s.startup_speed_scale if startup else 1.0)
        lo = clip(self.q_lo, q_prev - dq, q_prev + dq)
        hi = clip(self.q_hi, q_prev - dq, q_prev + dq)
        return lo, hi

    def hold(self, q_prev: np.ndarray, q_other: np.ndarray | None = None) -> ArmStep:
        of, _ = self.other_spheres(q_other)
        c, active = self.checks(q_prev, of)
        return ArmStep(q_prev.copy(), None, c, 0.0, False, active, float("nan"), float("nan"))

    def step(self, q_prev: np.ndarray, T_world_target: np.ndarray, *, dt_s: float,
             q_other: np.ndarray | None = None, startup: bool = False) -> ArmStep:
        q_prev = np.asarray(q_prev, float)
        n = self.models.fine.model.n_joints
        if q_prev.shape != (n,) or not np.all(np.isfinite(q_prev)):
            raise ValueError(f"q_prev must be {n} finite numbers, got {q_prev!r}")
        T = np.asarray(T_world_target, float)
        other_fine, other_coarse = self.other_spheres(q_other)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            st = self.hold(q_prev, q_other)
            return ArmStep(st.q_rad, None, st.checks, 0.0, False, st.active_pairs, st.pos_err_m,
                           st.rot_err_rad, notes=("non-finite target: hold",))
        s, w = self.config.safety, self.config.weights
        lo, hi = self.bounds(q_prev, dt_s, startup)
        if self.dls:
            return self._dls_step(q_prev, T, lo, hi, other_fine)
        c_prev, m_prev = self._measured(q_prev, other_fine)
        active_prev, T_prev = m_prev.active, m_prev.T_world_ee
        sin_active = bool(self.config.terms.singularity and c_prev.sigma_min < s.s_low)
        scalars = {"w_pos": w.pos_per_m2, "w_rot": w.rot_per_rad2, "w_smooth": w.smooth_per_rad2,
                   "w_col": w.col_per_m2, "w_env": w.env_per_m2, "w_sin": w.sin,
                   "sin_active": float(sin_active), "d_act_m": self._act_m, "d_act_env_m": self._act_env_m,
                   "d_act_hand_m": self._act_hand_m, "d_act_hands_m": self._act_hands_m,
                   "lambda_sin": s.manipulability_lambda, "paper_pos": w.paper_pos_per_m,
                   "paper_rot": w.paper_rot_per_rad, "paper_col": w.paper_col_m, "paper_eps": w.paper_col_eps_m}
        # (in free space only: near a hinge, a goal a few millimetres off would pull too weakly
        # to work the arm past it, and it stalled there in the pour task)
        T_goal = (self._goal(T_prev, T, dt_s, lambda: self._near_other_arm(m_prev.coarse_world, other_coarse),
                             lambda dp, R_err: self._turn_room_rad(m_prev.J, q_prev, lo, hi, dp, R_err))
                  if active_prev == 0 else T)
        solver, spec = (self.solver_hands if self.solver_hands is not None and c_prev.hand_m < self._hands_near_m
                        else (self.solver, self.spec))
        k = spec.n_other_hand
        p = pack_params(q_prev=q_prev, T_target=T_goal, scalars=scalars,
                        other_spheres=other_coarse if spec.n_other else None, n_other=spec.n_other,
                        other_hand_spheres=self.nearest_other_hand(m_prev.fine_world, other_fine, k), n_other_hand=k)
        q0 = clip(q_prev, lo, hi)
        out = solver.solve(q0, lo, hi, p)
        q_sol = out.q_rad
        rejected = not np.all(np.isfinite(q_sol))
        if rejected:
            q_sol = q0
        q_sol = clip(q_sol, lo, hi)  # the solver honours bounds to its tolerance: make it exact
        kept, q_cmd, c_cmd, active, T_cmd = 0.0, q0, None, 0, T_prev
        t, refused_by = 1.0, None  # (the first refusal is the whole step's)
        for _ in range(s.filter_steps):
            q_try = clip(q_prev + t * (q_sol - q_prev), lo, hi)
            c_try, act, T_try = self._checks(q_try, other_fine)
            refusal = self._refusal(c_try, c_prev)
            if refusal is None:
                kept, q_cmd, c_cmd, active, T_cmd = t, q_try, c_try, act, T_try
                break
            refused_by = refused_by or refusal
            t *= 0.5
        if c_cmd is None:  # nothing along the step passed: hold (q0 is q_prev clipped into the bounds)
            c_cmd, active, T_cmd = self._checks(q0, other_fine)
            if not self._acceptable(c_cmd, c_prev):
                q_cmd, c_cmd, active, T_cmd = q_prev.copy(), c_prev, active_prev, T_prev
        pos_err = float(np.linalg.norm(T_cmd[:3, 3] - T[:3, 3]))
        rot_err = rotation_angle(T[:3, :3].T @ T_cmd[:3, :3])
        return ArmStep(q_cmd, out, c_cmd, kept, sin_active, active, pos_err, rot_err, rejected,
                       refused_by=refused_by, hands_hinge=k > 0)

    def step_joints(self, q_prev: np.ndarray, q_target: np.ndarray, *, dt_s: float,
                    q_other: np.ndarray | None = None) -> ArmStep:
        """Towards a joint target (a policy's) through the same safety filter as a solved step: the target
        clipped to the joint range and this tick's speed bounds, then the longest part of the way whose
        sphere distances and singularity pass (halving as ``step`` does), else a hold."""
        q_prev = np.asarray(q_prev, float)
        n = self.models.fine.model.n_joints
        if q_prev.shape != (n,) or not np.all(np.isfinite(q_prev)):
            raise ValueError(f"q_prev must be {n} finite numbers, got {q_prev!r}")
        q_target = np.asarray(q_target, float)
        if q_target.shape != (n,) or not np.all(np.isfinite(q_target)):
            st = self.hold(q_prev, q_other)
            return replace(st, notes=(f"target not {n} finite numbers: hold",))
        other_fine, _ = self.other_spheres(q_other)
        lo, hi = self.bounds(q_prev, dt_s, startup=False)
        q_goal = clip(q_target, lo, hi)
        c_prev, active_prev = self.checks(q_prev, other_fine)
        t, refused_by = 1.0, None  # (the first refusal is the whole step's)
        for _ in range(self.config.safety.filter_steps):
            q_try = q_prev + t * (q_goal - q_prev)
            c_try, act = self.checks(q_try, other_fine)
            refusal = self._refusal(c_try, c_prev)
            if refusal is None:
                return ArmStep(q_try, None, c_try, t, False, act, float("nan"), float("nan"),
                               notes=("clipped",) if not np.array_equal(q_goal, q_target) else (),
                               refused_by=refused_by)
            refused_by = refused_by or refusal
            t *= 0.5
        return ArmStep(q_prev.copy(), None, c_prev, 0.0, False, active_prev, float("nan"), float("nan"),
                       notes=("no safe part of the way: hold",), refused_by=refused_by)

    def _near_other_arm(self, coarse_world: np.ndarray, other_coarse: np.ndarray | None) -> bool:
        """Whether a pair of the solver's hinge against the other arm is within its activation
        (coarse spheres: they reach the other arm's ~4 cm before the fine ones that ``active`` counts)."""
        if other_coarse is None:
            return False
        mine = coarse_world[self.models.moving_coarse]
        d = (np.linalg.norm(mine[:, None, :3] - other_coarse[None, :, :3], axis=-1)
             - mine[:, None, 3] - other_coarse[None, :, 3])
        return bool(np.any(d < self._coarse_act_other))

    def _turn_room_rad(self, J: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, dp_m: np.ndarray,
                       R_err: np.ndarray) -> float:
        """How far [rad] the hand can turn about ``R_err``'s axis this tick within the joints' bounds
        ``lo``..``hi`` once the travel ``dp_m`` has its share (damped least squares at ``q``: the
        travel's joint step first, the turn with what each joint's bound leaves of it)."""
        axis, _ = rotation_axis_angle(R_err)
        if axis is None:
            return float("inf")
        P = J.T @ np.linalg.inv(J @ J.T + TURN_ROOM_DAMPING**2 * np.eye(6))
        dq_travel, dq_turn = P[:, :3] @ dp_m, P[:, 3:] @ axis  # rad, rad per rad
        turns = np.abs(dq_turn) > 1e-12
        room = np.where(dq_turn > 0, hi - q - dq_travel, lo - q - dq_travel)[turns] / dq_turn[turns]
        return max(0.0, float(np.min(room))) if room.size else float("inf")

    def _goal(self, T_now: np.ndarray, T: np.ndarray, dt_s: float, near_other_arm: Callable[[], bool],
              turn_room: Callable[[np.ndarray, np.ndarray], float]) -> np.ndarray:
        """This frame's goal: the target, or the pose the fractions of the way to it from ``T_now``
        which the goal speeds allow. Coupled (``solver.goal_coupled``, or beside the other arm, asked
        only where the fractions differ): the smaller fraction for position and rotation alike, so
        the hand keeps the operator's coordination; apart, the travel does not wait for a wide turn.
        A target beyond one frame's joint bounds otherwise gets a box-constrained best fit every
        frame, whose joints run at their caps in whatever direction cuts the residual (a longer
        joint path, with self-motion)."""
        sc = self.config.solver
        dt = self._tick_s(dt_s)
        a_pos = a_rot = 1.0
        if sc.goal_speed_m_s is not None:
            d = float(np.linalg.norm(T[:3, 3] - T_now[:3, 3]))
            a_pos = min(1.0, sc.goal_speed_m_s * dt / d) if d > 0 else 1.0
        if sc.goal_rot_speed_rad_s is not None:
            angle = rotation_angle(T_now[:3, :3].T @ T[:3, :3])
            w_max = sc.goal_rot_speed_rad_s
            if sc.goal_rot_speed_max_rad_s is not None and angle > w_max * dt:  # (where the cap binds)
                room_rad = turn_room(a_pos * (T[:3, 3] - T_now[:3, 3]), T[:3, :3] @ T_now[:3, :3].T)
                w_max = max(w_max, min(sc.goal_rot_speed_max_rad_s, room_rad / dt))
            a_rot = min(1.0, w_max * dt / angle) if angle > 0 else 1.0
        if a_pos != a_rot and (sc.goal_coupled or near_other_arm()):
            a_pos = a_rot = min(a_pos, a_rot)
        if a_pos >= 1.0 and a_rot >= 1.0:
            return T
        G = np.eye(4)
        G[:3, 3] = T_now[:3, 3] + a_pos * (T[:3, 3] - T_now[:3, 3])
        G[:3, :3] = slerp(T_now[:3, :3], T[:3, :3], a_rot)
        return G

    def _dls_step(self, q_prev: np.ndarray, T: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  other_fine: np.ndarray | None) -> ArmStep:
        """The baseline: one damped-least-squares step towards the target (the public code's IK);
        its checks are measured, never acted on."""
        t0 = time.perf_counter()
        sc = self.config.solver
        J, T_now = self.measure.ee(q_prev)
        R_err = T[:3, :3] @ T_now[:3, :3].T  # world-frame rotation still to go
        angle = rotation_angle(R_err)
        axis = np.array([R_err[2, 1] - R_err[1, 2], R_err[0, 2] - R_err[2, 0], R_err[1, 0] - R_err[0, 1]])
        n = np.linalg.norm(axis)
        w = axis / n * angle if n > 1e-9 else np.zeros(3)
        e = np.r_[T[:3, 3] - T_now[:3, 3], sc.dls_rot_weight_m * w]
        J[3:] *= sc.dls_rot_weight_m
        dq = J.T @ np.linalg.solve(J @ J.T + sc.dls_damping**2 * np.eye(6), e)
        q_cmd = clip(q_prev + dq, lo, hi)
        c, active, T_cmd = self._checks(q_cmd, other_fine)
        out = SolveOutput(q_cmd, 1, True, time.perf_counter() - t0, float(e @ e))
        return ArmStep(q_cmd, out, c, 1.0, False, active, float(np.linalg.norm(T_cmd[:3, 3] - T[:3, 3])),
                       rotation_angle(T[:3, :3].T @ T_cmd[:3, :3]))
