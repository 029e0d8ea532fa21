"""World kinematics of a robot file's arm and hand: Pinocchio on their URDFs, the hand at its mount on
the flange, the arm's base link at its placement.

Frames are named as the simulation's scene names them (:mod:`bunny.robots.mjscene`, less the side
prefix): arm links as the arm URDF names them, hand links ``hand_<link>`` (an arm and a hand URDF
may share link names). Joints in the robot file's orders: the arm's wire order, the hand's full
state (every movable joint, URDF order).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from bunny.messages import Side

from .robotfile import HAND_PREFIX, Robot
from .spheres import Sphere

#: How close to vertical (in the world) a first joint's axis must be for its link to count as fixed-height.
VERTICAL_COS = 1 - 1e-6
_JOINT_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}


def joint_axis(model: pin.Model, jid: int) -> tuple[float, float, float] | None:
    """A revolute joint's axis in its own frame (any direction a URDF gives); None for another kind."""
    kind = model.joints[jid].shortname()
    if kind in _JOINT_AXES:
        return _JOINT_AXES[kind]
    if kind == "JointModelRevoluteUnaligned":
        a = model.joints[jid].extract().axis
        return (float(a[0]), float(a[1]), float(a[2]))
    return None


def T_world_root(robot: Robot, side: Side, arm_model: pin.Model) -> np.ndarray:
    """Pinocchio's universe (the arm URDF's root) in the world: the placement puts the arm's base
    link there. Raises ValueError if a joint moves the base link."""
    arm = robot.arm[side]
    base = arm_model.frames[arm_model.getFrameId(arm.base_link)]
    if base.parentJoint != 0:
        raise ValueError(f"the arm's base link {arm.base_link} moves (a joint above it)")
    return np.asarray(robot.spec.placement[side].matrix() @ np.linalg.inv(base.placement.homogeneous))


def fixed_height_links(robot: Robot, side: Side) -> tuple[str, ...]:
    """Arm links that only turn about the vertical on the pedestal: the base's body, and the first
    joint's when its axis is vertical in the world. They stand next to the other arm's on the
    pedestal: the world and other-arm checks leave them out (as the project robot's link_base, link1)."""
    arm = robot.arm[side]
    tree = arm.urdf.moving_bodies(arm.base_link)
    fixed = [link for link, (body, _) in tree.items() if body == arm.base_link]
    model = pin.buildModelFromXML(arm.urdf.text)
    data = model.createData()
    q0 = pin.neutral(model)
    pin.computeJointJacobians(model, data, q0)
    first = model.getJointId(arm.joint_names[0])
    axis_root = pin.getJointJacobian(model, data, first, pin.ReferenceFrame.WORLD)[3:, model.joints[first].idx_v]
    if abs((T_world_root(robot, side, model)[:3, :3] @ axis_root)[2]) > VERTICAL_COS:
        first_body = tree[arm.urdf.joint(arm.joint_names[0]).child][0]
        fixed += [link for link, (body, _) in tree.items() if body == first_body]
    return tuple(fixed)


class ArmHandChain:
    """One side's arm + hand of a robot file."""

    def __init__(self, robot: Robot, side: Side) -> None:
        arm, hand, spec = robot.arm[side], robot.hands[side], robot.spec
        self._robot, self._side = robot, side
        self.arm_model, self.hand_model = pin.buildModelFromXML(arm.urdf.text), pin.buildModelFromXML(hand.urdf.text)
        self.arm_data, self.hand_data = self.arm_model.createData(), self.hand_model.createData()
        below_arm, below_hand = arm.urdf.below(arm.base_link), hand.urdf.below(hand.base_link)
        self._arm_frames = {link: self.arm_model.getFrameId(link) for link in arm.urdf.links if link in below_arm}
        self._hand_frames = {HAND_PREFIX + link: self.hand_model.getFrameId(link)
                             for link in hand.urdf.links if link in below_hand}
        #: Every frame: the arm's links, then the hand's.
        self.frames: tuple[str, ...] = (*self._arm_frames, *self._hand_frames)
        #: The frame of each touch sensor, wire order (the fingertips where the hand has none).
        self.sensor_frames: tuple[str, ...] = tuple(HAND_PREFIX + link for _, link in spec.hands[side].sensor_links)
        self._arm_idx = np.array([self.arm_model.idx_qs[self.arm_model.getJointId(n)] for n in arm.joint_names])
        self._hand_idx = np.array([self.hand_model.idx_qs[self.hand_model.getJointId(n)]
                                   for n in hand.full_joint_names])
        self.n_arm, self.n_hand = len(self._arm_idx), len(self._hand_idx)
        self._T_world_root = T_world_root(robot, side, self.arm_model)
        self._flange = self.arm_model.getFrameId(spec.arm.flange_link)
        self._T_flange_base = spec.mount[side].matrix()
        self._hand_base = self.hand_model.getFrameId(hand.base_link)

    def spheres(self) -> tuple[list[tuple[str, Sphere]], list[tuple[str, Sphere]]]:
        """(the arm's, the hand's) collision spheres fitted to the URDFs (:mod:`bunny.robots.spheregen`,
        cached), each with the frame it is on (the arm's only on the chain's links)."""
        from .spheregen import fit_part_cached, fit_settings

        settings = fit_settings(self._robot)
        arm = [(s.link, s) for s in fit_part_cached(self._robot.arm[self._side], settings)[0]
               if s.link in self._arm_frames]
        hand = [(HAND_PREFIX + s.link, s) for s in fit_part_cached(self._robot.hands[self._side], settings)[0]]
        return arm, hand

    def world(self, arm_q_rad: np.ndarray, hand_q_rad: np.ndarray, names: tuple[str, ...]) -> list[np.ndarray]:
        """World poses (4, 4) of the named frames."""
        qa, qh = pin.neutral(self.arm_model), pin.neutral(self.hand_model)
        qa[self._arm_idx], qh[self._hand_idx] = arm_q_rad, hand_q_rad
        pin.framesForwardKinematics(self.arm_model, self.arm_data, qa)
        pin.framesForwardKinematics(self.hand_model, self.hand_data, qh)
        T_world_hand_root = (self._T_world_root @ self.arm_data.oMf[self._flange].homogeneous @ self._T_flange_base
                             @ np.linalg.inv(self.hand_data.oMf[self._hand_base].homogeneous))
        out = []
        for name in names:
            if name in self._arm_frames:
                out.append(self._T_world_root @ self.arm_data.oMf[self._arm_frames[name]].homogeneous)
            else:
                out.append(T_world_hand_root @ self.hand_data.oMf[self._hand_frames[name]].homogeneous)
        return out
