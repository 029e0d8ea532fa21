"""Messages -> Foxglove's own schemas, for looking at an episode in Foxglove's 3D, Image and Plot panels.

- `JointState` (each side) -> `/tf`, `foxglove.FrameTransforms`: `world` -> `{side}/link_base` …
  every arm and hand link and FSR site, by forward kinematics of the measured joints;
- `JointState` (each side, 1 Hz) -> `/scene/collision_spheres`, `foxglove.SceneUpdate`: the
  collision spheres, locked to their link frames;
- `TactileFrame` -> `/scene/tactile`, `foxglove.SceneUpdate`: a sphere on every FSR site, size
  and colour by the raw count;
- `HandTrackingFrame` -> `/scene/operator_hands`, `foxglove.SceneUpdate`: the operator's hand
  skeletons (lines and joints) in the robot world;
- `CameraFrame` -> `/camera/{name}`, `foxglove.CompressedImage` (jpeg/png, every frame).

Frames: `world` is the robot world; `{side}/<link>` are the Pinocchio frames of `arm_hand` (the
arm base sits at `BIMANUAL_BASE_POS_M[side]`, identity rotation). Derived channels other than
images are rate limited per source stream (``viz_rate_hz``): they are for looking; the JSON
channels keep every message. Pure logic: no bus, no file.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import foxglove.messages as fm
import numpy as np

from bunny.frames import operator_keypoints, quat_wxyz_from_matrix
from bunny.messages import CameraFrame, HandTrackingFrame, JointState, Message, Side, TactileFrame
from bunny.robots import (
    ARM_JOINT_NAMES,
    ARM_LINK_NAMES,
    BIMANUAL_BASE_POS_M,
    FSR_SITE_NAMES,
    HAND_JOINT_NAMES,
    HAND_LINK_NAMES,
    load_pinocchio,
    load_spheres,
)
from bunny.robots.robotfile import HAND_PREFIX, Robot

TF_TOPIC = "/tf"
SPHERES_TOPIC = "/scene/collision_spheres"
TACTILE_TOPIC = "/scene/tactile"
HANDS_TOPIC = "/scene/operator_hands"
SPHERES_PERIOD_NS = 1_000_000_000
WORLD = "world"


@dataclass(frozen=True, slots=True)
class VizMessage:
    """One encoded Foxglove message: which topic, which schema class, the protobuf bytes."""

    topic: str
    schema: type
    data: bytes


def schema_of(cls: Any) -> tuple[str, str, bytes]:
    """(name, encoding, data) of a Foxglove schema class, for MCAP's register_schema."""
    s = cls.get_schema()
    return s.name, s.encoding, s.data


def stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def frame_id(side: Side, name: str) -> str:
    return f"{side}/{name}"


# --------------------------------------------------------------------------- kinematics
class ArmHandKinematics:
    """Forward kinematics of one arm + hand in the robot world, joints mapped by name.

    The project's robot (``robot`` None): the Pinocchio model of ``arm_hand``, frames ``{side}/<link>``.
    A robot file's: its arm and hand URDFs, the hand at the mount on the flange, the arm at its
    placement; arm links ``{side}/<link>``, hand links ``{side}/hand_<link>`` (an arm and a hand
    URDF may share link names), as in the simulation's scene."""

    FRAMES = (*ARM_LINK_NAMES, *HAND_LINK_NAMES, *FSR_SITE_NAMES)

    def __init__(self, side: Side, robot: Robot | None = None) -> None:
        import pinocchio as pin

        self._pin = pin
        self.side = side
        self.robot = robot if robot is not None and not robot.builtin else None
        if self.robot is not None:
            from bunny.robots.chain import ArmHandChain

            self.chain = ArmHandChain(self.robot, side)
            self.frames, self.sensor_frames = self.chain.frames, self.chain.sensor_frames
            return
        self.model = load_pinocchio("arm_hand", side)
        self.data = self.model.createData()
        self.frames = self.FRAMES
        self.sensor_frames = FSR_SITE_NAMES
        self._arm_idx = np.array([self.model.idx_qs[self.model.getJointId(n)] for n in ARM_JOINT_NAMES])
        self._hand_idx = np.array([self.model.idx_qs[self.model.getJointId(n)] for n in HAND_JOINT_NAMES])
        self.frame_ids = {name: self.model.getFrameId(name) for name in self.FRAMES}
        self.base_m = np.asarray(BIMANUAL_BASE_POS_M[side], dtype=float)

    def q(self, arm_q_rad: np.ndarray, hand_q_rad: np.ndarray | None) -> np.ndarray:
        """The configuration from the message orders (a hand vector of another length than the
        hand's joints leaves the hand at zero)."""
        if self.robot is not None:
            n = self.chain.n_hand
            return np.concatenate([arm_q_rad, hand_q_rad if hand_q_rad is not None and len(hand_q_rad) == n
                                   else np.zeros(n)])
        q = np.zeros(self.model.nq)
        q[self._arm_idx] = arm_q_rad
        if hand_q_rad is not None and len(hand_q_rad) == len(HAND_JOINT_NAMES):
            q[self._hand_idx] = hand_q_rad
        return q

    def poses(self, q: np.ndarray, names: tuple[str, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
        """World (position, rotation) of the named frames at configuration ``q``."""
        if self.robot is not None:
            n = self.chain.n_arm
            return [(T[:3, 3].copy(), T[:3, :3].copy()) for T in self.chain.world(q[:n], q[n:], names)]
        self._pin.forwardKinematics(self.model, self.data, q)
        self._pin.updateFramePlacements(self.model, self.data)
        out = []
        for name in names:
            M = self.data.oMf[self.frame_ids[name]]
            out.append((M.translation + self.base_m, M.rotation.copy()))
        return out

    def positions(self, q: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        return np.array([p for p, _ in self.poses(q, names)])


def _quat(R: np.ndarray) -> fm.Quaternion:
    w, x, y, z = quat_wxyz_from_matrix(R)
    return fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _vec(p: np.ndarray) -> fm.Vector3:
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(p: np.ndarray, R: np.ndarray | None = None) -> fm.Pose:
    return fm.Pose(position=_vec(p),
                   orientation=_quat(R) if R is not None else fm.Quaternion(x=0, y=0, z=0, w=1))


# --------------------------------------------------------------------------- skeleton
def skeleton_bones(n_joints: int) -> list[tuple[int, int]]:
    """Bones of the visionOS skeleton (25 joints, or 27 with the forearm)."""
    bones = [(0, 1), (1, 2), (2, 3), (3, 4)]
    for base in (5, 10, 15, 20):  # index, middle, ring, little: metacarpal .. tip
        bones.append((0, base))
        bones += [(base + k, base + k + 1) for k in range(4)]
    if n_joints == 27:
        bones += [(0, 25), (25, 26)]
    return bones


def hand_points_world(T_world_wrist: np.ndarray, T_wrist_joints: np.ndarray, side: Side) -> np.ndarray:
    """(N, 3) joint positions of the operator's hand in the robot world."""
    p_op = operator_keypoints(T_wrist_joints, side)
    return p_op @ T_world_wrist[:3, :3].T + T_world_wrist[:3, 3]


_SIDE_COLOR = {"left": fm.Color(r=0.2, g=0.6, b=1.0, a=1.0), "right": fm.Color(r=1.0, g=0.5, b=0.1, a=1.0)}


# --------------------------------------------------------------------------- the converter
class FoxgloveConverter:
    """Turns bus messages into Foxglove messages (rate limited per source key)."""

    def __init__(self, viz_rate_hz: float = 30.0, robot: Robot | None = None) -> None:
        self.min_period_ns = int(1e9 / viz_rate_hz)
        self.robot = robot
        self._last_ns: dict[str, int] = {}
        self._spheres_ns: dict[Side, int] = {}
        self._kin: dict[Side, ArmHandKinematics] = {}

    def kinematics(self, side: Side) -> ArmHandKinematics:
        if side not in self._kin:
            self._kin[side] = ArmHandKinematics(side, self.robot)
        return self._kin[side]

    def _due(self, key: str, t_ns: int) -> bool:
        last = self._last_ns.get(key)
        if last is not None and 0 <= t_ns - last < self.min_period_ns:
            return False
        self._last_ns[key] = t_ns
        return True

    def convert(self, key: str, msg: Message, t_ns: int) -> Iterator[VizMessage]:
        """Foxglove messages derived from ``msg`` received on ``key`` at ``t_ns``."""
        if isinstance(msg, CameraFrame):
            yield VizMessage(f"/camera/{msg.camera}", fm.CompressedImage, fm.CompressedImage(
                timestamp=stamp(msg.stamp_ns), frame_id=f"camera/{msg.camera}",
                data=msg.data, format=msg.encoding).encode())
            return
        if not self._due(key, t_ns):
            return
        if isinstance(msg, JointState):
            yield from self._joint_state(msg)
        elif isinstance(msg, TactileFrame):
            yield self._tactile(msg)
        elif isinstance(msg, HandTrackingFrame):
            yield self._hands(msg)

    def _joint_state(self, msg: JointState) -> Iterator[VizMessage]:
        kin = self.kinematics(msg.side)
        q = kin.q(msg.arm_q_rad, msg.hand_q_rad)
        ts = stamp(msg.stamp_ns)
        transforms = [fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD,
                                        child_frame_id=frame_id(msg.side, name),
                                        translation=_vec(p), rotation=_quat(R))
                      for name, (p, R) in zip(kin.frames, kin.poses(q, kin.frames), strict=True)]
        yield VizMessage(TF_TOPIC, fm.FrameTransforms, fm.FrameTransforms(transforms=transforms).encode())
        last = self._spheres_ns.get(msg.side)
        if last is None or not 0 <= msg.stamp_ns - last < SPHERES_PERIOD_NS:
            self._spheres_ns[msg.side] = msg.stamp_ns
            yield VizMessage(SPHERES_TOPIC, fm.SceneUpdate,
                             collision_spheres(msg.side, msg.stamp_ns, self.robot).encode())

    def _tactile(self, msg: TactileFrame) -> VizMessage:
        counts = msg.fsr_counts.astype(float)
        kin = self.kinematics(msg.side)
        sensors = [] if kin.robot is None else kin.robot.spec.hands[msg.side].sensor_links
        offsets = ([np.zeros(3)] * len(kin.sensor_frames) if kin.robot is None else
                   [np.asarray(t.xyz_m) if t else np.zeros(3) for t, _ in sensors])
        entities = []
        if len(counts) != len(kin.sensor_frames):
            return VizMessage(TACTILE_TOPIC, fm.SceneUpdate, fm.SceneUpdate(entities=[]).encode())
        for k, (name, c) in enumerate(zip(kin.sensor_frames, counts, strict=True)):
            level = min(1.0, c / 1000.0)
            size = 0.004 + 0.008 * level
            entities.append(fm.SceneEntity(
                timestamp=stamp(msg.stamp_ns), frame_id=frame_id(msg.side, name),
                id=f"{msg.side}/{name}/{k}", frame_locked=True, lifetime=fm.Duration(sec=1, nsec=0),
                spheres=[fm.SpherePrimitive(pose=_pose(offsets[k]), size=_vec(np.full(3, size)),
                                            color=fm.Color(r=level, g=0.2, b=1.0 - level, a=0.9))]))
        return VizMessage(TACTILE_TOPIC, fm.SceneUpdate, fm.SceneUpdate(entities=entities).encode())

    def _hands(self, msg: HandTrackingFrame) -> VizMessage:
        entities = []
        for side in ("left", "right"):
            hand = getattr(msg, side)
            if not hand.tracked:
                continue
            pts = hand_points_world(hand.T_world_wrist, hand.T_wrist_joints, side)
            line_pts = [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in pts]
            indices = [i for bone in skeleton_bones(len(pts)) for i in bone]
            entities.append(fm.SceneEntity(
                timestamp=stamp(msg.capture_stamp_ns), frame_id=WORLD, id=f"operator/{side}",
                lifetime=fm.Duration(sec=0, nsec=500_000_000),
                lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=_pose(np.zeros(3)),
                                        thickness=0.004, points=line_pts, indices=indices,
                                        color=_SIDE_COLOR[side])],
                spheres=[fm.SpherePrimitive(pose=_pose(p), size=_vec(np.full(3, 0.012)), color=_SIDE_COLOR[side])
                         for p in pts]))
        return VizMessage(HANDS_TOPIC, fm.SceneUpdate, fm.SceneUpdate(entities=entities).encode())


_SPHERES: dict[tuple[Side, str | None], dict[str, list[fm.SpherePrimitive]]] = {}


def _spheres_by_link(side: Side, robot: Robot | None = None) -> dict[str, list[fm.SpherePrimitive]]:
    key = (side, None if robot is None else str(robot.file))
    if key not in _SPHERES:
        _SPHERES[key] = _fit_spheres(side, robot)
    return _SPHERES[key]


def _fit_spheres(side: Side, robot: Robot | None) -> dict[str, list[fm.SpherePrimitive]]:
    by_link: dict[str, list[fm.SpherePrimitive]] = {}
    if robot is None or robot.placed_spheres:
        spheres = [(s.link, s) for s in load_spheres("arm_hand", side)]
    else:  # fitted to the URDFs' collision geometry (cached: arm-control fitted them already)
        from bunny.robots.chain import ArmHandChain

        arm, hand = ArmHandChain(robot, side).spheres()
        # (the project's robot draws its frames as arm_hand names them: its hand links unprefixed)
        spheres = arm + ([(link.removeprefix(HAND_PREFIX), s) for link, s in hand] if robot.builtin else hand)
    for link, s in spheres:
        d = 2 * s.radius_m
        by_link.setdefault(link, []).append(fm.SpherePrimitive(
            pose=_pose(np.asarray(s.center_m)), size=_vec(np.full(3, d)),
            color=fm.Color(r=0.9, g=0.9, b=0.2, a=0.25)))
    return by_link


def collision_spheres(side: Side, stamp_ns: int, robot: Robot | None = None) -> fm.SceneUpdate:
    """The arm's and hand's collision spheres, one entity per link, locked to the link frame."""
    by_link = _spheres_by_link(side, robot)
    return fm.SceneUpdate(entities=[
        fm.SceneEntity(timestamp=stamp(stamp_ns), frame_id=frame_id(side, link), id=f"spheres/{side}/{link}",
                       frame_locked=True, spheres=spheres)
        for link, spheres in by_link.items()])
