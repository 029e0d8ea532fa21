"""The robot's latest messages -> a policy's observation, and its action -> per-side joint targets (pure).

Every feature is matched to the robot by its element names (``bunny.features``), or, where a
policy gives none, by its size in the export's order. A name the robot lacks, or a size that does
not fit, is a ``PolicyError`` naming what the robot has, before anything runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bunny import features as F
from bunny.messages import SIDES, CameraFrame, JointState, SceneState, Side, TactileFrame
from bunny.robots.robotfile import Robot

from .policy import Feature, Policy, PolicyError


@dataclass
class Latest:
    """The newest of each message the observation needs (None: not received yet)."""

    states: dict[Side, JointState] = field(default_factory=dict)
    tactile: dict[Side, TactileFrame] = field(default_factory=dict)
    cameras: dict[str, CameraFrame] = field(default_factory=dict)
    scene: SceneState | None = None


def _state_names(robot: Robot, side: Side) -> list[str]:
    return F.side_names(side, [*robot.arm[side].joint_names, *robot.hands[side].full_joint_names])


def _action_names(robot: Robot, side: Side) -> list[str]:
    return F.side_names(side, [*robot.arm[side].joint_names, *robot.hands[side].joint_names])


def _names(feature: Feature, robot_names: list[str], what: str) -> list[str]:
    if feature.names is not None:
        unknown = [n for n in feature.names if n not in robot_names]
        if unknown:
            raise PolicyError(f"the policy's {feature.key} names {', '.join(unknown[:5])}"
                              f"{' ...' if len(unknown) > 5 else ''}, which the robot has not; its {what} are "
                              f"{', '.join(robot_names)}")
        return list(feature.names)
    if int(np.prod(feature.shape)) != len(robot_names):
        raise PolicyError(f"the policy's {feature.key} has {int(np.prod(feature.shape))} values and no names; the "
                          f"robot's {what} are {len(robot_names)}: {', '.join(robot_names)}")
    return robot_names


@dataclass
class ObservationMap:
    """Where each element of each input comes from, and where each action element goes."""

    robot: Robot
    state: list[tuple[Side, str, int]] | None = None  # (side, "arm" | "hand" | "tactile", index)
    tactile: list[tuple[Side, int]] | None = None
    objects: list[str] | None = None
    object_columns: list[int] = field(default_factory=list)  # the feature's columns of the objects' poses
    cameras: dict[str, tuple[str, tuple[int, int]]] = field(default_factory=dict)  # key -> (camera, (H, W))
    action_index: dict[Side, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # arm, hand columns

    @classmethod
    def build(cls, policy: Policy, robot: Robot) -> ObservationMap:
        m = cls(robot)
        for key, feature in policy.inputs.items():
            if key == F.STATE:
                sensors = [f"{s}/{n}" for s in SIDES for n in robot.spec.hands[s].sensor_names]
                names = [n for s in SIDES for n in _state_names(robot, s)]
                m.state = []
                # the joints, and the touch sensors where the export appended them (--tactile-in-state)
                known = names + [n for n in sensors if n not in names] if feature.names is not None else names
                for n in _names(feature, known, "state's joints"):
                    side, name = n.split("/", 1)
                    arm = robot.arm[side].joint_names  # type: ignore[index]
                    hand = robot.hands[side].full_joint_names  # type: ignore[index]
                    part = "arm" if name in arm else "hand" if name in hand else "tactile"
                    table = {"arm": arm, "hand": hand, "tactile": robot.spec.hands[side].sensor_names}[part]  # type: ignore[index]
                    m.state.append((side, part, list(table).index(name)))  # type: ignore[arg-type]
            elif key == F.TACTILE:
                names = [f"{s}/{n}" for s in SIDES for n in robot.spec.hands[s].sensor_names]
                m.tactile = [(n.split("/", 1)[0], robot.spec.hands[n.split("/", 1)[0]].sensor_names.index(  # type: ignore[misc, index]
                    n.split("/", 1)[1])) for n in _names(feature, names, "touch sensors")]
            elif key == F.ENVIRONMENT:
                if feature.names is None:
                    raise PolicyError(f"the policy's {key} has no names: which objects it holds is unknown")
                try:
                    m.objects, m.object_columns = F.environment_columns(feature.names)
                except ValueError as exc:
                    raise PolicyError(f"the policy's {key}: {exc}") from None
            elif key.startswith(F.IMAGE_PREFIX):
                shape = feature.shape
                hw = shape[:2] if shape[-1] == 3 else shape[1:]  # HWC, or CHW as LeRobot declares images
                if len(shape) != 3 or 3 not in (shape[0], shape[-1]):
                    raise PolicyError(f"the policy's {key} has shape {shape}: an RGB image is (3, H, W) or (H, W, 3)")
                m.cameras[key] = (key.removeprefix(F.IMAGE_PREFIX), (int(hw[0]), int(hw[1])))
            else:
                raise PolicyError(f"the policy needs {key!r}, which policy-runner does not provide (it provides "
                                  f"{F.STATE}, {F.TACTILE}, {F.ENVIRONMENT}, {F.IMAGE_PREFIX}<camera>)")
        names = [n for s in SIDES for n in _action_names(robot, s)]
        action = _names(policy.action, names, "commanded joints (arm, then the hand's actuated ones)")
        for side in SIDES:
            arm_names = F.side_names(side, robot.arm[side].joint_names)
            hand_names = F.side_names(side, robot.hands[side].joint_names)
            present = [n for n in (*arm_names, *hand_names) if n in action]
            if not present:
                continue
            if len(present) != len(arm_names) + len(hand_names):
                missing = [n for n in (*arm_names, *hand_names) if n not in action]
                raise PolicyError(f"the policy's action drives part of the {side} side only: it lacks "
                                  f"{', '.join(missing)}")
            m.action_index[side] = (np.array([action.index(n) for n in arm_names]),
                                    np.array([action.index(n) for n in hand_names]))
        if not m.action_index:
            raise PolicyError("the policy's action drives no joint of the robot")
        return m

    def missing(self, latest: Latest) -> str | None:
        """What the observation still lacks (None: complete)."""
        if self.state is not None and (need := {s for s, _, _ in self.state} - set(latest.states)):
            return f"joint state {', '.join(sorted(need))}"
        if self.state is not None and (need := {s for s, p, _ in self.state if p == "tactile"} - set(latest.tactile)):
            return f"tactile {', '.join(sorted(need))}"
        if self.tactile is not None and (need := {s for s, _ in self.tactile} - set(latest.tactile)):
            return f"tactile {', '.join(sorted(need))}"
        if self.objects is not None and latest.scene is None:
            return "the sim's scene state"
        if cams := {c for c, _ in self.cameras.values()} - set(latest.cameras):
            return f"camera {', '.join(sorted(cams))}"
        return None

    def observation(self, latest: Latest) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        if self.state is not None:
            obs[F.STATE] = np.array([self._state_value(latest, s, p, i) for s, p, i in self.state], np.float32)
        if self.tactile is not None:
            obs[F.TACTILE] = np.array([latest.tactile[s].fsr_counts[i] for s, i in self.tactile], np.float32)
        if self.objects is not None and latest.scene is not None:
            obs[F.ENVIRONMENT] = F.environment_values(latest.scene, self.objects)[self.object_columns].astype(
                np.float32)
        for key, (camera, (h, w)) in self.cameras.items():
            obs[key] = F.rgb(latest.cameras[camera].data, (w, h))
        return obs

    @staticmethod
    def _state_value(latest: Latest, side: Side, part: str, i: int) -> float:
        if part == "tactile":
            return float(latest.tactile[side].fsr_counts[i])
        state = latest.states[side]
        return float((state.arm_q_rad if part == "arm" else state.hand_q_rad)[i])

    def targets(self, action: np.ndarray) -> dict[Side, tuple[np.ndarray, np.ndarray]]:
        """Per driven side: (arm q, hand q_active) from one action vector."""
        return {s: (action[a].astype(float), action[h].astype(float)) for s, (a, h) in self.action_index.items()}
