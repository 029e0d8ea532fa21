"""The robot's clearance at measured joint positions: how close its collision spheres come to one
another, to the other arm and to the table, pedestal and floor.

A referee (``bunny eval`` reads it for both systems alike): it measures the robot as described,
every sphere of ``spheres.yaml`` at its own radius on the fingers' measured joints, pairs by
:func:`~bunny.robots.spheres.collision_pairs` less those within the hand (fingers meet to grasp)
and those the structure holds together (``STRUCTURAL_PAIR_M``). It is not arm-control's planning
model, which thins and inflates the finger spheres and holds the fingers open; on 200 random
configurations the two agree to -8...+5 mm (median 0: the finger spheres' inflation).

    clearance = Clearance()
    c = clearance.measure({"left": (arm_q, hand_q), "right": (arm_q, hand_q)})   # ClearanceResult
    c.min_m
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from bunny.messages import SIDES, Side

from . import load_pinocchio
from .description import (
    ARM_JOINT_NAMES,
    BIMANUAL_BASE_POS_M,
    FIXED_HEIGHT_LINKS,
    FLOOR_Z_M,
    HAND_JOINT_NAMES,
    PEDESTAL_GEOM,
    TABLE_GEOM,
)
from .robotfile import HAND_PREFIX, Part, Robot, UrdfJoint
from .spheres import STRUCTURAL_PAIR_M, collision_pairs, load_spheres, pairs_by_link

#: Joint-range samples that decide it (seeded: the same pairs every run).
STRUCTURE_SAMPLES = 600

#: (arm q, hand q) in the robot's orders (the project's: ARM_JOINT_NAMES and HAND_JOINT_NAMES), radians.
ArmHandQ = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class ClearanceResult:
    """Least surface distances [m]; negative where spheres overlap. NaN in, NaN out."""

    self_m: float  # within one arm and its hand (either side), the hand's own parts apart
    between_arms_m: float  # one arm or hand against the other
    env_m: float  # to the table, the pedestal and the floor

    @property
    def min_m(self) -> float:
        return min(self.self_m, self.between_arms_m, self.env_m)


class _Spheres:
    """One arm and hand's spheres, pairs and limits (q_lo, q_hi: arm then hand joints)."""

    n_arm: int
    q_lo: np.ndarray
    q_hi: np.ndarray
    radius_m: np.ndarray
    moving: np.ndarray
    pairs: np.ndarray

    def centers_world(self, arm_q_rad: np.ndarray, hand_q_rad: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _apart_somewhere(self, pairs: np.ndarray) -> np.ndarray:
        """True for pairs that separate beyond STRUCTURAL_PAIR_M somewhere in the joint range."""
        rng = np.random.default_rng(7)
        lo, hi = np.maximum(self.q_lo, -np.pi), np.minimum(self.q_hi, np.pi)
        d_max = np.full(len(pairs), -np.inf)
        for q in rng.uniform(lo, hi, (STRUCTURE_SAMPLES, len(lo))):
            c = self.centers_world(q[:self.n_arm], q[self.n_arm:])
            d = np.linalg.norm(c[pairs[:, 0]] - c[pairs[:, 1]], axis=1)
            d_max = np.maximum(d_max, d - self.radius_m[pairs[:, 0]] - self.radius_m[pairs[:, 1]])
        return d_max >= STRUCTURAL_PAIR_M



class _Side(_Spheres):
    """The project's arm and hand: its spheres in world coordinates at (arm q, hand q)."""

    def __init__(self, side: Side) -> None:
        self.model = load_pinocchio("arm_hand", side)
        self.data = self.model.createData()
        names = (*ARM_JOINT_NAMES, *HAND_JOINT_NAMES)
        joints = [self.model.joints[self.model.getJointId(n)] for n in names]
        if self.model.nq != len(names):
            raise ValueError(f"the {side} arm and hand have {self.model.nq} coordinates, not {len(names)}")
        self.idx_q = np.array([j.idx_q for j in joints])
        self.n_arm = len(ARM_JOINT_NAMES)
        self.q_lo = np.array([self.model.lowerPositionLimit[j.idx_q] for j in joints])
        self.q_hi = np.array([self.model.upperPositionLimit[j.idx_q] for j in joints])
        spheres = load_spheres("arm_hand", side)
        self.frames = sorted({self.model.getFrameId(s.link) for s in spheres})
        self.frame_of = np.array([self.frames.index(self.model.getFrameId(s.link)) for s in spheres])
        self.center_link_m = np.array([s.center_m for s in spheres])
        self.radius_m = np.array([s.radius_m for s in spheres])
        self.moving = np.array([s.link not in FIXED_HEIGHT_LINKS for s in spheres])
        self.p_world_base = np.asarray(BIMANUAL_BASE_POS_M[side])
        hand = {s.link for s in load_spheres("hand", side)}
        pairs = np.array([(i, j) for i, j in collision_pairs(spheres, "arm_hand")
                          if not (spheres[i].link in hand and spheres[j].link in hand)],  # a grasp: fingers meet
                         dtype=np.int64).reshape(-1, 2)
        self.pairs = pairs[self._apart_somewhere(pairs)]

    def centers_world(self, arm_q_rad: np.ndarray, hand_q_rad: np.ndarray) -> np.ndarray:
        """(n, 3) sphere centres in the world frame."""
        q = np.zeros(self.model.nq)
        q[self.idx_q] = np.concatenate([np.asarray(arm_q_rad, float), np.asarray(hand_q_rad, float)])
        pin.framesForwardKinematics(self.model, self.data, q)
        R = np.array([self.data.oMf[f].rotation for f in self.frames])[self.frame_of]
        p = np.array([self.data.oMf[f].translation for f in self.frames])[self.frame_of]
        return np.einsum("nij,nj->ni", R, self.center_link_m) + p + self.p_world_base


class _FileSide(_Spheres):
    """One arm and hand of a robot file: the spheres fitted to its URDFs (the hand's on its measured
    joints), the adjacency rule from the URDFs' trees (the hand's base on the flange's body), the
    hand's own parts apart and the structural pairs dropped as for the project's robot."""

    def __init__(self, robot: Robot, side: Side) -> None:
        from .chain import ArmHandChain, fixed_height_links

        arm, hand, spec = robot.arm[side], robot.hands[side], robot.spec
        self.chain = ArmHandChain(robot, side)
        spheres, hand_spheres = self.chain.spheres()
        links = [link for link, _ in spheres + hand_spheres]
        self.frames_named = tuple(dict.fromkeys(links))
        self.frame_of = np.array([self.frames_named.index(link) for link in links])
        self.center_link_m = np.array([s.center_m for _, s in spheres + hand_spheres])
        self.radius_m = np.array([s.radius_m for _, s in spheres + hand_spheres])
        fixed = set(fixed_height_links(robot, side))
        self.moving = np.array([link not in fixed for link in links])
        arm_tree = arm.urdf.moving_bodies(arm.base_link)
        flange = arm_tree[spec.arm.flange_link]
        tree = dict(arm_tree)
        for link, (body, parent) in hand.urdf.moving_bodies(hand.base_link).items():
            tree[HAND_PREFIX + link] = flange if body == hand.base_link else (
                HAND_PREFIX + body, flange[0] if parent == hand.base_link else HAND_PREFIX + str(parent))
        on_hand = {link for link, _ in hand_spheres}
        pairs = np.array([(i, j) for i, j in pairs_by_link(links, tree)
                          if not (links[i] in on_hand and links[j] in on_hand)], dtype=np.int64).reshape(-1, 2)
        self.q_lo = np.r_[arm.lower_rad, [j.lower_rad for j in self._hand_limits(hand)]]
        self.q_hi = np.r_[arm.upper_rad, [j.upper_rad for j in self._hand_limits(hand)]]
        self.n_arm = len(arm.joints)
        self.pairs = pairs[self._apart_somewhere(pairs)]

    @staticmethod
    def _hand_limits(hand: Part) -> list[UrdfJoint]:
        return [hand.urdf.joint(n) for n in hand.full_joint_names]

    def centers_world(self, arm_q_rad: np.ndarray, hand_q_rad: np.ndarray) -> np.ndarray:
        T = np.array(self.chain.world(np.asarray(arm_q_rad, float), np.asarray(hand_q_rad, float), self.frames_named))
        R, p = T[self.frame_of, :3, :3], T[self.frame_of, :3, 3]
        return np.einsum("nij,nj->ni", R, self.center_link_m) + p


def box_sdf(c: np.ndarray, center: tuple[float, ...], half: tuple[float, ...]) -> np.ndarray:
    """Signed distance [m] of points ``c`` (..., 3) to an axis-aligned box (negative inside)."""
    d = np.abs(c - np.asarray(center)) - np.asarray(half)
    return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)


class Clearance:
    """The bimanual robot's clearance (both arms on their pedestal, the table in front).

    The spheres of the base and of link 1 (which turns about the vertical axis, so its height is
    fixed) stand on the pedestal next to the other arm's: they are left out of the environment
    check and of the pairs between arms, as the planners leave them out.
    """

    def __init__(self, robot: Robot | None = None) -> None:
        """``robot``: a robot file's (None, or the project's own: the hand-placed spheres)."""
        self._sides: dict[Side, _Spheres] = {s: _Side(s) if robot is None or robot.placed_spheres
                                             else _FileSide(robot, s) for s in SIDES}

    def measure(self, q_rad: Mapping[Side, ArmHandQ]) -> ClearanceResult:
        C = {s: self._sides[s].centers_world(*q_rad[s]) for s in SIDES}
        self_m = env_m = np.inf
        for s in SIDES:
            side, c = self._sides[s], C[s]
            i, j = side.pairs[:, 0], side.pairs[:, 1]
            d = np.linalg.norm(c[i] - c[j], axis=1) - side.radius_m[i] - side.radius_m[j]
            self_m = min(self_m, float(d.min()))
            cm, rm = c[side.moving], side.radius_m[side.moving]
            d_env = [box_sdf(cm, g.center_m, g.half_size_m) - rm for g in (TABLE_GEOM, PEDESTAL_GEOM)]
            env_m = min(env_m, *(float(x.min()) for x in d_env), float((cm[:, 2] - FLOOR_Z_M - rm).min()))
        left, right = self._sides["left"], self._sides["right"]
        cl, cr = C["left"][left.moving], C["right"][right.moving]
        d = np.linalg.norm(cl[:, None] - cr[None], axis=2) - left.radius_m[left.moving][:, None] \
            - right.radius_m[right.moving][None]
        between_m = float(d.min())
        if not all(np.all(np.isfinite(C[s])) for s in SIDES):  # min() drops NaN: say it
            return ClearanceResult(float("nan"), float("nan"), float("nan"))
        return ClearanceResult(self_m, between_m, env_m)
