"""Messages -> Foxglove's own schemas, for looking at an episode in Foxglove's 3D, Image and Plot panels.

- `JointState` (each side) -> `/tf`, `foxglove.FrameTransforms`: `world` -> `{side}/link_base` …
  every arm and hand link and FSR site, by forward kinematics of the measured joints;
- `JointState` (each side, 1 Hz) -> `/scene/collision_spheres`, `foxglove.SceneUpdate`: the
  collision spheres, locked to their link frames;
- `TactileFrame` -> `/scene/tactile`, `foxglove.SceneUpdate`: a sphere on every FSR site, size
  and colour by the raw count;
- `HandTrackingFrame` -> `/scene/operator_hands`, `foxglove.SceneUpdate`: the operator's hand
  skeletons (lines and joints) in the robot world;
- `JointState` (each side, 1 Hz, and at once when its colour changes) -> `/scene/robot`,
  `foxglove.SceneUpdate`: the robot drawn as a robot, every link's visual geometry of its URDF
  (boxes, spheres, cylinders, capsules, meshes as triangle lists) locked to the link frame; the
  arm turns red for a while after robot-driver clamped its commands, amber after arm-control held
  it, and both grey-red under an emergency stop (from `ServiceStats`, where they are received);
- `SceneState` -> `/scene/objects`, `foxglove.SceneUpdate`: the table and the task objects in
  their places (the simulation's ground truth);
- `CameraFrame` -> `/camera/{name}`, `foxglove.CompressedImage` (jpeg/png, every frame).

Frames: `world` is the robot world; `{side}/<link>` are the Pinocchio frames of `arm_hand` (the
arm base sits at `BIMANUAL_BASE_POS_M[side]`, identity rotation). Derived channels other than
images are rate limited per source stream (``viz_rate_hz``): they are for looking; the JSON
channels keep every message. Pure logic: no bus, no file.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove.messages as fm
import numpy as np

from bunny import stat_names
from bunny.frames import operator_keypoints, quat_wxyz_from_matrix
from bunny.messages import (
    SIDES,
    CameraFrame,
    HandTrackingFrame,
    JointState,
    Message,
    SceneState,
    ServiceStats,
    Side,
    TactileFrame,
)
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

log = logging.getLogger("bunny.foxglove")

TF_TOPIC = "/tf"
SPHERES_TOPIC = "/scene/collision_spheres"
TACTILE_TOPIC = "/scene/tactile"
HANDS_TOPIC = "/scene/operator_hands"
ROBOT_TOPIC = "/scene/robot"
OBJECTS_TOPIC = "/scene/objects"
#: The scene's fixed parts (spheres, robot links: frame-locked) are re-sent this often, for a viewer
#: that joins late or seeks in a recording.
SPHERES_PERIOD_NS = 1_000_000_000
RECOLOUR_NS = 500_000_000
#: How long an arm stays red (clamped) or amber (held) after the stats that said so.
TINT_HOLD_NS = 1_500_000_000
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

    def world(self, q: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        """World poses (n, 4, 4) of the named frames at configuration ``q``."""
        if self.robot is not None:
            n = self.chain.n_arm
            return np.array(self.chain.world(q[:n], q[n:], names))
        self._pin.framesForwardKinematics(self.model, self.data, q)
        oMf = self.data.oMf
        T = np.array([oMf[self.frame_ids[name]].homogeneous for name in names])
        T[:, :3, 3] += self.base_m
        return T

    def positions(self, q: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        return self.world(q, names)[:, :3, 3]


_NO_TURN = fm.Quaternion(x=0, y=0, z=0, w=1)


def _quat(R: np.ndarray) -> fm.Quaternion:
    w, x, y, z = quat_wxyz_from_matrix(R)
    return fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _vec(p: np.ndarray | tuple[float, ...]) -> fm.Vector3:
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(p: np.ndarray, R: np.ndarray | None = None) -> fm.Pose:
    return fm.Pose(position=_vec(p), orientation=_quat(R) if R is not None else _NO_TURN)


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


_KEYPOINT_SIZE = fm.Vector3(x=0.012, y=0.012, z=0.012)
_SIDE_COLOR = {"left": fm.Color(r=0.2, g=0.6, b=1.0, a=1.0), "right": fm.Color(r=1.0, g=0.5, b=0.1, a=1.0)}


# --------------------------------------------------------------------------- the converter
class FoxgloveConverter:
    """Turns bus messages into Foxglove messages (rate limited per source key)."""

    def __init__(self, viz_rate_hz: float = 30.0, robot: Robot | None = None) -> None:
        self.min_period_ns = int(1e9 / viz_rate_hz)
        self.robot = robot
        self._last_ns: dict[str, int] = {}
        self._spheres_ns: dict[Side, int] = {}
        self._robot_drawn: dict[Side, tuple[int, str]] = {}
        self._robot_bytes: dict[tuple[Side, str], bytes] = {}
        self._kin: dict[Side, ArmHandKinematics] = {}
        self._tf_ids: dict[Side, list[str]] = {}
        self._sensors: dict[Side, list[tuple[str, str, fm.Pose]]] = {}
        self.tint = CommandTint()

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
        if isinstance(msg, ServiceStats):  # every report counts: a clamp between two would be missed
            self.tint.observe(msg, t_ns)
            return
        if not self._due(key, t_ns):
            return
        if isinstance(msg, JointState):
            yield from self._joint_state(msg, t_ns)
        elif isinstance(msg, TactileFrame):
            yield self._tactile(msg)
        elif isinstance(msg, HandTrackingFrame):
            yield self._hands(msg)
        elif isinstance(msg, SceneState):
            yield VizMessage(OBJECTS_TOPIC, fm.SceneUpdate, scene_objects(msg).encode())

    def _joint_state(self, msg: JointState, t_ns: int) -> Iterator[VizMessage]:
        kin = self.kinematics(msg.side)
        q = kin.q(msg.arm_q_rad, msg.hand_q_rad)
        ts = stamp(msg.stamp_ns)
        T_world = kin.world(q, kin.frames)
        p_world = T_world[:, :3, 3].tolist()
        wxyz = quat_wxyz_from_matrix(T_world[:, :3, :3]).tolist()  # one pass for every frame
        transforms = [fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=fid,
                                        translation=fm.Vector3(x=p[0], y=p[1], z=p[2]),
                                        rotation=fm.Quaternion(x=x, y=y, z=z, w=w))
                      for fid, p, (w, x, y, z) in zip(self._frame_ids(msg.side), p_world, wxyz, strict=True)]
        yield VizMessage(TF_TOPIC, fm.FrameTransforms, fm.FrameTransforms(transforms=transforms).encode())
        last = self._spheres_ns.get(msg.side)
        if last is None or not 0 <= msg.stamp_ns - last < SPHERES_PERIOD_NS:
            self._spheres_ns[msg.side] = msg.stamp_ns
            yield VizMessage(SPHERES_TOPIC, fm.SceneUpdate,
                             collision_spheres(msg.side, msg.stamp_ns, self.robot).encode())
        state = self.tint.state(msg.side, t_ns)
        drawn = self._robot_drawn.get(msg.side)
        age_ns = None if drawn is None else msg.stamp_ns - drawn[0]
        # a colour change at most twice a second: a mesh-heavy hand is costly to encode
        if drawn is None or age_ns is None or not 0 <= age_ns < SPHERES_PERIOD_NS or (
                drawn[1] != state and age_ns >= RECOLOUR_NS):
            self._robot_drawn[msg.side] = (msg.stamp_ns, state)
            key = (msg.side, state)
            if key not in self._robot_bytes:  # frame-locked entities: the first stamp serves every redraw
                self._robot_bytes[key] = robot_links(msg.side, msg.stamp_ns, kin.frames, self.robot, state).encode()
            yield VizMessage(ROBOT_TOPIC, fm.SceneUpdate, self._robot_bytes[key])

    def _frame_ids(self, side: Side) -> list[str]:
        if side not in self._tf_ids:
            self._tf_ids[side] = [frame_id(side, name) for name in self.kinematics(side).frames]
        return self._tf_ids[side]

    def _sensor_layout(self, side: Side) -> list[tuple[str, str, fm.Pose]]:
        """Each touch sensor's (frame id, entity id, pose on its link), built once per side."""
        if side not in self._sensors:
            kin = self.kinematics(side)
            links = [] if kin.robot is None else kin.robot.spec.hands[side].sensor_links
            offsets = ([np.zeros(3)] * len(kin.sensor_frames) if kin.robot is None else
                       [np.asarray(t.xyz_m) if t else np.zeros(3) for t, _ in links])
            self._sensors[side] = [(frame_id(side, name), f"{side}/{name}/{k}", _pose(offsets[k]))
                                   for k, name in enumerate(kin.sensor_frames)]
        return self._sensors[side]

    def _tactile(self, msg: TactileFrame) -> VizMessage:
        layout = self._sensor_layout(msg.side)
        if len(msg.fsr_counts) != len(layout):
            return VizMessage(TACTILE_TOPIC, fm.SceneUpdate, fm.SceneUpdate(entities=[]).encode())
        levels = np.minimum(1.0, msg.fsr_counts / 1000.0).tolist()
        ts, lifetime = stamp(msg.stamp_ns), fm.Duration(sec=1, nsec=0)
        entities = []
        for (fid, eid, pose), level in zip(layout, levels, strict=True):
            size = 0.004 + 0.008 * level
            entities.append(fm.SceneEntity(
                timestamp=ts, frame_id=fid, id=eid, frame_locked=True, lifetime=lifetime,
                spheres=[fm.SpherePrimitive(pose=pose, size=fm.Vector3(x=size, y=size, z=size),
                                            color=fm.Color(r=level, g=0.2, b=1.0 - level, a=0.9))]))
        return VizMessage(TACTILE_TOPIC, fm.SceneUpdate, fm.SceneUpdate(entities=entities).encode())

    def _hands(self, msg: HandTrackingFrame) -> VizMessage:
        entities = []
        for side in ("left", "right"):
            hand = getattr(msg, side)
            if not hand.tracked:
                continue
            pts = hand_points_world(hand.T_world_wrist, hand.T_wrist_joints, side).tolist()
            line_pts = [fm.Point3(x=x, y=y, z=z) for x, y, z in pts]
            indices = [i for bone in skeleton_bones(len(pts)) for i in bone]
            entities.append(fm.SceneEntity(
                timestamp=stamp(msg.capture_stamp_ns), frame_id=WORLD, id=f"operator/{side}",
                lifetime=fm.Duration(sec=0, nsec=500_000_000),
                lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=_pose(np.zeros(3)),
                                        thickness=0.004, points=line_pts, indices=indices,
                                        color=_SIDE_COLOR[side])],
                spheres=[fm.SpherePrimitive(pose=_pose(p), size=_KEYPOINT_SIZE, color=_SIDE_COLOR[side])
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


# --------------------------------------------------------------------------- the robot drawn as a robot
@dataclass(frozen=True)
class Visual:
    """One visual shape of a link, in the link's frame: ``kind`` box (``dims`` half sizes),
    sphere (radius), cylinder or capsule (radius, half length along z), mesh (``points``: (3 n, 3)
    triangle corners)."""

    kind: str
    T_link_shape: np.ndarray
    dims: tuple[float, ...] = ()
    points: np.ndarray | None = None


#: Most triangles drawn per link: a viewer's budget (finer meshes are thinned, evenly).
MAX_TRIANGLES_PER_LINK = 4000
_VISUALS: dict[tuple[Side, str | None], dict[str, list[Visual]]] = {}


def robot_visuals(side: Side, robot: Robot | None = None) -> dict[str, list[Visual]]:
    """Every link's visual shapes (its URDF's ``<visual>`` elements, through Pinocchio's loaders),
    by the frame name the scene's ``/tf`` gives the link (cached)."""
    key = (side, None if robot is None or robot.builtin else str(robot.file))
    if key not in _VISUALS:
        import pinocchio as pin

        from bunny.robots import build_urdf

        parts: list[tuple[str, Any, str]] = []  # (frame prefix, urdf path or None, urdf text)
        if robot is None or robot.builtin:
            parts.append(("", None, build_urdf("arm_hand", side)))
        else:
            parts += [("", robot.arm[side].urdf_path, robot.arm[side].urdf.text),
                      (HAND_PREFIX, robot.hands[side].urdf_path, robot.hands[side].urdf.text)]
        out: dict[str, list[Visual]] = {}
        for prefix, path, text in parts:
            model = pin.buildModelFromXML(text)
            geoms = _geometry(pin, model, path, text)
            for g in geoms.geometryObjects:
                frame = model.frames[g.parentFrame]
                T = (frame.placement.inverse() * g.placement).homogeneous
                visual = _visual(g.geometry, T, np.asarray(g.meshScale, dtype=float))
                if visual is not None:
                    out.setdefault(prefix + frame.name, []).append(visual)
        _VISUALS[key] = out
    return _VISUALS[key]


def _geometry(pin: Any, model: Any, path: Path | None, text: str) -> Any:
    """The URDF's visual geometry; its collision geometry where the visual meshes are not there
    (a package may ship only what the simulation needs: the LEAP hand's collision meshes)."""
    for kind in (pin.GeometryType.VISUAL, pin.GeometryType.COLLISION):
        try:
            if path is None:
                return pin.buildGeomFromUrdfString(model, text, kind)
            return pin.buildGeomFromUrdf(model, str(path), kind, package_dirs=[str(path.parent)])
        except ValueError as exc:
            log.info("%s: %s geometry not drawn: %s", path, kind, exc)
    return pin.GeometryModel()


def _visual(geo: Any, T: np.ndarray, scale: np.ndarray) -> Visual | None:
    kind = type(geo).__name__
    if kind == "Box":
        return Visual("box", T, tuple(float(h) for h in geo.halfSide))
    if kind == "Sphere":
        return Visual("sphere", T, (float(geo.radius),))
    if kind in ("Cylinder", "Capsule"):
        return Visual(kind.lower(), T, (float(geo.radius), float(geo.halfLength)))
    if kind.startswith("BVHModel") and geo.num_tris > 0:
        V = np.asarray(geo.vertices(), dtype=float)  # (the loader applied the mesh's scale)
        F = np.array([[t[0], t[1], t[2]] for t in map(geo.tri_indices, range(geo.num_tris))], dtype=np.int64)
        if len(F) > MAX_TRIANGLES_PER_LINK:
            F = F[np.linspace(0, len(F) - 1, MAX_TRIANGLES_PER_LINK).astype(np.int64)]
        return Visual("mesh", T, (), V[F.reshape(-1)])
    return None  # (an octree, a height field: nothing a URDF's visual gives)


#: Link colours by the command state (:class:`CommandTint`).
ROBOT_COLORS: dict[str, fm.Color] = {
    "ok": fm.Color(r=0.78, g=0.80, b=0.84, a=1.0),
    "held": fm.Color(r=1.0, g=0.72, b=0.1, a=1.0),
    "clamped": fm.Color(r=0.95, g=0.2, b=0.15, a=1.0),
    "estop": fm.Color(r=0.55, g=0.25, b=0.25, a=1.0),
}


def robot_links(side: Side, stamp_ns: int, frames: tuple[str, ...], robot: Robot | None = None,
                state: str = "ok") -> fm.SceneUpdate:
    """One entity per link with visual geometry, on the link's frame (only frames ``/tf`` gives)."""
    color = ROBOT_COLORS[state]
    entities = []
    known = set(frames)
    for link, visuals in robot_visuals(side, robot).items():
        if link not in known:
            continue
        cubes, spheres, cylinders, triangles = [], [], [], []
        for v in visuals:
            R, p = v.T_link_shape[:3, :3], v.T_link_shape[:3, 3]
            if v.kind == "box":
                cubes.append(fm.CubePrimitive(pose=_pose(p, R), size=_vec(2 * np.asarray(v.dims)), color=color))
            elif v.kind == "sphere":
                spheres.append(fm.SpherePrimitive(pose=_pose(p, R), size=_vec(np.full(3, 2 * v.dims[0])), color=color))
            elif v.kind in ("cylinder", "capsule"):
                r, h = v.dims
                cylinders.append(fm.CylinderPrimitive(pose=_pose(p, R), size=_vec((2 * r, 2 * r, 2 * h)),
                                                      bottom_scale=1.0, top_scale=1.0, color=color))
                if v.kind == "capsule":
                    spheres += [fm.SpherePrimitive(pose=_pose(p + R[:, 2] * z), size=_vec(np.full(3, 2 * r)),
                                                   color=color) for z in (-h, h)]
            elif v.points is not None:
                triangles.append(fm.TriangleListPrimitive(
                    pose=_pose(p, R), color=color,
                    points=[fm.Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in v.points]))
        entities.append(fm.SceneEntity(
            timestamp=stamp(stamp_ns), frame_id=frame_id(side, link), id=f"robot/{side}/{link}", frame_locked=True,
            metadata=[fm.KeyValuePair(key="state", value=state)],
            cubes=cubes, spheres=spheres, cylinders=cylinders, triangles=triangles))
    return fm.SceneUpdate(entities=entities)


class CommandTint:
    """Which colour each arm has, from the services' stats: ``clamped`` for a while after
    robot-driver's clamp gauges of that side grew, ``held`` after arm-control's hold counter grew,
    ``estop`` while robot-driver is stopped, else ``ok``."""

    def __init__(self, hold_ns: int = TINT_HOLD_NS) -> None:
        self.hold_ns = hold_ns
        self._last: dict[str, float] = {}
        self._until: dict[tuple[Side, str], int] = {}
        self.estopped = False

    def observe(self, stats: ServiceStats, t_ns: int) -> None:
        if stats.service == "robot-driver":
            self.estopped = stats.gauges.get(stat_names.RobotDriverGauge.ESTOPPED, 0.0) >= 1.0
            for side in SIDES:
                total = sum(v for k, v in stats.gauges.items()
                            if k.startswith(f"clamped/{side}/") and k.count("/") == 3)
                self._grew(f"{stats.instance}/clamped/{side}", total, side, "clamped", t_ns)
        elif stats.service == "arm-control":
            for side in SIDES:
                held = stats.counters.get(stat_names.per_side(side, stat_names.ArmControlCounter.HOLD), 0)
                self._grew(f"{stats.instance}/held/{side}", float(held), side, "held", t_ns)

    def _grew(self, name: str, value: float, side: Side, state: str, t_ns: int) -> None:
        last = self._last.get(name)
        self._last[name] = value
        if last is not None and value > last:
            self._until[(side, state)] = t_ns + self.hold_ns

    def state(self, side: Side, t_ns: int) -> str:
        if self.estopped:
            return "estop"
        for state in ("clamped", "held"):
            if t_ns < self._until.get((side, state), -1):
                return state
        return "ok"


# --------------------------------------------------------------------------- the workcell
_OBJECT_COLORS: dict[str, fm.Color] = {
    "table": fm.Color(r=0.55, g=0.42, b=0.3, a=1.0), "pedestal": fm.Color(r=0.35, g=0.35, b=0.38, a=1.0),
    "box": fm.Color(r=0.85, g=0.25, b=0.2, a=1.0), "cup": fm.Color(r=0.2, g=0.55, b=0.9, a=1.0),
    "toy": fm.Color(r=0.95, g=0.75, b=0.55, a=1.0), "bin": fm.Color(r=0.3, g=0.6, b=0.3, a=0.8),
    "carton": fm.Color(r=0.75, g=0.6, b=0.4, a=1.0)}
_OTHER = fm.Color(r=0.8, g=0.8, b=0.8, a=0.8)


Shape = tuple[str, tuple[float, ...], tuple[float, ...]]  # (kind, centre, size) in the body frame


def _object_shapes(name: str) -> list[Shape]:
    """The workcell object's shapes in its body frame, (kind, centre, size), from
    :mod:`bunny.workcell`'s sizes (an object it does not know: a 4 cm cube)."""
    from bunny import workcell as wc

    if name == "cup":
        d = 2 * wc.CUP.radius_m
        return [("cylinder", (0, 0, 0), (d, d, 2 * wc.CUP.half_height_m))]
    if name == "toy":
        t = wc.TOY
        d = 2 * t.body_radius_m
        return [("cylinder", (0, 0, t.body_z_m), (d, d, 2 * t.body_half_m)),
                ("sphere", (0, 0, t.head_z_m), (2 * t.head_radius_m,) * 3)]
    if name == "bin":
        h, w, f = wc.BIN_HALF_M, wc.BIN_WALL_M, wc.BIN_FLOOR_M
        return [("cube", (0, 0, f / 2), (2 * h, 2 * h, f))] + [
            ("cube", (sx * h, sy * h, w / 2), (0.01 if sx else 2 * h, 0.01 if sy else 2 * h, w))
            for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    half = {"carton": wc.CARTON_HALF_M, "box": (0.025, 0.025, 0.025)}.get(name, (0.02, 0.02, 0.02))
    return [("cube", (0, 0, 0), tuple(2 * h for h in half))]


def scene_objects(msg: SceneState) -> fm.SceneUpdate:
    """The table and pedestal (fixed, in ``world``) and every object of the simulation where it is
    (the arms' ee frames it also reports are drawn by ``/tf``, not here)."""
    from bunny.robots.description import PEDESTAL_GEOM, TABLE_GEOM

    ts = stamp(msg.stamp_ns)
    entities = [fm.SceneEntity(timestamp=ts, frame_id=WORLD, id=f"workcell/{name}", cubes=[fm.CubePrimitive(
        pose=_pose(np.asarray(g.center_m)), size=_vec(2 * np.asarray(g.half_size_m)), color=_OBJECT_COLORS[name])])
        for name, g in (("table", TABLE_GEOM), ("pedestal", PEDESTAL_GEOM))]
    for body in msg.bodies:
        if body.name.endswith("_ee"):
            continue
        T = np.asarray(body.T_world_body)
        prims = _placed(_object_shapes(body.name), T, _OBJECT_COLORS.get(body.name, _OTHER))
        entities.append(fm.SceneEntity(timestamp=ts, frame_id=WORLD, id=f"object/{body.name}",
                                       lifetime=fm.Duration(sec=1, nsec=0),
                                       metadata=[fm.KeyValuePair(key="name", value=body.name)],
                                       cubes=prims["cubes"], spheres=prims["spheres"], cylinders=prims["cylinders"]))
    return fm.SceneUpdate(entities=entities)


def _placed(shapes: list[Shape], T_world_body: np.ndarray, color: fm.Color) -> dict[str, list[Any]]:
    """The primitives of ``shapes`` (given in the body frame) placed in the world: an entity on
    ``world`` needs no transform of the object's own."""
    R, p = T_world_body[:3, :3], T_world_body[:3, 3]
    out: dict[str, list[Any]] = {"cubes": [], "spheres": [], "cylinders": []}
    for kind, centre, size in shapes:
        pose = _pose(R @ np.asarray(centre, dtype=float) + p, R)
        if kind == "cube":
            out["cubes"].append(fm.CubePrimitive(pose=pose, size=_vec(size), color=color))
        elif kind == "sphere":
            out["spheres"].append(fm.SpherePrimitive(pose=pose, size=_vec(size), color=color))
        else:
            out["cylinders"].append(fm.CylinderPrimitive(pose=pose, size=_vec(size), bottom_scale=1.0,
                                                         top_scale=1.0, color=color))
    return out
