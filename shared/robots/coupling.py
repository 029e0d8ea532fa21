"""The four-bar coupling of the Ability Hand's PIP joints (q2 driven by q1).

Two angle conventions:

* ``q2_abs``: the angle of the distal link relative to the proximal link's line, as in
  PSYONIC's linkage (exact law) and the older linear law ``q2_abs = 1.05851325 q1 + 0.72349796``.
* ``q2_joint``: our model's joint coordinate (newer PSYONIC convention: the q2 origin carries
  yaw 0.766 rad and ``q2_joint = 1.05851325 q1``). ``q2_joint = q2_abs - 0.72349796``, so the
  linear law is exactly the model's mimic/equality ``q2_joint = 1.05851325 q1``.

All functions accept floats or numpy arrays (vectorised) and return numpy values, except
:func:`pip_exact_scalar` (floats in, floats out) for per-evaluation hot paths.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .description import FINGER_Q2_RANGE_RAD, PIP_MULTIPLIER

PIP_LINEAR_MULTIPLIER = PIP_MULTIPLIER  # 1.05851325
PIP_LINEAR_OFFSET_RAD = 0.72349796  # q2_abs - q2_joint
Q2_JOINT_LIMITS_RAD = FINGER_Q2_RANGE_RAD  # (0, 1.844)

# PSYONIC's linkage (mm, rad)
_T_OFFSET_RAD = 0.084474
_L1_MM = 38.6104
_L2_MM = 36.875
_L3_MM = 9.1241
_P3X_MM, _P3Y_MM = 9.47966, -0.62133

__all__ = [
    "PIP_LINEAR_MULTIPLIER",
    "PIP_LINEAR_OFFSET_RAD",
    "Q2_JOINT_LIMITS_RAD",
    "clamp_q2_joint",
    "pip_exact",
    "pip_exact_derivative",
    "pip_exact_joint",
    "pip_exact_scalar",
    "pip_exact_xp",
    "pip_linear",
    "pip_linear_derivative",
    "pip_linear_joint",
    "q2_abs_to_joint",
    "q2_joint_to_abs",
]


def pip_linear(q1: ArrayLike) -> NDArray[np.float64]:
    """Linear stand-in, absolute angle: ``q2_abs = 1.05851325 q1 + 0.72349796``."""
    return PIP_LINEAR_MULTIPLIER * np.asarray(q1, dtype=float) + PIP_LINEAR_OFFSET_RAD


def pip_linear_derivative(q1: ArrayLike) -> NDArray[np.float64]:
    """``d q2 / d q1`` of the linear law (the multiplier, broadcast to q1's shape)."""
    return np.full_like(np.asarray(q1, dtype=float), PIP_LINEAR_MULTIPLIER)


def _linkage_xy(q1: Any, xp: Any) -> tuple[Any, Any]:
    """(q2_abs, d q2_abs / d q1) of PSYONIC's four-bar linkage, written component-wise so the
    same formula runs on floats (``xp = math``, the optimiser's hot path: ~100x faster than
    numpy on a scalar) and on arrays (``xp = numpy``)."""
    t = q1 + _T_OFFSET_RAD
    p1x, p1y = _L1_MM * xp.cos(t), _L1_MM * xp.sin(t)
    dp1x, dp1y = -p1y, p1x  # d p1 / dt
    vx, vy = p1x - _P3X_MM, p1y - _P3Y_MM
    d = xp.hypot(vx, vy)
    ex, ey = vx / d, vy / d
    nx, ny = -ey, ex  # e rotated +90 deg
    dd = ex * dp1x + ey * dp1y
    dex, dey = (dp1x - ex * dd) / d, (dp1y - ey * dd) / d
    dnx, dny = -dey, dex
    k = _L2_MM**2 - _L3_MM**2
    a = k / (2 * d) + d / 2  # distance from p3 to the chord's foot along e
    da = (-k / (2 * d * d) + 0.5) * dd
    h = xp.sqrt(_L2_MM**2 - a * a)
    dh = -a * da / h
    # the "second" intersection of circle(p3, L2) and circle(p1, L3): the +n side
    p2x, p2y = _P3X_MM + a * ex + h * nx, _P3Y_MM + a * ey + h * ny
    dp2x = da * ex + a * dex + dh * nx + h * dnx
    dp2y = da * ey + a * dey + dh * ny + h * dny
    wx, wy = p2x - p1x, p2y - p1y
    dwx, dwy = dp2x - dp1x, dp2y - dp1y
    q2 = xp.atan2(wy, wx) - t
    q2 = (q2 + math.pi) % (2 * math.pi) - math.pi
    dq2 = (wx * dwy - wy * dwx) / (wx * wx + wy * wy) - 1.0
    return q2, dq2


def pip_exact_xp(q1: Any, xp: Any) -> tuple[Any, Any]:
    """(q2_abs, d q2_abs / d q1) of the exact law in any math namespace with ``cos``, ``sin``,
    ``hypot``, ``sqrt`` and ``atan2`` (``math``, ``numpy``, or one over CasADi symbols: the
    compiled retargeting objective writes the same law as the float path)."""
    return _linkage_xy(q1, xp)


def _linkage(q1: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    q2, dq2 = _linkage_xy(np.asarray(q1, dtype=float), np)
    return np.asarray(q2), np.asarray(dq2)


def pip_exact_scalar(q1: float) -> tuple[float, float]:
    """(q2_abs, d q2_abs / d q1) for one float: the same law as :func:`pip_exact`, no numpy."""
    return _linkage_xy(float(q1), math)


def pip_exact(q1: ArrayLike) -> NDArray[np.float64]:
    """Exact linkage law, absolute angle ``q2_abs`` (0.7110 at q1 = 0, 2.5437 at 1.74)."""
    return _linkage(q1)[0]


def pip_exact_derivative(q1: ArrayLike) -> NDArray[np.float64]:
    """Analytic ``d q2_abs / d q1`` of :func:`pip_exact`."""
    return _linkage(q1)[1]


def q2_abs_to_joint(q2_abs: ArrayLike) -> NDArray[np.float64]:
    """Absolute linkage angle -> model joint coordinate (``q2_abs - 0.72349796``)."""
    return np.asarray(q2_abs, dtype=float) - PIP_LINEAR_OFFSET_RAD


def q2_joint_to_abs(q2_joint: ArrayLike) -> NDArray[np.float64]:
    """Model joint coordinate -> absolute linkage angle."""
    return np.asarray(q2_joint, dtype=float) + PIP_LINEAR_OFFSET_RAD


def clamp_q2_joint(q2_joint: ArrayLike) -> NDArray[np.float64]:
    """Clamp a q2 joint coordinate to the model's limits [0, 1.844] rad."""
    lo, hi = Q2_JOINT_LIMITS_RAD
    return np.clip(np.asarray(q2_joint, dtype=float), lo, hi)


def pip_linear_joint(q1: ArrayLike) -> NDArray[np.float64]:
    """Linear law in joint coordinates: exactly ``1.05851325 q1`` (the model's mimic)."""
    return q2_abs_to_joint(pip_linear(q1))


def pip_exact_joint(q1: ArrayLike, clamp: bool = True) -> NDArray[np.float64]:
    """Exact law in joint coordinates, clamped to the joint limits by default
    (unclamped it is -0.0125 rad at q1 = 0, below the lower limit)."""
    q2 = q2_abs_to_joint(pip_exact(q1))
    return clamp_q2_joint(q2) if clamp else q2
