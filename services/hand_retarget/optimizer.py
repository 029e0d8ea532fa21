"""Vector retargeting (the paper's Eq. 1-3) on a Pinocchio model, solved with NLopt.

Objective over the optimisation variables ``x``::

    L(x) = sum_i w_i |alpha v_i - (p_task_i(q) - p_origin_i(q))|^2 + beta |x - x_prev|^2

with ``q = q(x)`` the full joint vector. Three variants (:data:`~.config.Variant`):

* ``reduced`` (default, the paper's method): ``x`` = the active joints only; every passive joint
  is ``q_j = c_j(x)`` in the forward pass (clamped into its limits) and, in the backward pass, its
  Jacobian column is added to its source's: ``J_x = J_q · dq/dx`` (Eq. 3). Passive joints are
  consistent with the coupling by construction.
* ``free``: ``x`` = every joint, the coupling ignored (no loop handling; benchmark only).
* ``constrained``: ``x`` = every joint, ``q_j - c_j(x) = 0`` as NLopt equality constraints.

Gradients are analytic (frame Jacobians from Pinocchio, ``LOCAL_WORLD_ALIGNED`` in the hand's
fixed base frame) and are exactly the gradient of the value returned. No finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import nlopt
import numpy as np
import pinocchio as pin

from bunny.compiled import default_cache_dir

from . import compiled
from .config import CouplingLaw, HandSpec, SolverSpec, Variant
from .coupling import EXACT_LAWS, Law, Linear

_ALGORITHMS = {"slsqp": nlopt.LD_SLSQP, "lbfgs": nlopt.LD_LBFGS, "mma": nlopt.LD_MMA}


@dataclass(frozen=True)
class Solution:
    """One solve. ``q_active``/``q_full`` follow the hand file's joint orders."""

    q_active: np.ndarray
    q_full: np.ndarray
    success: bool
    cost: float
    evaluations: int
    status: str


class VectorRetargeter:
    """One hand's retargeting problem: build once, then :meth:`solve` every frame (warm-started)."""

    def __init__(self, spec: HandSpec, urdf: str, *, variant: Variant = "reduced",
                 coupling: CouplingLaw | None = None, solver: SolverSpec | None = None) -> None:
        self.spec = spec
        self.variant: Variant = variant
        self.coupling: CouplingLaw = coupling or spec.coupling
        self.solver = solver or SolverSpec()
        model = pin.buildModelFromXML(urdf)
        self.model = model
        self.data = model.createData()

        def q_index(name: str) -> int:
            if not model.existJointName(name):
                raise ValueError(f"{spec.name}: joint {name!r} is not in the model")
            jid = model.getJointId(name)
            if model.nqs[jid] != 1 or model.nvs[jid] != 1:
                raise ValueError(f"{spec.name}: joint {name!r} is not a 1-dof joint")
            return int(model.idx_qs[jid])

        if set(spec.full_joints) != {model.names[j] for j in range(1, model.njoints)}:
            raise ValueError(f"{spec.name}: full_joints must name every joint of the model")
        self._full_idx = np.array([q_index(n) for n in spec.full_joints])  # pinocchio q index per full joint
        self._active_idx = np.array([q_index(n) for n in spec.active_joints])
        self.lower = model.lowerPositionLimit.copy()  # pinocchio order
        self.upper = model.upperPositionLimit.copy()
        if not (np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper))):
            raise ValueError(f"{spec.name}: every joint needs finite limits")
        #: Limits of the active joints (command order) and of all joints (hand-file order).
        self.active_lower, self.active_upper = self.lower[self._active_idx], self.upper[self._active_idx]
        self.full_lower, self.full_upper = self.lower[self._full_idx], self.upper[self._full_idx]

        # Couplings: (passive q index, source position among the active joints, law).
        active_pos = {n: i for i, n in enumerate(spec.active_joints)}
        self._couplings: list[tuple[int, int, Law]] = []
        for p in spec.passive_joints:
            if self.coupling == "exact" and p.exact_law is not None:
                law = EXACT_LAWS[p.exact_law]
            else:
                law = Linear(p.multiplier, p.offset_rad)
            self._couplings.append((q_index(p.joint), active_pos[p.source], law))

        # Keypoint vectors: frames (unique), their ids, the pairs, the weights.
        names: list[str] = []
        for v in spec.vectors:
            for f in (v.robot_origin, v.robot_task):
                if not model.existFrame(f):
                    raise ValueError(f"{spec.name}: frame {f!r} is not in the model")
                if f not in names:
                    names.append(f)
        # Frames on the root (the base) never move: their position is set once, Jacobian zero.
        self._P = np.zeros((len(names), 3))
        self._J = np.zeros((len(names), 3, model.nv))
        self._J2 = self._J.reshape(-1, model.nv)  # a view: (F * 3, nv)
        pin.framesForwardKinematics(model, self.data, pin.neutral(model))
        self._moving: list[tuple[int, int]] = []
        for k, f in enumerate(names):
            fid = model.getFrameId(f)
            self._P[k] = self.data.oMf[fid].translation
            if model.frames[fid].parentJoint != 0:
                self._moving.append((k, fid))
        self._task = np.array([names.index(v.robot_task) for v in spec.vectors])
        self._origin = np.array([names.index(v.robot_origin) for v in spec.vectors])
        # Vectors as one linear map of the frame positions: V = S @ P, S (N, F) of +1/-1.
        self._S = np.zeros((len(spec.vectors), len(names)))
        self._S[np.arange(len(spec.vectors)), self._task] += 1.0
        self._S[np.arange(len(spec.vectors)), self._origin] -= 1.0
        self._weights = np.array([v.weight for v in spec.vectors])
        self._human_task = np.array([v.human_task for v in spec.vectors])
        self._human_origin = np.array([v.human_origin for v in spec.vectors])
        self.R_robot_operator = np.asarray(spec.R_robot_operator, dtype=float)

        # Variables.
        if variant == "reduced":
            self._x_idx = self._active_idx
        else:
            self._x_idx = np.arange(model.nq)  # pinocchio order
        self.nx = len(self._x_idx)
        self.x_lower = self.lower[self._x_idx].copy()
        self.x_upper = self.upper[self._x_idx].copy()
        self._q = np.zeros(model.nq)  # work buffer of the objective
        self._opt = self._make_opt()
        self._x_last = self._x_neutral()
        # Per-solve inputs of the objective.
        self._target = np.zeros((len(spec.vectors), 3))
        self._x_prev = self._x_last.copy()
        self._best: tuple[float, np.ndarray | None] = (np.inf, None)
        self._compiled: compiled.Objective | None = None
        if variant == "reduced" and self.solver.codegen:
            cache = Path(self.solver.cache_dir) if self.solver.cache_dir else default_cache_dir("hand-retarget")
            self._compiled = compiled.build(self, cache)

    @property
    def compiled(self) -> bool:
        """True when the objective runs as generated C (else in Python: the same values)."""
        return self._compiled is not None

    # ----------------------------------------------------------------------- kinematics
    def _x_neutral(self) -> np.ndarray:
        """The pose closest to q = 0 inside the limits, passive joints on their coupling."""
        q_active = np.clip(np.zeros(len(self._active_idx)), self.lower[self._active_idx],
                           self.upper[self._active_idx])
        return self._q_from_active(q_active)[self._x_idx].copy()

    def _couple(self, q: np.ndarray, q_active: np.ndarray) -> list[float]:
        """Set every passive joint of ``q`` from the active values (command order), clamped into
        its limits; returns each passive joint's d q / d q_source (0 where clamped)."""
        slopes = []
        for qi, src, law in self._couplings:
            value, slope = law(float(q_active[src]))
            if value < self.lower[qi]:
                value, slope = self.lower[qi], 0.0
            elif value > self.upper[qi]:
                value, slope = self.upper[qi], 0.0
            q[qi] = value
            slopes.append(slope)
        return slopes

    def _q_from_active(self, q_active: np.ndarray) -> np.ndarray:
        """Pinocchio q of active joints (command order), passive joints from the coupling."""
        q = np.zeros(self.model.nq)
        q[self._active_idx] = q_active
        self._couple(q, np.asarray(q_active, dtype=float))
        return q

    def full_from_active(self, q_active: np.ndarray) -> np.ndarray:
        """q_full (hand-file order) of active joints (command order), passive from the coupling."""
        return self._q_from_active(q_active)[self._full_idx]

    def coupling_residual(self, q_full: np.ndarray) -> float:
        """Largest |q_passive - c(q_active)| of a full vector (hand-file order), rad."""
        q = np.zeros(self.model.nq)
        q[self._full_idx] = q_full
        ref = q.copy()
        self._couple(ref, q[self._active_idx])
        return float(np.max(np.abs(ref - q), initial=0.0))

    def _kinematics(self, q: np.ndarray, with_jacobians: bool) -> None:
        """Frame positions into ``self._P`` (F, 3) and translational Jacobians into ``self._J``
        (F, 3, nv), in the base frame. Frames fixed to the root keep their constant rows."""
        m, d = self.model, self.data
        if with_jacobians:
            pin.computeJointJacobians(m, d, q)
        else:
            pin.forwardKinematics(m, d, q)
        P, J = self._P, self._J
        for k, fid in self._moving:
            P[k] = pin.updateFramePlacement(m, d, fid).translation
            if with_jacobians:
                J[k] = pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)[:3]

    def robot_vectors(self, q_full: np.ndarray) -> np.ndarray:
        """The robot's keypoint vectors (N, 3) of a full joint vector (hand-file order), metres."""
        q = np.zeros(self.model.nq)
        q[self._full_idx] = q_full
        self._kinematics(q, with_jacobians=False)
        return self._P[self._task] - self._P[self._origin]

    def target_vectors(self, keypoints_operator: np.ndarray) -> np.ndarray:
        """Scaled human vectors (N, 3) in the robot base frame from MANO-21 keypoints in the
        operator hand frame (21, 3)."""
        p = keypoints_operator @ self.R_robot_operator.T
        return self.spec.scale * (p[self._human_task] - p[self._human_origin])

    # ----------------------------------------------------------------------- objective
    def objective(self, x: np.ndarray, target: np.ndarray, x_prev: np.ndarray) -> tuple[float, np.ndarray]:
        """(L(x), dL/dx) of Eq. 1 for the current variant (compiled where it is)."""
        if self._compiled is not None:
            return self._compiled(x, target, x_prev)
        return self.python_objective(x, target, x_prev)

    def python_objective(self, x: np.ndarray, target: np.ndarray, x_prev: np.ndarray) -> tuple[float, np.ndarray]:
        """:meth:`objective` on Pinocchio in Python: the specification the compiled one is tested against."""
        q = self._q
        q[self._x_idx] = x
        reduced = self.variant == "reduced"
        if reduced:
            slopes = self._couple(q, x)
        self._kinematics(q, with_jacobians=True)
        e = target - self._S @ self._P  # (N, 3) residuals
        we = self._weights[:, None] * e
        dx = x - x_prev
        beta = self.spec.smoothness_weight
        value = float(np.vdot(we, e) + beta * np.vdot(dx, dx))
        # d/dq sum_i w_i |e_i|^2 = -2 sum_f (S^T W e)_f . J_f
        grad_q = -2.0 * ((self._S.T @ we).reshape(-1) @ self._J2)
        grad = grad_q[self._x_idx] + 2.0 * beta * dx
        if reduced:  # Eq. 3: each passive joint's gradient, through its coupling, onto its source
            for (qi, src, _), slope in zip(self._couplings, slopes, strict=True):
                grad[src] += slope * grad_q[qi]
        return value, grad

    def _nlopt_objective(self, x: np.ndarray, grad: np.ndarray) -> float:
        # Scaled so its Hessian is O(1): the quasi-Newton solvers start from the identity, and
        # unscaled (m^2, Hessian ~1e-3) their first steps are tiny and trip the x tolerance.
        scale = self.solver.objective_scale
        if self._compiled is not None:  # the hot path: the solve's target and x_prev are set
            scaled = self._compiled.value_into(x, grad, scale)
        else:
            value, g = self.python_objective(x, self._target, self._x_prev)
            scaled = scale * value
            if grad.size:
                grad[:] = scale * g
        if scaled < self._best[0]:
            self._best = (scaled, x.copy())
        return scaled

    def _constraints(self, result: np.ndarray, x: np.ndarray, grad: np.ndarray) -> None:
        """h_j(x) = q_passive_j - c_j(q_source_j) = 0 (constrained variant), x in pinocchio order."""
        for k, (qi, src, law) in enumerate(self._couplings):
            si = int(self._active_idx[src])
            value, slope = law(float(x[si]))
            if value < self.lower[qi]:
                value, slope = self.lower[qi], 0.0
            elif value > self.upper[qi]:
                value, slope = self.upper[qi], 0.0
            result[k] = x[qi] - value
            if grad.size:
                grad[k, :] = 0.0
                grad[k, qi] = 1.0
                grad[k, si] = -slope

    def _make_opt(self) -> nlopt.opt:
        opt = nlopt.opt(_ALGORITHMS[self.solver.algorithm], self.nx)
        opt.set_lower_bounds(self.x_lower)
        opt.set_upper_bounds(self.x_upper)
        opt.set_min_objective(self._nlopt_objective)
        opt.set_ftol_abs(self.solver.ftol_abs)
        opt.set_ftol_rel(self.solver.ftol_rel)
        opt.set_xtol_abs(self.solver.xtol_abs_rad)
        opt.set_maxeval(self.solver.max_evaluations)
        if self.variant == "constrained" and self._couplings:
            if self.solver.algorithm != "slsqp":
                raise ValueError("the constrained variant needs the slsqp algorithm")
            opt.add_equality_mconstraint(self._constraints, [self.solver.constraint_tol] * len(self._couplings))
        return opt

    # ----------------------------------------------------------------------- solving
    def reset(self, q_active: np.ndarray | None = None) -> None:
        """Forget the warm start (back to the neutral pose, or to ``q_active``)."""
        if q_active is None:
            self._x_last = self._x_neutral()
        else:
            self._x_last = self._q_from_active(q_active)[self._x_idx].copy()

    def solve(self, target: np.ndarray) -> Solution:
        """Minimise Eq. 1 for target vectors (N, 3), warm-started from the previous solution.

        Never raises for a solver problem: ``success`` False (then the caller holds).
        """
        self._target = np.asarray(target, dtype=float)
        self._x_prev = self._x_last
        if self._compiled is not None:
            self._compiled.set_solve(self._target, self._x_prev)
        x0 = np.clip(self._x_last, self.x_lower, self.x_upper)
        self._best = (np.inf, None)
        try:
            x = self._opt.optimize(x0)
            code = self._opt.last_optimize_result()
            success, status = code > 0, f"nlopt {code}"
            cost = self._opt.last_optimum_value() / self.solver.objective_scale
        except nlopt.RoundoffLimited:
            # SLSQP's "more than 3 iterations without progress": the best point seen is good.
            x, success, status = self._best[1], self._best[1] is not None, "roundoff"
            cost = self._best[0] / self.solver.objective_scale
        except Exception as exc:  # any solver or model error: the caller holds its last command
            x, success, status, cost = None, False, f"error: {type(exc).__name__}: {exc}", float("inf")
        evaluations = int(self._opt.get_numevals())
        if x is None or not np.all(np.isfinite(x)):
            return Solution(np.full(len(self._active_idx), np.nan), np.full(self.model.nq, np.nan),
                            False, float("inf"), evaluations, status if x is None else "non-finite")
        x = np.clip(np.asarray(x, dtype=float), self.x_lower, self.x_upper)
        if self._compiled is not None:  # the same projection onto the coupling, compiled
            q = self._compiled.joints(x)
        else:
            q = np.zeros(self.model.nq)
            q[self._x_idx] = x
            if self.variant != "free":  # the real hand follows its linkage: project onto the coupling
                self._couple(q, q[self._active_idx])
        if success:
            self._x_last = x
        return Solution(q[self._active_idx].copy(), q[self._full_idx].copy(), success, float(cost),
                        evaluations, status)
