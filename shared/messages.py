"""Typed messages of every stream in bunny-teleop.

Each message class names its schema (``SCHEMA``) and version (``VERSION = (major, minor)``);
the codec (:mod:`bunny.codec`) puts both in every payload. Compatibility rule: a minor version
only adds optional fields (older readers ignore them); anything else bumps the major version,
and readers reject a major version they do not know.

Conventions: ``*_ns`` are Unix-epoch nanoseconds; angles are radians (``*_rad``), joint
velocities rad/s (``*_rad_s``); ``T_a_b`` is the 4x4 homogeneous pose of frame b in frame a
(metres). "world" is the robot's Z-up world (x forward, y left, z up; origin between the arm
bases); "avp" is the Vision Pro's visionOS world as received (Y-up). Arrays are numpy arrays
(see :mod:`bunny.arrays`) and never carry NaN or inf.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bunny.arrays import ArraySpec

Side = Literal["left", "right"]
SIDES: tuple[Side, Side] = ("left", "right")
#: How arm-control maps the operator's wrists to the arms when it engages (its README).
InitMode = Literal["align_separately", "align_center", "align_left", "align_right"]
_T = TypeVar("_T")


def both_sides(left: _T, right: _T) -> dict[Side, _T]:
    """A value per side (a typed default for per-side settings)."""
    return {"left": left, "right": right}

StampNs = Annotated[int, Field(ge=0, lt=2**63)]
Seq = Annotated[int, Field(ge=0, lt=2**63)]
#: A joint command's plan stamp: the instant (sender's wall clock, ns) its speed bound counts
#: from. A sender bounds each step by v_max over the time between two commands' plan stamps, so
#: the receiver judges the planned speed on them, not on when commands arrive (0: not given).
PlanStampNs = Annotated[int, Field(ge=0, lt=2**63)]
#: Sequence number of the upstream message a command was computed from (-1: none).
SourceSeq = Annotated[int, Field(ge=-1, lt=2**63)]
Name = Annotated[str, Field(min_length=1, max_length=128)]
Text = Annotated[str, Field(max_length=4096)]


Pose = Annotated[np.ndarray, ArraySpec("float64", (4, 4), homogeneous=True)]
#: The joint poses of one hand: a Vision Pro skeleton has 25 or 27 joints.
Skeleton = Annotated[np.ndarray, ArraySpec("float64", ((25, 27), 4, 4), homogeneous=True)]
Vector = Annotated[np.ndarray, ArraySpec("float64", (None,))]
ArmVector = Annotated[np.ndarray, ArraySpec("float64", ((6, 7),))]  # an arm of 6 or 7 joints (the robot file's)


class _Model(BaseModel):
    model_config = ConfigDict(
        frozen=True,
        extra="ignore",  # forward compatibility within a major version
        allow_inf_nan=False,
        arbitrary_types_allowed=True,
        protected_namespaces=(),
    )


class Message(_Model):
    """Base of every top-level message on the bus."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[tuple[int, int]]
    #: The largest payload the codec decodes as this type: anything larger is refused before
    #: parsing. A few times the largest valid message (tests/test_codec.py checks both ways).
    MAX_BYTES: ClassVar[int] = 64 * 2**10


#: Joint commands: a few hundred bytes each.
_COMMAND_MAX_BYTES = 4 * 2**10
#: Requests and replies: a few Text fields (4096 characters, up to 4 bytes each in UTF-8).
_REQUEST_MAX_BYTES = 20 * 2**10


# --------------------------------------------------------------------------- vision
class HandPose(_Model):
    """One tracked hand as pose-bridge publishes it."""

    tracked: bool = Field(description="False before first seen and during tracking loss")
    T_world_wrist: Pose = Field(
        description="Operator wrist frame (x out of the palm, z wrist -> middle tip) in the robot world"
    )
    T_avp_wrist: Pose = Field(description="Wrist anchor in the visionOS world, as received")
    T_wrist_joints: Skeleton = Field(
        description="Joint poses relative to the wrist anchor as the stream delivers them (25 or 27)"
    )


class HandTrackingFrame(Message):
    """Both hands and the head, one per new Vision Pro pose (~90 Hz)."""

    SCHEMA = "bunny.HandTrackingFrame"
    VERSION = (1, 0)

    seq: Seq
    capture_stamp_ns: StampNs = Field(description="Best estimate of when the pose was captured")
    receive_stamp_ns: StampNs = Field(description="When pose-bridge received it")
    left: HandPose
    right: HandPose
    T_world_head: Pose
    T_avp_head: Pose


# --------------------------------------------------------------------------- commands
class HandJointCommand(Message):
    """Hand joint targets for one side (hand-retarget -> robot-driver; also the applied command)."""

    SCHEMA = "bunny.HandJointCommand"
    VERSION = (1, 1)  # 1.1: plan_stamp_ns
    MAX_BYTES = _COMMAND_MAX_BYTES

    side: Side
    stamp_ns: StampNs
    plan_stamp_ns: PlanStampNs = 0
    source_seq: SourceSeq = -1
    q_active_rad: Vector = Field(description="Actuated joints, in the hand config's order")
    q_full_rad: Vector = Field(description="All joints, passive (coupled) ones included")


class ArmJointCommand(Message):
    """Arm joint targets for one side, wire order (arm-control -> robot-driver; also the applied command)."""

    SCHEMA = "bunny.ArmJointCommand"
    VERSION = (1, 2)  # 1.1: arms of 6 joints too; 1.2: plan_stamp_ns
    MAX_BYTES = _COMMAND_MAX_BYTES

    side: Side
    stamp_ns: StampNs
    plan_stamp_ns: PlanStampNs = 0
    source_seq: SourceSeq = -1
    q_rad: ArmVector


class HapticCommand(Message):
    """PWM duty per vibration motor for one side (haptics-driver's output, for recording)."""

    SCHEMA = "bunny.HapticCommand"
    VERSION = (1, 0)
    MAX_BYTES = _COMMAND_MAX_BYTES

    side: Side
    stamp_ns: StampNs
    source_seq: SourceSeq = -1
    pwm: Annotated[np.ndarray, ArraySpec("uint8", (None,))] = Field(
        description="0-255 per motor, default order thumb, index, middle, ring, pinky"
    )


# --------------------------------------------------------------------------- robot state
class JointState(Message):
    """Measured state of one arm and its hand (robot-driver, >= 100 Hz)."""

    SCHEMA = "bunny.JointState"
    VERSION = (1, 1)  # 1.1: arms of 6 joints too

    side: Side
    stamp_ns: StampNs
    seq: Seq
    arm_q_rad: ArmVector
    arm_dq_rad_s: ArmVector
    arm_effort_nm: ArmVector
    hand_q_rad: Vector
    hand_dq_rad_s: Vector
    hand_effort: Vector = Field(description="Joint torque (Nm) in simulation, motor current (A) on the real hand")


class TactileFrame(Message):
    """Raw 12-bit counts of one hand's touch sensors, in the robot file's order (the Ability hand's
    30 FSRs: index 0-5, middle 6-11, ring 12-17, pinky 18-23, thumb 24-29)."""

    SCHEMA = "bunny.TactileFrame"
    VERSION = (1, 1)  # 1.1: any number of sensors

    side: Side
    stamp_ns: StampNs
    seq: Seq
    fsr_counts: Annotated[np.ndarray, ArraySpec("uint16", (None,), bounds=(0, 4095))]


class CameraFrame(Message):
    """One encoded camera image (robot-driver's simulated cameras)."""

    SCHEMA = "bunny.CameraFrame"
    VERSION = (1, 0)
    MAX_BYTES = 16 * 2**20  # a large PNG

    camera: Name
    stamp_ns: StampNs
    seq: Seq
    encoding: Literal["jpeg", "png"]
    width_px: int = Field(gt=0, le=16384)
    height_px: int = Field(gt=0, le=16384)
    data: bytes = Field(max_length=16 * 2**20 - 1024)


# --------------------------------------------------------------------------- episodes
class EpisodeRequest(Message):
    """Recorder control: start, stop (finish the file), discard, or mark success."""

    SCHEMA = "bunny.EpisodeRequest"
    VERSION = (1, 1)  # 1.1: init_mode
    MAX_BYTES = _REQUEST_MAX_BYTES

    action: Literal["start", "stop", "discard", "mark"]
    task: Text = ""
    operator: Text = ""
    success: bool | None = None
    notes: Text = ""
    init_mode: InitMode | None = Field(
        default=None, description="Arm-control init mode of this episode, stored in its metadata")


class EpisodeStatus(Message):
    """Recorder state (published periodically and returned by every EpisodeRequest)."""

    SCHEMA = "bunny.EpisodeStatus"
    VERSION = (1, 2)  # 1.1: messages_on_disk; 1.2: episodes_saved

    state: Literal["idle", "recording"]
    episode_id: Text = ""
    path: Text = ""
    task: Text = ""
    elapsed_s: float = Field(default=0.0, ge=0)
    messages: int = Field(default=0, ge=0)
    messages_on_disk: int = Field(default=0, ge=0, description="Of them, in chunks already in the file: "
                                  "what survives a kill -9 (bunny recover); all of them once saved")
    dropped: int = Field(default=0, ge=0)
    bytes_written: int = Field(default=0, ge=0)
    success: bool | None = None
    detail: Text = ""
    episodes_saved: int = Field(default=0, ge=0, description="Episodes this recorder kept since it started")


# --------------------------------------------------------------------------- requests
class ArmInitRequest(Message):
    """(Re-)initialise the human-to-robot frame alignment (arm-control)."""

    SCHEMA = "bunny.ArmInitRequest"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    mode: InitMode
    motion_scale: float = Field(default=1.0, gt=0, le=5)


class ClutchRequest(Message):
    """Pause (disengaged) or resume (engaged) following without a jump (arm-control)."""

    SCHEMA = "bunny.ClutchRequest"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    engaged: bool


ControlSourceName = Literal["teleop", "policy"]


class SourceRequest(Message):
    """Who drives the arms and hands: the operator (teleop) or a policy (policy-runner's targets); to arm-control."""

    SCHEMA = "bunny.SourceRequest"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    source: ControlSourceName
    policy: Text = Field(default="", description="The policy's name (policy-runner's), when source is policy")


class ControlSource(Message):
    """Who drives now (arm-control decides: on a request, and the operator's clutch takes over from a policy).
    Published on every change and at 1 Hz; hand-retarget and policy-runner follow it."""

    SCHEMA = "bunny.ControlSource"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    stamp_ns: StampNs
    source: ControlSourceName
    policy: Text = ""
    reason: Text = Field(default="", description="Why it last changed (a request, the operator's clutch)")
    changes: Annotated[int, Field(ge=0)] = Field(default=0, description="Changes since arm-control started")


class PolicyTarget(Message):
    """One side's joint targets from a policy (policy-runner -> arm-control and hand-retarget, which check
    them like their own: limits, speed, collisions; nothing reaches the robot unchecked)."""

    SCHEMA = "bunny.PolicyTarget"
    VERSION = (1, 0)
    MAX_BYTES = _COMMAND_MAX_BYTES

    side: Side
    stamp_ns: StampNs
    seq: Seq
    obs_stamp_ns: StampNs = Field(description="Capture time of the observation it was inferred from")
    arm_q_rad: ArmVector
    hand_q_active_rad: Vector = Field(description="The hand's actuated joints, in the robot file's order")


class ObjectPlacement(_Model):
    """Where one simulated object starts: position (m) and orientation (quaternion w, x, y, z) in the world."""

    name: Name
    pos_m: Annotated[np.ndarray, ArraySpec("float64", (3,))]
    quat_wxyz: Annotated[np.ndarray, ArraySpec("float64", (4,))] = Field(
        description="Normalised by the reader; a norm far from 1 is rejected there")


class ResetRequest(Message):
    """Reset the simulation; objects placed from ``seed`` (robot-driver), or exactly as ``layout``
    says (objects it does not name are put away, off the table)."""

    SCHEMA = "bunny.ResetRequest"
    VERSION = (1, 1)  # 1.1: layout

    seed: int | None = Field(default=None, ge=0, lt=2**32)
    layout: list[ObjectPlacement] | None = Field(default=None, max_length=64)


class BodyPose(_Model):
    name: Name
    T_world_body: Pose


class SceneState(Message):
    """Ground truth of the simulated scene (robot-driver, simulation only): the objects' body
    frames and both arms' ee frames (``left_ee``, ``right_ee``: the frame arm-control targets)."""

    SCHEMA = "bunny.SceneState"
    VERSION = (1, 0)

    stamp_ns: StampNs
    seq: Seq
    sim_time_s: float = Field(ge=0)
    bodies: list[BodyPose] = Field(max_length=64)


class EmergencyStopRequest(Message):
    """Stop all motion now (robot-driver). ``release`` is refused: a release is its own request
    (:class:`ReleaseRequest`, on its own key), so that access control can let everyone stop the
    robot and only the operator release it."""

    SCHEMA = "bunny.EmergencyStopRequest"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    reason: Text
    release: bool = False


class EmergencyStop(Message):
    """Stop all motion now, published: every robot-driver obeys it, whether or not a request's
    reply ever comes back (``bunny estop`` sends both). A release is a request only."""

    SCHEMA = "bunny.EmergencyStop"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    stamp_ns: StampNs
    reason: Text


class ReleaseRequest(Message):
    """Release an emergency stop (robot-driver soft-starts to the next command)."""

    SCHEMA = "bunny.ReleaseRequest"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    reason: Text


class CalibrateRequest(Message):
    """Redo the tactile zero-drift calibration (haptics-driver); ``side`` None = both."""

    SCHEMA = "bunny.CalibrateRequest"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    side: Side | None = None


class CommandReply(Message):
    """Generic reply to a request that has no richer answer."""

    SCHEMA = "bunny.CommandReply"
    VERSION = (1, 0)
    MAX_BYTES = _REQUEST_MAX_BYTES

    ok: bool
    detail: Text = ""


# --------------------------------------------------------------------------- health
class LoopStats(_Model):
    """Timing of one fixed-rate loop since the previous stats message."""

    rate_hz: float = Field(gt=0)
    ticks: int = Field(ge=0)
    overruns: int = Field(ge=0, description="Ticks whose work ran past the next deadline")
    period_p50_ms: float = Field(ge=0)
    period_p99_ms: float = Field(ge=0)
    period_max_ms: float = Field(ge=0)
    jitter_p99_ms: float = Field(ge=0, description="p99 of |actual period - nominal period|")


class ServiceStats(Message):
    """Health and counters of one service instance (published ~1 Hz)."""

    SCHEMA = "bunny.ServiceStats"
    VERSION = (1, 0)

    service: Name
    instance: Name
    stamp_ns: StampNs
    uptime_s: float = Field(ge=0)
    state: Literal["starting", "running", "degraded", "stopping"]
    counters: dict[Name, Annotated[int, Field(ge=0)]] = Field(default_factory=dict)
    gauges: dict[Name, float] = Field(default_factory=dict)
    loops: dict[Name, LoopStats] = Field(default_factory=dict)


MESSAGE_TYPES: tuple[type[Message], ...] = (
    HandTrackingFrame,
    HandJointCommand,
    ArmJointCommand,
    HapticCommand,
    JointState,
    TactileFrame,
    CameraFrame,
    EpisodeRequest,
    EpisodeStatus,
    ArmInitRequest,
    ClutchRequest,
    SourceRequest,
    ControlSource,
    PolicyTarget,
    ResetRequest,
    SceneState,
    EmergencyStopRequest,
    ReleaseRequest,
    EmergencyStop,
    CalibrateRequest,
    CommandReply,
    ServiceStats,
)
