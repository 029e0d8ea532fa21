"""L_arm = L_ik + L_sin + L_col (+ smoothing, environment) as CasADi expressions.

The default forms are sums of squared residuals ``L = Σ r_k(q)²`` so a Gauss-Newton Hessian
``2 JᵣᵀJᵣ`` is available (the exact Hessian diverged with these terms in our prototypes):

- IK: ``r_pos = √w_pos (p_ee − p_t)``, ``r_rot = √(w_rot/2) vec(R_ee − R_t)`` (‖R_ee − R_t‖²_F =
  8 sin²(θ/2), so ``Σ r_rot² = 4 w_rot sin²(θ/2) ≈ w_rot θ²``: smooth everywhere, even at θ = π).
- smoothing: ``r = √w_smooth (q − q_prev)``.
- collision (hinge): ``r_ij = √w_col max(0, d_act − d_ij)``, ``d_ij = |c_i − c_j| − r_i − r_j``, over
  this arm's pairs (same body and parent-child skipped) and pairs with the other arm's spheres
  (world positions given as a parameter: each arm sees the other's current command). The hand's
  coarse spheres (up to 7 cm) would hold it ~12 cm from the other arm, too far to pass or hold
  one object with the other hand: pairs of a hand with the other arm's links start at the shorter
  ``d_act_hand``, and the two hands' coarse pairs are left out. The hands meet on their fine
  spheres instead, the ones the safety filter keeps ``hand_margin_m`` apart: this hand's against
  the other hand's nearest few (a parameter picked per tick), from ``d_act_hands``. Without that
  hinge the solver steered the hand into the filter's floor, which refused step after step: the
  fitted spheres' pour stalled there ~17 s in 2 of 10 trials.
- environment: ``r_j = √w_env max(0, d_act_env − sdf(c_j) + r_j)`` for boxes (table, pedestal) and the floor
  (the fine spheres of the hand and the wrist, :func:`near_table_bodies`; the coarse ones elsewhere).
- singularity: ``r = √w_sin · a · max(0, 1 − m(q)/λ)``, ``m = √det(JJᵀ)``; ``a`` ∈ {0, 1} is set per
  solve from σ_min(J(q_prev)) < s_low (the paper's trigger).

The paper's own forms (``ik_form="paper"``: ``β_pos|Δp| + β_rot θ``; ``collision_form="paper"``:
``β_col / (Σ d_ij + ε)``) are added as plain scalar costs and need IPOPT.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np

from bunny.robots.description import FLOOR_Z_M, PEDESTAL_GEOM, TABLE_GEOM

from .kinematics import ArmKinematics, ArmModel

#: Static obstacles of the bimanual scene: (centre, half size) boxes [m].
OBSTACLE_BOXES: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    (TABLE_GEOM.center_m, TABLE_GEOM.half_size_m),
    (PEDESTAL_GEOM.center_m, PEDESTAL_GEOM.half_size_m),
)
FLOOR_Z = FLOOR_Z_M


def near_table_bodies(model: ArmModel) -> tuple[str, str]:
    """Bodies that work at the table: the hand's, and the wrist's above it in a side grasp. Their
    fine spheres enter the environment term: the xArm7's link 6 coarse sphere (7 cm) reached the
    table's hinge 15 mm before its fine ones (31 mm) and held the hand a centimetre or more above
    a cup's grasp."""
    return (model.hand_body, model.wrist_body)


#: Names of the scalar parameters, in order, after q_prev (joints), p_t (3), R_t (9, column-major).
SCALAR_PARAMS = ("w_pos", "w_rot", "w_smooth", "w_col", "w_env", "w_sin", "sin_active",
                 "d_act_m", "d_act_env_m", "lambda_sin", "paper_pos", "paper_rot", "paper_col", "paper_eps",
                 "d_act_hand_m", "d_act_hands_m")


@dataclass(frozen=True)
class ProblemSpec:
    """The structure of one arm's problem (what a built solver depends on)."""

    side: str
    collision: bool
    environment: bool
    singularity: bool
    ik_form: str = "squared"
    collision_form: str = "hinge"
    n_other: int = 0  # the other arm's coarse spheres seen as parameters
    #: Which of those are on its hand (empty: the other arm's layout is this arm's, as the project's
    #: robot's; a robot file's left and right hands are fitted apart).
    other_hand: tuple[bool, ...] = ()
    #: The other hand's fine spheres seen as parameters (the hand-to-hand hinge; 0: none).
    n_other_hand: int = 0

    def key(self, model: ArmModel, extra: dict | None = None) -> str:
        """Hash of the spec, the model numbers and solver options: the cache key."""
        fields = {k: v for k, v in asdict(self).items()
                  if k not in ("other_hand", "n_other_hand") or v}  # (keys from before them)
        h = hashlib.sha256(json.dumps({**fields, **(extra or {})}, sort_keys=True).encode())
        hash_model(h, model)
        return h.hexdigest()[:16]


def hash_model(h: hashlib._Hash, model: ArmModel) -> None:
    """Feed what generated code depends on to ``h``: the model's numbers and the obstacles."""
    for M in (*model.M_parent_joint, model.T_world_base, model.T_j7_ee):
        h.update(np.round(M, 12).tobytes())
    for s in model.spheres:
        h.update(np.round(np.r_[s.center_m, s.radius_m, s.joint], 12).tobytes())
    h.update(np.asarray(model.self_pairs, dtype=np.int64).tobytes())
    h.update(repr(OBSTACLE_BOXES).encode() + repr(FLOOR_Z).encode())


@dataclass
class Problem:
    """Symbols and expressions of one arm's NLP (x = q, p = parameters)."""

    spec: ProblemSpec
    x: ca.SX
    p: ca.SX
    f: ca.SX  # total cost
    r: ca.SX  # least-squares residuals (f = Σ r² + scalar paper terms)
    n_param: int
    H_gn: ca.SX  # Gauss-Newton Hessian 2 JᵣᵀJᵣ (valid when no paper terms)

    def fingerprint(self) -> str:
        """Hash of the problem's expressions (part of the cache key): a library built from any
        other objective is never loaded for this one, whatever the version constants say."""
        fn = ca.Function("problem", [self.x, self.p], [self.f, self.r, self.H_gn])
        return hashlib.sha256(fn.serialize().encode()).hexdigest()[:16]

    @property
    def least_squares(self) -> bool:
        return self.spec.ik_form == "squared" and not (self.spec.collision and self.spec.collision_form == "paper")


def _box_sdf(c: ca.SX, center: tuple[float, ...], half: tuple[float, ...]) -> ca.SX:
    d = ca.fabs(c - ca.DM(center)) - ca.DM(half)
    outside = ca.sqrt(ca.sumsqr(ca.fmax(d, 0)) + 1e-12)
    inside = ca.fmin(ca.mmax(d), 0)
    return outside + inside


def build_problem(kin: ArmKinematics, coarse: ArmKinematics, spec: ProblemSpec) -> Problem:
    """The NLP of one arm. ``kin`` gives the ee pose and Jacobian, ``coarse`` the cost spheres
    (both on the same joint symbols)."""
    q = kin.q_sym
    if coarse.q_sym is not q:
        raise ValueError("kin and coarse must share the joint symbol")
    q_prev = ca.SX.sym("q_prev", kin.model.n_joints)
    p_t = ca.SX.sym("p_t", 3)
    R_t = ca.reshape(ca.SX.sym("R_t", 9), 3, 3)
    sc = {n: ca.SX.sym(n) for n in SCALAR_PARAMS}
    other = ca.SX.sym("other", 4, spec.n_other) if spec.n_other else ca.SX(4, 0)  # rows x, y, z, r
    hands_other = ca.SX.sym("hands_other", 4, spec.n_other_hand) if spec.n_other_hand else ca.SX(4, 0)
    p = ca.vertcat(q_prev, p_t, ca.vec(R_t), *sc.values(), ca.vec(other), ca.vec(hands_other))

    def residuals(p_ee: ca.SX, R_ee: ca.SX, C: ca.SX, Cf: ca.SX, q_: ca.SX) -> tuple[list[ca.SX], ca.SX]:
        """Every least-squares residual but the singularity's, and the scalar paper terms, from the ee
        pose, the coarse (C) and fine (Cf) sphere centres and q: called on the kinematics for the cost,
        and on symbols for the Hessian's structure (below)."""
        res: list[ca.SX] = []
        scalar = ca.SX(0)
        dp = p_ee - p_t
        if spec.ik_form == "squared":
            res += [ca.sqrt(sc["w_pos"]) * dp, ca.sqrt(sc["w_rot"] / 2) * ca.vec(R_ee - R_t)]
        else:
            cos_theta = (ca.trace(R_t.T @ R_ee) - 1) / 2
            theta = ca.acos(ca.fmin(ca.fmax(cos_theta, -1 + 1e-9), 1 - 1e-9))
            scalar += sc["paper_pos"] * ca.sqrt(ca.sumsqr(dp) + 1e-12) + sc["paper_rot"] * theta
        res.append(ca.sqrt(sc["w_smooth"]) * (q_ - q_prev))

        rad = coarse.radii_m
        if spec.collision:
            dists: list[Any] = []
            hand_dists: list[Any] = []
            for i, j in coarse.model.self_pairs:
                dists.append(ca.norm_2(C[:, i] - C[:, j]) - rad[i] - rad[j])
            spheres = coarse.model.spheres
            fixed_height, hand_body = coarse.model.fixed_height_links, coarse.model.hand_body
            moving = [i for i, s in enumerate(spheres) if s.link not in fixed_height]
            hinge = spec.collision_form == "hinge"  # (the paper's form keeps every pair, as the paper has it)
            other_hand = spec.other_hand or tuple(s.body == hand_body for s in spheres)
            for i in moving:  # the other arm: its spheres (world, parameter) against this arm's moving ones
                for j in range(spec.n_other):
                    hands = (spheres[i].body == hand_body) + other_hand[j]
                    if hinge and hands == 2:
                        continue  # hand to hand: the filter's fine check
                    d_ij = ca.norm_2(C[:, i] - other[:3, j]) - rad[i] - other[3, j]
                    (hand_dists if hinge and hands else dists).append(d_ij)
            d = ca.vertcat(*dists)
            if hinge:
                res.append(ca.sqrt(sc["w_col"]) * ca.fmax(0, sc["d_act_m"] - d))
                if hand_dists:
                    res.append(ca.sqrt(sc["w_col"]) * ca.fmax(0, sc["d_act_hand_m"] - ca.vertcat(*hand_dists)))
                if spec.n_other_hand:  # this hand's fine spheres against the other hand's given ones
                    rf = kin.radii_m
                    mine = [i for i, s in enumerate(kin.model.spheres) if s.body == kin.model.hand_body]
                    d_hands = [ca.norm_2(Cf[:, i] - hands_other[:3, j]) - rf[i] - hands_other[3, j]
                               for i in mine for j in range(spec.n_other_hand)]
                    res.append(ca.sqrt(sc["w_col"]) * ca.fmax(0, sc["d_act_hands_m"] - ca.vertcat(*d_hands)))
            else:
                scalar += sc["paper_col"] / (ca.sum1(d) + sc["paper_eps"])
        if spec.environment:
            # The hand works at the table: its and the wrist's coarse enclosing spheres (up to 7 cm) would
            # hold it centimetres above it, so those bodies use the fine spheres the safety check uses.
            envs = []
            near_table = near_table_bodies(kin.model)
            for centers, kinematics, use in ((C, coarse, lambda s: s.body not in near_table),
                                             (Cf, kin, lambda s: s.body in near_table)):
                for i, s in enumerate(kinematics.model.spheres):
                    if s.link in kin.model.fixed_height_links or not use(s):
                        continue
                    c, r_i = centers[:, i], kinematics.radii_m[i]
                    for center, half in OBSTACLE_BOXES:
                        envs.append(_box_sdf(c, center, half) - r_i)
                    envs.append(c[2] - FLOOR_Z - r_i)
            res.append(ca.sqrt(sc["w_env"]) * ca.fmax(0, sc["d_act_env_m"] - ca.vertcat(*envs)))
        return res, scalar

    res, scalar = residuals(kin.p_ee, kin.R_ee, coarse.sphere_centers, kin.sphere_centers, q)
    r_z = ca.vertcat(*res)
    r_sin = ca.SX(0, 1)
    if spec.singularity:
        m = ca.sqrt(ca.det(kin.J @ kin.J.T) + 1e-12)
        r_sin = ca.sqrt(sc["w_sin"]) * sc["sin_active"] * ca.fmax(0, 1 - m / sc["lambda_sin"])
    r = ca.vertcat(r_z, r_sin)
    f = ca.sumsqr(r) + scalar
    return Problem(spec, q, p, f, r, int(p.numel()), _gauss_newton_hessian(kin, coarse, residuals, r_sin))


def _gauss_newton_hessian(kin: ArmKinematics, coarse: ArmKinematics,
                          residuals: Callable[..., tuple[list[ca.SX], ca.SX]], r_sin: ca.SX) -> ca.SX:
    """2 JᵣᵀJᵣ, through the quantities the residuals are built from: z = (p_ee, R_ee, the sphere
    centres, q). With G = ∂r/∂z (a row of a sphere pair touches one or two 3-blocks) and
    J_z = ∂z/∂q, JᵣᵀJᵣ = J_zᵀ (GᵀG) J_z: the same matrix as ``jacobian(r, q)ᵀ jacobian(r, q)``,
    in two thirds of the operations (85k against 130k for the full objective: the other arm's
    pairs share their sphere's 3×7 J_z block instead of each carrying its own row of 7). The
    singularity residual, a function of q through the ee Jacobian, adds its own row."""
    q = kin.q_sym
    z_parts = [kin.p_ee, ca.vec(kin.R_ee), ca.vec(coarse.sphere_centers), ca.vec(kin.sphere_centers), q]
    syms = [ca.SX.sym(name, e.numel()) for name, e in zip(("p_ee", "R_ee", "C", "Cf", "q"), z_parts, strict=True)]
    n_c, n_f = coarse.sphere_centers.shape[1], kin.sphere_centers.shape[1]
    res_s, _ = residuals(syms[0], ca.reshape(syms[1], 3, 3), ca.reshape(syms[2], 3, n_c),
                         ca.reshape(syms[3], 3, n_f), syms[4])
    z_sym, z = ca.vertcat(*syms), ca.vertcat(*z_parts)
    G = ca.jacobian(ca.vertcat(*res_s), z_sym)
    GtG = ca.substitute(G.T @ G, z_sym, z)
    J_z = ca.jacobian(z, q)
    H = J_z.T @ GtG @ J_z
    if r_sin.numel():
        j_sin = ca.jacobian(r_sin, q)
        H += j_sin.T @ j_sin
    return 2 * H


def pack_params(*, q_prev: np.ndarray, T_target: np.ndarray, scalars: dict[str, float],
                other_spheres: np.ndarray | None, n_other: int,
                other_hand_spheres: np.ndarray | None = None, n_other_hand: int = 0) -> np.ndarray:
    """The parameter vector of :func:`build_problem`; ``other_spheres`` (n_other, 4) and
    ``other_hand_spheres`` (n_other_hand, 4): x, y, z, r in the world (None: far away, i.e. no
    other arm)."""
    missing = set(SCALAR_PARAMS) - scalars.keys()
    if missing:
        raise ValueError(f"missing scalar parameters: {sorted(missing)}")
    blocks = []
    for name, spheres, n in (("other_spheres", other_spheres, n_other),
                             ("other_hand_spheres", other_hand_spheres, n_other_hand)):
        if spheres is None:
            block = np.zeros((4, n))
            block[2] = 1e3  # a kilometre up: no pair is active
        else:
            block = np.asarray(spheres, float).T
        if block.shape != (4, n):
            raise ValueError(f"{name} must be ({n}, 4), got {block.T.shape}")
        blocks.append(block.ravel(order="F"))
    return np.concatenate([q_prev, T_target[:3, 3], T_target[:3, :3].ravel(order="F"),
                           [scalars[n] for n in SCALAR_PARAMS], *blocks])
