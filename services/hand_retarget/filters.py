"""Output shaping of the joint commands: a first-order low-pass and a joint speed limit."""

from __future__ import annotations

import numpy as np


class LowPass:
    """``y <- y + alpha (x - y)``: alpha = 1 passes the input through unchanged."""

    def __init__(self, alpha: float) -> None:
        if not 0 < alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {alpha}")
        self.alpha = alpha
        self.y: np.ndarray | None = None

    def reset(self, y: np.ndarray | None = None) -> None:
        self.y = None if y is None else np.array(y, dtype=float)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.y is None:
            self.y = np.array(x, dtype=float)
        else:
            self.y = self.y + self.alpha * (np.asarray(x, dtype=float) - self.y)
        return self.y.copy()


def limit_step(q_from: np.ndarray, q_to: np.ndarray, dt_s: float, max_speed_rad_s: float,
               max_dt_s: float) -> np.ndarray:
    """Move from ``q_from`` towards ``q_to`` by at most ``max_speed * dt`` per joint.

    ``dt`` is clamped to ``[0, max_dt_s]``: after a gap (tracking lost, a stalled stream) the
    first step is still small, so a large jump in the target becomes a ramp, not a snap.
    """
    step = max_speed_rad_s * min(max(dt_s, 0.0), max_dt_s)
    return q_from + np.clip(q_to - q_from, -step, step)
