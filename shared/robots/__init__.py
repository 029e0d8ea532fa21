"""Robot models authored from published kinematics: xArm7, Ability hands, the bimanual scene."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from bunny.messages import Side

from .coupling import (
    PIP_LINEAR_MULTIPLIER,
    PIP_LINEAR_OFFSET_RAD,
    clamp_q2_joint,
    pip_exact,
    pip_exact_derivative,
    pip_exact_joint,
    pip_exact_scalar,
    pip_exact_xp,
    pip_linear,
    pip_linear_derivative,
    pip_linear_joint,
    q2_abs_to_joint,
    q2_joint_to_abs,
)
from .description import (
    ARM_JOINT_NAMES,
    ARM_LINK_NAMES,
    BIMANUAL_BASE_POS_M,
    FINGERTIP_NAMES,
    FSR_SITE_NAMES,
    HAND_ACTIVE_JOINT_NAMES,
    HAND_JOINT_NAMES,
    HAND_LINK_NAMES,
    R_HANDBASE_EE,
    SCENE_PREFIX,
)
from .mjcf import build_mjcf
from .spheres import Sphere, collision_pairs, load_spheres
from .urdf import build_urdf

if TYPE_CHECKING:
    import mujoco
    import pinocchio

MjcfModel = Literal["arm", "hand", "arm_hand", "bimanual"]
UrdfModel = Literal["arm", "hand", "arm_hand"]

__all__ = [
    "ARM_JOINT_NAMES",
    "ARM_LINK_NAMES",
    "BIMANUAL_BASE_POS_M",
    "FINGERTIP_NAMES",
    "FSR_SITE_NAMES",
    "HAND_ACTIVE_JOINT_NAMES",
    "HAND_JOINT_NAMES",
    "HAND_LINK_NAMES",
    "PIP_LINEAR_MULTIPLIER",
    "PIP_LINEAR_OFFSET_RAD",
    "R_HANDBASE_EE",
    "SCENE_PREFIX",
    "MjcfModel",
    "Sphere",
    "UrdfModel",
    "build_mjcf",
    "build_urdf",
    "clamp_q2_joint",
    "collision_pairs",
    "load_mujoco",
    "load_pinocchio",
    "load_spheres",
    "pip_exact",
    "pip_exact_derivative",
    "pip_exact_joint",
    "pip_exact_scalar",
    "pip_exact_xp",
    "pip_linear",
    "pip_linear_derivative",
    "pip_linear_joint",
    "q2_abs_to_joint",
    "q2_joint_to_abs",
    "scene_names",
]


def load_mujoco(model: MjcfModel, side: Side = "right") -> mujoco.MjModel:
    """Compile :func:`build_mjcf` with MuJoCo."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(model, side))


def load_pinocchio(model: UrdfModel, side: Side = "right", mimic: bool = False) -> pinocchio.Model:
    """Build a fixed-base Pinocchio model from :func:`build_urdf`.

    ``mimic=False`` (default): the four PIP joints are independent coordinates (nq = 17 for
    ``arm_hand``); ``mimic=True`` makes Pinocchio follow the URDF mimic tags.
    """
    import pinocchio

    return pinocchio.buildModelFromXML(build_urdf(model, side), mimic=mimic)


def scene_names(side: Side, names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Names as they appear in the bimanual scene: e.g. ``joint1`` -> ``left_joint1``."""
    return tuple(SCENE_PREFIX[side] + n for n in names)
