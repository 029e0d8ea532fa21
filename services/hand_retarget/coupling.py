"""Coupling laws of the passive joints: a float path for the optimiser's Python objective and a
symbolic one for its compiled objective, the same law.

The float path (``law(q)``: value and slope, no numpy) is :mod:`bunny.robots.coupling`'s scalar
form in joint coordinates; ``law.expr(q)`` writes the same formula on a CasADi symbol, which the
compiled objective differentiates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca

from bunny.robots import PIP_LINEAR_OFFSET_RAD, pip_exact_scalar, pip_exact_xp


class Law(Protocol):
    """q_source -> (q_passive, d q_passive / d q_source), joint coordinates, unclamped."""

    def __call__(self, q: float) -> tuple[float, float]: ...

    def expr(self, q: ca.SX) -> ca.SX:
        """q_passive of a symbolic q_source (the same law)."""
        ...


@dataclass(frozen=True)
class Linear:
    """``q = multiplier * q_source + offset_rad``."""

    multiplier: float
    offset_rad: float

    def __call__(self, q: float) -> tuple[float, float]:
        return self.multiplier * q + self.offset_rad, self.multiplier

    def expr(self, q: ca.SX) -> ca.SX:
        return self.multiplier * q + self.offset_rad


class _CasadiMath:
    """The math namespace of :func:`bunny.robots.pip_exact_xp` on CasADi symbols."""

    cos, sin, sqrt, atan2 = ca.cos, ca.sin, ca.sqrt, ca.atan2

    @staticmethod
    def hypot(a: Any, b: Any) -> Any:
        return ca.sqrt(a * a + b * b)


class AbilityPip:
    """Exact four-bar law of the Ability Hand's PIPs in joint coordinates."""

    def __call__(self, q: float) -> tuple[float, float]:
        q2_abs, dq2 = pip_exact_scalar(q)
        return q2_abs - PIP_LINEAR_OFFSET_RAD, dq2

    def expr(self, q: ca.SX) -> ca.SX:
        return pip_exact_xp(q, _CasadiMath)[0] - PIP_LINEAR_OFFSET_RAD


EXACT_LAWS: dict[str, Law] = {"ability_pip": AbilityPip()}
