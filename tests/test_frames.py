"""The frame conventions of shared/frames.py, checked axis by axis."""

from __future__ import annotations

import numpy as np
import pytest

from bunny.frames import (
    MANO21_FROM_AVP27,
    R_ANCHOR_OPERATOR,
    R_WORLD_AVP,
    mano21,
    operator_keypoints,
    world_head_from_avp,
    world_wrist_from_avp_anchor,
)


def _is_rotation(R: np.ndarray) -> bool:
    return np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_all_fixed_frame_changes_are_proper_rotations() -> None:
    assert _is_rotation(R_WORLD_AVP)
    assert all(_is_rotation(R) for R in R_ANCHOR_OPERATOR.values())


def test_visionos_up_is_robot_up_and_visionos_forward_is_robot_forward() -> None:
    up_avp, forward_avp, right_avp = np.array([0, 1, 0]), np.array([0, 0, -1]), np.array([1, 0, 0])
    assert np.allclose(R_WORLD_AVP @ up_avp, [0, 0, 1])
    assert np.allclose(R_WORLD_AVP @ forward_avp, [1, 0, 0])
    assert np.allclose(R_WORLD_AVP @ right_avp, [0, -1, 0])  # the robot world's y points left


@pytest.mark.parametrize("side", ["left", "right"])
def test_operator_frame_axes_for_each_hand(side: str) -> None:
    """x out of the palm, z wrist -> middle finger, y pinky -> thumb (right) / thumb -> pinky (left)."""
    if side == "right":  # ARKit right anchor: x middle->wrist, y palm->back, z little->index
        wrist_to_middle, out_of_palm, pinky_to_thumb = [-1, 0, 0], [0, -1, 0], [0, 0, 1]
    else:  # ARKit left anchor: x wrist->middle, y back->palm, z index->little
        wrist_to_middle, out_of_palm, pinky_to_thumb = [1, 0, 0], [0, 1, 0], [0, 0, -1]
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, 3] = [wrist_to_middle, out_of_palm, pinky_to_thumb]
    p = operator_keypoints(T, side)  # type: ignore[arg-type]
    assert np.allclose(p[0], [0, 0, 1])
    assert np.allclose(p[1], [1, 0, 0])
    assert np.allclose(p[2], [0, 1, 0] if side == "right" else [0, -1, 0])


def test_a_right_hand_held_palm_down_fingers_forward_has_its_operator_frame_so_in_the_world() -> None:
    # In visionOS: fingers point forward (-z), palm faces the floor (-y), thumb to the left (-x).
    # ARKit right anchor axes in visionOS: x (middle->wrist) = +z, y (palm->back) = +y, z (little->index) = -x.
    T_avp_anchor = np.eye(4)
    T_avp_anchor[:3, :3] = np.column_stack([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    T_avp_anchor[:3, 3] = [0.2, 1.1, -0.4]
    T = world_wrist_from_avp_anchor(T_avp_anchor, "right")
    assert np.allclose(T[:3, 0], [0, 0, -1])  # out of the palm: down
    assert np.allclose(T[:3, 2], [1, 0, 0])  # wrist -> middle: forward
    assert np.allclose(T[:3, 1], [0, 1, 0])  # pinky -> thumb: left
    assert np.allclose(T[:3, 3], [0.4, -0.2, 1.1])


def test_head_at_identity_looks_forward_with_z_up() -> None:
    T = world_head_from_avp(np.eye(4))
    assert np.allclose(T[:3, :3], np.eye(3))
    look_left = np.eye(4)  # yaw +90° about visionOS up: gaze from -z to -x (left)
    look_left[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    assert np.allclose(world_head_from_avp(look_left)[:3, 0], [0, 1, 0])


def test_mano21_drops_metacarpals_and_forearm() -> None:
    idx = np.arange(27)
    assert list(mano21(idx)) == list(MANO21_FROM_AVP27)
    assert not {5, 10, 15, 20, 25, 26} & set(mano21(idx).tolist())
    assert len(mano21(np.arange(25))) == 21


def test_the_rotation_helpers_agree_with_one_another() -> None:
    from bunny.frames import (
        quat_from_rpy,
        quat_to_matrix,
        quat_wxyz_from_matrix,
        rot_axis_angle,
        rot_x,
        rot_y,
        rot_z,
        rotation_angle,
        rpy_from_quat,
        slerp,
    )

    a = 0.7
    for R, axis in ((rot_x(a), (1, 0, 0)), (rot_y(a), (0, 1, 0)), (rot_z(a), (0, 0, 2))):
        assert np.allclose(R, rot_axis_angle(np.array(axis, float), a))
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(quat_to_matrix(quat_wxyz_from_matrix(R)), R)
    batch = np.stack([rot_x(a), rot_z(2.9) @ rot_y(-1.2), np.eye(3)])  # many at once: each as alone
    assert np.array_equal(quat_wxyz_from_matrix(batch), np.stack([quat_wxyz_from_matrix(R) for R in batch]))
    R = rot_z(0.3) @ rot_y(-0.4) @ rot_x(1.1)  # URDF rpy order
    q = quat_from_rpy(1.1, -0.4, 0.3)
    assert np.allclose(quat_to_matrix(q), R) and np.allclose(rpy_from_quat(q), (1.1, -0.4, 0.3))
    assert np.isclose(rotation_angle(slerp(np.eye(3), rot_z(0.8), 0.25)), 0.2)
    # Half a turn apart (the task suite's reach from the xArm's home to the palm facing in is one),
    # about an axis with components of both signs: the way ends at Rb and halves at π/2.
    Ra = np.column_stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    for axis in ((1.0, -1.0, 0.0), (0.3, -0.5, 0.8), (0.0, 1.0, -2.0)):
        Rb = Ra @ rot_axis_angle(np.array(axis), np.pi)
        assert np.allclose(slerp(Ra, Rb, 1.0), Rb, atol=1e-6) and np.allclose(slerp(Ra, Rb, 0.0), Ra)
        half = slerp(Ra, Rb, 0.5)
        assert np.isclose(rotation_angle(Ra.T @ half), np.pi / 2) and np.isclose(rotation_angle(half.T @ Rb), np.pi / 2)
