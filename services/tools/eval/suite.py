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
import pinocchio as pin

from bunny.frames import quat_wxyz_from_matrix, rot_x, rot_z
from bunny.human_hand import THUMB, open_hand
from bunny.messages import SIDES, InitMode, Side
from bunny.robots.robotfile import GraspSpec, Robot
from bunny.workcell import (
    BIN_FLOOR_M,
    BIN_HALF_M,
    BIN_WALL_M,
    CARTON_HALF_M,
    CUP_HALF_HEIGHT_M,
    CUP_RADIUS_M,
    TOY,
)

from .operator import R_PALM_DOWN, R_PALM_IN, Goal, Step, World, open_thumb_out, power_grasp

Layout = dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (position (3,), quaternion wxyz (4,))
SUCCESS_HOLD_S = 0.5

TOY_HALF_HEIGHT_M = TOY.half_height_m
#: Palm-face offset from the ee origin along the palm normal, and the palm's half length.
PALM_FACE_M, PALM_HALF_LENGTH_M = 0.012, 0.05


def _grip(closure: float, thumb_deg: tuple[float, ...]) -> np.ndarray:
    a = power_grasp(closure)
    a[THUMB] = np.radians(thumb_deg)
    return a


def _approach_hand(thumb_deg: tuple[float, ...]) -> np.ndarray:
    a = open_thumb_out()
    a[THUMB] = np.radians(thumb_deg)
    return a


@dataclass(frozen=True)
class Grasp:
    """The side grasp of one robot hand (palm facing the object from the right, fingers forward, as
    one picks up a bottle), from its robot file's ``hands.right.grasp``. The project's Ability hand's
    (the defaults of :class:`~bunny.robots.robotfile.GraspSpec`): the body stands 5 mm off the palm
    face just past the finger roots, the ee at its lowest reachable height (8 cm: arm-control keeps
    the palm's lower edge off the table). The thumb, swung out of the palm beforehand, stands just
    behind the body; closing, the fingers (half closed: they stop on the toy, the rest is squeeze)
    wrap the body from its far side while the thumb bends onto it from behind (the retargeted thumb
    flexes 0.75 rad: only a thumb across the palm and little abducted gives the Ability thumb's
    flexor that much)."""

    depth_m: float
    palm_gap_m: float
    height_m: float
    approach_m: float
    grip: np.ndarray  # the operator's fingers (5, 4) gripping
    approach: np.ndarray  # ... while approaching

    @classmethod
    def from_spec(cls, g: GraspSpec) -> Grasp:
        return cls(g.depth_m, g.palm_gap_m, g.height_m, g.approach_m, _grip(g.closure, g.thumb_deg),
                   _approach_hand(g.approach_thumb_deg))

    @classmethod
    def of(cls, robot: Robot) -> Grasp:
        return cls.from_spec(robot.spec.hands["right"].grasp)

    def offset_m(self, radius_m: float, half_height_m: float) -> np.ndarray:
        """The right ee relative to an upright cylinder's centre (on the table)."""
        return np.array([-self.depth_m, -(radius_m + self.palm_gap_m), self.height_m - half_height_m])

    @property
    def toy_m(self) -> np.ndarray:
        return self.offset_m(TOY.body_radius_m, TOY_HALF_HEIGHT_M)

    @property
    def cup_m(self) -> np.ndarray:
        return self.offset_m(CUP_RADIUS_M, CUP_HALF_HEIGHT_M)

    @property
    def waiting_m(self) -> np.ndarray:
        """Where the open hand waits before sliding in sideways (from the grasp pose): beside the
        object, the thumb behind it."""
        return np.array([-0.02, -self.approach_m, 0.0])


#: The project's hand's grasp (what the tasks use unless given a robot's).
ABILITY = Grasp.from_spec(GraspSpec())
TOY_GRASP_M = ABILITY.toy_m
GRIP = ABILITY.grip


def _quat_z(yaw: float) -> np.ndarray:
    return quat_wxyz_from_matrix(rot_z(yaw))


def _on_table(x: float, y: float, half_height_m: float, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    return np.array([x, y, half_height_m]), _quat_z(yaw)


def _tilt_rad(T: np.ndarray) -> float:
    return math.acos(min(1.0, max(-1.0, float(T[2, 2]))))


@dataclass(frozen=True)
class Task:
    name: str
    description: str
    init_mode: InitMode
    layout: Callable[[np.random.Generator], Layout]
    steps: Callable[..., list[Step]]  # (grasp: Grasp = ABILITY)
    success: Callable[..., bool]  # (now, at the start of the trial, grasp: Grasp = ABILITY)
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


def _pick_steps(g: Grasp, name: str = "toy") -> list[Step]:
    """Reach beside the object, slide the open hand in sideways, grasp, lift (right arm, palm in)."""
    R = R_PALM_IN["right"]
    grasp_m = g.toy_m if name == "toy" else g.cup_m

    def at_toy(offset_m: np.ndarray, fingers: np.ndarray) -> Callable[[World], dict[Side, Goal]]:
        return lambda w: _right(w.pos(name) + grasp_m + offset_m, R, fingers)

    return [
        # (high enough that the hand turning palm in and the thumb swinging out clear the toy)
        Step("reach", at_toy(g.waiting_m + np.array([0.0, 0.0, 0.12]), g.approach), move_s=3.0,
             tol_m=0.015, timeout_s=4.0),
        Step("descend", at_toy(g.waiting_m, g.approach), move_s=1.5, tol_m=0.01, timeout_s=3.0),
        Step("approach", at_toy(np.zeros(3), g.approach), move_s=1.5, tol_m=0.006, hold_s=0.3,
             timeout_s=4.0),
        Step("grasp", at_toy(np.zeros(3), g.grip), move_s=1.0, tol_m=None, hold_s=0.4),
        Step("lift", from_hand("right", [0, 0, 0.15], g.grip, R), move_s=1.5, tol_m=0.03),
    ]


def from_hand(side: Side, offset_m: list[float], fingers: np.ndarray,
              R: np.ndarray | None = R_PALM_DOWN) -> Callable[[World], dict[Side, Goal]]:
    """The robot hand moved by ``offset_m`` from where the operator sees it now, turned to ``R``
    (``None``: as it is now)."""
    return lambda w: {side: Goal(w.ee(side)[:3, 3] + offset_m, w.ee(side)[:3, :3] if R is None else R, fingers)}


def carry_toy_to(point: Callable[[World], np.ndarray], side: Side, fingers: np.ndarray,
                 R: np.ndarray = R_PALM_DOWN) -> Callable[[World], dict[Side, Goal]]:
    """Move the hand so that the toy it holds (where the operator sees it in the hand) gets to
    ``point``."""
    return lambda w: {side: Goal(w.ee(side)[:3, 3] + point(w) - w.pos("toy"), R, fingers)}


def _pick_place_steps(g: Grasp = ABILITY) -> list[Step]:
    R = R_PALM_IN["right"]

    def over_bin(toy_z: float) -> Callable[[World], np.ndarray]:
        return lambda w: w.pos("bin") + np.array([0.0, 0.0, toy_z])

    return [
        *_pick_steps(g),
        Step("carry", carry_toy_to(over_bin(BIN_WALL_M + 0.04 + TOY_HALF_HEIGHT_M), "right", g.grip, R),
             move_s=5.0, tol_m=0.02),
        Step("aim", carry_toy_to(over_bin(BIN_WALL_M + 0.03 + TOY_HALF_HEIGHT_M), "right", g.grip, R),
             move_s=0.8, tol_m=0.015),
        Step("put down", carry_toy_to(over_bin(BIN_FLOOR_M + 0.01 + TOY_HALF_HEIGHT_M), "right", g.grip, R),
             move_s=1.0, tol_m=0.015),
        # open the fingers and straighten the thumb (still out of the palm: swinging it back in
        # bends it across the toy)
        Step("release", from_hand("right", [0, 0, 0], g.approach, R), move_s=1.0, tol_m=None, hold_s=0.5),
        # move the open palm sideways and back off the toy before lifting it (the thumb out behind
        # it must not hook its head; the palm's edge rises over the bin wall)
        Step("slide off", from_hand("right", [-0.05, -0.07, 0.02], g.approach, R), move_s=1.2, tol_m=None,
             hold_s=0.2),
        Step("retreat", from_hand("right", [0, 0, 0.12], open_hand(), R), move_s=1.2, tol_m=None, hold_s=1.0),
    ]


def _toy_in_bin(w: World, start: World, g: Grasp = ABILITY) -> bool:
    T_bin = w.bodies["bin"]
    p = T_bin[:3, :3].T @ (w.pos("toy") - T_bin[:3, 3])  # in the bin's frame
    inside = abs(p[0]) < BIN_HALF_M - 0.01 and abs(p[1]) < BIN_HALF_M - 0.01 and p[2] < TOY_HALF_HEIGHT_M + 0.03
    released = np.linalg.norm(w.pos("toy") - (w.ee("right")[:3, 3] - g.toy_m)) > 0.06
    return bool(inside and released)


# ---------------------------------------------------------------------------- bimanual lift
def _lift_layout(rng: np.random.Generator) -> Layout:
    return {"carton": _on_table(0.52 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), CARTON_HALF_M[2],
                                rng.uniform(-0.1, 0.1))}


def _lift_steps(g: Grasp = ABILITY) -> list[Step]:
    half_y = CARTON_HALF_M[1]

    def squeeze(gap_m: float, dz: float) -> Callable[[World], dict[Side, Goal]]:
        def goals(w: World) -> dict[Side, Goal]:
            c = w.pos("carton")
            out: dict[Side, Goal] = {}
            for side, sign in zip(SIDES, (1.0, -1.0), strict=True):
                p = c + np.array([-PALM_HALF_LENGTH_M, sign * (half_y + PALM_FACE_M + gap_m), dz])
                out[side] = Goal(p, R_PALM_IN[side], open_hand())
            return out
        return goals

    def both(dy_m: float, dz_m: float) -> Callable[[World], dict[Side, Goal]]:
        return lambda w: {s: Goal(np.array([0.0, sign * dy_m, dz_m]), R_PALM_IN[s], open_hand())
                          for s, sign in zip(SIDES, (1.0, -1.0), strict=True)}

    return [
        # (the palms' lower edge keeps the ee ~8 cm above the table: a lower goal is unreachable,
        # and the operator would learn a wrong correction from it)
        # beside the carton, above its top first, then down: straight from rest, a hand turning
        # palm in cut across the carton's top edge and tipped it over (2 of 7 trials)
        Step("above", squeeze(0.08, 0.11), move_s=2.5, tol_m=0.02, hold_s=0.0),
        Step("reach", squeeze(0.06, 0.035), move_s=1.5, tol_m=0.015),
        Step("squeeze", squeeze(-0.015, 0.035), move_s=1.5, tol_m=None, hold_s=0.5),
        Step("lift", both(0.0, 0.14), move_s=2.0, tol_m=None, hold_s=1.5, relative=True),
        Step("put down", both(0.0, -0.135), move_s=2.0, tol_m=None, hold_s=0.3, relative=True),
        Step("release", both(0.075, 0.0), move_s=1.0, tol_m=None, hold_s=0.3, relative=True),
    ]


def _carton_lifted(w: World, start: World, g: Grasp = ABILITY) -> bool:
    return bool(w.pos("carton")[2] > start.pos("carton")[2] + 0.08 and _tilt_rad(w.bodies["carton"]) < math.radians(20))


# ---------------------------------------------------------------------------- handover
#: The left ee for catching the toy in an open palm: palm up, fingers pointing right (-y), so the
#: left forearm comes from the left, clear of the right hand and wrist beside and behind the toy.
R_PALM_UP_LEFT = np.column_stack([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
#: Where the right hand brings the toy: over the middle, high enough for the left arm under it.
HANDOVER_TOY_M = np.array([0.50, 0.0, 0.30])
#: The left palm's face this far under the toy's bottom (the hands may come this close: arm-control
#: keeps no hinge between them); the ee this far to the left of the toy (the toy sits on the palm
#: near the finger roots).
HANDOVER_GAP_M, HANDOVER_LEFT_DY_M = 0.005, 0.075


def _handover_layout(rng: np.random.Generator) -> Layout:
    return {"toy": _on_table(0.62 + rng.uniform(-0.03, 0.03), -0.25 + rng.uniform(-0.03, 0.03), TOY_HALF_HEIGHT_M,
                             rng.uniform(-math.pi, math.pi))}


def _toy_bottom(w: World) -> np.ndarray:
    """The centre of the toy's flat bottom (world), where the toy stands however it leans."""
    T = w.bodies["toy"]
    return T[:3, 3] - TOY_HALF_HEIGHT_M * T[:3, 2]


def _level_toy(grip: np.ndarray) -> Callable[[World], dict[Side, Goal]]:
    """The right hand turned about the toy's centre so that the toy stands upright, as an operator
    seeing it lean would: after the carry it leans 14-30 deg forward in the side grasp (its
    bottom ~3.5 cm behind its centre), and a leaning toy let go on a palm falls off it."""
    def goals(w: World) -> dict[Side, Goal]:
        T = w.bodies["toy"]
        R_fix = pin.Quaternion.FromTwoVectors(T[:3, 2], np.array([0.0, 0.0, 1.0])).matrix()  # toy axis -> up
        T_ee = w.ee("right")
        return {"right": Goal(T[:3, 3] + R_fix @ (T_ee[:3, 3] - T[:3, 3]), R_fix @ T_ee[:3, :3], grip)}
    return goals


def _handover_steps(g: Grasp = ABILITY) -> list[Step]:
    R = R_PALM_IN["right"]
    below = np.array([0.0, HANDOVER_LEFT_DY_M, -(HANDOVER_GAP_M + PALM_FACE_M)])
    # the left palm comes up with its thumb in the palm plane (swung out, it stands up under the
    # toy's front and lifts it out of the right hand's grasp); it closes round the toy at the end
    cupped, caught = power_grasp(0.3), power_grasp(0.75)
    cupped[THUMB] = 0.0

    def left(dz: float, fingers: np.ndarray) -> Callable[[World], dict[Side, Goal]]:
        return lambda w: {"left": Goal(_toy_bottom(w) + below + [0, 0, dz], R_PALM_UP_LEFT, fingers)}

    return [
        *_pick_steps(g),
        Step("carry", carry_toy_to(lambda w: HANDOVER_TOY_M, "right", g.grip, R), move_s=5.0, tol_m=0.02),
        Step("level", _level_toy(g.grip), move_s=1.5, tol_m=0.02, hold_s=0.3),
        Step("offer", left(-0.08, cupped), move_s=3.0, tol_m=0.025),
        Step("under", left(0.0, cupped), move_s=1.5, tol_m=0.02, hold_s=0.3),
        # the right hand opens with its thumb kept out of the palm, the toy standing on the left
        # palm; then it backs off along its fingers (its thumb, swung out behind the toy, must
        # clear it: sideways it dragged the toy over the left fingers, rising it caught the head),
        # and only then moves aside and up
        Step("let go", from_hand("right", [0, 0, 0], g.approach, None), move_s=0.8, tol_m=None, hold_s=0.5),
        Step("back off", from_hand("right", [-0.06, -0.01, 0.0], g.approach, None), move_s=1.0, tol_m=None,
             hold_s=0.1),
        Step("slide off", from_hand("right", [0, -0.06, 0.0], g.approach, None), move_s=1.2, tol_m=None,
             hold_s=0.2),
        Step("clear", from_hand("right", [0, 0, 0.08], open_hand(), None), move_s=1.0, tol_m=None, hold_s=0.2),
        Step("catch", left(0.0, caught), move_s=0.8, tol_m=None, hold_s=0.4),
        Step("hold", lambda w: {"left": Goal(w.ee("left")[:3, 3], R_PALM_UP_LEFT, caught)}, move_s=0.8,
             tol_m=None, hold_s=1.0),
    ]


def _toy_in_left_hand(w: World, start: World, g: Grasp = ABILITY) -> bool:
    toy = w.pos("toy")
    near_left = np.linalg.norm(toy - w.ee("left")[:3, 3]) < 0.16
    off_right = np.linalg.norm(toy - (w.ee("right")[:3, 3] - g.toy_m)) > 0.06
    return bool(toy[2] > 0.12 and near_left and off_right)


# ---------------------------------------------------------------------------- pour
#: The cup (robot-driver scene): a tall slim cup the side grasp closes on like the toy's body.
CUP_GRASP_M = ABILITY.cup_m
#: Pouring: the right hand turns about its fingers' axis (pronation) until the cup lies this far
#: past horizontal, its mouth this high over the bin's centre, beside it until then.
POUR_TILT_RAD, POUR_MOUTH_Z_M = math.radians(120.0), BIN_WALL_M + 0.06
#: The left hand holds the bin: palm down on its far wall's rim (+y), fingers pointing right (-y)
#: over the bin, the wrist outside, towards the bin's front corner (beside where the cup's mouth
#: comes). The wrist flange hangs ~3 cm below the palm face and ends ~2.5 cm behind the ee, so a
#: hand with its fingers along the wall rests on its wrist and pushes the bin. Alternatives tried,
#: with their numbers: CHANGELOG.md, "Design notes".
R_PALM_DOWN_FINGERS_RIGHT = np.column_stack([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
HOLD_BIN_M = np.array([0.05, BIN_HALF_M + 0.06, BIN_WALL_M + PALM_FACE_M])


def _pour_layout(rng: np.random.Generator) -> Layout:
    return {
        "cup": _on_table(0.62 + rng.uniform(-0.02, 0.02), -0.25 + rng.uniform(-0.02, 0.02), CUP_HALF_HEIGHT_M),
        "bin": _on_table(0.50 + rng.uniform(-0.02, 0.02), 0.06 + rng.uniform(-0.02, 0.02), 0.0, rng.uniform(-0.2, 0.2)),
    }


def _pour_goal(grip: np.ndarray, tilt_rad: float, mouth_dy_m: float,
               mouth_dz_m: float = 0.0) -> Callable[[World], dict[Side, Goal]]:
    """The right hand turned ``tilt_rad`` about the world x axis (its fingers' axis) with the cup's
    mouth, where the operator sees it in the hand now, ``mouth_dy_m`` beside the bin's centre and
    ``mouth_dz_m`` over the pouring height."""
    def goals(w: World) -> dict[Side, Goal]:
        T_ee, T_cup = w.ee("right"), w.bodies["cup"]
        mouth_w = T_cup[:3, 3] + CUP_HALF_HEIGHT_M * T_cup[:3, 2]
        mouth_ee = T_ee[:3, :3].T @ (mouth_w - T_ee[:3, 3])  # where the mouth sits in the hand
        R = rot_x(-tilt_rad) @ R_PALM_IN["right"]
        target = w.pos("bin") + np.array([0.0, mouth_dy_m, POUR_MOUTH_Z_M + mouth_dz_m])
        return {"right": Goal(target - R @ mouth_ee, R, grip)}
    return goals


def _pour_steps(g: Grasp = ABILITY) -> list[Step]:
    def hold_bin(dz: float) -> Callable[[World], dict[Side, Goal]]:
        return lambda w: {"left": Goal(w.pos("bin") + HOLD_BIN_M + [0, 0, dz], R_PALM_DOWN_FINGERS_RIGHT,
                                       open_hand())}

    return [
        Step("hold over", hold_bin(0.08), move_s=3.0, tol_m=0.02),
        Step("hold", hold_bin(0.0), move_s=1.5, tol_m=None, hold_s=0.3),
        *_pick_steps(g, "cup"),
        # beside the bin, the cup's bottom over the wall
        Step("carry", _pour_goal(g.grip, 0.0, -0.12, 0.16), move_s=5.0, tol_m=0.02),
        Step("pour", _pour_goal(g.grip, POUR_TILT_RAD, 0.0), move_s=2.5, tol_m=0.03, hold_s=1.5),
        Step("upright", _pour_goal(g.grip, 0.0, -0.12, 0.16), move_s=2.0, tol_m=None, hold_s=0.3),
    ]


def _poured(w: World, start: World, g: Grasp = ABILITY) -> bool:
    """The cup tipped past horizontal with its mouth over the inside of the bin, the bin still
    where it was (held) and the left hand on it."""
    T_cup, T_bin = w.bodies["cup"], w.bodies["bin"]
    mouth = T_cup[:3, 3] + CUP_HALF_HEIGHT_M * T_cup[:3, 2]
    p = T_bin[:3, :3].T @ (mouth - T_bin[:3, 3])
    over = abs(p[0]) < BIN_HALF_M - 0.01 and abs(p[1]) < BIN_HALF_M - 0.01 and p[2] > BIN_WALL_M
    tipped = _tilt_rad(T_cup) > math.radians(95)
    bin_still = np.linalg.norm(w.pos("bin") - start.pos("bin")) < 0.03
    held = np.linalg.norm(w.ee("left")[:3, 3] - (w.pos("bin") + HOLD_BIN_M)) < 0.05
    return bool(over and tipped and bin_still and held and w.pos("cup")[2] > BIN_WALL_M)


TASKS: dict[str, Task] = {t.name: t for t in (
    Task("pick-place", "right hand: grasp the toy, put it in the bin", "align_separately",
         _pick_place_layout, _pick_place_steps, _toy_in_bin),
    Task("lift-box", "both hands: squeeze the carton between the palms and lift it 8 cm", "align_separately",
         _lift_layout, _lift_steps, _carton_lifted, at_end=False),
    Task("handover", "right hand: grasp the toy, lift it over the middle, drop it into the left palm",
         "align_separately", _handover_layout, _handover_steps, _toy_in_left_hand),
    Task("pour", "left hand holds the bin; right hand: grasp the cup, tip it out over the bin", "align_separately",
         _pour_layout, _pour_steps, _poured, at_end=False, time_limit_s=55.0),
)}
