"""Episodes as the recorder writes them, with known signals (for the export and policy tests)."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from bunny import keys
from bunny.messages import (
    ArmJointCommand,
    BodyPose,
    CameraFrame,
    HandJointCommand,
    JointState,
    SceneState,
    TactileFrame,
)
from bunny_services.recorder.writer import EpisodeWriter, Item, WriterSettings

T0_NS = 1_700_000_000_000_000_000
W, H = 64, 48


def q0_of(t_s: float, episode: int) -> float:
    """Left joint1's known course: a slow sine, its phase per episode."""
    return 0.5 * np.sin(2 * np.pi * 0.5 * t_s + episode)


def picture(j: int) -> np.ndarray:
    """Camera frame j: a horizontal ramp whose brightness steps with j (what the video must keep)."""
    x = np.linspace(0, 60, W)[None, :, None]
    return np.broadcast_to(x + 3 * j, (H, W, 3)).astype(np.uint8)  # j <= 61 here: never clipped


def jpeg(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def toy_pose(t_s: float) -> np.ndarray:
    """The sim's toy: sliding along +x at 5 cm/s and turning about z at 0.2 rad/s."""
    T = rot_z4(0.2 * t_s)
    T[:3, 3] = [0.4 + 0.05 * t_s, 0.0, 0.8]
    return T


def rot_z4(angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    return T


def record(path: Path, episode: int, *, duration_s: float = 2.0, task: str = "pick-place",
           success: bool = True, hole_s: tuple[float, float] | None = None, camera: bool = True,
           right_turn_rad: float = 0.0) -> Path:
    """An episode as the recorder writes it: joint states, applied commands and left tactile at 100 Hz,
    the sim's scene at 50 Hz, a 30 Hz camera. ``hole_s``: the joint states stop from ``hole_s[0]`` for
    ``hole_s[1]`` seconds. ``right_turn_rad``: the right joint5 turns by this much over the episode."""
    w = EpisodeWriter(path, WriterSettings(min_free_disk_bytes=0, foxglove=False, queue_max_messages=100_000))
    w.start({"episode": {"task": task}})
    for i in range(int(duration_s * 100) + 1):
        t_ns = T0_NS + i * 10_000_000
        t_s = i * 0.01
        for side in ("left", "right"):
            q = np.zeros(7)
            q[0] = q0_of(t_s, episode) if side == "left" else -0.2
            if side == "right":
                q[4] = right_turn_rad * t_s / duration_s
            if not (hole_s and hole_s[0] <= t_s < hole_s[0] + hole_s[1]):
                w.submit(Item(keys.JOINT_STATE(side=side).key, JointState(
                    side=side, stamp_ns=t_ns, seq=i, arm_q_rad=q, arm_dq_rad_s=np.zeros(7),
                    arm_effort_nm=np.zeros(7), hand_q_rad=np.full(10, 0.2), hand_dq_rad_s=np.zeros(10),
                    hand_effort=np.zeros(10)), None, t_ns))
            w.submit(Item(keys.APPLIED_ARM(side=side).key, ArmJointCommand(side=side, stamp_ns=t_ns, q_rad=q + 0.1),
                          None, t_ns))
            w.submit(Item(keys.APPLIED_HAND(side=side).key, HandJointCommand(
                side=side, stamp_ns=t_ns, q_active_rad=np.full(6, 0.3), q_full_rad=np.full(10, 0.3)), None, t_ns))
        force = np.zeros(30, np.uint16)
        force[0] = 1000 * t_s
        w.submit(Item(keys.TACTILE(side="left").key, TactileFrame(side="left", stamp_ns=t_ns, seq=i, fsr_counts=force),
                      None, t_ns))
        if i % 2 == 0:
            w.submit(Item(keys.SIM_SCENE.key, SceneState(stamp_ns=t_ns, seq=i // 2, sim_time_s=t_s, bodies=[
                BodyPose(name="toy", T_world_body=toy_pose(t_s)), BodyPose(name="left_ee", T_world_body=np.eye(4))]),
                None, t_ns))
    for j in range(int(duration_s * 30) + 1 if camera else 0):
        t_ns = T0_NS + j * 33_333_333
        w.submit(Item(keys.CAMERA(name="front").key, CameraFrame(
            camera="front", stamp_ns=t_ns, seq=j, encoding="png", width_px=W, height_px=H, data=jpeg(picture(j))),
            None, t_ns))
    w.finish({"episode_result": {"success": json.dumps(success)}})
    return path


#: The Python of a venv with the real lerobot (its torch pins are not the project's): ``.ci/run`` makes it.
LEROBOT_PYTHON = Path(os.environ.get("BUNNY_LEROBOT_PYTHON",
                                     Path(__file__).parents[1] / ".venv-lerobot" / "bin" / "python"))
