"""Frames shared by every service that reads hand tracking (pose-bridge, hand-retarget, arm-control).

| frame | x | y | z | origin |
| --- | --- | --- | --- | --- |
| `avp` (visionOS world, as received) | right | up | back (towards the user at start) | floor |
| `world` (robot) | forward (towards the table) | left | up | between the arm bases |
| right hand anchor (ARKit) | middle finger → wrist | palm → back of hand | little → index | wrist |
| left hand anchor (ARKit) | wrist → middle finger | back of hand → palm | index → little | wrist |
| operator hand frame, both hands | out of the palm | right: pinky → thumb; left: thumb → pinky | wrist → middle fingertip | wrist |
| head (in `world`) | gaze direction | left | up | between the eyes |

The operator hand frame is the one dex-retargeting and Bunny-VisionPro use; both retargeting and
arm control read wrist poses and keypoints in it. ``R_WORLD_AVP`` maps visionOS to the robot world
(``p_world = R_WORLD_AVP @ p_avp``): x_world = -z_avp, y_world = -x_avp, z_world = y_avp.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from bunny.messages import Side

#: visionOS world -> robot world (a proper rotation).
R_WORLD_AVP: Final = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

#: Columns: the operator hand frame's axes in the ARKit hand-anchor frame, per side.
R_ANCHOR_OPERATOR: Final[dict[Side, np.ndarray]] = {
    "right": np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "left": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
}

#: Indices of the 27-joint visionOS skeleton that form the 21-point MediaPipe/MANO layout
#: (metacarpals and forearm dropped): wrist, thumb 4, index 4, middle 4, ring 4, little 4.
MANO21_FROM_AVP27: Final = (0, 1, 2, 3, 4, 6, 7, 8, 9, 11, 12, 13, 14, 16, 17, 18, 19, 21, 22, 23, 24)
#: Fingertips in the 21-point layout: thumb, index, middle, ring, little.
MANO21_TIPS: Final = (4, 8, 12, 16, 20)

_T_WORLD_AVP = np.eye(4)
_T_WORLD_AVP[:3, :3] = R_WORLD_AVP


def world_from_avp(T_avp_x: np.ndarray) -> np.ndarray:
    """A pose in visionOS world coordinates -> the same pose in the robot world (frame axes kept)."""
    return _T_WORLD_AVP @ T_avp_x


def world_wrist_from_avp_anchor(T_avp_anchor: np.ndarray, side: Side) -> np.ndarray:
    """The ARKit wrist anchor in visionOS -> the operator wrist frame in the robot world.

    ``R = R_WORLD_AVP · R_avp_anchor · R_ANCHOR_OPERATOR[side]``, ``p = R_WORLD_AVP · p_avp``.
    """
    T = world_from_avp(T_avp_anchor)
    T[:3, :3] = T[:3, :3] @ R_ANCHOR_OPERATOR[side]
    return T


def world_head_from_avp(T_avp_head: np.ndarray) -> np.ndarray:
    """The device pose in visionOS -> the head frame (x gaze, y left, z up) in the robot world."""
    T = world_from_avp(T_avp_head)
    T[:3, :3] = T[:3, :3] @ R_WORLD_AVP.T  # the device's own axes follow the same convention change
    return T


def operator_keypoints(T_anchor_joints: np.ndarray, side: Side) -> np.ndarray:
    """Joint positions (N, 3) in the operator hand frame from wrist-anchor joint poses (N, 4, 4)."""
    return T_anchor_joints[:, :3, 3] @ R_ANCHOR_OPERATOR[side]


def mano21(points: np.ndarray) -> np.ndarray:
    """The 21-point MediaPipe/MANO subset (21, ...) of a 25- or 27-joint visionOS skeleton."""
    return points[list(MANO21_FROM_AVP27)]


# ---------------------------------------------------------------------------- rotations
def rotation_angle(R: np.ndarray) -> float:
    """The angle (rad, 0..π) of the rotation matrix ``R``."""
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def slerp(Ra: np.ndarray, Rb: np.ndarray, alpha: float) -> np.ndarray:
    """Ra -> Rb by the fraction ``alpha`` of their relative rotation (axis-angle, Rodrigues)."""
    R = Ra.T @ Rb
    angle = rotation_angle(R)
    if angle < 1e-9:
        return Rb.copy() if alpha >= 1 else Ra.copy()
    if np.pi - angle < 1e-6:  # axis from the symmetric part at π
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        axis /= np.linalg.norm(axis)
    else:
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle))
    a = alpha * angle
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return Ra @ (np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K)
