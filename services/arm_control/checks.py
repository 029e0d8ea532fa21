"""The safety filter's measurements at one q: one compiled kinematics call and one distances call.

The filter measures every candidate q on the fine sphere model (~1,300 self pairs, ~5,000 pairs
with the other arm, the table, pedestal and floor) plus the Jacobian; it runs two to eight times
per arm per frame. Done pair group by pair group, with three uncompiled CasADi calls, that took
~0.5 ms a call, more than the solver; as whole-array numpy, ~110 us; in one C pass
(``distances.c``), ~20 us. :func:`reference_measure` keeps the plain form as the specification
:class:`Measure` is tested against; without a C compiler it measures with numpy.

    measure = Measure.build(models, codegen=True, cache_dir=None)
    m = measure(q, other_fine, act_m=0.06, act_env_m=0.015)   # Measurement
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from bunny.compiled import BuildError, CFunction, compile_c_file, compile_cached, default_cache_dir
from bunny.robots.clearance import box_sdf

from .objective import FLOOR_Z, OBSTACLE_BOXES, hash_model

if TYPE_CHECKING:
    from .controller import ArmModels

log = logging.getLogger("bunny.arm-control")

#: Bumped when the generated functions change (part of the cache key).
CHECKS_VERSION = 2
DISTANCES_C = Path(__file__).with_name("distances.c")


@dataclass(frozen=True)
class Measurement:
    """Surface distances [m] (min over each group), pairs within activation, and the ee."""

    self_m: float
    other_m: float  # to the other arm, hand-to-hand pairs apart; inf without another arm
    env_m: float
    hand_m: float  # between the two hands (spheres on the hand body); inf without another arm
    active: int  # pairs within activation of a cost hinge (hand-to-hand pairs have none)
    J: np.ndarray  # (6, joints) world-aligned geometric Jacobian at the ee
    T_world_ee: np.ndarray  # (4, 4)
    fine_world: np.ndarray  # (n, 4) this arm's fine spheres x, y, z, r (world): what was measured
    coarse_world: np.ndarray  # (k, 4) its coarse spheres (world): the solver's cost set at the same q


def on_hand(models: ArmModels) -> np.ndarray:
    """(fine spheres,): True where the sphere is on the hand."""
    m = models.fine.model
    return np.array([s.body == m.hand_body for s in m.spheres], dtype=bool)


def coarse_on_hand(models: ArmModels) -> np.ndarray:
    """(coarse spheres,): True where the sphere is on the hand."""
    m = models.coarse.model
    return np.array([s.body == m.hand_body for s in m.spheres], dtype=bool)


def _hand_pairs(models: ArmModels, other: ArmModels | None = None) -> np.ndarray:
    """(moving fine spheres, fine spheres of the other arm): True where both are on the hand
    (``other`` None: the other arm's spheres have this arm's layout, as the project's robot's)."""
    return on_hand(models)[models.moving_fine][:, None] & on_hand(other or models)[None, :]


def reference_measure(models: ArmModels, q: np.ndarray, other_fine: np.ndarray | None,
                      act_m: float, act_env_m: float, other: ArmModels | None = None) -> Measurement:
    """The measurements in plain numpy (``other_fine``: (n, 4) world spheres x, y, z, r, or None)."""
    kin = models.fine
    C, r = kin.centers_world(q), kin.radii_m
    pairs = np.asarray(kin.model.self_pairs, dtype=np.int64).reshape(-1, 2)
    pi, pj = pairs[:, 0], pairs[:, 1]
    d_self = np.linalg.norm(C[pi] - C[pj], axis=1) - r[pi] - r[pj]
    mv = models.moving_fine
    Cm, rm = C[mv], r[mv]
    d_env = np.concatenate([box_sdf(Cm, c, h) - rm for c, h in OBSTACLE_BOXES] + [Cm[:, 2] - FLOOR_Z - rm])
    d_other = d_hand = np.array([np.inf])
    if other_fine is not None:
        d = (np.linalg.norm(Cm[:, None, :] - other_fine[None, :, :3], axis=2) - rm[:, None] - other_fine[None, :, 3])
        hand = _hand_pairs(models, other)
        d_other, d_hand = d[~hand], d[hand]
    active = int((d_self < act_m).sum() + (d_env < act_env_m).sum() + (d_other < act_m).sum())
    coarse = np.c_[models.coarse.centers_world(q), models.coarse.radii_m]
    return Measurement(float(d_self.min()), float(d_other.min()), float(d_env.min()), float(d_hand.min()),
                       active, kin.jac(q), kin.T_world_ee(q), np.c_[C, r], coarse)


def _geometry_function(models: ArmModels) -> ca.Function:
    """``geometry(q) -> (fine spheres (4, n): x, y, z, r; coarse (4, k); J; p_ee; R_ee)``.

    Only the kinematics is generated: unrolled, the ~7,000 pair distances made a 1.6 MB library
    slower than numpy (instruction cache); numpy does the pairs in a few calls.
    """
    fine, coarse = models.fine, models.coarse
    return ca.Function(
        f"geometry_{models.side}", [fine.q_sym],
        [ca.densify(e) for e in (ca.vertcat(fine.sphere_centers, ca.DM(fine.radii_m).T),
                                 ca.vertcat(coarse.sphere_centers, ca.DM(coarse.radii_m).T),
                                 fine.J, fine.p_ee, fine.R_ee)],
        ["q"], ["fine", "coarse", "J", "p_ee", "R_ee"])


class Measure:
    """The measurements of one arm at a q (and its world spheres, for the other arm).

    Compiled, the distances come from ``distances.c``. Without it (no C compiler, or a library
    that does not build or load), from one numpy product per call: ``|a − b|² = |a|² + |b|² −
    2 a·b`` for this arm's spheres against its own and the other arm's, then the checked pairs are
    picked out of it.
    """

    def __init__(self, models: ArmModels, geometry: ca.Function | CFunction, compiled: bool,
                 distances: Path | None = None, other: ArmModels | None = None) -> None:
        self._geometry = geometry
        self.compiled = compiled
        kin = models.fine
        n = len(kin.model.spheres)
        self._r = kin.radii_m
        pairs = np.asarray(kin.model.self_pairs, dtype=np.int64).reshape(-1, 2)
        self._self_flat = pairs[:, 0] * n + pairs[:, 1]  # into the (n, n) distance matrix
        self._self_rsum = self._r[pairs[:, 0]] + self._r[pairs[:, 1]]
        self._mv = np.asarray(models.moving_fine, dtype=np.int64)
        self._rm = self._r[self._mv]
        self._box_c = np.array([c for c, _ in OBSTACLE_BOXES])[:, None, :]
        self._box_h = np.array([h for _, h in OBSTACLE_BOXES])[:, None, :]
        self._hand = _hand_pairs(models, other)
        self._arm = ~self._hand
        self._kernel: _DistancesKernel | None = None
        if distances is not None:
            try:
                self._kernel = _DistancesKernel(distances, pairs, self._mv, self._hand)
            except (OSError, AttributeError) as exc:  # a library that does not load: numpy measures
                log.error("not using %s (%s): the distances stay in numpy", distances, exc)

    @classmethod
    def build(cls, models: ArmModels, *, codegen: bool, cache_dir: Path | None = None,
              other: ArmModels | None = None) -> Measure:
        """``other``: the other arm's models, where its sphere layout is not this arm's."""
        geometry = _geometry_function(models)
        if codegen:
            h = hashlib.sha256(f"geometry {CHECKS_VERSION} {models.side}".encode() + geometry.serialize().encode())
            for m in (models.fine.model, models.coarse.model):
                hash_model(h, m)
            lib = compile_cached(geometry, h.hexdigest()[:16], cache_dir or default_cache_dir("arm-control"))
            if lib is not None:
                try:
                    distances = compile_c_file(DISTANCES_C, cache_dir or default_cache_dir("arm-control"))
                except BuildError as exc:  # numpy measures the same, slower
                    log.error("the distances stay in numpy: %s", exc)
                    distances = None
                return cls(models, CFunction.load(geometry, lib), True, distances, other)
        return cls(models, geometry, False, other=other)

    def __call__(self, q: np.ndarray, other_fine: np.ndarray | None, act_m: float, act_env_m: float) -> Measurement:
        fine, coarse, J, p, R = self._geometry(q)
        if self._kernel is not None:
            self_m, other_m, env_m, hand_m, active = self._kernel(fine, other_fine, act_m, act_env_m)
            return Measurement(self_m, other_m, env_m, hand_m, active, J, _pose(p, R), np.asarray(fine).T,
                               np.asarray(coarse).T)
        C = np.asarray(fine)[:3].T  # (n, 3); np.asarray: the uncompiled fallback returns DMs
        sq = np.einsum("ij,ij->i", C, C)
        d_self = np.sqrt(np.maximum((sq[:, None] + sq[None, :] - 2.0 * (C @ C.T)).take(self._self_flat), 0.0))
        d_self -= self._self_rsum
        Cm, rm = C[self._mv], self._rm
        d = np.abs(Cm[None] - self._box_c) - self._box_h  # (boxes, m, 3)
        d_box = np.sqrt(np.einsum("bij,bij->bi", dp := np.maximum(d, 0.0), dp)) + np.minimum(d.max(-1), 0.0) - rm
        d_floor = Cm[:, 2] - FLOOR_Z - rm
        active = int(np.count_nonzero(d_self < act_m)) + int(np.count_nonzero(d_box < act_env_m)) + \
            int(np.count_nonzero(d_floor < act_env_m))
        other_m = hand_m = float("inf")
        if other_fine is not None:
            Co = other_fine[:, :3]
            d2 = sq[self._mv][:, None] + np.einsum("ij,ij->i", Co, Co)[None, :] - 2.0 * (Cm @ Co.T)
            d_all = np.sqrt(np.maximum(d2, 0.0)) - rm[:, None] - other_fine[None, :, 3]
            d_other, d_hand = d_all[self._arm], d_all[self._hand]
            other_m, hand_m = float(d_other.min()), float(d_hand.min())
            active += int(np.count_nonzero(d_other < act_m))
        return Measurement(float(d_self.min()), other_m, min(float(d_box.min()), float(d_floor.min())), hand_m,
                           int(active), np.asarray(J), _pose(p, R), np.asarray(fine).T, np.asarray(coarse).T)

    def ee(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J (6, 7), T_world_ee (4, 4)) at ``q``: the same kinematics, without the distances."""
        _, _, J, p, R = self._geometry(q)
        return np.array(J), _pose(p, R)  # (a copy: callers may scale J)

    def T_world_ee(self, q: np.ndarray) -> np.ndarray:
        return self.ee(q)[1]

    def spheres(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(fine (n, 4), coarse (k, 4)) world spheres x, y, z, r at ``q``."""
        fine, coarse, *_ = self._geometry(q)
        return np.asarray(fine).T, np.asarray(coarse).T


class _DistancesKernel:
    """``distances.c`` for one arm's sphere model: the pair tables are bound once."""

    def __init__(self, lib: Path, pairs: np.ndarray, moving: np.ndarray, hand_pairs: np.ndarray) -> None:
        self._fn = ctypes.CDLL(str(lib)).bunny_arm_distances
        self._fn.restype = None
        i64, f64, ptr = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
        self._fn.argtypes = [ptr, i64, ptr, i64, ptr, i64, ptr, i64, f64, ptr, i64, ptr, f64, f64, ptr]
        self._pairs = np.ascontiguousarray(pairs, dtype=np.int64)
        self._moving = np.ascontiguousarray(moving, dtype=np.int64)
        if hand_pairs.shape[0] != len(self._moving):
            raise ValueError(f"hand pairs {hand_pairs.shape} do not match {len(self._moving)} moving spheres")
        self._n_min = int(max(self._pairs.max(initial=-1), self._moving.max(initial=-1))) + 1  # spheres indexed
        self._boxes = np.ascontiguousarray([[*c, *h] for c, h in OBSTACLE_BOXES], dtype=np.float64)
        self._hand = np.ascontiguousarray(hand_pairs, dtype=np.uint8)
        self._n_other = hand_pairs.shape[1]
        # the bound tables' pointers, taken once (``.ctypes.data`` costs ~1.5 µs a call: a fifth of the kernel)
        self._tables = (self._pairs.ctypes.data, len(self._pairs), self._moving.ctypes.data, len(self._moving),
                        self._boxes.ctypes.data, len(self._boxes), FLOOR_Z)
        self._hand_ptr = self._hand.ctypes.data

    def __call__(self, fine: np.ndarray, other_fine: np.ndarray | None, act_m: float,
                 act_env_m: float) -> tuple[float, float, float, float, int]:
        spheres = np.ascontiguousarray(np.asarray(fine, dtype=np.float64).T)  # (4, n) -> rows x, y, z, r
        other = None if other_fine is None else np.ascontiguousarray(other_fine, dtype=np.float64)
        # the C code trusts these shapes (it indexes by the bound tables)
        if spheres.shape[1] != 4 or spheres.shape[0] < self._n_min:
            raise ValueError(f"this arm's spheres do not fit its pair tables: {spheres.shape}")
        if other is not None and other.shape != (self._n_other, 4):
            raise ValueError(f"other arm's spheres must be ({self._n_other}, 4), got {other.shape}")
        out = np.empty(5)  # per call: the measure may be called from more than one thread
        self._fn(spheres.ctypes.data, len(spheres), *self._tables, None if other is None else other.ctypes.data,
                 self._n_other, self._hand_ptr, act_m, act_env_m, out.ctypes.data)
        active = int(out[4]) if np.isfinite(out[4]) else 0  # NaN: every distance is NaN as well
        return float(out[0]), float(out[1]), float(out[2]), float(out[3]), active


def _pose(p: object, R: object) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(R), np.asarray(p).ravel()
    return T
