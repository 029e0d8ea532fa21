"""Zero-drift calibration of the fingertip FSRs (the paper's Section 3.4, Step I).

FSR readings wrapped in the fingertip's deformable cover drift with the finger's pose even with
nothing touched. Calibration records no-contact readings at many joint positions; in operation
the baseline *interpolated at the current joint positions* is subtracted from each reading.

Model, per finger group (the sensors of one finger and the joints that bend it):

* the recorded samples are binned in the group's joint space (cells of ``bin_rad``); each cell
  keeps the mean joint position and the per-sensor *median* reading (robust to a brief touch);
* one joint (the fingers: flexion ``*_q1``; ``*_q2`` follows it through the coupling): linear
  interpolation between cell centres, held at the edge values beyond the calibrated range;
* several joints (the thumb: rotator and flexor): a polynomial of total degree <= 3 fitted by
  least squares to the cells (a smooth surface that bridges the gaps a few sweeps leave in a
  2-D range, where local interpolation cannot), evaluated with the joints clamped to the
  calibrated box and the result bounded by the recorded readings, so it never extrapolates.

Calibration is only as good as its coverage: the motion recorded must sweep each finger, and the
thumb's rotator and flexor together, through the range used in operation.

Noise: per sensor, 1.4826 x the median absolute deviation of the samples from their cell's
baseline (a robust standard deviation); the processor derives its activation threshold from it.
Pure logic: numpy in, numpy out; files are JSON (:meth:`Baseline.save` / :meth:`Baseline.load`).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bunny.errors import BunnyError

#: The Ability hand's FSRs (the default hand's sensor count).
ABILITY_SENSORS = 30
FILE_VERSION = 1


class CalibrationError(BunnyError, ValueError):
    """Calibration cannot be computed or loaded; the message says why."""


@dataclass(frozen=True)
class FingerGroup:
    """Sensors whose baseline depends on the same joints."""

    name: str
    joints: tuple[int, ...]   # indices into hand_q_rad (HAND_JOINT_NAMES order)
    sensors: tuple[int, ...]  # indices into fsr_counts (wire order)

    def __post_init__(self) -> None:
        if not self.joints or not self.sensors:
            raise CalibrationError(f"group {self.name!r} needs at least one joint and one sensor")


@dataclass(frozen=True)
class _GroupModel:
    group: FingerGroup
    centres_rad: np.ndarray    # (m, d): mean joint position per cell; sorted when d == 1
    baseline_counts: np.ndarray  # (m, len(sensors)): median reading per cell
    degree: int = 3            # d >= 2: polynomial fitted to the cells

    def __post_init__(self) -> None:
        object.__setattr__(self, "joint_idx", np.array(self.group.joints, dtype=np.intp))
        object.__setattr__(self, "sensor_idx", np.array(self.group.sensors, dtype=np.intp))
        m, d = self.centres_rad.shape
        if d == 1 or m < 2:
            return
        # Normalised coordinates in [-1, 1] over the calibrated box keep the fit well conditioned.
        lo, hi = self.centres_rad.min(axis=0), self.centres_rad.max(axis=0)
        half = np.maximum((hi - lo) / 2, 1e-6)
        degree = self.degree
        while degree > 0 and len(_monomials(d, degree)) > m:
            degree -= 1  # too few cells for this many terms
        exponents = np.array(_monomials(d, degree))
        coef, *_ = np.linalg.lstsq(_design((self.centres_rad - (lo + hi) / 2) / half, exponents),
                                   self.baseline_counts, rcond=None)
        bounds = (self.baseline_counts.min(axis=0), self.baseline_counts.max(axis=0))
        object.__setattr__(self, "_fit", (lo, hi, (lo + hi) / 2, half, exponents, coef, bounds))

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        c = self.centres_rad
        if c.shape[0] == 1:
            return self.baseline_counts[0]
        if c.shape[1] == 1:
            return _interp_rows(float(x[0]), c[:, 0], self.baseline_counts)
        lo, hi, mid, half, exponents, coef, (vmin, vmax) = self._fit  # type: ignore[attr-defined]
        u = (np.clip(x, lo, hi) - mid) / half
        # A poorly covered range can bend the fit: never beyond the readings actually recorded.
        return np.clip((_design(u[None, :], exponents) @ coef)[0], vmin, vmax)


class CalibrationRecorder:
    """Collects no-contact (joint positions, FSR counts) samples and fits a :class:`Baseline`."""

    def __init__(self, groups: tuple[FingerGroup, ...], n_joints: int, n_sensors: int = ABILITY_SENSORS) -> None:
        sensors = [s for g in groups for s in g.sensors]
        if len(set(sensors)) != len(sensors) or not all(0 <= s < n_sensors for s in sensors):
            raise CalibrationError(f"groups must use distinct sensors 0..{n_sensors - 1}: {sensors}")
        if not all(0 <= j < n_joints for g in groups for j in g.joints):
            raise CalibrationError(f"group joints must be in 0..{n_joints - 1}")
        self.groups = groups
        self.n_joints, self.n_sensors = n_joints, n_sensors
        self._q: list[np.ndarray] = []
        self._fsr: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._q)

    def add(self, q_rad: np.ndarray, fsr_counts: np.ndarray) -> None:
        q = np.asarray(q_rad, dtype=np.float64)
        fsr = np.asarray(fsr_counts, dtype=np.float64)
        if q.shape != (self.n_joints,) or fsr.shape != (self.n_sensors,):
            raise CalibrationError(f"sample shapes {q.shape}, {fsr.shape}; "
                                   f"want ({self.n_joints},), ({self.n_sensors},)")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(fsr))):
            raise CalibrationError("sample holds NaN or inf")
        self._q.append(q)
        self._fsr.append(fsr)

    def fit(self, *, bin_rad: float = 0.05, min_samples: int = 20) -> Baseline:
        if len(self._q) < min_samples:
            raise CalibrationError(f"{len(self._q)} no-contact samples; need at least {min_samples}")
        if bin_rad <= 0:
            raise CalibrationError(f"bin_rad must be > 0, got {bin_rad}")
        q_all = np.stack(self._q)
        fsr_all = np.stack(self._fsr)
        models = []
        noise = np.zeros(self.n_sensors)
        for g in self.groups:
            q = q_all[:, list(g.joints)]
            fsr = fsr_all[:, list(g.sensors)]
            cells = np.floor(q / bin_rad).astype(np.int64)
            _, cell_of, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
            cell_of = cell_of.reshape(-1)
            centres = np.stack([q[cell_of == c].mean(axis=0) for c in range(len(counts))])
            medians = np.stack([np.median(fsr[cell_of == c], axis=0) for c in range(len(counts))])
            residual = fsr - medians[cell_of]
            noise[list(g.sensors)] = 1.4826 * np.median(np.abs(residual), axis=0)
            if len(g.joints) == 1:
                order = np.argsort(centres[:, 0])
                centres, medians = centres[order], medians[order]
            models.append(_GroupModel(g, centres, medians))
        return Baseline(tuple(models), noise, n_samples=len(self._q), n_joints=self.n_joints)


class Baseline:
    """The no-contact FSR reading as a function of the hand's joint positions."""

    def __init__(self, models: tuple[_GroupModel, ...], noise_counts: np.ndarray, *,
                 n_samples: int, n_joints: int, meta: dict[str, str] | None = None) -> None:
        self._models = models
        self.noise_counts = np.asarray(noise_counts, dtype=np.float64)
        self.n_sensors = len(self.noise_counts)
        self.n_samples = n_samples
        self.n_joints = n_joints
        self.meta = dict(meta or {})
        self.sensors = np.array(sorted(s for m in models for s in m.group.sensors), dtype=np.int64)

    @property
    def groups(self) -> tuple[FingerGroup, ...]:
        return tuple(m.group for m in self._models)

    def range_rad(self, group: str) -> tuple[np.ndarray, np.ndarray]:
        """Lowest and highest calibrated joint positions of ``group`` (cell centres)."""
        m = next(m for m in self._models if m.group.name == group)
        return m.centres_rad.min(axis=0), m.centres_rad.max(axis=0)

    def __call__(self, q_rad: np.ndarray) -> np.ndarray:
        """Baseline counts (one per sensor) at joint positions ``q_rad``; 0 for sensors in no group."""
        out = np.zeros(self.n_sensors)
        for m in self._models:
            out[m.sensor_idx] = m.evaluate(q_rad[m.joint_idx])  # type: ignore[attr-defined]
        return out

    # -- persistence ----------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write atomically (a crash mid-write never leaves half a calibration)."""
        doc = _CalibrationFile(
            version=FILE_VERSION, n_samples=self.n_samples, n_joints=self.n_joints, meta=self.meta,
            noise_counts=self.noise_counts.tolist(),
            groups=[_GroupDoc(name=m.group.name, joints=list(m.group.joints), sensors=list(m.group.sensors),
                              centres_rad=m.centres_rad.tolist(), baseline_counts=m.baseline_counts.tolist())
                    for m in self._models],
        )
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(doc.model_dump_json(indent=1))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> Baseline:
        try:
            doc = _CalibrationFile.model_validate(json.loads(Path(path).read_text()))
        except (OSError, ValueError, ValidationError) as exc:
            raise CalibrationError(f"cannot load calibration {path}: {exc}") from exc
        if doc.version != FILE_VERSION:
            raise CalibrationError(f"{path}: calibration file version {doc.version}, this driver reads {FILE_VERSION}")
        models = []
        for g in doc.groups:
            centres = np.asarray(g.centres_rad, dtype=np.float64)
            values = np.asarray(g.baseline_counts, dtype=np.float64)
            if centres.ndim != 2 or centres.shape != (values.shape[0], len(g.joints)) \
                    or values.shape[1:] != (len(g.sensors),):
                raise CalibrationError(f"{path}: group {g.name!r} has inconsistent shapes")
            models.append(_GroupModel(FingerGroup(g.name, tuple(g.joints), tuple(g.sensors)), centres, values))
        if not all(0 <= s < len(doc.noise_counts) for g in doc.groups for s in g.sensors):
            raise CalibrationError(f"{path}: a group's sensors beyond the {len(doc.noise_counts)} of noise_counts")
        return cls(tuple(models), np.asarray(doc.noise_counts), n_samples=doc.n_samples,
                   n_joints=doc.n_joints, meta=doc.meta)


def _interp_rows(x: float, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """np.interp of every column of ``fp`` (m, k) at ``x``, clamped at the ends."""
    i = int(np.searchsorted(xp, x))
    if i <= 0:
        return fp[0]
    if i >= len(xp):
        return fp[-1]
    w = (x - xp[i - 1]) / (xp[i] - xp[i - 1])
    return fp[i - 1] + w * (fp[i] - fp[i - 1])


def _monomials(d: int, degree: int) -> list[tuple[int, ...]]:
    """Exponent tuples of every monomial of total degree <= ``degree`` in ``d`` variables."""
    if d == 0:
        return [()]
    return [(e, *rest) for e in range(degree + 1) for rest in _monomials(d - 1, degree - e)]


def _design(x: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """(n, d) points -> (n, terms) monomial values."""
    return np.prod(x[:, None, :] ** exponents[None, :, :], axis=2)


class _GroupDoc(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    joints: list[int]
    sensors: list[int]
    centres_rad: list[list[float]]
    baseline_counts: list[list[float]]


class _CalibrationFile(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    version: int
    n_samples: int = Field(ge=0)
    n_joints: int = Field(gt=0)
    noise_counts: list[float]
    groups: list[_GroupDoc]
    meta: dict[str, str] = Field(default_factory=dict)
