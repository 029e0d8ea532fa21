"""The four-bar coupling of the Ability Hand's PIP joints (q2 driven by q1).

Two angle conventions:

* ``q2_abs``: the angle of the distal link relative to the proximal link's line, as in
  PSYONIC's linkage (exact law) and the older linear law ``q2_abs = 1.05851325 q1 + 0.72349796``.
* ``q2_joint``: our model's joint coordinate (newer PSYONIC convention: the q2 origin carries
  yaw 0.766 rad and ``q2_joint = 1.05851325 q1``). ``q2_joint = q2_abs - 0.72349796``, so the
  linear law is exactly the model's mimic/equality ``q2_joint = 1.05851325 q1``.

All functions accept floats or numpy arrays (vectorised) and return numpy values.
"""

from __future__ import annotations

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
_P3_MM = np.array([9.47966, -0.62133])

__all__ = [
    "PIP_LINEAR_MULTIPLIER",
    "PIP_LINEAR_OFFSET_RAD",
    "Q2_JOINT_LIMITS_RAD",
    "clamp_q2_joint",
    "pip_exact",
    "pip_exact_derivative",
    "pip_exact_joint",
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


def _linkage(q1: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(q2_abs, d q2_abs / d q1) of PSYONIC's four-bar linkage."""
    t = np.asarray(q1, dtype=float) + _T_OFFSET_RAD
    ct, st = np.cos(t), np.sin(t)
    p1 = np.stack([_L1_MM * ct, _L1_MM * st], axis=-1)
    dp1 = np.stack([-_L1_MM * st, _L1_MM * ct], axis=-1)  # d p1 / dt
    v = p1 - _P3_MM
    d = np.linalg.norm(v, axis=-1)
    e = v / d[..., None]
    n = np.stack([-e[..., 1], e[..., 0]], axis=-1)  # e rotated +90 deg
    dd = np.sum(e * dp1, axis=-1)
    de = (dp1 - e * dd[..., None]) / d[..., None]
    dn = np.stack([-de[..., 1], de[..., 0]], axis=-1)
    k = _L2_MM**2 - _L3_MM**2
    a = k / (2 * d) + d / 2  # distance from p3 to the chord's foot along e
    da = (-k / (2 * d**2) + 0.5) * dd
    h = np.sqrt(_L2_MM**2 - a**2)
    dh = -a * da / h
    # the "second" intersection of circle(p3, L2) and circle(p1, L3): the +n side
    p2 = _P3_MM + a[..., None] * e + h[..., None] * n
    dp2 = da[..., None] * e + a[..., None] * de + dh[..., None] * n + h[..., None] * dn
    w = p2 - p1
    dw = dp2 - dp1
    q2 = np.arctan2(w[..., 1], w[..., 0]) - t
    q2 = (q2 + np.pi) % (2 * np.pi) - np.pi
    dq2 = (w[..., 0] * dw[..., 1] - w[..., 1] * dw[..., 0]) / np.sum(w * w, axis=-1) - 1.0
    return q2, dq2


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
