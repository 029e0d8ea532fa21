"""Symbolic (CasADi) forward kinematics, Jacobian and collision spheres of one xArm7 + hand.

``pinocchio.casadi`` is not in the ``pin`` wheels, so the chain is rebuilt here from the
Pinocchio model's joint placements: ``T_world_j = T_world_parent · M_j · Rz(q_j)`` (every xArm7
joint is a revolute about its local z). Tests check it against Pinocchio to 1e-9.

Frames:
- ``world``: the bimanual world (z up, +x towards the table); the arm base sits at
  ``BIMANUAL_BASE_POS_M[side]`` with identity rotation.
- ``ee``: the *operator-wrist-aligned* frame on the hand: origin at the hand base (= link7
  origin), x out of the palm (hand base +y), y = -(hand base x), z towards the fingers. Both
  hands use the same axes as the operator wrist frame of :mod:`bunny.frames`, so an IK target is
  simply a wrist pose.

The hand's finger joints are not arm-control's to move: finger spheres are taken at a nominal
(open) finger pose and treated as rigid on link7, optionally inflated (see ``HandSphereConfig``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np
import pinocchio as pin

from bunny.messages import Side
from bunny.robots import ARM_JOINT_NAMES, BIMANUAL_BASE_POS_M, load_pinocchio, load_spheres
from bunny.robots import R_HANDBASE_EE as _R_HANDBASE_EE
from bunny.robots.chain import T_world_root, fixed_height_links, joint_axis
from bunny.robots.description import FIXED_HEIGHT_LINKS
from bunny.robots.robotfile import Pose, Robot
from bunny.robots.spheres import moving_body_parents, pairs_by_link

#: Hand base frame -> operator-wrist-aligned ee frame (the common library's convention).
R_HANDBASE_EE = np.array(_R_HANDBASE_EE)


@dataclass(frozen=True)
class ArmSphere:
    """A collision sphere rigidly attached to the frame of arm joint ``joint`` (0 = base)."""

    link: str  # the link it came from (hand fingers keep their own link name)
    joint: int  # 0: base (fixed), 1..7: after joint1..joint7
    center_m: np.ndarray  # (3,) in that joint's frame
    radius_m: float
    body: str  # moving body for the adjacency rule (fingers count as link7)


@dataclass(frozen=True)
class ArmModel:
    """Numbers of one arm, extracted once from Pinocchio (no CasADi in here)."""

    side: Side
    joint_names: tuple[str, ...]
    q_min_rad: np.ndarray  # (7,)
    q_max_rad: np.ndarray  # (7,)
    v_limit_rad_s: np.ndarray  # (7,) the model's velocity limits
    M_parent_joint: tuple[np.ndarray, ...]  # 7 × (4, 4): joint placement in its parent joint frame
    T_world_base: np.ndarray  # (4, 4)
    T_j7_ee: np.ndarray  # (4, 4): ee frame in the joint7 frame
    spheres: tuple[ArmSphere, ...]
    self_pairs: tuple[tuple[int, int], ...]  # sphere index pairs checked within this arm
    #: Each joint's axis in its own frame (empty: every one about z, as the xArm7's).
    axes: tuple[tuple[float, float, float], ...] = ()
    #: Links that only turn about the vertical on the pedestal: left out of the world and other-arm checks.
    fixed_height_links: tuple[str, ...] = FIXED_HEIGHT_LINKS
    hand_body: str = "link7"  # the moving body that carries the hand (its spheres ride on the last joint)
    wrist_body: str = "link6"  # its parent
    #: link -> (its moving body, the parent moving body or None): the adjacency rule's tree.
    body_tree: Mapping[str, tuple[str, str | None]] = field(default_factory=lambda: moving_body_parents("arm_hand"))
    #: Coarse spheres per moving body for the optimiser (None: :data:`DEFAULT_COARSE_SPHERES`, the xArm7's).
    coarse_per_body: Mapping[str, int] | None = None

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)


def _se3(M: pin.SE3) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = M.rotation, M.translation
    return T


def _axis(model: pin.Model, jid: int, name: str) -> tuple[float, float, float]:
    axis = joint_axis(model, jid)
    if axis is None:
        raise ValueError(f"arm joint {name} is a {model.joints[jid].shortname()}: arm-control moves revolute "
                         "joints only")
    return axis


def robot_arm_model(robot: Robot, side: Side) -> ArmModel:
    """The arm (+ rigid hand envelope) of ``side`` of a robot file: the chain from its arm URDF (any
    joint axis, 6 or 7 joints), the ee frame from the flange, mount and the hand's operator frame, the
    collision spheres fitted to both URDFs (:mod:`bunny.robots.spheregen`, cached), the hand's rigid
    on the flange at its open pose, and the adjacency rule from the URDF's tree."""
    from bunny.robots.spheregen import fit_part_cached, fit_settings

    arm, hand, spec = robot.arm[side], robot.hands[side], robot.spec
    flange_link = spec.arm.flange_link
    model = pin.buildModelFromXML(arm.urdf.text)
    jids = [model.getJointId(n) for n in arm.joint_names]
    for k, jid in enumerate(jids):
        if model.parents[jid] != (0 if k == 0 else jids[k - 1]):
            raise ValueError(f"{arm.joint_names[k]} is not a child of the previous arm joint")
    axes = tuple(_axis(model, j, n) for j, n in zip(jids, arm.joint_names, strict=True))
    M = tuple(_se3(model.jointPlacements[j]) for j in jids)
    flange = model.frames[model.getFrameId(flange_link)]
    if flange.parentJoint != jids[-1]:
        raise ValueError(f"the flange {flange_link} does not hang on the last arm joint")
    T_last_base = _se3(flange.placement) @ spec.mount[side].matrix()
    T_base_ee = Pose(rpy_rad=spec.hands[side].operator_frame_rpy_rad).matrix()
    tree = arm.urdf.moving_bodies(arm.base_link)
    hand_body = tree[flange_link][0]
    wrist_body = tree[hand_body][1] or hand_body
    settings = fit_settings(robot)
    joint_of = {0: 0, **{jid: k + 1 for k, jid in enumerate(jids)}}
    spheres: list[ArmSphere] = []
    for s in fit_part_cached(arm, settings)[0]:
        if s.link not in tree:
            continue  # off the chain (its problems are bunny robots check's)
        frame = model.frames[model.getFrameId(s.link)]
        c = _se3(frame.placement) @ np.r_[s.center_m, 1.0]
        spheres.append(ArmSphere(s.link, joint_of[frame.parentJoint], c[:3], s.radius_m, tree[s.link][0]))
    # The hand at its open pose (joints at 0, inside their limits), rigid on the last joint.
    hmodel = pin.buildModelFromXML(hand.urdf.text)
    hdata = hmodel.createData()
    pin.framesForwardKinematics(hmodel, hdata, np.clip(pin.neutral(hmodel), hmodel.lowerPositionLimit,
                                                       hmodel.upperPositionLimit))
    T_last_root = T_last_base @ np.linalg.inv(hdata.oMf[hmodel.getFrameId(hand.base_link)].homogeneous)
    for s in fit_part_cached(hand, settings)[0]:
        c = T_last_root @ hdata.oMf[hmodel.getFrameId(s.link)].homogeneous @ np.r_[s.center_m, 1.0]
        spheres.append(ArmSphere(s.link, len(jids), c[:3], s.radius_m, hand_body))
    T_world_base = T_world_root(robot, side, model)
    fixed = fixed_height_links(robot, side)
    body_tree = {**tree, **{link: tree[hand_body] for link in hand.urdf.links}}
    pairs = pairs_by_link([s.body for s in spheres], body_tree)
    q_min, q_max = arm.lower_rad, arm.upper_rad
    v_lim = np.array([j.velocity_rad_s for j in arm.joints])
    return ArmModel(side, arm.joint_names, q_min, q_max, v_lim, M, T_world_base, T_last_base @ T_base_ee,
                    tuple(spheres), tuple(pairs), axes=axes, fixed_height_links=tuple(fixed), hand_body=hand_body,
                    wrist_body=wrist_body, body_tree=body_tree,
                    coarse_per_body={b: COARSE_HAND_SPHERES if b == hand_body else COARSE_LINK_SPHERES
                                     for b in {s.body for s in spheres}})


def load_arm_model(side: Side, *, robot: Robot | None = None, finger_stride: int = 2, finger_inflate_m: float = 0.005,
                   palm_spheres: bool = True, finger_spheres: bool = True) -> ArmModel:
    """The arm (+ rigid hand envelope) of ``side``, joints mapped by name from Pinocchio: the
    project's xArm7 + Ability (``robot`` None, or builtin arm and hands: the hand-placed spheres),
    else (or when its robot file asks for fitted spheres) :func:`robot_arm_model`.

    ``finger_stride``: keep every n-th finger sphere (plus the tip), inflated by ``finger_inflate_m``
    so the kept ones still cover the finger capsule.
    """
    if robot is not None and not _is_project_robot(robot):
        return robot_arm_model(robot, side)
    model = load_pinocchio("arm_hand", side)
    data = model.createData()
    jids = [model.getJointId(n) for n in ARM_JOINT_NAMES]
    for k, jid in enumerate(jids):
        if jid >= model.njoints:
            raise ValueError(f"joint {ARM_JOINT_NAMES[k]} not in the {side} arm model")
        expect_parent = 0 if k == 0 else jids[k - 1]
        if model.parents[jid] != expect_parent:
            raise ValueError(f"{ARM_JOINT_NAMES[k]} is not a child of the previous arm joint")
    iq = [model.joints[j].idx_q for j in jids]
    q_min = np.array([model.lowerPositionLimit[i] for i in iq])
    q_max = np.array([model.upperPositionLimit[i] for i in iq])
    v_lim = np.array([model.velocityLimit[model.joints[j].idx_v] for j in jids])
    M = tuple(_se3(model.jointPlacements[j]) for j in jids)

    base_fid = model.getFrameId("base")
    if model.frames[base_fid].parentJoint != jids[-1]:
        raise ValueError("hand base is not attached to joint7")
    T_j7_base = _se3(model.frames[base_fid].placement)
    T_base_ee = np.eye(4)
    T_base_ee[:3, :3] = R_HANDBASE_EE
    T_j7_ee = T_j7_base @ T_base_ee

    T_world_base = np.eye(4)
    T_world_base[:3, 3] = BIMANUAL_BASE_POS_M[side]

    # Nominal finger pose: all hand joints at 0 (open hand).
    q0 = pin.neutral(model)
    pin.forwardKinematics(model, data, q0)
    pin.updateFramePlacements(model, data)
    joint_of = {0: 0, **{jid: k + 1 for k, jid in enumerate(jids)}}
    tree = moving_body_parents("arm_hand")
    spheres: list[ArmSphere] = []
    by_link: dict[str, list] = {}
    for s in load_spheres("arm_hand", side):
        by_link.setdefault(s.link, []).append(s)
    for link, items in by_link.items():
        fid = model.getFrameId(link)
        frame = model.frames[fid]
        is_finger = link not in ("base",) and not link.startswith("link")
        if link == "base" and not palm_spheres:
            continue
        if is_finger:
            if not finger_spheres:
                continue
            keep = [i for i in range(len(items)) if i % finger_stride == 0 or i == len(items) - 1]
            # Express in the joint7 frame at the nominal finger pose: rigid on link7.
            T_j7_link = np.linalg.inv(data.oMi[jids[-1]].homogeneous) @ data.oMf[fid].homogeneous
            for i in keep:
                c = T_j7_link[:3, :3] @ np.asarray(items[i].center_m) + T_j7_link[:3, 3]
                spheres.append(ArmSphere(link, 7, c, items[i].radius_m + finger_inflate_m, "link7"))
            continue
        parent_joint = frame.parentJoint
        if parent_joint not in joint_of:
            raise ValueError(f"link {link} does not hang on an arm joint")
        T_j_link = _se3(frame.placement)
        body = tree[link][0]
        for s in items:
            c = T_j_link[:3, :3] @ np.asarray(s.center_m) + T_j_link[:3, 3]
            spheres.append(ArmSphere(link, joint_of[parent_joint], c, s.radius_m, body))
    pairs = pairs_by_link([s.body for s in spheres], tree)  # same moving body or parent-child: skipped
    return ArmModel(side, tuple(ARM_JOINT_NAMES), q_min, q_max, v_lim, M, T_world_base, T_j7_ee,
                    tuple(spheres), tuple(pairs))


def _is_project_robot(robot: Robot) -> bool:
    """Builtin arm and hands, mounted and placed as the generated models are, and no fitted spheres
    asked for: the hand-placed spheres apply."""
    from bunny.robots.description import HAND_MOUNT_POSE

    return robot.placed_spheres and all(
        np.allclose(robot.spec.mount[s].matrix()[:3, 3], HAND_MOUNT_POSE.pos_m)
        and np.allclose(robot.spec.mount[s].matrix()[:3, :3], np.eye(3))
        and np.allclose(robot.spec.placement[s].matrix(), _placement(s)) for s in ("left", "right"))


def _placement(side: Side) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = BIMANUAL_BASE_POS_M[side]
    return T


def _rz(q: ca.SX) -> ca.SX:
    c, s = ca.cos(q), ca.sin(q)
    R = ca.SX.eye(3)
    R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c, -s, s, c
    return R


def _rotation(axis: tuple[float, float, float], q: ca.SX) -> ca.SX:
    """Rotation by ``q`` about a unit ``axis`` (Rodrigues); about z exactly :func:`_rz`."""
    if axis == (0.0, 0.0, 1.0):
        return _rz(q)
    K = ca.skew(ca.DM(axis))
    return ca.DM.eye(3) + ca.sin(q) * K + (1 - ca.cos(q)) * (K @ K)


class ArmKinematics:
    """CasADi expressions and functions of one arm; ``q`` is (n,) in the model's joint order."""

    def __init__(self, model: ArmModel) -> None:
        self.model = model
        n = model.n_joints
        axes = model.axes or ((0.0, 0.0, 1.0),) * n
        q = ca.SX.sym("q", n)
        self.q_sym = q
        R_w, p_w = ca.SX(model.T_world_base[:3, :3]), ca.SX(model.T_world_base[:3, 3])
        # joint frames in the world, index 0 = base, k = after joint k
        self._frames: list[tuple[ca.SX, ca.SX]] = [(R_w, p_w)]
        for k in range(n):
            Mk = model.M_parent_joint[k]
            R = R_w @ ca.SX(Mk[:3, :3])
            p_w = p_w + R_w @ ca.SX(Mk[:3, 3])
            R_w = R @ _rotation(axes[k], q[k])
            self._frames.append((R_w, p_w))
        R_last, p_last = self._frames[n]
        self.R_ee = R_last @ ca.SX(model.T_j7_ee[:3, :3])
        self.p_ee = p_last + R_last @ ca.SX(model.T_j7_ee[:3, 3])
        # Geometric Jacobian at the ee origin, world-aligned: rows (v, ω), column k: (a_k × (p_ee - p_k), a_k)
        # with a_k joint k's axis in the world.
        cols = []
        for k in range(1, n + 1):
            Rk, pk = self._frames[k]
            a = Rk[:, 2] if axes[k - 1] == (0.0, 0.0, 1.0) else Rk @ ca.DM(axes[k - 1])
            cols.append(ca.vertcat(ca.cross(a, self.p_ee - pk), a))
        self.J = ca.horzcat(*cols)
        self.sphere_centers = self.spheres_expr(q)  # (3, n)
        self.fk = ca.Function("fk", [q], [self.p_ee, self.R_ee], ["q"], ["p_ee", "R_ee"])
        self.jacobian = ca.Function("ee_jacobian", [q], [self.J], ["q"], ["J"])
        self.spheres = ca.Function("spheres", [q], [self.sphere_centers], ["q"], ["centers"])
        self.radii_m = np.array([s.radius_m for s in model.spheres])

    def spheres_expr(self, q: ca.SX) -> ca.SX:
        if q is not self.q_sym:
            raise ValueError("spheres_expr is built on the model's own symbol")
        cols = []
        for s in self.model.spheres:
            R, p = self._frames[s.joint]
            cols.append(p + R @ ca.SX(s.center_m))
        return ca.horzcat(*cols)

    # -- numeric helpers (numpy in, numpy out)
    def T_world_ee(self, q_rad: np.ndarray) -> np.ndarray:
        p, R = self.fk(q_rad)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.asarray(R), np.asarray(p).ravel()
        return T

    def jac(self, q_rad: np.ndarray) -> np.ndarray:
        return np.asarray(self.jacobian(q_rad))

    def centers_world(self, q_rad: np.ndarray) -> np.ndarray:
        """(n, 3) sphere centres in the world."""
        return np.asarray(self.spheres(q_rad)).T


def sigma_min(J: np.ndarray) -> float:
    """Smallest singular value of a (6, n) Jacobian."""
    return float(np.linalg.svd(J, compute_uv=False)[-1])


def manipulability(J: np.ndarray) -> float:
    """Yoshikawa's index √det(J Jᵀ)."""
    return float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))


def enclosing_clusters(centers: np.ndarray, radii: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``k`` spheres that each enclose whole member spheres (deterministic k-means).

    Used for the optimiser's coarse sphere set: every fine sphere lies inside one coarse sphere,
    so a coarse distance is never larger than the fine distance it stands for.
    """
    n = len(centers)
    if k >= n:
        return centers.copy(), radii.copy()
    # farthest-point initialisation from the centroid, then Lloyd iterations
    idx = [int(np.argmax(np.linalg.norm(centers - centers.mean(0), axis=1)))]
    while len(idx) < k:
        d = np.min(np.linalg.norm(centers[:, None] - centers[idx][None], axis=2), axis=1)
        idx.append(int(np.argmax(d)))
    mu = centers[idx].copy()
    for _ in range(20):
        label = np.argmin(np.linalg.norm(centers[:, None] - mu[None], axis=2), axis=1)
        mu = np.array([centers[label == c].mean(0) if np.any(label == c) else mu[c] for c in range(k)])
    label = np.argmin(np.linalg.norm(centers[:, None] - mu[None], axis=2), axis=1)
    out_c, out_r = [], []
    for c in range(k):
        members = label == c
        if not np.any(members):
            continue
        out_c.append(mu[c])
        out_r.append(float(np.max(np.linalg.norm(centers[members] - mu[c], axis=1) + radii[members])))
    return np.array(out_c), np.array(out_r)


#: Coarse spheres per moving body of a robot file's arm (its hand counts as its flange's body). With
#: 8 on the hand, the LEAP hand's clusters stood 2.6 cm proud of its fitted spheres: on a UR5e, whose
#: wrist_1 is always near the hand, their hinge never let go and held the hand 10° off its target.
COARSE_LINK_SPHERES, COARSE_HAND_SPHERES = 3, 16
#: Coarse spheres per moving body for the optimiser (the hand and its fingers count as link7).
DEFAULT_COARSE_SPHERES: dict[str, int] = {
    "link_base": 2, "link1": 3, "link2": 2, "link3": 2, "link4": 3, "link5": 2, "link6": 2, "link7": 5,
}


def coarse_model(model: ArmModel, per_body: Mapping[str, int] | None = None) -> ArmModel:
    """The same arm with each moving body's spheres replaced by a few enclosing ones."""
    per_body = per_body or model.coarse_per_body or DEFAULT_COARSE_SPHERES
    tree = model.body_tree
    spheres: list[ArmSphere] = []
    bodies: dict[str, list[ArmSphere]] = {}
    for s in model.spheres:
        bodies.setdefault(s.body, []).append(s)
    for body, items in bodies.items():
        joints = {s.joint for s in items}
        if len(joints) != 1:
            raise ValueError(f"body {body} spans several joints: {sorted(joints)}")
        k = per_body.get(body, len(items))
        c, r = enclosing_clusters(np.array([s.center_m for s in items]), np.array([s.radius_m for s in items]), k)
        spheres += [ArmSphere(body, items[0].joint, ci, float(ri), body) for ci, ri in zip(c, r, strict=True)]
    pairs = pairs_by_link([s.body for s in spheres], dict(tree))
    return replace(model, spheres=tuple(spheres), self_pairs=tuple(pairs))


def sample_configurations(model: ArmModel, n: int = 3000, seed: int = 7) -> np.ndarray:
    """(n, joints) deterministic joint samples within the limits (continuous joints within ±π)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.maximum(model.q_min_rad, -np.pi), np.minimum(model.q_max_rad, np.pi)
    return rng.uniform(lo, hi, (n, model.n_joints))


def pair_distance_range(kin: ArmKinematics, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max surface distance [m] of every self pair over the configurations ``Q`` (n, joints)."""
    pairs = np.asarray(kin.model.self_pairs, dtype=np.int64).reshape(-1, 2)
    C = np.asarray(kin.spheres.map(len(Q))(Q.T)).reshape(3, len(Q), -1)
    r = kin.radii_m
    d = np.linalg.norm(C[:, :, pairs[:, 0]] - C[:, :, pairs[:, 1]], axis=0) - r[pairs[:, 0]] - r[pairs[:, 1]]
    return d.min(0), d.max(0)


def prune_structural_pairs(kin: ArmKinematics, *, never_apart_m: float, never_close_m: float | None = None,
                           Q: np.ndarray | None = None) -> ArmModel:
    """Drop self pairs that never separate beyond ``never_apart_m`` over the joint range (parts of
    one joint's structure, e.g. shoulder spheres two links apart: checking them would only block
    motion) and, if given, pairs that never come closer than ``never_close_m`` (speed)."""
    Q = sample_configurations(kin.model) if Q is None else Q
    dmin, dmax = pair_distance_range(kin, Q)
    keep = dmax >= never_apart_m
    if never_close_m is not None:
        keep &= dmin <= never_close_m
    m = kin.model
    return replace(m, self_pairs=tuple(p for p, k in zip(m.self_pairs, keep, strict=True) if k))
