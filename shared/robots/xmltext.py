"""Number and attribute formatting shared by the MJCF and URDF generators.

``repr(float)`` round-trips exactly, so both formats carry bit-identical values.
"""

from __future__ import annotations

from collections.abc import Sequence
from xml.sax.saxutils import quoteattr


def num(x: float) -> str:
    return repr(float(x))


def vec(xs: Sequence[float]) -> str:
    return " ".join(num(x) for x in xs)


def attrs(**kw: str) -> str:
    return " ".join(f"{k}={quoteattr(v)}" for k, v in kw.items())
