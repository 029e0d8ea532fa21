"""Scalar, allocation-free coupling laws for the per-evaluation hot path.

The optimiser evaluates each law several hundred times a second per finger, so it uses the
float path of :mod:`bunny.robots.coupling` (``pip_exact_scalar``, no numpy) in joint
coordinates; the linear law is built from its multiplier and offset.
"""

from __future__ import annotations

from collections.abc import Callable

from bunny.robots import PIP_LINEAR_OFFSET_RAD, pip_exact_scalar

#: A coupling law: q_source -> (q_passive, d q_passive / d q_source), joint coordinates, unclamped.
Law = Callable[[float], tuple[float, float]]

def ability_pip(q1: float) -> tuple[float, float]:
    """Exact four-bar law in joint coordinates: (q2_joint, d q2 / d q1), unclamped."""
    q2_abs, dq2 = pip_exact_scalar(q1)
    return q2_abs - PIP_LINEAR_OFFSET_RAD, dq2


def linear(multiplier: float, offset_rad: float) -> Law:
    """``q = multiplier * q_source + offset_rad``."""
    def law(q: float) -> tuple[float, float]:
        return multiplier * q + offset_rad, multiplier
    return law


EXACT_LAWS: dict[str, Law] = {"ability_pip": ability_pip}
