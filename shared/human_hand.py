"""A parametric human hand: finger joint angles -> the 27 visionOS/ARKit joint poses.

API (stable; used by the simulated Vision Pro, retargeting tests and scripted operators)::

    from bunny.human_hand import joint_poses, open_hand, fist, pinch, spread, point, blend

    angles = pinch()                           # (5, 4) radians, rows THUMB, INDEX, MIDDLE, RING, LITTLE
    T_anchor_joints = joint_poses(angles, "right")          # (27, 4, 4), relative to the wrist anchor
    T_anchor_joints = joint_poses(blend(open_hand(), fist(), 0.5), "left", scale=0.9)

Angles, one row per finger (radians; 0 everywhere = the flat hand, fingers straight and together):

- row 0, the thumb: CMC flexion (across the palm, towards the little finger), CMC abduction (out
  of the palm plane), MCP flexion, IP flexion;
- rows 1-4, index, middle, ring, little: MCP flexion (towards the palm), MCP abduction (spreads
  away from the middle finger; the middle finger spreads towards the thumb), PIP flexion, DIP
  flexion.

Output: joint poses in the wrist anchor frame of that side, in ARKit's axes (see
:mod:`bunny.frames`): right x = middle finger -> wrist, y = palm -> back, z = little -> index;
left x = wrist -> middle finger, y = back -> palm, z = index -> little. Joint order is the
visionOS one: 0 wrist, 1-4 thumb (knuckle, intermediate base, intermediate tip, tip), 5-9 index
(metacarpal, knuckle, intermediate base, intermediate tip, tip), 10-14 middle, 15-19 ring,
20-24 little, 25 forearmWrist, 26 forearmArm. Each joint's axes follow the bone distal to it
the way the anchor's axes follow the hand (right: x points back along the bone, towards the
wrist; left: x along the bone, distally), so a straight finger's joints are (nearly) parallel
to the anchor; fingertips take the distal phalanx's orientation; wrist and forearm joints are
parallel to the anchor. The left hand is the exact mirror image of the right.

Geometry: an average adult hand (hand length ~19 cm, wrist to middle fingertip), bone lengths
after published anthropometry of the phalanges and metacarpals (Buchholz et al. 1992 ratios);
``scale`` resizes it uniformly. Everything is pure numpy.
"""

from __future__ import annotations

from functools import cache
from typing import Final

import numpy as np

from bunny.frames import R_ANCHOR_OPERATOR, rot_axis_angle, rot_x, rot_y
from bunny.messages import Side

THUMB, INDEX, MIDDLE, RING, LITTLE = range(5)
FINGERS: Final = ("thumb", "index", "middle", "ring", "little")

JOINT_NAMES: Final = (
    "wrist",
    "thumbKnuckle", "thumbIntermediateBase", "thumbIntermediateTip", "thumbTip",
    "indexMetacarpal", "indexKnuckle", "indexIntermediateBase", "indexIntermediateTip", "indexTip",
    "middleMetacarpal", "middleKnuckle", "middleIntermediateBase", "middleIntermediateTip", "middleTip",
    "ringMetacarpal", "ringKnuckle", "ringIntermediateBase", "ringIntermediateTip", "ringTip",
    "littleMetacarpal", "littleKnuckle", "littleIntermediateBase", "littleIntermediateTip", "littleTip",
    "forearmWrist", "forearmArm",
)
N_JOINTS: Final = 27
#: Index of each finger's tip in the 27-joint skeleton.
TIPS: Final = (4, 9, 14, 19, 24)

# ---------------------------------------------------------------------------- geometry
# Built in the *right* operator hand frame (metres): x out of the palm, y little -> thumb side,
# z wrist -> middle finger (bunny.frames); the left hand mirrors y.

#: Metacarpal base (carpometacarpal joint) and knuckle (MCP) of index, middle, ring, little.
_METACARPAL_BASE: Final = np.array([
    [0.000, 0.016, 0.022],
    [0.000, 0.004, 0.022],
    [-0.002, -0.008, 0.020],
    [-0.004, -0.018, 0.018],
])
_KNUCKLE: Final = np.array([
    [0.000, 0.028, 0.090],
    [0.000, 0.008, 0.094],
    [-0.003, -0.011, 0.089],
    [-0.007, -0.028, 0.080],
])
#: Proximal, intermediate, distal phalanx lengths (to the fingertip), index..little.
_PHALANX_M: Final = np.array([
    [0.041, 0.024, 0.021],
    [0.046, 0.028, 0.022],
    [0.043, 0.027, 0.022],
    [0.033, 0.019, 0.019],
])
#: Rest direction of each finger about the palm normal, radians towards the thumb (a slight fan).
_REST_SPLAY_RAD: Final = np.radians([4.0, 0.0, -4.0, -9.0])
#: Sign turning "abduction" (away from the middle finger) into a rotation towards the thumb side.
_ABDUCTION_TOWARDS_THUMB: Final = np.array([1.0, 1.0, -1.0, -1.0])

_THUMB_CMC: Final = np.array([0.012, 0.020, 0.028])
#: Thumb metacarpal, proximal and distal phalanx lengths (to the tip).
_THUMB_BONES_M: Final = np.array([0.046, 0.032, 0.028])
#: Flat hand: the thumb lies near the palm plane, ~42 degrees from the middle finger.
_THUMB_REST_DIR: Final = np.array([0.12, np.sin(np.radians(42.0)), np.cos(np.radians(42.0))])

_FOREARM: Final = np.array([[0.0, 0.0, -0.012], [0.0, 0.0, -0.20]])


def _frame_along(z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """Rotation whose z is ``z`` and whose x is ``x_hint`` made orthogonal to it."""
    z = z / np.linalg.norm(z)
    x = x_hint - z * (x_hint @ z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


# Thumb rest frame: z along the metacarpal, x where its MCP/IP flexion moves the tip (into the
# palm and towards the little finger).
_THUMB_REST: Final = _frame_along(_THUMB_REST_DIR, np.array([1.0, -0.45, 0.0]))
_PALM_NORMAL: Final = np.array([1.0, 0.0, 0.0])
_THUMB_ABDUCTION_AXIS: Final = np.cross(_THUMB_REST_DIR, _PALM_NORMAL)  # turns the thumb towards +x
#: The metacarpals' frames (index..little): fixed bones, so built once.
_R_METACARPAL: Final = tuple(_frame_along(knuckle - base, _PALM_NORMAL)
                             for knuckle, base in zip(_KNUCKLE, _METACARPAL_BASE, strict=True))


def _right_operator_skeleton(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (27, 3) and rotations (27, 3, 3) in the right operator frame.

    A joint's rotation is the frame of the bone distal to it: z along the bone (distally), x its
    palmar side. Wrist and forearm joints keep the operator frame itself.
    """
    p = np.zeros((N_JOINTS, 3))
    R = np.tile(np.eye(3), (N_JOINTS, 1, 1))

    # Thumb: CMC flexion about the palm normal, CMC abduction out of the palm plane, then MCP, IP.
    t = angles[THUMB]
    R_cmc = rot_x(t[0]) @ rot_axis_angle(_THUMB_ABDUCTION_AXIS, t[1]) @ _THUMB_REST
    R_mcp = R_cmc @ rot_y(t[2])
    R_ip = R_mcp @ rot_y(t[3])
    p[1] = _THUMB_CMC
    p[2] = p[1] + R_cmc[:, 2] * _THUMB_BONES_M[0]
    p[3] = p[2] + R_mcp[:, 2] * _THUMB_BONES_M[1]
    p[4] = p[3] + R_ip[:, 2] * _THUMB_BONES_M[2]
    R[1], R[2], R[3], R[4] = R_cmc, R_mcp, R_ip, R_ip

    # Fingers: a fixed metacarpal, MCP (abduction then flexion), PIP, DIP.
    for f in range(4):
        mcp_flex, mcp_abd, pip, dip = angles[f + 1]
        base = 5 + 5 * f
        # rx(-a) turns +z towards +y (the thumb side).
        R_prox = rot_x(-(_REST_SPLAY_RAD[f] + _ABDUCTION_TOWARDS_THUMB[f] * mcp_abd)) @ rot_y(mcp_flex)
        R_mid = R_prox @ rot_y(pip)
        R_dist = R_mid @ rot_y(dip)
        p[base] = _METACARPAL_BASE[f]
        p[base + 1] = _KNUCKLE[f]
        p[base + 2] = p[base + 1] + R_prox[:, 2] * _PHALANX_M[f, 0]
        p[base + 3] = p[base + 2] + R_mid[:, 2] * _PHALANX_M[f, 1]
        p[base + 4] = p[base + 3] + R_dist[:, 2] * _PHALANX_M[f, 2]
        R[base] = _R_METACARPAL[f]
        R[base + 1], R[base + 2], R[base + 3], R[base + 4] = R_prox, R_mid, R_dist, R_dist

    p[25], p[26] = _FOREARM
    return p, R


_MIRROR_Y: Final = np.diag([1.0, -1.0, 1.0])


def joint_poses(angles_rad: np.ndarray, side: Side, *, scale: float = 1.0) -> np.ndarray:
    """The 27 joint poses (27, 4, 4) relative to the wrist anchor of ``side``, in ARKit axes.

    ``angles_rad``: (5, 4) as in the module docstring. ``scale`` resizes the hand (1.0: average adult).
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    if angles.shape != (5, 4):
        raise ValueError(f"angles must be (5, 4) (thumb, index, middle, ring, little x 4), got {angles.shape}")
    if not np.isfinite(angles).all():
        raise ValueError("angles must be finite")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive, got {scale}")
    p_op, R_op = _right_operator_skeleton(angles)
    if side == "left":  # the mirror image: y (little -> thumb) flips; rotations are conjugated
        p_op = p_op @ _MIRROR_Y
        R_op = _MIRROR_Y @ R_op @ _MIRROR_Y
    elif side != "right":
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    A = R_ANCHOR_OPERATOR[side]  # columns: operator axes in the anchor frame
    T = np.tile(np.eye(4), (N_JOINTS, 1, 1))
    T[:, :3, 3] = scale * p_op @ A.T
    T[:, :3, :3] = A @ R_op @ A.T  # a rotation in operator axes, expressed in anchor axes
    return T


# ---------------------------------------------------------------------------- named poses
def open_hand() -> np.ndarray:
    """The flat hand: fingers straight and together, thumb in the palm plane (all zeros)."""
    return np.zeros((5, 4))


flat = open_hand


def relaxed() -> np.ndarray:
    """A relaxed open hand, slightly curled (what an idle operator shows)."""
    a = np.zeros((5, 4))
    a[1:, 0] = np.radians([8, 10, 12, 14])
    a[1:, 2] = np.radians([12, 14, 16, 18])
    a[1:, 3] = np.radians([6, 7, 8, 9])
    a[THUMB] = np.radians([10, 15, 8, 8])
    return a


def _curled_fingers() -> np.ndarray:
    a = np.zeros((5, 4))
    a[1:, 0] = np.radians(85)
    a[1:, 2] = np.radians(100)
    a[1:, 3] = np.radians(65)
    return a


def fist() -> np.ndarray:
    """A closed fist: fingers curled into the palm, the thumb tip over the index and middle."""
    return np.array(_solved("fist"))


def spread() -> np.ndarray:
    """Fingers straight and spread wide, thumb abducted."""
    a = np.zeros((5, 4))
    a[1:, 1] = np.radians([15, 8, 12, 18])
    a[THUMB] = np.radians([-10, 25, 0, 0])
    return a


def point() -> np.ndarray:
    """Index straight, the other fingers curled, the thumb tip over the middle finger."""
    return np.array(_solved("point"))


def _thumb_tip_on(others: np.ndarray, target: object, prior_deg: list[float]) -> np.ndarray:
    """``others`` with thumb angles that put the thumb tip on ``target(positions)`` (damped
    Gauss-Newton with a weak pull towards a natural thumb posture ``prior_deg``)."""
    prior = np.radians(prior_deg)

    def residual(thumb: np.ndarray) -> np.ndarray:
        b = others.copy()
        b[THUMB] = thumb
        p, _ = _right_operator_skeleton(b)
        return np.concatenate([p[TIPS[THUMB]] - target(p), 0.01 * (thumb - prior)])  # type: ignore[operator]

    x = prior.copy()
    for _ in range(60):
        r = residual(x)
        J = np.empty((r.size, 4))
        for k in range(4):
            dx = np.zeros(4)
            dx[k] = 1e-6
            J[:, k] = (residual(x + dx) - r) / 1e-6
        step = np.linalg.solve(J.T @ J + 1e-6 * np.eye(4), J.T @ r)
        x = x - step
        if np.linalg.norm(step) < 1e-9:
            break
    out = others.copy()
    out[THUMB] = x
    return out


@cache
def _solved(name: str) -> tuple[tuple[float, ...], ...]:
    """Poses whose thumb is placed by a small solve (computed once per process)."""
    if name == "pinch":
        a = relaxed()
        a[INDEX] = np.radians([40, 0, 45, 25])
        a[MIDDLE:, 0] += np.radians(10)
        a = _thumb_tip_on(a, lambda p: p[TIPS[INDEX]], [25, 35, 15, 15])
    elif name == "fist":  # thumb tip 1.5 cm in front of the index/middle middle phalanges
        a = _curled_fingers()
        a = _thumb_tip_on(a, lambda p: (p[7] + p[8] + p[12] + p[13]) / 4 + [0.015, 0.0, 0.0],
                          [40, 10, 30, 20])
    elif name == "point":
        a = _curled_fingers()
        a[INDEX] = 0.0
        a = _thumb_tip_on(a, lambda p: (p[12] + p[13]) / 2 + [0.015, 0.0, 0.0], [40, 10, 30, 20])
    else:
        raise KeyError(name)
    return tuple(map(tuple, a))


def pinch() -> np.ndarray:
    """Thumb and index tips touching (within a millimetre at ``scale=1``), the rest relaxed."""
    return np.array(_solved("pinch"))


def blend(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Linear interpolation of two poses' angles: t=0 gives ``a``, t=1 gives ``b``."""
    return (1.0 - t) * np.asarray(a, dtype=np.float64) + t * np.asarray(b, dtype=np.float64)


NAMED_POSES: Final = {
    "open": open_hand, "flat": open_hand, "relaxed": relaxed, "fist": fist,
    "pinch": pinch, "spread": spread, "point": point,
}
