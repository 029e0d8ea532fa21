"""The pure signal path: FSR counts -> PWM duty per motor (the paper's Algorithm 1).

Per tactile frame of one hand::

    v      = fsr_counts - baseline(q)            zero-drift calibration (calibration.py)
    v_hat  = low-pass(v)                         first order, cutoff in Hz, per sensor
    m      = reduce(v_hat over each motor's sensors)   max (default) or mean
    pwm    = clip(floor((m - T) * 255 / (M - T)), 0, 255)          Algorithm 1

``T`` (the activation threshold, counts above baseline) is the larger of a configured floor
and ``threshold_noise_k`` x the calibration's noise of the noisiest mapped sensor.

What "max" means: ``M = max(max_i m_i, full_scale_counts)``: the largest motor signal of *this*
frame (the paper's max(V_hat)), but never less than ``full_scale_counts``. With the floor a
light touch gives a light vibration instead of full power (the paper's purely relative scaling
would drive the strongest finger at 255 whatever the force); ``full_scale_counts = 0`` restores
the paper's behaviour. Edge cases: every m <= T, or M <= T, gives all zeros (no division);
NaN/inf inputs drive nothing (0) and take no part in M.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from bunny_services.haptics_driver.calibration import ABILITY_SENSORS, Baseline

PWM_MAX = 255
#: floor() tolerance: an exactly representable quotient such as 51.0 must not become 50
#: through binary rounding of (v - T) / (M - T) * 255.
_FLOOR_EPS = 1e-9


def algorithm1_pwm(v: np.ndarray, threshold: float, full_scale: float = 0.0) -> np.ndarray:
    """PWM duties (uint8) of signals ``v`` per Algorithm 1, ``M = max(max(v), full_scale)``."""
    v = np.asarray(v, dtype=np.float64)
    finite = np.isfinite(v)
    out = np.zeros(v.shape, dtype=np.uint8)
    if not finite.any():
        return out
    peak = max(float(v[finite].max()), float(full_scale))
    if not math.isfinite(threshold) or peak <= threshold:
        return out
    x = (v[finite] - threshold) / (peak - threshold) * PWM_MAX
    out[finite] = np.clip(np.floor(x + _FLOOR_EPS), 0, PWM_MAX).astype(np.uint8)
    return out


class LowPass:
    """First-order low-pass per channel: y += a (x - y), a = 1 - exp(-2 pi fc dt).

    ``dt`` comes from the frames' stamps, so the cutoff holds whatever the tactile rate; a gap
    longer than ``reset_after_s`` (or a stamp going backwards) restarts from the new sample.
    """

    def __init__(self, cutoff_hz: float, reset_after_s: float = 0.5) -> None:
        if cutoff_hz <= 0:
            raise ValueError(f"cutoff_hz must be > 0, got {cutoff_hz}")
        self.cutoff_hz = cutoff_hz
        self.reset_after_s = reset_after_s
        self._y: np.ndarray | None = None
        self._stamp_ns = 0

    def reset(self) -> None:
        self._y = None

    def __call__(self, x: np.ndarray, stamp_ns: int) -> np.ndarray:
        dt = (stamp_ns - self._stamp_ns) * 1e-9
        self._stamp_ns = stamp_ns
        if self._y is None or not 0 < dt <= self.reset_after_s:
            self._y = np.array(x, dtype=np.float64)
        else:
            a = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt)
            self._y += a * (x - self._y)
        return self._y


@dataclass(frozen=True)
class MotorMap:
    """Which sensors (wire order) drive each motor, and how they combine. A motor with no sensors (a
    glove finger the robot hand lacks) stays off."""

    names: tuple[str, ...]
    sensors: tuple[tuple[int, ...], ...]
    reduce: Literal["max", "mean"] = "max"
    n_sensors: int = ABILITY_SENSORS
    # precomputed in __post_init__ for the per-frame reduction
    _fed: np.ndarray = field(init=False, repr=False, compare=False)
    _order: np.ndarray = field(init=False, repr=False, compare=False)
    _starts: np.ndarray = field(init=False, repr=False, compare=False)
    _sizes: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.sensors) or not 1 <= len(self.names) <= 16:
            raise ValueError("one sensor list per motor, 1..16 motors")
        for name, s in zip(self.names, self.sensors, strict=True):
            if not all(0 <= i < self.n_sensors for i in s):
                raise ValueError(f"motor {name!r}: sensors must be a subset of 0..{self.n_sensors - 1}")
        fed = [k for k, s in enumerate(self.sensors) if s]
        if not fed:
            raise ValueError("no motor has a sensor")
        # One gather and one reduceat per frame instead of a Python loop over motors.
        sizes = np.array([len(self.sensors[k]) for k in fed])
        object.__setattr__(self, "_fed", np.array(fed, dtype=np.intp))
        object.__setattr__(self, "_order", np.concatenate([np.array(self.sensors[k], dtype=np.intp) for k in fed]))
        object.__setattr__(self, "_starts", np.concatenate([[0], np.cumsum(sizes)[:-1]]))
        object.__setattr__(self, "_sizes", sizes.astype(np.float64))

    @property
    def all_sensors(self) -> np.ndarray:
        return np.array(sorted({i for s in self.sensors for i in s}), dtype=np.int64)

    def __call__(self, v: np.ndarray) -> np.ndarray:
        if self.reduce == "max":
            fed = np.maximum.reduceat(v[self._order], self._starts)
        else:
            fed = np.add.reduceat(v[self._order], self._starts) / self._sizes
        if len(fed) == len(self.names):
            return fed
        out = np.full(len(self.names), -np.inf)  # below any threshold: off
        out[self._fed] = fed
        return out


@dataclass(frozen=True)
class ProcessingParams:
    lowpass_cutoff_hz: float = 10.0
    threshold_counts: float = 30.0
    threshold_noise_k: float = 4.0
    full_scale_counts: float = 1000.0


class HapticProcessor:
    """One hand's signal path, frame by frame. Outputs zeros until it has a baseline."""

    def __init__(self, params: ProcessingParams, motors: MotorMap, baseline: Baseline | None = None) -> None:
        self.params = params
        self.motors = motors
        self.filter = LowPass(params.lowpass_cutoff_hz)
        self.baseline: Baseline | None = None
        self.threshold_counts = params.threshold_counts
        if baseline is not None:
            self.set_baseline(baseline)

    def set_baseline(self, baseline: Baseline | None) -> None:
        self.baseline = baseline
        self.filter.reset()
        noise = 0.0
        if baseline is not None:
            noise = float(baseline.noise_counts[self.motors.all_sensors].max())
        self.threshold_counts = max(self.params.threshold_counts, self.params.threshold_noise_k * noise)

    def signals(self, fsr_counts: np.ndarray, q_rad: np.ndarray, stamp_ns: int) -> np.ndarray:
        """Per-motor signal in counts above baseline, filtered (before Algorithm 1)."""
        if self.baseline is None:
            return np.zeros(len(self.motors.names))
        v = fsr_counts.astype(np.float64) - self.baseline(q_rad)
        return self.motors(self.filter(v, stamp_ns))

    def step(self, fsr_counts: np.ndarray, q_rad: np.ndarray, stamp_ns: int) -> np.ndarray:
        """PWM duty (uint8) per motor for one tactile frame."""
        if self.baseline is None:
            return np.zeros(len(self.motors.names), dtype=np.uint8)
        m = self.signals(fsr_counts, q_rad, stamp_ns)
        return algorithm1_pwm(m, self.threshold_counts, self.params.full_scale_counts)
