"""A robot as data: the robot file (YAML) names everything the services need, by reference to URDFs.

One file describes the bimanual robot: the arm's URDF (the same arm on both sides), one hand URDF
per side, the mount (hand base in the arm's flange frame), the placement (arm base in the world),
joint names in wire order, the home pose, limit overrides, mimic (loop) joints, fingertips and
touch sensors, the retargeting vectors and sim gains. :func:`load_robot` reads it, validates it
against the URDFs it names and returns a :class:`Robot` with every table resolved; every
problem found comes back at once, each with the file and line it is on (:class:`RobotFileError`).

A URDF reference is a path (relative to the robot file; ``$VAR`` and ``~`` expand, so a file can
point at a robot the user keeps elsewhere) or ``builtin:arm`` / ``builtin:hand``, the models
:mod:`bunny.robots.description` generates (the xArm7 and the Ability hand of the side).
Nothing is ever fetched from the network.
"""

from __future__ import annotations

import math
import os
import re
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from bunny.errors import BunnyError
from bunny.frames import rot_x, rot_y, rot_z
from bunny.messages import SIDES, Side

#: The robot files shipped with the package (``bunny robots list``).
ROBOTS_DIR = Path(__file__).resolve().parent / "files"
FORMAT_VERSION = 1
#: A hand's links in the bimanual scene and the 3D view: ``hand_<link>`` (an arm and a hand URDF may
#: share link names).
HAND_PREFIX = "hand_"
BUILTIN_PREFIX = "builtin:"
#: MANO-21 keypoint layout of the operator's hand (the retargeting vectors index it).
HUMAN_KEYPOINTS = 21


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Pose(_Strict):
    """A rigid transform: translation, then rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (URDF's rpy)."""

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform."""
        r, p, y = self.rpy_rad
        T = np.eye(4)
        T[:3, :3] = rot_z(y) @ rot_y(p) @ rot_x(r)
        T[:3, 3] = self.xyz_m
        return T


class JointOverride(_Strict):
    """Limits that replace the URDF's for one joint (each one optional)."""

    lower_rad: float | None = None
    upper_rad: float | None = None
    velocity_rad_s: float | None = Field(default=None, gt=0)


class SimGains(_Strict):
    """The simulated position servo: one value for every joint, or one per joint in wire order."""

    kp_nm_per_rad: float | list[float]
    #: Required: an undamped servo on a light finger link makes the simulation diverge.
    damping_nms_per_rad: float | list[float]


#: Real-hardware backends of the robot-driver (services/robot_driver/drivers/): xarm (xarm-python-sdk),
#: ur-rtde (Universal Robots e-Series, servoJ), ability (PSYONIC's serial protocol), leap-dynamixel
#: (the LEAP hand's Dynamixel motors, motor i = joint i of the wire order).
ArmHardware = Literal["xarm", "ur-rtde"]
HandHardware = Literal["ability", "leap-dynamixel"]


class ArmSpec(_Strict):
    """The arm: a serial chain of 6 or 7 joints from ``base_link`` to ``flange_link``."""

    urdf: str = Field(description="URDF path (relative to the robot file) or builtin:arm")
    base_link: str
    flange_link: str = Field(description="The link the hand is mounted on")
    joints: list[str] | None = Field(default=None, description="Wire order; default: the chain's, base to flange")
    home_rad: list[float] = Field(description="Where the arm starts and returns to, in wire order")
    limits: dict[str, JointOverride] = Field(default_factory=dict)
    sim: SimGains
    hardware: ArmHardware | None = Field(default=None, description="The robot-driver's hardware backend for "
                                         "this arm (None: simulation only)")


class MimicJoint(_Strict):
    """A joint driven by another: ``q = multiplier * q_source + offset_rad`` (``law: linear``), or a
    named exact law (``ability_pip``: the Ability hand's four-bar PIP)."""

    joint: str
    source: str
    multiplier: float = 1.0
    offset_rad: float = 0.0
    law: Literal["linear", "ability_pip"] = "linear"


class RetargetVector(_Strict):
    """One vector ``task - origin``: human keypoint indices (MANO-21) and robot link names."""

    human_origin: int = Field(ge=0, lt=HUMAN_KEYPOINTS)
    human_task: int = Field(ge=0, lt=HUMAN_KEYPOINTS)
    robot_origin: str
    robot_task: str
    weight: float = Field(default=1.0, gt=0)


class TouchSensor(_Strict):
    """A touch sensor: its name on the wire and the link it sits on (at ``xyz_m`` in that link)."""

    name: str
    link: str | None = Field(default=None, description="Default: the link of the sensor's name")
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def link_name(self) -> str:
        return self.link or self.name


class GraspSpec(_Strict):
    """How the scripted operator of ``bunny eval`` grasps an upright object from the side with this
    hand (palm facing it, fingers forward). Lengths in the operator frame; the defaults are the
    project's Ability hand's."""

    depth_m: float = Field(default=0.112, gt=0, description="The object's axis this far along the fingers "
                           "(operator z) from the hand frame's origin")
    palm_gap_m: float = Field(default=0.017, gt=0, description="The object's surface this far out of the palm "
                              "(operator x) from the origin")
    height_m: float = Field(default=0.08, gt=0, description="The origin this high over the table while "
                            "grasping (the lowest the arm can take the hand there)")
    approach_m: float = Field(default=0.09, gt=0, description="The open hand waits this far beside the object "
                              "before sliding in (the thumb, out of the palm, short of it)")
    closure: float = Field(default=0.5, ge=0, le=1, description="The operator's fingers closed this share of a fist")
    thumb_deg: tuple[float, float, float, float] = Field(
        default=(60.0, 20.0, 0.0, 0.0), description="The operator's thumb in the grip (bunny.human_hand's angles)")
    approach_thumb_deg: tuple[float, float, float, float] = Field(
        default=(0.0, 90.0, 0.0, 0.0), description="The operator's thumb while approaching (default: swung out "
        "of the palm)")


GloveFinger = Literal["thumb", "index", "middle", "ring", "pinky"]
#: The glove's vibration motors, in the board's order (firmware/README.md).
GLOVE_FINGERS: tuple[str, ...] = get_args(GloveFinger)


class HapticMotor(_Strict):
    """One glove motor: the touch sensors it feels and the joints their no-contact reading depends on."""

    finger: GloveFinger
    sensors: list[str] = Field(min_length=1, description="Touch sensor names (a hand without any: its "
                               "fingertip links)")
    joints: list[str] = Field(min_length=1, description="Hand joints the sensors' no-contact reading "
                              "depends on (the haptics-driver's calibration)")


class HandSpec(_Strict):
    """One hand. Its actuated joints are the URDF's movable joints that no mimic drives."""

    urdf: str = Field(description="URDF path (relative to the robot file) or builtin:hand")
    base_link: str
    joints: list[str] | None = Field(default=None, description="Actuated joints in wire order; "
                                     "default: the URDF's order")
    mimic: Literal["urdf"] | list[MimicJoint] = Field(default="urdf", description="'urdf': the URDF's "
                                                      "<mimic> tags, else the list (which replaces them)")
    fingertips: list[str] = Field(min_length=1, description="Fingertip links, thumb first")
    touch_sensors: list[TouchSensor] = Field(default_factory=list, description="Empty: in simulation the "
                                             "fingertips sense contact")
    operator_frame_rpy_rad: tuple[float, float, float] = Field(
        description="The operator's hand frame (x out of the palm, z wrist -> middle tip, y pinky -> "
        "thumb; mirrored for the left) in the hand base frame: what the wrist pose and the vectors align to")
    vectors: list[RetargetVector] = Field(min_length=1)
    scale: float = Field(default=1.0, gt=0, description="Human vectors are multiplied by it")
    limits: dict[str, JointOverride] = Field(default_factory=dict)
    sim: SimGains
    grasp: GraspSpec = Field(default_factory=GraspSpec, description="The task suite's side grasp with this hand")
    haptics: list[HapticMotor] | None = Field(default=None, description="Which sensors feed which glove motor; "
                                              "default: each fingertip (thumb first) its finger's motor, with the "
                                              "sensors and actuated joints on that finger")
    hardware: HandHardware | None = Field(default=None, description="The robot-driver's hardware backend for "
                                          "this hand (None: simulation only)")

    @property
    def sensor_links(self) -> list[tuple[TouchSensor | None, str]]:
        """Each touch sensor (None: a fingertip standing in for one, as the simulation senses) and its
        link, wire order."""
        if self.touch_sensors:
            return [(t, t.link_name) for t in self.touch_sensors]
        return [(None, tip) for tip in self.fingertips]

    @property
    def sensor_names(self) -> list[str]:
        """The touch sensors' names, wire order (a hand without any: its fingertip links)."""
        return [t.name if t is not None else link for t, link in self.sensor_links]


class SphereSettings(_Strict):
    """How the collision spheres are fitted to the links' collision geometry (bunny.robots.spheregen)."""

    margin_m: float = Field(default=0.02, gt=0)
    max_per_link: int = Field(default=16, gt=0)
    fitted: bool = Field(default=False, description="The project's robot (builtin arm and hands) gets spheres "
                         "fitted to its generated URDFs too, not its hand-placed ones (robots from URDF files "
                         "always get fitted spheres)")


class RobotFile(_Strict):
    """A bimanual robot: the same arm on both sides, a hand per side."""

    format: Literal[1] = Field(description="The robot file's format version")
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$")
    description: str = ""
    arm: ArmSpec
    hands: dict[Side, HandSpec]
    mount: dict[Side, Pose] = Field(description="Hand base in the arm's flange frame")
    placement: dict[Side, Pose] = Field(description="Arm base in the world (z up, table top at z = 0)")
    spheres: SphereSettings = Field(default_factory=SphereSettings)

    @field_validator("hands", "mount", "placement")
    @classmethod
    def _both_sides(cls, v: dict[str, Any]) -> dict[str, Any]:
        missing = [s for s in SIDES if s not in v]
        if missing:
            raise ValueError(f"needs both sides; missing {', '.join(missing)}")
        return v


# --------------------------------------------------------------------------------------
# Problems, with the line they are on
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Problem:
    file: Path
    line: int | None
    where: str  # dotted path in the robot file, e.g. "hands.right.fingertips[2]"
    message: str

    def __str__(self) -> str:
        at = f"{self.file}:{self.line}" if self.line else str(self.file)
        return f"{at}: {self.where}: {self.message}" if self.where else f"{at}: {self.message}"


class RobotFileError(BunnyError, ValueError):
    """A robot file that cannot be used; ``problems`` lists every one found."""

    def __init__(self, problems: list[Problem]) -> None:
        self.problems = problems
        super().__init__("\n".join(str(p) for p in problems))


def _where(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _line_map(text: str) -> dict[tuple[Any, ...], int]:
    """The 1-based line of every mapping key and sequence item, by its path."""
    lines: dict[tuple[Any, ...], int] = {}

    def walk(node: yaml.Node, path: tuple[Any, ...]) -> None:
        lines.setdefault(path, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                key = k.value
                lines[(*path, key)] = k.start_mark.line + 1
                walk(v, (*path, key))
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                walk(item, (*path, i))

    root = yaml.compose(text, Loader=yaml.SafeLoader)
    if root is not None:
        walk(root, ())
    return lines


class _Report:
    def __init__(self, file: Path, lines: dict[tuple[Any, ...], int]) -> None:
        self.file, self.lines = file, lines
        self.problems: list[Problem] = []

    def add(self, loc: tuple[Any, ...], message: str) -> None:
        line = None
        for n in range(len(loc), -1, -1):  # the deepest part of the path the file has
            if (line := self.lines.get(tuple(loc[:n]))) is not None:
                break
        self.problems.append(Problem(self.file, line, _where(loc), message))


# --------------------------------------------------------------------------------------
# URDF tables (names, tree, limits, mimics) with the line of each element
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str
    parent: str
    child: str
    lower_rad: float | None
    upper_rad: float | None
    velocity_rad_s: float | None
    mimic: tuple[str, float, float] | None  # (joint, multiplier, offset)
    line: int

    @property
    def movable(self) -> bool:
        return self.type in ("revolute", "continuous", "prismatic")


@dataclass(frozen=True)
class UrdfTables:
    source: str  # the path, or builtin:NAME
    text: str
    links: tuple[str, ...]
    joints: tuple[UrdfJoint, ...]

    def joint(self, name: str) -> UrdfJoint:
        return next(j for j in self.joints if j.name == name)

    def parent_joint(self, link: str) -> UrdfJoint | None:
        return next((j for j in self.joints if j.child == link), None)

    def path(self, base: str, tip: str) -> list[UrdfJoint] | None:
        """The joints from ``base`` down to ``tip``, or None if ``tip`` is not below ``base``."""
        out: list[UrdfJoint] = []
        link = tip
        while link != base:
            j = self.parent_joint(link)
            if j is None:
                return None
            out.append(j)
            link = j.parent
        return out[::-1]

    def moving_bodies(self, root: str) -> dict[str, tuple[str, str | None]]:
        """link -> (its moving body, the parent moving body or None) under ``root``: links welded by
        fixed joints move as one body (the adjacency rule: a body and its parent are never checked)."""
        out: dict[str, tuple[str, str | None]] = {root: (root, None)}
        todo = [root]
        while todo:
            link = todo.pop()
            for j in self.joints:
                if j.parent == link and j.child not in out:
                    out[j.child] = (j.child, out[link][0]) if j.movable else out[link]
                    todo.append(j.child)
        return out

    def below(self, base: str) -> set[str]:
        """Every link in the subtree of ``base``, itself included."""
        out, todo = {base}, [base]
        while todo:
            link = todo.pop()
            for j in self.joints:
                if j.parent == link and j.child not in out:
                    out.add(j.child)
                    todo.append(j.child)
        return out


def _float(attrs: dict[str, str], key: str) -> float | None:
    return float(attrs[key]) if key in attrs else None


def parse_urdf(text: str, source: str) -> UrdfTables:
    """Links and joints of a URDF (a real XML parser; raises ValueError with the line on bad XML)."""
    links: list[str] = []
    joints: list[UrdfJoint] = []
    stack: list[str] = []
    current: dict[str, Any] = {}
    parser = xml.parsers.expat.ParserCreate()

    def start(tag: str, attrs: dict[str, str]) -> None:
        nonlocal current
        depth = len(stack)
        stack.append(tag)
        if depth == 1 and tag == "link":
            links.append(attrs.get("name", ""))
        elif depth == 1 and tag == "joint":
            current = {"name": attrs.get("name", ""), "type": attrs.get("type", ""), "parent": "", "child": "",
                       "limit": {}, "mimic": None, "line": parser.CurrentLineNumber}
        elif depth == 2 and stack[1] == "joint":
            if tag in ("parent", "child"):
                current[tag] = attrs.get("link", "")
            elif tag == "limit":
                current["limit"] = attrs
            elif tag == "mimic":
                current["mimic"] = (attrs.get("joint", ""), _float(attrs, "multiplier") or 1.0,
                                    _float(attrs, "offset") or 0.0)

    def end(tag: str) -> None:
        stack.pop()
        if not stack or len(stack) != 1 or tag != "joint":
            return
        lim = current["limit"]
        joints.append(UrdfJoint(current["name"], current["type"], current["parent"], current["child"],
                                _float(lim, "lower"), _float(lim, "upper"), _float(lim, "velocity"),
                                current["mimic"], current["line"]))

    parser.StartElementHandler, parser.EndElementHandler = start, end
    try:
        parser.Parse(text, True)
    except (xml.parsers.expat.ExpatError, ValueError) as exc:
        raise ValueError(f"{source}: not a URDF: {exc}") from exc
    return UrdfTables(source, text, tuple(links), tuple(joints))


def _resolve_path(ref: str, base_dir: Path) -> Path:
    expanded = os.path.expanduser(os.path.expandvars(ref))
    if unset := re.findall(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)", expanded):
        raise ValueError(f"{ref}: environment variable {', '.join(unset)} is not set "
                         "(set it to the folder that holds this robot's URDF)")
    p = Path(expanded)
    return p if p.is_absolute() else base_dir / p


def read_urdf(ref: str, base_dir: Path, side: Side) -> tuple[UrdfTables, Path | None]:
    """The URDF a reference names: (tables, its path, or None for a builtin model)."""
    if ref.startswith(BUILTIN_PREFIX):
        from bunny.robots.urdf import build_urdf

        name = ref[len(BUILTIN_PREFIX):]
        if name not in ("arm", "hand"):
            raise ValueError(f"{ref}: unknown builtin model; builtin:arm (the xArm7) or builtin:hand "
                             "(the Ability hand of the side)")
        return parse_urdf(build_urdf(name, side), ref), None
    path = _resolve_path(ref, base_dir)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read URDF {path}: {exc.strerror}") from exc
    return parse_urdf(text, str(path)), path


# --------------------------------------------------------------------------------------
# The resolved robot
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class JointLimits:
    name: str
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float


def inset_range(lower_rad: np.ndarray, upper_rad: np.ndarray, margin_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The range ``margin_rad`` inside each end, never past the middle: the robot-driver's applied
    range (its ``limit_margin_rad``), and so the range a command keeps to for the driver to clamp none."""
    mid = 0.5 * (lower_rad + upper_rad)
    return np.minimum(lower_rad + margin_rad, mid), np.maximum(upper_rad - margin_rad, mid)


@dataclass(frozen=True)
class Part:
    """An arm or a hand with its URDF read and its tables resolved."""

    urdf: UrdfTables
    urdf_path: Path | None  # None: a builtin model
    base_link: str
    joints: tuple[JointLimits, ...]  # the commanded joints, in wire order
    mimics: tuple[MimicJoint, ...] = ()  # hands: the passive joints and their laws
    tip_link: str | None = None  # arms: the flange

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def full_joint_names(self) -> tuple[str, ...]:
        """Every movable joint of the URDF, passive ones included, in the URDF's order (a hand's state)."""
        return tuple(j.name for j in self.urdf.joints if j.movable)

    @property
    def lower_rad(self) -> np.ndarray:
        return np.array([j.lower_rad for j in self.joints])

    @property
    def upper_rad(self) -> np.ndarray:
        return np.array([j.upper_rad for j in self.joints])


@dataclass(frozen=True)
class Robot:
    """A robot file, validated against its URDFs."""

    spec: RobotFile
    file: Path
    arm: dict[Side, Part]
    hands: dict[Side, Part]
    lines: dict[tuple[Any, ...], int] = field(repr=False, default_factory=dict)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def builtin(self) -> bool:
        """Arm and hands are the project's generated models (their own scene, spheres and 3D view)."""
        return self.arm["right"].urdf_path is None and all(h.urdf_path is None for h in self.hands.values())

    @property
    def placed_spheres(self) -> bool:
        """The project's hand-placed collision spheres apply (its builtin models, unless fitted ones are asked)."""
        return self.builtin and not self.spec.spheres.fitted


@dataclass(frozen=True)
class HapticFinger:
    """One glove motor's inputs as indices: into the hand's sensors (TactileFrame order) and into its
    joints (JointState.hand_q_rad: every movable joint, the URDF's order)."""

    finger: str
    sensors: tuple[int, ...]
    joints: tuple[int, ...]


def haptic_fingers(robot: Robot, side: Side) -> tuple[HapticFinger, ...]:
    """The hand's touch -> glove mapping: its robot file's ``haptics``, else each fingertip (thumb
    first) drives its finger's motor with the sensors on that finger (below the first joint on the way
    to the tip) and the actuated joints on that way."""
    spec, part = robot.spec.hands[side], robot.hands[side]
    names = spec.sensor_names
    actuated, state = part.joint_names, part.full_joint_names
    if spec.haptics is not None:
        return tuple(HapticFinger(m.finger, tuple(names.index(n) for n in m.sensors),
                                  tuple(state.index(j) for j in m.joints)) for m in spec.haptics)
    links = [link for _, link in spec.sensor_links]
    out = []
    for finger, tip in zip(GLOVE_FINGERS, spec.fingertips, strict=False):
        way = part.urdf.path(part.base_link, tip) or []
        first = next((j.name for j in way if j.movable), None)
        on_finger = tuple(i for i, link in enumerate(links) if first is not None
                          and first in [j.name for j in part.urdf.path(part.base_link, link) or []])
        joints = tuple(state.index(j.name) for j in way if j.name in actuated)
        if on_finger and joints:
            out.append(HapticFinger(finger, on_finger, joints))
    return tuple(out)


def shipped_robots() -> dict[str, Path]:
    """Name -> file of every robot file shipped with the package."""
    return {p.stem.replace("_", "-"): p for p in sorted(ROBOTS_DIR.glob("*.yaml"))}


def robot_path(name_or_file: str | Path) -> Path:
    """A shipped robot's name (``xarm7-ability``) or a robot file's path."""
    shipped = shipped_robots()
    if str(name_or_file) in shipped:
        return shipped[str(name_or_file)]
    p = Path(name_or_file)
    if p.exists():
        return p
    raise RobotFileError([Problem(p, None, "", "no such robot file or shipped robot; shipped: "
                                  + ", ".join(shipped))])


def load_robot(name_or_file: str | Path) -> Robot:
    """Read, validate and resolve a robot file; raises :class:`RobotFileError` listing every problem."""
    path = robot_path(name_or_file)
    try:
        text = path.read_text()
        data = yaml.safe_load(text)
        lines = _line_map(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotFileError([Problem(path, None, "", f"cannot read: {exc}")]) from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise RobotFileError([Problem(path, mark.line + 1 if mark else None, "", f"not YAML: {exc}")]) from exc
    report = _Report(path, lines)
    try:
        spec = RobotFile.model_validate(data)
    except ValidationError as exc:
        for e in exc.errors():
            report.add(tuple(e["loc"]), e["msg"])
        raise RobotFileError(report.problems) from None
    the_arm = _resolve_arm(spec.arm, path.parent, "right", report)  # the same arm on both sides
    hands = {side: _resolve_hand(spec.hands[side], path.parent, side, report) for side in SIDES}
    if report.problems or the_arm is None:
        raise RobotFileError(report.problems)
    return Robot(spec, path, {side: the_arm for side in SIDES},
                 {side: h for side, h in hands.items() if h is not None}, lines)


def _names(values: list[str] | tuple[str, ...]) -> str:
    shown = ", ".join(values[:40])
    return shown + (f", ... ({len(values)} in all)" if len(values) > 40 else "")


def _limits(j: UrdfJoint, override: JointOverride | None, urdf: UrdfTables, where: tuple[Any, ...],
            report: _Report) -> JointLimits:
    lo, hi, vel = j.lower_rad, j.upper_rad, j.velocity_rad_s
    if override is not None:
        lo = override.lower_rad if override.lower_rad is not None else lo
        hi = override.upper_rad if override.upper_rad is not None else hi
        vel = override.velocity_rad_s if override.velocity_rad_s is not None else vel
    if lo is None or hi is None:
        report.add(where, f"joint {j.name} ({j.type}, line {j.line} of {Path(urdf.source).name}) has no position "
                   "limits: give lower_rad and upper_rad under limits")
    elif not lo < hi:
        report.add(where, f"joint {j.name}: empty range [{lo}, {hi}] rad")
    if vel is None or vel <= 0:
        report.add(where, f"joint {j.name} has no velocity limit: give velocity_rad_s under limits")
    nan = math.nan  # missing: reported above, never used
    return JointLimits(j.name, lo if lo is not None else nan, hi if hi is not None else nan, vel or nan)


def _read(ref: str, base_dir: Path, side: Side, where: tuple[Any, ...],
          report: _Report) -> tuple[UrdfTables, Path | None] | None:
    try:
        tables, p = read_urdf(ref, base_dir, side)
    except ValueError as exc:
        report.add(where, str(exc))
        return None
    dupes = sorted({n for n in tables.links if tables.links.count(n) > 1})
    if dupes:
        report.add(where, f"{tables.source}: links named twice: {_names(dupes)}")
    return tables, p


def _link(tables: UrdfTables, name: str, where: tuple[Any, ...], report: _Report) -> bool:
    if name in tables.links:
        return True
    report.add(where, f"{name!r} is not a link of {Path(tables.source).name}; links: {_names(list(tables.links))}")
    return False


def _resolve_arm(spec: ArmSpec, base_dir: Path, side: Side, report: _Report) -> Part | None:
    got = _read(spec.urdf, base_dir, side, ("arm", "urdf"), report)
    if got is None:
        return None
    t, path = got
    ok = _link(t, spec.base_link, ("arm", "base_link"), report) & _link(t, spec.flange_link, ("arm", "flange_link"),
                                                                        report)
    if not ok:
        return None
    chain = t.path(spec.base_link, spec.flange_link)
    if chain is None:
        report.add(("arm", "flange_link"), f"{spec.flange_link} is not below {spec.base_link} in "
                   f"{Path(t.source).name}: no chain between them")
        return None
    movable = [j for j in chain if j.movable]
    off_chain = [j.name for j in t.joints if j.movable and j not in chain and j.child in t.below(spec.base_link)]
    if off_chain:
        report.add(("arm", "urdf"), f"not a serial arm: movable joints off the {spec.base_link} -> "
                   f"{spec.flange_link} chain: {_names(off_chain)}")
    if not 6 <= len(movable) <= 7:
        report.add(("arm", "flange_link"), f"the chain {spec.base_link} -> {spec.flange_link} has "
                   f"{len(movable)} movable joints ({_names([j.name for j in movable])}); an arm has 6 or 7")
    if any(j.mimic for j in movable):
        report.add(("arm", "urdf"), "an arm joint is a mimic joint; arm joints are all actuated")
    chain_names = [j.name for j in movable]
    order = spec.joints if spec.joints is not None else chain_names
    if spec.joints is not None and sorted(spec.joints) != sorted(chain_names):
        report.add(("arm", "joints"), f"must name the chain's movable joints once each: {_names(chain_names)}")
        return None
    _unknown_overrides(spec.limits, chain_names, ("arm", "limits"), report)
    joints = tuple(_limits(t.joint(n), spec.limits.get(n), t, ("arm", "limits", n) if n in spec.limits else
                           ("arm", "urdf"), report) for n in order)
    _check_vector(spec.home_rad, len(order), ("arm", "home_rad"), report)
    for i, (q, j) in enumerate(zip(spec.home_rad, joints, strict=False)):
        if not j.lower_rad <= q <= j.upper_rad and not math.isnan(j.lower_rad + j.upper_rad):
            report.add(("arm", "home_rad", i), f"{j.name}: {q} rad is outside [{j.lower_rad}, {j.upper_rad}]")
    _check_gains(spec.sim, len(order), ("arm", "sim"), report)
    return Part(t, path, spec.base_link, joints, tip_link=spec.flange_link)


def _resolve_hand(spec: HandSpec, base_dir: Path, side: Side, report: _Report) -> Part | None:
    here: tuple[Any, ...] = ("hands", side)
    got = _read(spec.urdf, base_dir, side, (*here, "urdf"), report)
    if got is None:
        return None
    t, path = got
    if not _link(t, spec.base_link, (*here, "base_link"), report):
        return None
    subtree = t.below(spec.base_link)
    movable = [j for j in t.joints if j.movable and j.child in subtree]
    movable_names = [j.name for j in movable]
    if spec.mimic == "urdf":
        mimics = [MimicJoint(joint=j.name, source=j.mimic[0], multiplier=j.mimic[1], offset_rad=j.mimic[2])
                  for j in movable if j.mimic is not None]
        mimic_where: tuple[Any, ...] = (*here, "urdf")
    else:
        mimics = list(spec.mimic)
        mimic_where = (*here, "mimic")
    passive = {m.joint for m in mimics}
    for i, m in enumerate(mimics):
        where = (*mimic_where, i) if spec.mimic != "urdf" else mimic_where
        if m.joint not in movable_names:
            report.add(where, f"mimic joint {m.joint!r} is not a movable joint of the hand; joints: "
                       f"{_names(movable_names)}")
        if m.source not in movable_names or m.source in passive:
            report.add(where, f"mimic {m.joint} follows {m.source!r}, which is not an actuated joint of the hand; "
                       f"actuated: {_names([n for n in movable_names if n not in passive])}")
    actuated = [n for n in movable_names if n not in passive]
    if spec.joints is not None and sorted(spec.joints) != sorted(actuated):
        report.add((*here, "joints"), f"must name the hand's actuated joints once each: {_names(actuated)}")
        return None
    order = spec.joints if spec.joints is not None else actuated
    links = list(subtree)
    for i, name in enumerate(spec.fingertips):
        if name not in subtree:
            report.add((*here, "fingertips", i), f"{name!r} is not a link of the hand; links: {_names(sorted(links))}")
    for i, s in enumerate(spec.touch_sensors):
        if s.link_name not in subtree:
            report.add((*here, "touch_sensors", i), f"{s.link_name!r} is not a link of the hand")
    for i, v in enumerate(spec.vectors):
        for key in ("robot_origin", "robot_task"):
            name = getattr(v, key)
            if name not in subtree:
                report.add((*here, "vectors", i, key), f"{name!r} is not a link of the hand; links: "
                           f"{_names(sorted(links))}")
    _unknown_overrides(spec.limits, movable_names, (*here, "limits"), report)
    joints = tuple(_limits(t.joint(n), spec.limits.get(n), t, (*here, "limits", n) if n in spec.limits else
                           (*here, "urdf"), report) for n in order)
    _check_gains(spec.sim, len(order), (*here, "sim"), report)
    if spec.haptics is not None:
        sensors = spec.sensor_names
        for i, motor in enumerate(spec.haptics):
            for k, name in enumerate(motor.sensors):
                if name not in sensors:
                    report.add((*here, "haptics", i, "sensors", k), f"{name!r} is not a touch sensor of the hand; "
                               f"sensors: {_names(sensors)}")
            for k, name in enumerate(motor.joints):
                if name not in movable_names:
                    report.add((*here, "haptics", i, "joints", k), f"{name!r} is not a movable joint of the hand; "
                               f"joints: {_names(movable_names)}")
        fingers = [motor.finger for motor in spec.haptics]
        if len(set(fingers)) != len(fingers):
            report.add((*here, "haptics"), "one entry per glove finger")
    elif len(spec.fingertips) > len(GLOVE_FINGERS):
        report.add((*here, "fingertips"), f"more fingertips than the glove's {len(GLOVE_FINGERS)} motors: "
                   "name the haptics mapping")
    return Part(t, path, spec.base_link, joints, tuple(mimics))


def _unknown_overrides(limits: dict[str, JointOverride], names: list[str], where: tuple[Any, ...],
                       report: _Report) -> None:
    for n in limits:
        if n not in names:
            report.add((*where, n), f"{n!r} is not one of the commanded joints: {_names(names)}")


def _check_vector(values: list[float], n: int, where: tuple[Any, ...], report: _Report) -> None:
    if len(values) != n:
        report.add(where, f"has {len(values)} values for {n} joints")
    if not all(math.isfinite(v) for v in values):
        report.add(where, "values must be finite")


def _check_gains(g: SimGains, n: int, where: tuple[Any, ...], report: _Report) -> None:
    for key in ("kp_nm_per_rad", "damping_nms_per_rad"):
        v = getattr(g, key)
        values = v if isinstance(v, list) else [v]
        if isinstance(v, list) and len(v) != n:
            report.add((*where, key), f"has {len(v)} values for {n} joints (or give one value)")
        if any(not math.isfinite(x) or x <= 0 for x in values):
            report.add((*where, key), "gains must be finite and > 0")


def json_schema() -> dict[str, Any]:
    """The robot file's JSON Schema (schemas/robot-file.json)."""
    schema = RobotFile.model_json_schema(mode="validation")
    schema["title"] = "bunny robot file"
    schema["x-bunny-version"] = str(FORMAT_VERSION)
    return schema
