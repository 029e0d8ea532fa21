"""The parametric human hand (bunny.human_hand): shapes checked in the operator hand frame."""

from __future__ import annotations

import numpy as np
import pytest

from bunny.frames import R_ANCHOR_OPERATOR, operator_keypoints
from bunny.human_hand import (
    INDEX,
    JOINT_NAMES,
    LITTLE,
    MIDDLE,
    N_JOINTS,
    NAMED_POSES,
    THUMB,
    TIPS,
    blend,
    fist,
    joint_poses,
    open_hand,
    pinch,
    point,
    spread,
)

SIDES = ("left", "right")
#: Bones as (parent, child) joint pairs: thumb, the four fingers with metacarpals, the forearm.
BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 25), (25, 26)] + [
    pair for base in (5, 10, 15, 20)
    for pair in ((0, base), (base, base + 1), (base + 1, base + 2), (base + 2, base + 3), (base + 3, base + 4))
]


def _random_angles(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(np.radians(-30), np.radians(110), size=(5, 4))


def _keypoints(angles: np.ndarray, side: str) -> np.ndarray:
    return operator_keypoints(joint_poses(angles, side), side)  # type: ignore[arg-type]


def _bone_lengths(T: np.ndarray) -> np.ndarray:
    p = T[:, :3, 3]
    return np.array([np.linalg.norm(p[b] - p[a]) for a, b in BONES])


@pytest.mark.parametrize("side", SIDES)
def test_bone_lengths_do_not_change_with_the_joint_angles(side: str) -> None:
    rng = np.random.default_rng(7)
    reference = _bone_lengths(joint_poses(open_hand(), side))  # type: ignore[arg-type]
    assert reference.min() > 0.005 and reference.max() < 0.25
    for _ in range(50):
        assert np.allclose(_bone_lengths(joint_poses(_random_angles(rng), side)), reference, atol=1e-12)  # type: ignore[arg-type]


def test_the_hand_has_adult_proportions() -> None:
    k = _keypoints(open_hand(), "right")
    assert 0.17 < np.linalg.norm(k[TIPS[MIDDLE]]) < 0.21  # hand length: wrist crease to middle tip
    assert 0.05 < np.linalg.norm(k[6] - k[21]) < 0.07  # index to little knuckle centres (palm ~8 cm wide)


@pytest.mark.parametrize("side", SIDES)
def test_every_joint_pose_is_a_rigid_transform(side: str) -> None:
    T = joint_poses(_random_angles(np.random.default_rng(1)), side)  # type: ignore[arg-type]
    assert T.shape == (N_JOINTS, 4, 4) == (len(JOINT_NAMES), 4, 4)
    R = T[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (N_JOINTS, 1)))


@pytest.mark.parametrize("side", SIDES)
def test_flat_hand_fingers_point_along_z_and_the_palm_faces_x(side: str) -> None:
    k = _keypoints(open_hand(), side)
    assert np.allclose(k[0], 0.0)  # the wrist joint is the anchor
    finger_tips = k[[TIPS[f] for f in range(INDEX, LITTLE + 1)]]
    assert (finger_tips[:, 2] > 0.14).all()  # wrist -> fingertips along +z
    assert np.abs(finger_tips[:, 0]).max() < 0.01  # a flat hand: tips in the palm plane
    middle = k[TIPS[MIDDLE]] / np.linalg.norm(k[TIPS[MIDDLE]])
    assert middle[2] > np.cos(np.radians(5))  # z is wrist -> middle fingertip
    # y: little -> thumb on the right hand, thumb -> little on the left (bunny.frames).
    across = k[6] - k[21] if side == "right" else k[21] - k[6]
    assert across[1] > 0.05 and k[TIPS[THUMB]][1] * (1 if side == "right" else -1) > 0.05
    palm_normal = np.cross(across, k[TIPS[MIDDLE]])  # x = y cross z
    assert palm_normal[0] / np.linalg.norm(palm_normal) > 0.98


@pytest.mark.parametrize("side", SIDES)
def test_flexing_a_finger_moves_its_tip_out_of_the_palm_side(side: str) -> None:
    flat = _keypoints(open_hand(), side)
    for f in range(INDEX, LITTLE + 1):
        a = open_hand()
        a[f, 0] = np.radians(45)
        bent = _keypoints(a, side)
        assert bent[TIPS[f], 0] > flat[TIPS[f], 0] + 0.05  # towards +x: the palm's side
        others = [TIPS[g] for g in range(5) if g != f]
        assert np.allclose(bent[others], flat[others])


@pytest.mark.parametrize("side", SIDES)
def test_fist_fingertips_end_up_near_the_palm(side: str) -> None:
    k = _keypoints(fist(), side)
    palm_centre = k[[0, 6, 11, 16, 21]].mean(axis=0)
    for f in range(INDEX, LITTLE + 1):
        assert np.linalg.norm(k[TIPS[f]] - palm_centre) < 0.045, f
        assert k[TIPS[f], 0] > 0.0  # in front of the palm, not through the back of the hand
    assert 0.0 < k[TIPS[THUMB], 0] < 0.08  # the thumb closes over the fingers


@pytest.mark.parametrize("side", SIDES)
def test_pinch_brings_the_thumb_and_index_tips_together(side: str) -> None:
    k = _keypoints(pinch(), side)
    assert np.linalg.norm(k[TIPS[THUMB]] - k[TIPS[INDEX]]) < 0.005
    assert np.linalg.norm(k[TIPS[THUMB]] - k[TIPS[MIDDLE]]) > 0.02  # only the index
    half = _keypoints(blend(open_hand(), pinch(), 0.5), side)
    assert 0.01 < np.linalg.norm(half[TIPS[THUMB]] - half[TIPS[INDEX]]) < 0.09


def test_spread_and_point_look_like_their_names() -> None:
    flat, wide, pt = (_keypoints(a, "right") for a in (open_hand(), spread(), point()))
    assert np.linalg.norm(wide[TIPS[INDEX]] - wide[TIPS[LITTLE]]) > np.linalg.norm(
        flat[TIPS[INDEX]] - flat[TIPS[LITTLE]]) + 0.02
    assert pt[TIPS[INDEX], 2] > 0.15 and pt[TIPS[MIDDLE], 2] < 0.09


@pytest.mark.parametrize("name", sorted(NAMED_POSES))
def test_the_left_hand_is_the_mirror_image_of_the_right(name: str) -> None:
    angles = NAMED_POSES[name]()
    mirror = np.diag([1.0, -1.0, 1.0])  # operator frames: y flips between hands, x and z agree
    right, left = joint_poses(angles, "right"), joint_poses(angles, "left")
    assert np.allclose(operator_keypoints(left, "left"), operator_keypoints(right, "right") @ mirror)
    A_r, A_l = R_ANCHOR_OPERATOR["right"], R_ANCHOR_OPERATOR["left"]
    R_right_op = A_r.T @ right[:, :3, :3] @ A_r
    R_left_op = A_l.T @ left[:, :3, :3] @ A_l
    assert np.allclose(R_left_op, mirror @ R_right_op @ mirror)


def test_random_poses_mirror_too() -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        a = _random_angles(rng)
        assert np.allclose(_keypoints(a, "left"), _keypoints(a, "right") * [1, -1, 1])


def test_joint_order_is_the_visionos_one() -> None:
    k = _keypoints(open_hand(), "right")
    assert JOINT_NAMES[4] == "thumbTip" and JOINT_NAMES[9] == "indexTip" and JOINT_NAMES[26] == "forearmArm"
    for base in (5, 10, 15, 20):  # metacarpal base, knuckle, PIP, DIP, tip: ever further out
        assert np.all(np.diff(k[base:base + 5, 2]) > 0)
    assert k[25, 2] < 0 and k[26, 2] < k[25, 2]  # the forearm joints lie behind the wrist


def test_scale_resizes_the_hand_uniformly() -> None:
    a = pinch()
    assert np.allclose(joint_poses(a, "left", scale=0.8)[:, :3, 3], 0.8 * joint_poses(a, "left")[:, :3, 3])


@pytest.mark.parametrize("bad", [np.zeros((5, 3)), np.full((5, 4), np.nan)])
def test_bad_angles_are_a_clear_error(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        joint_poses(bad, "right")
    with pytest.raises(ValueError):
        joint_poses(open_hand(), "middle")  # type: ignore[arg-type]
