"""One hand's touch -> glove layout: the robot file's haptics mapping, or the config's overrides.

Pure: from a config and a robot to the motor map and calibration groups, with index checks, so a
bad mapping is a clear error at start, not a wrong motor later.
"""

from __future__ import annotations

from dataclasses import dataclass

from bunny.messages import Side
from bunny.robots.robotfile import Robot, haptic_fingers
from bunny.service import ConfigError

from .calibration import FingerGroup
from .config import HapticsDriverConfig
from .processing import MotorMap


@dataclass(frozen=True)
class HandLayout:
    motors: MotorMap  # the glove's motors, board order
    groups: tuple[FingerGroup, ...]  # calibration groups
    n_joints: int  # JointState.hand_q_rad length (every movable hand joint)
    n_sensors: int  # TactileFrame.fsr_counts length

    @property
    def unfed(self) -> tuple[str, ...]:
        """Glove motors no sensor drives (fingers the robot hand lacks)."""
        return tuple(n for n, s in zip(self.motors.names, self.motors.sensors, strict=True) if not s)


def hand_layout(config: HapticsDriverConfig, robot: Robot, side: Side) -> HandLayout:
    """The layout of ``side``: config motors and groups where given, else the robot file's."""
    part, spec = robot.hands[side], robot.spec.hands[side]
    joints = part.full_joint_names
    n_sensors = len(spec.sensor_links)
    fingers = {f.finger: f for f in haptic_fingers(robot, side)}
    sensors = tuple(tuple(m.sensors) if m.sensors is not None else
                    (fingers[m.name].sensors if m.name in fingers else ()) for m in config.motors)
    try:
        motors = MotorMap(tuple(m.name for m in config.motors), sensors, reduce=config.processing.reduce,
                          n_sensors=n_sensors)
    except ValueError as exc:
        raise ConfigError(f"motors ({side} hand of {robot.name}, {n_sensors} sensors): {exc}") from None
    if config.calibration.groups is None:
        groups = tuple(FingerGroup(f.finger, f.joints, f.sensors) for f in fingers.values())
    else:
        unknown = sorted({j for g in config.calibration.groups for j in g.joints} - set(joints))
        if unknown:
            raise ConfigError(f"calibration.groups: unknown joints {unknown} of the {side} hand; valid: {list(joints)}")
        bad = sorted({s for g in config.calibration.groups for s in g.sensors if not 0 <= s < n_sensors})
        if bad:
            raise ConfigError(f"calibration.groups: sensors {bad} beyond the {side} hand's {n_sensors}")
        groups = tuple(FingerGroup(g.name, tuple(joints.index(j) for j in g.joints), tuple(g.sensors))
                       for g in config.calibration.groups)
    return HandLayout(motors, groups, len(joints), n_sensors)
