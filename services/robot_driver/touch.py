"""Simulated FSR readings: MuJoCo touch-sensor force (N) -> 12-bit counts like the real hand.

``counts = clip(round(force_N * counts_per_newton + bias + drift(t) + noise), 0, 4095)``

* ``counts_per_newton`` (default 400: ~10 N saturates, the order of the real sensors' range);
* ``bias``: a constant zero offset per sensor, uniform in [0, bias_counts_max];
* ``drift``: a slow random walk per sensor with ``drift_counts_per_sqrt_s`` (std after 1 s);
* ``noise``: white Gaussian noise of ``noise_counts`` std per reading.

Bias, drift and noise default to 0 (an untouched sensor reads exactly 0); turn them on to give
the haptics calibration something real to remove. All randomness comes from one seeded rng.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FSR_MAX_COUNTS = 4095


@dataclass(frozen=True)
class FsrParams:
    counts_per_newton: float = 400.0
    bias_counts_max: float = 0.0
    drift_counts_per_sqrt_s: float = 0.0
    noise_counts: float = 0.0
    seed: int = 0


@dataclass
class FsrModel:
    params: FsrParams
    n: int = 30
    _rng: np.random.Generator = field(init=False)
    _bias: np.ndarray = field(init=False)
    _drift: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.params.seed)
        self._bias = self._rng.uniform(0.0, self.params.bias_counts_max, self.n) if self.params.bias_counts_max > 0 \
            else np.zeros(self.n)
        self._drift = np.zeros(self.n)

    def counts(self, force_n: np.ndarray, dt_s: float) -> np.ndarray:
        """Counts (uint16, (n,)) for normal forces ``force_n`` (N); ``dt_s`` since the last call."""
        p = self.params
        if p.drift_counts_per_sqrt_s > 0 and dt_s > 0:
            self._drift += self._rng.normal(0.0, p.drift_counts_per_sqrt_s * np.sqrt(dt_s), self.n)
        raw = np.asarray(force_n, dtype=np.float64) * p.counts_per_newton + self._bias + self._drift
        if p.noise_counts > 0:
            raw = raw + self._rng.normal(0.0, p.noise_counts, self.n)
        return np.clip(np.rint(raw), 0, FSR_MAX_COUNTS).astype(np.uint16)
