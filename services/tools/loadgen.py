"""The full system's message mix at a chosen multiple of its nominal rates (load tests, benchmarks).

Nominal rates (schemas/README.md): hand frames 90 Hz; hand and arm commands 90 Hz per side;
joint states, applied arm and hand commands, tactile and haptic commands 100 Hz per side;
cameras 30 Hz x 2 (optional). Every stream carries a contiguous sequence number from 0
(``seq``, or ``source_seq`` for commands), so a recording can be checked message by message.
"""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bunny import keys
from bunny.bus import DATA, Bus, Qos
from bunny.keys import Topic
from bunny.messages import (
    SIDES,
    ArmJointCommand,
    BodyPose,
    CameraFrame,
    HandJointCommand,
    HandPose,
    HandTrackingFrame,
    HapticCommand,
    JointState,
    Message,
    SceneState,
    ServiceStats,
    TactileFrame,
)
from bunny.stat_names import BusCounter, per_key


@dataclass(frozen=True)
class Stream:
    topic: Topic[Any]
    rate_hz: float
    make: Callable[..., Message]  # (seq, now_ns) -> message (lambdas bind their side by default arguments)

    @property
    def key(self) -> str:
        return self.topic.key

    @property
    def cls(self) -> type[Message]:
        return self.topic.type

    @property
    def qos(self) -> Qos:
        return self.topic.qos


def _hand_pose(t: float) -> HandPose:
    T = np.eye(4)
    T[:3, 3] = (0.4 + 0.05 * np.sin(t), 0.2, 0.3)
    joints = np.tile(np.eye(4), (27, 1, 1))
    joints[:, 2, 3] = np.linspace(0.0, 0.18, 27)
    return HandPose(tracked=True, T_world_wrist=T, T_avp_wrist=np.eye(4), T_wrist_joints=joints)


def test_jpeg(width: int = 320, height: int = 240) -> bytes:
    from PIL import Image

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=80)
    return buf.getvalue()


def _scene(seq: int, now_ns: int) -> SceneState:
    """The simulation's objects where they stand, the toy sliding a little (its 50 Hz ground truth)."""
    from bunny.frames import quat_to_matrix
    from bunny.workcell import object_poses

    bodies = []
    for name, (pos, quat) in object_poses(None).items():
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quat_to_matrix(tuple(quat)), pos
        if name == "toy":
            T[1, 3] += 0.05 * np.sin(seq / 50)
        bodies.append(BodyPose(name=name, T_world_body=T))
    return SceneState(stamp_ns=now_ns, seq=seq, sim_time_s=seq / 50, bodies=bodies)


def nominal_streams(cameras: bool = True, jpeg: bytes | None = None) -> list[Stream]:
    streams = [Stream(keys.HAND_FRAMES, 90.0, lambda s, now: HandTrackingFrame(
        seq=s, capture_stamp_ns=now, receive_stamp_ns=now, left=_hand_pose(now * 1e-9),
        right=_hand_pose(now * 1e-9 + 1), T_world_head=np.eye(4), T_avp_head=np.eye(4)))]
    for side in SIDES:
        q7 = np.linspace(-0.5, 0.5, 7)
        streams += [
            Stream(keys.HAND_COMMAND(side=side), 90.0, lambda s, now, side=side: HandJointCommand(
                side=side, stamp_ns=now, source_seq=s, q_active_rad=np.full(6, 0.3), q_full_rad=np.full(10, 0.3))),
            Stream(keys.ARM_COMMAND(side=side), 90.0, lambda s, now, side=side, q7=q7: ArmJointCommand(
                side=side, stamp_ns=now, source_seq=s, q_rad=q7 + 0.01 * np.sin(now * 1e-9))),
            Stream(keys.JOINT_STATE(side=side), 100.0, lambda s, now, side=side, q7=q7: JointState(
                side=side, stamp_ns=now, seq=s, arm_q_rad=q7 + 0.01 * np.sin(now * 1e-9), arm_dq_rad_s=np.zeros(7),
                arm_effort_nm=np.zeros(7), hand_q_rad=np.full(10, 0.3), hand_dq_rad_s=np.zeros(10),
                hand_effort=np.zeros(10))),
            Stream(keys.APPLIED_ARM(side=side), 100.0, lambda s, now, side=side, q7=q7: ArmJointCommand(
                side=side, stamp_ns=now, source_seq=s, q_rad=q7)),
            Stream(keys.APPLIED_HAND(side=side), 100.0, lambda s, now, side=side: HandJointCommand(
                side=side, stamp_ns=now, source_seq=s, q_active_rad=np.full(6, 0.3), q_full_rad=np.full(10, 0.3))),
            Stream(keys.TACTILE(side=side), 100.0, lambda s, now, side=side: TactileFrame(
                side=side, stamp_ns=now, seq=s, fsr_counts=np.full(30, s % 4096, dtype=np.uint16))),
            Stream(keys.HAPTIC_COMMAND(side=side), 100.0, lambda s, now, side=side: HapticCommand(
                side=side, stamp_ns=now, source_seq=s, pwm=np.full(5, s % 256, dtype=np.uint8))),
        ]
    streams.append(Stream(keys.SIM_SCENE, 50.0, _scene))
    if cameras:
        data = jpeg if jpeg is not None else test_jpeg()
        for name in ("front", "top"):
            streams.append(Stream(keys.CAMERA(name=name), 30.0, lambda s, now, name=name: CameraFrame(
                camera=name, stamp_ns=now, seq=s, encoding="jpeg", width_px=320, height_px=240, data=data)))
    return streams


def stats_of(streams: list[Stream], service: str = "loadgen", instance: str = "load") -> Stream:
    """The mix's own stats (1 Hz), counting what it sends per key as every service's do: how a
    reader of the stats (the live view) learns which streams exist."""
    def make(s: int, now: int) -> ServiceStats:
        return ServiceStats(service=service, instance=instance, stamp_ns=now, uptime_s=float(s), state="running",
                            counters={per_key(BusCounter.SENT, st.key): int(s * st.rate_hz) for st in streams})
    return Stream(keys.STATS(service=service, instance=instance), 1.0, make)


def sequence_of(msg: Message) -> int:
    seq = getattr(msg, "seq", None)
    return int(seq) if seq is not None else int(msg.source_seq)  # type: ignore[attr-defined]


def publish_mix(bus: Bus, streams: list[Stream], *, scale: float, duration_s: float,
                stop: threading.Event | None = None, qos: Qos | None = DATA) -> dict[str, int]:
    """Publish every stream at ``scale`` x its rate for ``duration_s``; returns messages sent per key.

    ``qos``: one QoS for every stream (default DATA: blocking, so the transport never drops and
    a load test measures the recorder); None keeps each stream's system QoS (commands CONTROL,
    whose congestion control DROPs under load by design).

    Deadlines are absolute per stream (no drift); a late tick sends what is due, so counts match
    the rates even on a loaded machine.
    """
    stop = stop or threading.Event()
    pubs = [bus.publisher(s.topic, qos=qos or s.qos) for s in streams]
    sent = [0] * len(streams)
    periods = [1.0 / (s.rate_hz * scale) for s in streams]
    t0 = time.monotonic()
    t_end = t0 + duration_s
    while not stop.is_set():
        now = time.monotonic()
        if now >= t_end:
            break
        now_ns = time.time_ns()
        for i, (s, pub) in enumerate(zip(streams, pubs, strict=True)):
            due = int((now - t0) / periods[i]) + 1
            while sent[i] < due:
                pub.put(s.make(sent[i], now_ns))
                sent[i] += 1
        stop.wait(0.002)
    return {s.key: n for s, n in zip(streams, sent, strict=True)}
