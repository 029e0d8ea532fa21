"""The reduced objective (Eq. 1 with Eq. 3's chain rule) as one generated C function.

In Python an evaluation costs ~65 us: Pinocchio's forward pass and frame Jacobians, the coupling
laws as floats, a dozen small numpy operations. The same arithmetic is a few hundred flops: here
CasADi writes the hand's forward kinematics (revolute joints, the URDF's placements), the
couplings (clamped into the passive joints' limits) and the loss on symbols, differentiates it,
and the C is compiled once per machine (:mod:`bunny.compiled`). The value and gradient equal the
Python objective's to rounding (tested), so the solver takes the same steps.

    f = build(retargeter, cache_dir)        # None: no compiler, or a model it cannot write
    value, grad, q = f(x, target, x_prev)   # q: every joint at x (passive on the coupling)
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from bunny.compiled import BuildError, CFunction, compile_cached
from bunny.robots.chain import joint_axis

if TYPE_CHECKING:
    from .optimizer import VectorRetargeter

log = logging.getLogger("bunny.hand-retarget")

#: Bumped when what the generated function computes changes (part of the cache key).
OBJECTIVE_VERSION = 3

def _rotation(axis: tuple[float, float, float], q: ca.SX) -> ca.SX:
    """Rotation by ``q`` about a unit ``axis`` (Rodrigues)."""
    k = ca.DM(axis)
    K = ca.skew(k)
    return ca.DM.eye(3) + ca.sin(q) * K + (1 - ca.cos(q)) * (K @ K)


def objective_function(r: VectorRetargeter) -> ca.Function:
    """``hand_objective(x, target (N, 3), x_prev) -> (L, dL/dx, q)`` of a reduced retargeter (q:
    every joint in Pinocchio order, the passive ones on their clamped coupling).

    Raises ValueError for a joint type it does not write (only 1-dof revolute joints)."""
    if r.variant != "reduced":
        raise ValueError("only the reduced variant is compiled")
    m = r.model
    x = ca.SX.sym("x", r.nx)
    target = ca.SX.sym("target", len(r.spec.vectors), 3)
    x_prev = ca.SX.sym("x_prev", r.nx)
    q: list[ca.SX] = [ca.SX(0.0)] * m.nq
    for k, qi in enumerate(r._x_idx):
        q[int(qi)] = x[k]
    for qi, src, law in r._couplings:  # passive joints on their coupling, inside their limits
        v, lo, hi = law.expr(x[src]), float(r.lower[qi]), float(r.upper[qi])
        # clamped only strictly outside, as the Python objective does: on a limit the slope stays
        q[qi] = ca.if_else(v < lo, lo, ca.if_else(v > hi, hi, v))
    # forward kinematics: world rotation and position of every joint, parents first
    R: list[ca.SX] = [ca.SX.eye(3)]
    p: list[ca.SX] = [ca.SX.zeros(3)]
    for j in range(1, m.njoints):
        axis = joint_axis(m, j)  # (any direction a URDF gives, e.g. 0 0 -1)
        if axis is None:
            raise ValueError(f"joint {m.names[j]!r} is a {m.joints[j].shortname()}: the compiled objective writes "
                             "revolute joints only")
        M = m.jointPlacements[j]
        parent = m.parents[j]
        R.append(R[parent] @ ca.DM(M.rotation) @ _rotation(axis, q[m.joints[j].idx_q]))
        p.append(R[parent] @ ca.DM(M.translation) + p[parent])
    rows = [ca.DM(r._P[k]).T for k in range(len(r._P))]  # frames on the base keep their constant row
    for k, fid in r._moving:
        f = m.frames[fid]
        rows[k] = (R[f.parentJoint] @ ca.DM(f.placement.translation) + p[f.parentJoint]).T
    P = ca.vertcat(*rows)  # (F, 3)
    e = target - ca.DM(r._S) @ P
    dx = x - x_prev
    value = ca.sum1(ca.DM(r._weights) * ca.sum2(e * e)) + r.spec.smoothness_weight * ca.sumsqr(dx)
    return ca.Function("hand_objective", [x, target, x_prev], [value, ca.gradient(value, x), ca.vertcat(*q)],
                       ["x", "target", "x_prev"], ["value", "grad", "q"])


def build(r: VectorRetargeter, cache_dir: Path) -> Objective | None:
    """The compiled objective of ``r``, or None (logged: the Python objective runs instead)."""
    try:
        fn = objective_function(r)
    except ValueError as exc:
        log.warning("%s: the objective stays in Python: %s", r.spec.name, exc)
        return None
    key = hashlib.sha256(f"hand objective {OBJECTIVE_VERSION}".encode() + fn.serialize().encode()).hexdigest()[:16]
    try:
        lib = compile_cached(fn, f"hand-{key}", cache_dir)
        return None if lib is None else Objective(CFunction(fn, lib))  # its own buffers
    except BuildError as exc:
        log.error("%s: the objective stays in Python: %s", r.spec.name, exc)
        return None


class Objective:
    """The compiled objective of one retargeter, called on its own buffers: the solve's target
    and previous x are set once (:meth:`set_solve`), each evaluation writes only x."""

    def __init__(self, f: CFunction) -> None:
        self._f = f
        self._x, self._target, self._x_prev = f.inputs
        self._value, self._grad, self._q = (o.reshape(-1, order="F") for o in f.outputs)

    def set_solve(self, target: np.ndarray, x_prev: np.ndarray) -> None:
        self._target[:] = np.asarray(target, dtype=float).reshape(-1, order="F")
        self._x_prev[:] = x_prev

    def value_into(self, x: np.ndarray, grad_out: np.ndarray, scale: float) -> float:
        """``scale`` L(x), with ``scale`` dL/dx written into ``grad_out`` (if it has room)."""
        self._x[:] = x
        self._f.evaluate()
        if grad_out.size:
            np.multiply(self._grad, scale, out=grad_out)
        return scale * float(self._value[0])

    def __call__(self, x: np.ndarray, target: np.ndarray, x_prev: np.ndarray) -> tuple[float, np.ndarray]:
        """(L(x), dL/dx) for any target and x_prev."""
        self.set_solve(target, x_prev)
        grad = np.empty(len(x))
        return self.value_into(x, grad, 1.0), grad

    def joints(self, x: np.ndarray) -> np.ndarray:
        """Every joint (Pinocchio order) at ``x``, the passive ones on their clamped coupling."""
        self._x[:] = x
        self._f.evaluate()
        return self._q.copy()
