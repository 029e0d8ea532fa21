"""A scripted operator who watches the scene: task steps in robot terms -> human wrists and fingers.

A person teleoperating looks at the robot hand and the object, moves their own hand so the robot
hand goes where it should, and corrects what they see is off. This operator does the same with
the simulation's ground truth (:class:`~bunny.messages.SceneState`): each task step names, per
arm, where the robot's ee frame should be and what the human hand does; the operator turns that
into its own wrist pose through the relative mapping it learnt when the arms engaged

    p_wrist = p_wrist0 + (p_ee* − p_ee0 + c) / s,        R_wrist = R_ee* · R_ee0ᵀ · R_wrist0

(``s`` the motion scale, ``c`` its slowly integrated correction of the position error it sees),
moves there smoothly over the step's duration, and waits until the robot has arrived. Pure
logic: the caller feeds observations (:meth:`observe`) and asks for the human pose at a time
(:meth:`at`, a :class:`~bunny_services.tools.visionpro_sim.scripts.Script` function).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from bunny.frames import slerp
from bunny.human_hand import THUMB, open_hand
from bunny.messages import SIDES, Side
from bunny_services.tools.visionpro_sim.scripts import (
    LEFT_REST,
    PALM_DOWN,
    RIGHT_REST,
    HandState,
    Scene,
    hand_state,
    head_at,
)

REST: dict[Side, np.ndarray] = {"left": LEFT_REST, "right": RIGHT_REST}

# ---------------------------------------------------------------------------- robot ee orientations
# The ee frame follows the operator's wrist frame: x out of the palm, z towards the fingers.
#: Palm down, fingers forward (both hands).
R_PALM_DOWN = np.column_stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
#: Palm facing the other hand, fingers forward.
R_PALM_IN: dict[Side, np.ndarray] = {
    "right": np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    "left": np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]),
}


# ---------------------------------------------------------------------------- human hand shapes
def open_thumb_out() -> np.ndarray:
    """An open hand with the thumb swung out of the palm plane (ready to grasp from above)."""
    a = open_hand()
    a[THUMB] = np.radians([0.0, 90.0, 0.0, 0.0])
    return a


def power_grasp(closure: float = 0.7) -> np.ndarray:
    """Fingers curled by ``closure`` of a fist around an object, the thumb out against it."""
    a = open_thumb_out()
    a[1:, 0] = closure * math.radians(85)
    a[1:, 2] = closure * math.radians(100)
    a[1:, 3] = closure * math.radians(65)
    return a


# ---------------------------------------------------------------------------- steps
@dataclass(frozen=True)
class Goal:
    """Where one robot ee should be (world), and the operator's finger angles (5, 4)."""

    p_m: np.ndarray
    R: np.ndarray
    fingers: np.ndarray


@dataclass(frozen=True)
class World:
    """What the operator sees: object body poses and the robot ee poses (4x4, world)."""

    t_s: float
    bodies: dict[str, np.ndarray]

    def pos(self, name: str) -> np.ndarray:
        return self.bodies[name][:3, 3].copy()

    def ee(self, side: Side) -> np.ndarray:
        return self.bodies[f"{side}_ee"]


@dataclass(frozen=True)
class Step:
    """Move to the goals over ``move_s`` (the goals are taken from the scene when the step
    starts), then wait until every moving ee is within ``tol_m`` (at most ``timeout_s``), then
    stay ``hold_s``. Sides without a goal keep their last one. ``relative``: the goals' positions
    are offsets from the previous goals (a squeeze stays a squeeze while the hands move)."""

    name: str
    goals: Callable[[World], dict[Side, Goal]]
    move_s: float
    hold_s: float = 0.3
    tol_m: float | None = 0.015
    timeout_s: float = 3.0
    relative: bool = False


@dataclass
class _SideState:
    goal: Goal
    start: Goal
    correction_m: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _smooth(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class ScriptedOperator:
    """Plays a task's steps as a watching operator. Thread-safe: observations arrive on the bus
    thread, :meth:`at` is called by the simulated Vision Pro's stream."""

    #: Correction gain (1/s) and bound (m) of the position error the operator sees.
    CORRECTION_GAIN_PER_S = 1.5
    CORRECTION_MAX_M = 0.04

    def __init__(self, *, motion_scale: float = 1.0, tremor_mm: float = 0.5) -> None:
        self.motion_scale = motion_scale
        self.tremor_mm = tremor_mm
        self._lock = threading.Lock()
        self._world: World | None = None
        self._steps: list[Step] = []
        self._k = -1  # current step; -1: resting
        self._t_step = 0.0
        self._arrived_at: float | None = None
        self._ref: dict[Side, tuple[np.ndarray, np.ndarray]] | None = None  # robot ee at engage
        self._sides: dict[Side, _SideState] = {}
        self._last_t: float | None = None
        self.finished = threading.Event()
        self.step_log: list[tuple[str, float]] = []
        self._moving: tuple[Side, ...] = SIDES  # the sides the current step gives a goal

    # -- inputs
    def observe(self, world: World) -> None:
        with self._lock:
            self._world = world

    def rest(self) -> None:
        """Stand still at the rest pose, hands open (what arm-control engages on)."""
        with self._lock:
            self._steps, self._k, self._ref = [], -1, None
            self.finished.clear()

    def play(self, steps: Sequence[Step]) -> None:
        """Start the steps now; the robot ee poses seen now are the engaged reference."""
        with self._lock:
            if self._world is None:
                raise RuntimeError("the operator has not seen the scene yet")
            w = self._world
            self._ref = {s: (w.ee(s)[:3, 3].copy(), w.ee(s)[:3, :3].copy()) for s in SIDES}
            rest = {s: Goal(w.ee(s)[:3, 3].copy(), w.ee(s)[:3, :3].copy(), open_hand()) for s in SIDES}
            self._sides = {s: _SideState(rest[s], rest[s]) for s in SIDES}
            self._steps = list(steps)
            self.step_log = []
            self.finished.clear()
            self._k = -1
            self._advance(self._last_t or 0.0, w)

    @property
    def step_name(self) -> str:
        with self._lock:
            return self._steps[self._k].name if 0 <= self._k < len(self._steps) else "rest"

    # -- the human, at time t
    def at(self, t_s: float, tremor_mm: float) -> Scene:
        with self._lock:
            dt = 0.0 if self._last_t is None else max(0.0, min(t_s - self._last_t, 0.1))
            self._last_t = t_s
            ref, world = self._ref, self._world
            if ref is None or world is None:
                return self._scene(t_s, {s: (REST[s], PALM_DOWN, open_hand()) for s in SIDES})
            self._tick(t_s, dt, world)
            return self._scene(t_s, {s: self._human(s, t_s, ref) for s in SIDES})

    # -- internals (lock held)
    def _scene(self, t_s: float, hands: dict[Side, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> Scene:
        st: dict[Side, HandState] = {s: hand_state(s, t_s, self.tremor_mm, *hands[s]) for s in SIDES}
        return Scene(left=st["left"], right=st["right"], T_avp_head=head_at(t_s))

    def _advance(self, t_s: float, world: World) -> None:
        self._k += 1
        self._t_step, self._arrived_at = t_s, None
        if self._k >= len(self._steps):
            self.finished.set()
            return
        step = self._steps[self._k]
        self.step_log.append((step.name, t_s))
        goals = step.goals(world)
        self._moving = tuple(s for s in SIDES if goals.get(s) is not None) or SIDES
        for s in SIDES:  # a step only ends after its move: the previous goal is where each side is
            side = self._sides[s]
            side.start = side.goal
            g = goals.get(s)
            if g is not None and step.relative:
                g = Goal(side.goal.p_m + g.p_m, g.R, g.fingers)
            side.goal = g if g is not None else side.goal

    def _alpha(self, t_s: float) -> float:
        if not 0 <= self._k < len(self._steps):
            return 1.0
        return _smooth((t_s - self._t_step) / max(self._steps[self._k].move_s, 1e-3))

    def _interp(self, s: Side, t_s: float) -> Goal:
        side = self._sides[s]
        a = self._alpha(t_s)
        return Goal(side.start.p_m + a * (side.goal.p_m - side.start.p_m), slerp(side.start.R, side.goal.R, a),
                    side.start.fingers + a * (side.goal.fingers - side.start.fingers))

    def _tick(self, t_s: float, dt: float, world: World) -> None:
        if not 0 <= self._k < len(self._steps):
            return
        step = self._steps[self._k]
        moved = t_s - self._t_step >= step.move_s
        # (a side this step does not move keeps its goal but is not waited for: in the pour the
        # left hand resting on the bin 3-6 cm off its goal timed out every step of the right's)
        errors = [float(np.linalg.norm(self._sides[s].goal.p_m - world.ee(s)[:3, 3])) for s in self._moving]
        if moved and step.tol_m is not None:  # look and correct: the robot hand should be at the goal now
            # (steps without a tolerance press on something: their error is the point)
            for s in SIDES:
                side = self._sides[s]
                e = side.goal.p_m - world.ee(s)[:3, 3]
                side.correction_m = np.clip(side.correction_m + self.CORRECTION_GAIN_PER_S * dt * e,
                                            -self.CORRECTION_MAX_M, self.CORRECTION_MAX_M)
        if self._arrived_at is None and moved and (
                step.tol_m is None or max(errors) <= step.tol_m or t_s - self._t_step > step.move_s + step.timeout_s):
            self._arrived_at = t_s
        if self._arrived_at is not None and t_s - self._arrived_at >= step.hold_s:
            self._advance(t_s, world)

    def _human(self, s: Side, t_s: float, ref: dict[Side, tuple[np.ndarray, np.ndarray]]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g = self._interp(s, t_s) if 0 <= self._k < len(self._steps) else self._sides[s].goal
        p_ee0, R_ee0 = ref[s]
        p = REST[s] + (g.p_m - p_ee0 + self._sides[s].correction_m) / self.motion_scale
        R = g.R @ R_ee0.T @ PALM_DOWN
        return p, R, g.fingers
