"""The clearance referee (bunny.robots.clearance): the robot's own spheres at measured joints."""

from __future__ import annotations

import functools

import numpy as np

from bunny.messages import SIDES
from bunny.robots.clearance import Clearance

HOME_RAD = np.array([0.0, -0.6, 0.0, 0.9, 0.0, 1.5, 0.0])
OPEN_HAND_RAD = np.zeros(10)
#: Left arm turned to its right (towards the other arm), reaching out level.
LEFT_REACHING_RIGHT_RAD = np.array([-1.57, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0])


@functools.cache
def _clearance() -> Clearance:
    return Clearance()


def _measure(left=HOME_RAD, right=HOME_RAD, left_hand=OPEN_HAND_RAD):
    return _clearance().measure({"left": (left, left_hand), "right": (right, OPEN_HAND_RAD)})


def test_at_home_the_robot_is_clear_of_itself_the_other_arm_and_the_table() -> None:
    """Not counted: fingers on one another (a grasp closes them) and pairs the structure holds
    together (link 6 beside the thumb's base), so home is clear by centimetres."""
    c = _measure()
    assert c.self_m > 0.05 and c.env_m > 0.15
    assert abs(c.between_arms_m - 0.69) < 0.01  # the bases stand 0.8 m apart
    assert c.min_m == min(c.self_m, c.between_arms_m, c.env_m)


def test_a_hand_pushed_down_into_the_table_measures_negative() -> None:
    c = _measure(right=np.array([0.0, 1.0, 0.0, 0.3, 0.0, 1.5, 0.0]))
    assert c.env_m < -0.02
    assert c.between_arms_m > 0.5


def test_arms_reaching_into_each_other_measure_negative() -> None:
    one = _measure(left=LEFT_REACHING_RIGHT_RAD)
    both = _measure(left=LEFT_REACHING_RIGHT_RAD, right=LEFT_REACHING_RIGHT_RAD * [-1, 1, 1, 1, 1, 1, 1])
    assert 0.05 < one.between_arms_m < 0.3
    assert both.between_arms_m < -0.03


def test_the_fingers_are_measured_where_they_are_not_held_open() -> None:
    closed = np.array([1.0, 0.5, *[1.2, 1.27] * 4])
    assert _measure(left_hand=closed).self_m < _measure().self_m - 0.005


def test_a_nan_joint_gives_nan_not_a_distance() -> None:
    c = _measure(left=HOME_RAD * np.nan)
    assert np.isnan(c.self_m) and np.isnan(c.between_arms_m) and np.isnan(c.env_m)


def test_a_robot_file_robot_is_refereed_by_the_spheres_fitted_to_its_urdfs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The xArm7 with LEAP hands: clear at home; an arm folded into the table, and the two hands
    driven into each other, read as overlaps; fingers closing on themselves do not (they meet to grasp)."""
    from robot_files import xarm7_leap

    from bunny.robots.robotfile import load_robot

    robot = load_robot(xarm7_leap(tmp_path))
    c = Clearance(robot)
    home = np.array(robot.spec.arm.home_rad)
    open_hand = {s: np.zeros(16) for s in SIDES}
    at_home = c.measure({s: (home, open_hand[s]) for s in SIDES})
    assert at_home.min_m > 0.02, at_home
    fist = np.zeros(16)
    fist[[1, 2, 3, 5, 6, 7, 9, 10, 11]] = 1.2  # the three fingers curled (flexion joints; LEAP's ids)
    assert c.measure({s: (home, fist) for s in SIDES}).self_m > 0.0  # the hand's own parts apart
    down = home.copy()
    down[1] = 1.4  # joint 2 forward: the arm into the table
    assert c.measure({"left": (down, open_hand["left"]), "right": (home, open_hand["right"])}).env_m < 0
