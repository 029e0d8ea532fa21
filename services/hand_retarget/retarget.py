"""One hand's pipeline: tracking frame -> checks -> solve -> filter -> joint command (pure logic).

Safety rules it implements: an untracked hand, non-finite or out-of-range keypoints, and a
failed solve all hold the last command (and say why, so the service counts it); every command
is inside the joint limits, its passive joints follow the coupling, and no joint moves faster
than the hand file's ``max_speed_rad_s`` between frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from bunny.frames import mano21, operator_keypoints
from bunny.messages import HandPose
from bunny.robots.robotfile import inset_range

from .config import CouplingLaw, HandSpec, SolverSpec, Variant
from .filters import LowPass, limit_step
from .optimizer import Solution, VectorRetargeter

HoldReason = Literal["untracked", "non_finite", "out_of_range", "solver_failure"]


@dataclass(frozen=True)
class HandOutput:
    """What to command for one hand this frame (``held``: the previous command, unchanged)."""

    q_active: np.ndarray
    q_full: np.ndarray
    held: bool
    reason: HoldReason | None = None
    solve_s: float | None = None
    solution: Solution | None = None


class HandChannel:
    """Retargets one hand frame by frame, keeping the warm start, filter state and last command."""

    def __init__(self, spec: HandSpec, urdf: str, *, variant: Variant = "reduced",
                 coupling: CouplingLaw | None = None, solver: SolverSpec | None = None,
                 max_keypoint_m: float = 0.5) -> None:
        self.spec = spec
        self.retargeter = VectorRetargeter(spec, urdf, variant=variant, coupling=coupling, solver=solver)
        self.max_keypoint_m = max_keypoint_m
        self._lowpass = LowPass(spec.filter.alpha)
        self._lower, self._upper = inset_range(self.retargeter.active_lower, self.retargeter.active_upper,
                                               spec.filter.limit_inset_rad)
        # Before the first frame the hand is assumed at its neutral (open) pose: the first
        # commands ramp from there under the speed limit.
        self._q_cmd = np.clip(np.zeros(len(spec.active_joints)), self._lower, self._upper)
        self._lowpass.reset(self._q_cmd)
        self._last_stamp_ns: int | None = None
        self.has_command = False

    @property
    def q_active(self) -> np.ndarray:
        return self._q_cmd.copy()

    def _hold(self, reason: HoldReason, solve_s: float | None = None,
              solution: Solution | None = None) -> HandOutput:
        return HandOutput(self._q_cmd.copy(), self.retargeter.full_from_active(self._q_cmd), True,
                          reason, solve_s, solution)

    def step_pose(self, hand: HandPose, stamp_ns: int) -> HandOutput:
        """One tracking-frame hand (joints relative to the ARKit wrist anchor)."""
        if not hand.tracked:
            return self._hold("untracked")
        return self.step_keypoints(mano21(operator_keypoints(hand.T_wrist_joints, self.spec.side)), stamp_ns)

    def step_joints(self, q_active_target: np.ndarray, stamp_ns: int) -> HandOutput:
        """A joint target (a policy's) under the same rules as a solved one: finite and of the right size or
        held, no joint faster than ``max_speed_rad_s``, inside the limits, the coupling for the passive joints.
        Retargeting later continues from here under the same speed limit."""
        q = np.asarray(q_active_target, dtype=float)
        if q.shape != self._q_cmd.shape or not np.all(np.isfinite(q)):
            return self._hold("non_finite")
        self._lowpass.reset(self._command(q, stamp_ns))
        return HandOutput(self._q_cmd.copy(), self.retargeter.full_from_active(self._q_cmd), False)

    def step_keypoints(self, keypoints_operator: np.ndarray, stamp_ns: int) -> HandOutput:
        """MANO-21 keypoints (21, 3) in the operator hand frame, captured at ``stamp_ns``."""
        kp = np.asarray(keypoints_operator, dtype=float)
        if kp.shape != (21, 3) or not np.all(np.isfinite(kp)):
            return self._hold("non_finite")
        if np.max(np.linalg.norm(kp - kp[0], axis=1)) > self.max_keypoint_m:
            return self._hold("out_of_range")
        t0 = time.perf_counter()
        solution = self.retargeter.solve(self.retargeter.target_vectors(kp))
        solve_s = time.perf_counter() - t0
        if not solution.success:
            return self._hold("solver_failure", solve_s, solution)
        self._command(self._lowpass(solution.q_active), stamp_ns)
        return HandOutput(self._q_cmd.copy(), self.retargeter.full_from_active(self._q_cmd), False,
                          None, solve_s, solution)

    def _command(self, q_target: np.ndarray, stamp_ns: int) -> np.ndarray:
        """The next command towards ``q_target``: no joint faster than ``max_speed_rad_s`` since the last one
        (the first may move one ``max_dt_s`` worth from the neutral pose), inside the limits."""
        f = self.spec.filter
        dt_s = f.max_dt_s if self._last_stamp_ns is None else (stamp_ns - self._last_stamp_ns) * 1e-9
        self._last_stamp_ns = stamp_ns
        self._q_cmd = np.clip(limit_step(self._q_cmd, q_target, dt_s, f.max_speed_rad_s, f.max_dt_s),
                              self._lower, self._upper)
        self.has_command = True
        return self._q_cmd
