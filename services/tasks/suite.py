"""The simulated task suite: randomised layouts (by seed), operator steps, success checks.

Each task places only its own objects (the others wait off the table), gives the scripted
operator its steps in robot terms (:mod:`.operator`) and says what success looks like in the
scene's ground truth. Success must hold for :data:`SUCCESS_HOLD_S` to count; its time is when it
started holding.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bunny.human_hand import open_hand
from bunny.messages import Side
from bunny_services.robot_driver.scene import BIN_FLOOR_M, BIN_HALF_M, BIN_WALL_M, CARTON_HALF_M

from .operator import R_PALM_DOWN, R_PALM_IN, Goal, Step, World, open_thumb_out, power_grasp

Layout = dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (position (3,), quaternion wxyz (4,))
SUCCESS_HOLD_S = 0.5

#: The right ee relative to the toy for a grasp from above (palm down, fingers forward): the toy
#: sits under the finger roots, between the curling fingers and the thumb swung out of the palm.
TOY_GRASP_M = np.array([-0.135, 0.0, 0.062])
TOY_HALF_HEIGHT_M = 0.045
#: Palm-face offset from the ee origin along the palm normal, and the palm's half length.
PALM_FACE_M, PALM_HALF_LENGTH_M = 0.012, 0.05


def _quat_z(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _on_table(x: float, y: float, half_height_m: float, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    return np.array([x, y, half_height_m]), _quat_z(yaw)


def _tilt_rad(T: np.ndarray) -> float:
    return math.acos(min(1.0, max(-1.0, float(T[2, 2]))))


@dataclass(frozen=True)
class Task:
    name: str
    description: str
    init_mode: str
    layout: Callable[[np.random.Generator], Layout]
    steps: Callable[[], list[Step]]
    success: Callable[[World, World], bool]  # (now, at the start of the trial)
    #: True: success is judged on the final scene (the object must stay where it was put);
    #: False: once it held for SUCCESS_HOLD_S (a lift that is put down again afterwards).
    at_end: bool = True
    time_limit_s: float = 45.0

    def layout_for(self, seed: int) -> Layout:
        return self.layout(np.random.default_rng([seed, sum(map(ord, self.name))]))


# ---------------------------------------------------------------------------- pick and place
def _pick_place_layout(rng: np.random.Generator) -> Layout:
    return {
        "toy": _on_table(0.62 + rng.uniform(-0.03, 0.03), -0.25 + rng.uniform(-0.03, 0.03), TOY_HALF_HEIGHT_M,
                         rng.uniform(-math.pi, math.pi)),
        "bin": _on_table(0.50 + rng.uniform(-0.02, 0.02), 0.0 + rng.uniform(-0.02, 0.02), 0.0, rng.uniform(-0.2, 0.2)),
    }


def _right(p: np.ndarray, R: np.ndarray, fingers: np.ndarray) -> dict[Side, Goal]:
    return {"right": Goal(p, R, fingers)}


def _pick_steps() -> list[Step]:
    """Reach over the toy, descend, grasp, lift (right arm)."""
    def at_toy(dz: float, fingers: np.ndarray) -> Callable[[World], dict[Side, Goal]]:
        return lambda w: _right(w.pos("toy") + TOY_GRASP_M + [0, 0, dz], R_PALM_DOWN, fingers)

    return [
        Step("reach", at_toy(0.10, open_thumb_out()), move_s=3.0, tol_m=0.01, timeout_s=4.0),
        Step("descend", at_toy(0.0, open_thumb_out()), move_s=1.5, tol_m=0.005, hold_s=0.3, timeout_s=4.0),
        Step("grasp", at_toy(0.0, GRIP), move_s=1.2, tol_m=None, hold_s=0.3),
        Step("lift", from_hand("right", [0, 0, 0.15], GRIP), move_s=1.5, tol_m=0.03),
    ]


#: Finger closure of the grasp: the fingers stop on the toy, the rest is squeeze.
GRIP = power_grasp(0.7)


def from_hand(side: Side, offset_m: list[float], fingers: np.ndarray,
              R: np.ndarray = R_PALM_DOWN) -> Callable[[World], dict[Side, Goal]]:
    """The robot hand moved by ``offset_m`` from where the operator sees it now."""
    return lambda w: {side: Goal(w.ee(side)[:3, 3] + offset_m, R, fingers)}


def carry_toy_to(point: Callable[[World], np.ndarray], side: Side, fingers: np.ndarray,
                 R: np.ndarray = R_PALM_DOWN) -> Callable[[World], dict[Side, Goal]]:
    """Move the hand so that the toy it holds (where the operator sees it in the hand) gets to
    ``point``."""
    return lambda w: {side: Goal(w.ee(side)[:3, 3] + point(w) - w.pos("toy"), R, fingers)}


def _pick_place_steps() -> list[Step]:
    def over_bin(toy_z: float) -> Callable[[World], np.ndarray]:
        return lambda w: w.pos("bin") + np.array([0.0, 0.0, toy_z])

    return [
        *_pick_steps(),
        Step("carry", carry_toy_to(over_bin(BIN_WALL_M + 0.04 + TOY_HALF_HEIGHT_M), "right", GRIP),
             move_s=5.0, tol_m=0.02),
        Step("aim", carry_toy_to(over_bin(BIN_WALL_M + 0.03 + TOY_HALF_HEIGHT_M), "right", GRIP),
             move_s=0.8, tol_m=0.015),
        Step("put down", carry_toy_to(over_bin(BIN_FLOOR_M + 0.01 + TOY_HALF_HEIGHT_M), "right", GRIP),
             move_s=1.0, tol_m=0.015),
        Step("release", from_hand("right", [0, 0, 0], open_hand()), move_s=1.0, tol_m=None, hold_s=0.5),
        # slide the open hand back off the toy before lifting it (it can stay wedged under the palm)
        Step("slide off", from_hand("right", [-0.06, 0, 0.01], open_hand()), move_s=1.0, tol_m=None, hold_s=0.2),
        Step("retreat", from_hand("right", [0, 0, 0.12], open_hand()), move_s=1.2, tol_m=None, hold_s=1.0),
    ]


def _toy_in_bin(w: World, start: World) -> bool:
    T_bin = w.bodies["bin"]
    p = T_bin[:3, :3].T @ (w.pos("toy") - T_bin[:3, 3])  # in the bin's frame
    inside = abs(p[0]) < BIN_HALF_M - 0.01 and abs(p[1]) < BIN_HALF_M - 0.01 and p[2] < TOY_HALF_HEIGHT_M + 0.03
    released = np.linalg.norm(w.pos("toy") - (w.ee("right")[:3, 3] - TOY_GRASP_M)) > 0.06
    return bool(inside and released)


# ---------------------------------------------------------------------------- bimanual lift
def _lift_layout(rng: np.random.Generator) -> Layout:
    return {"carton": _on_table(0.52 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), CARTON_HALF_M[2],
                                rng.uniform(-0.1, 0.1))}


def _lift_steps() -> list[Step]:
    half_y = CARTON_HALF_M[1]

    def squeeze(gap_m: float, dz: float) -> Callable[[World], dict[Side, Goal]]:
        def goals(w: World) -> dict[Side, Goal]:
            c = w.pos("carton")
            out = {}
            for side, sign in (("left", 1.0), ("right", -1.0)):
                p = c + np.array([-PALM_HALF_LENGTH_M, sign * (half_y + PALM_FACE_M + gap_m), dz])
                out[side] = Goal(p, R_PALM_IN[side], open_hand())
            return out
        return goals

    def both(dy_m: float, dz_m: float) -> Callable[[World], dict[Side, Goal]]:
        return lambda w: {s: Goal(np.array([0.0, sign * dy_m, dz_m]), R_PALM_IN[s], open_hand())
                          for s, sign in (("left", 1.0), ("right", -1.0))}

    return [
        # (the palms' lower edge keeps the ee ~8 cm above the table: a lower goal is unreachable,
        # and the operator would learn a wrong correction from it)
        Step("reach", squeeze(0.06, 0.035), move_s=3.0, tol_m=0.015),
        Step("squeeze", squeeze(-0.015, 0.035), move_s=1.5, tol_m=None, hold_s=0.5),
        Step("lift", both(0.0, 0.14), move_s=2.0, tol_m=None, hold_s=1.5, relative=True),
        Step("put down", both(0.0, -0.135), move_s=2.0, tol_m=None, hold_s=0.3, relative=True),
        Step("release", both(0.075, 0.0), move_s=1.0, tol_m=None, hold_s=0.3, relative=True),
    ]


def _carton_lifted(w: World, start: World) -> bool:
    return bool(w.pos("carton")[2] > start.pos("carton")[2] + 0.08 and _tilt_rad(w.bodies["carton"]) < math.radians(20))


# ---------------------------------------------------------------------------- handover
#: The left ee for catching the toy in an open palm (palm up, fingers forward), relative to the toy.
R_PALM_UP_LEFT = np.column_stack([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
HANDOVER_TOY_M = np.array([0.50, 0.0, 0.26])


def _handover_layout(rng: np.random.Generator) -> Layout:
    return {"toy": _on_table(0.62 + rng.uniform(-0.03, 0.03), -0.25 + rng.uniform(-0.03, 0.03), TOY_HALF_HEIGHT_M,
                             rng.uniform(-math.pi, math.pi))}


def _handover_steps() -> list[Step]:
    below = np.array([-PALM_HALF_LENGTH_M, 0.0, -(TOY_HALF_HEIGHT_M + 0.03 + PALM_FACE_M)])
    cupped = power_grasp(0.35)

    def left(dz: float) -> Callable[[World], dict[Side, Goal]]:
        return lambda w: {"left": Goal(w.pos("toy") + below + [0, 0, dz], R_PALM_UP_LEFT, cupped)}

    return [
        *_pick_steps(),
        Step("carry", carry_toy_to(lambda w: HANDOVER_TOY_M, "right", GRIP), move_s=5.0, tol_m=0.02),
        Step("offer", left(-0.08), move_s=3.0, tol_m=0.025),
        Step("under", left(0.0), move_s=1.5, tol_m=0.02, hold_s=0.3),
        Step("let go", from_hand("right", [0, 0, 0], open_thumb_out()), move_s=0.8, tol_m=None, hold_s=0.5),
        Step("withdraw", from_hand("right", [0, 0, 0.08], open_thumb_out()), move_s=1.0, tol_m=None, hold_s=1.0),
    ]


def _toy_in_left_hand(w: World, start: World) -> bool:
    toy = w.pos("toy")
    near_left = np.linalg.norm(toy - w.ee("left")[:3, 3]) < 0.16
    off_right = np.linalg.norm(toy - (w.ee("right")[:3, 3] - TOY_GRASP_M)) > 0.06
    return bool(toy[2] > 0.12 and near_left and off_right)


TASKS: dict[str, Task] = {t.name: t for t in (
    Task("pick-place", "right hand: grasp the toy, put it in the bin", "align_separately",
         _pick_place_layout, _pick_place_steps, _toy_in_bin),
    Task("lift-box", "both hands: squeeze the carton between the palms and lift it 8 cm", "align_separately",
         _lift_layout, _lift_steps, _carton_lifted, at_end=False),
    Task("handover", "right hand: grasp the toy, lift it over the middle, drop it into the left palm",
         "align_separately", _handover_layout, _handover_steps, _toy_in_left_hand),
)}
