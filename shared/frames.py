"""Frames shared by every service that reads hand tracking (pose-bridge, hand-retarget, arm-control).

| frame | x | y | z | origin |
| --- | --- | --- | --- | --- |
| `avp` (visionOS world, as received) | right | up | back (towards the user at start) | floor |
| `world` (robot) | forward (towards the table) | left | up | between the arm bases |
| right hand anchor (ARKit) | middle finger → wrist | palm → back of hand | little → index | wrist |
| left hand anchor (ARKit) | wrist → middle finger | back of hand → palm | index → little | wrist |
| operator hand frame | out of the palm | right: pinky → thumb; left: thumb → pinky | wrist → middle tip | wrist |
| head (in `world`) | gaze direction | left | up | between the eyes |

The operator hand frame is the one dex-retargeting and Bunny-VisionPro use; both retargeting and
arm control read wrist poses and keypoints in it. ``R_WORLD_AVP`` maps visionOS to the robot world
(``p_world = R_WORLD_AVP @ p_avp``): x_world = -z_avp, y_world = -x_avp, z_world = y_avp.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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
# The project's one set of rotation helpers (3x3 matrices; quaternions w, x, y, z as MuJoCo
# and URDF tools take them). The compiled solvers have their own CasADi forms.
def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """The rotation by ``angle_rad`` about ``axis`` (any length but zero; Rodrigues' formula)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1.0 - np.cos(angle_rad)) * (K @ K)


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z), w >= 0, of a proper rotation matrix; (..., 3, 3) -> (..., 4)."""
    R = np.asarray(R, dtype=np.float64)
    d0, d1, d2 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    w = np.sqrt(np.maximum(0.0, 1.0 + d0 + d1 + d2)) / 2
    x = np.copysign(np.sqrt(np.maximum(0.0, 1.0 + d0 - d1 - d2)) / 2, R[..., 2, 1] - R[..., 1, 2])
    y = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - d0 + d1 - d2)) / 2, R[..., 0, 2] - R[..., 2, 0])
    z = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - d0 - d1 + d2)) / 2, R[..., 1, 0] - R[..., 0, 1])
    return np.stack([w, x, y, z], axis=-1)


def rotation_angle(R: np.ndarray) -> float:
    """The angle (rad, 0..π) of the rotation matrix ``R`` (NaN for a non-finite one)."""
    c = (float(R[0, 0]) + float(R[1, 1]) + float(R[2, 2]) - 1.0) / 2.0
    # plain floats: a per-frame helper of every service, at a tenth of np.clip's cost (NaN passes the clamp)
    return math.acos(1.0 if c > 1.0 else -1.0 if c < -1.0 else c)


def rotation_axis_angle(R: np.ndarray) -> tuple[np.ndarray | None, float]:
    """(unit axis, angle in 0..π) of the rotation matrix ``R``; the axis is None below 1e-9 rad."""
    angle = rotation_angle(R)
    if angle < 1e-9:
        return None, angle
    if np.pi - angle < 1e-6:  # at π, (R + I) / 2 = axis axisᵀ: its largest column keeps the components'
        B = (R + np.eye(3)) / 2  # relative signs (the diagonal alone loses them: a wrong axis, not Rb at 1)
        axis = B[:, int(np.argmax(np.diag(B)))]
        return axis / np.linalg.norm(axis), angle
    return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle)), angle


def slerp(Ra: np.ndarray, Rb: np.ndarray, alpha: float) -> np.ndarray:
    """Ra -> Rb by the fraction ``alpha`` of their relative rotation (axis-angle, Rodrigues)."""
    axis, angle = rotation_axis_angle(Ra.T @ Rb)
    if axis is None:
        return Rb.copy() if alpha >= 1 else Ra.copy()
    a = alpha * angle
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return Ra @ (np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K)  # as Rodrigues (a degenerate axis: Ra, not NaN)


# The same as plain floats, for the robot models' URDF and MJCF (quaternions w, x, y, z).
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
IDENTITY_QUAT: Quat = (1.0, 0.0, 0.0, 0.0)


def quat_normalized(q: Sequence[float]) -> Quat:
    """Unit quaternion (w, x, y, z) from an unnormalised one (as MuJoCo accepts)."""
    n = math.sqrt(sum(float(c) * float(c) for c in q))
    w, x, y, z = (float(c) / n for c in q)
    return (w, x, y, z)


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> Quat:
    """Quaternion of URDF rpy: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation matrix of a (normalised on the fly) quaternion (w, x, y, z)."""
    w, x, y, z = quat_normalized(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rpy_from_quat(q: Sequence[float]) -> Vec3:
    """URDF rpy (roll, pitch, yaw) of a quaternion; inverse of :func:`quat_from_rpy`."""
    r = quat_to_matrix(q)
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-12:  # gimbal lock: put everything into roll
        return (math.atan2(-r[1, 2], r[1, 1]), pitch, 0.0)
    return (math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0]))
