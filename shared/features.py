"""The names of a dataset's and a policy's features, one convention for the export and policy-runner.

``observation.state``: per recorded side, the measured arm joints then every hand joint (passive
ones included), ``{side}/<joint>``. ``action``: per side, the applied arm joints then the hand's
actuated joints. ``observation.tactile``: ``{side}/<sensor>``. ``observation.environment_state``
(simulation): per scene object (not the ee frames), ``<body>/x, y, z`` (m, world) and
``<body>/qw, qx, qy, qz``; on request also ``<body>/right_ee_dx, dy, dz`` (and ``left_ee_``): the
object's position less that ee frame's (m, world axes), the offset a grasp must get right.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bunny.frames import quat_wxyz_from_matrix
from bunny.messages import SceneState, Side

STATE = "observation.state"
ACTION = "action"
TACTILE = "observation.tactile"
ENVIRONMENT = "observation.environment_state"
IMAGE_PREFIX = "observation.images."
POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
#: SceneState bodies that are the robot's own frames, not objects of the task
ROBOT_BODIES = frozenset({"left_ee", "right_ee"})
#: an object's position relative to an ee frame (world axes)
RELATIVE_FIELDS = tuple(f"{ee}_d{axis}" for ee in sorted(ROBOT_BODIES) for axis in "xyz")
#: every field environment_values gives per object, in its order
FIELDS = POSE_FIELDS + RELATIVE_FIELDS


def image_key(camera: str) -> str:
    return f"{IMAGE_PREFIX}{camera}"


def rgb(encoded: bytes, size_wh: tuple[int, int] | None = None) -> np.ndarray:
    """A camera frame's JPEG/PNG bytes as (H, W, 3) uint8 RGB, resized to ``size_wh`` where it differs."""
    import io

    from PIL import Image

    img = Image.open(io.BytesIO(encoded)).convert("RGB")
    if size_wh is not None and img.size != size_wh:
        img = img.resize(size_wh)
    return np.asarray(img, dtype=np.uint8)


def scene_objects(scene: SceneState) -> list[str]:
    return sorted(b.name for b in scene.bodies if b.name not in ROBOT_BODIES)


def environment_names(objects: Sequence[str], fields: Sequence[str]) -> list[str]:
    return [f"{o}/{f}" for o in objects for f in fields]


def environment_columns(names: Sequence[str]) -> tuple[list[str], list[int]]:
    """The objects an environment feature's ``names`` (``<object>/<field>``, fields of FIELDS:
    all seven pose fields, or some, positions only say, or offsets from an ee) hold, and each name's
    column in ``environment_values(scene, objects)``. Raises ValueError naming a field that is not one."""
    objects = list(dict.fromkeys(n.rsplit("/", 1)[0] for n in names))
    columns = []
    for n in names:
        obj, _, f = n.rpartition("/")
        if f not in FIELDS:
            raise ValueError(f"{n!r}: an environment name is <object>/<field>, the field one of {', '.join(FIELDS)}")
        columns.append(len(FIELDS) * objects.index(obj) + FIELDS.index(f))
    return objects, columns


def object_fields(positions: dict[str, np.ndarray], T_world_body: np.ndarray) -> np.ndarray:
    """One object's FIELDS: position, orientation (w >= 0), offsets from the ee frames in
    ``positions`` (NaN for one that is not there)."""
    rel = [T_world_body[:3, 3] - positions[ee] if ee in positions else np.full(3, np.nan)
           for ee in sorted(ROBOT_BODIES)]
    return np.r_[T_world_body[:3, 3], quat_wxyz_from_matrix(T_world_body[:3, :3]), *rel]


def environment_values(scene: SceneState, objects: Sequence[str]) -> np.ndarray:
    """Each object's FIELDS (:func:`object_fields`) in ``objects``' order."""
    poses = {b.name: b.T_world_body for b in scene.bodies}
    missing = [o for o in objects if o not in poses]
    if missing:
        raise KeyError(f"the scene has no {', '.join(missing)} (it has {', '.join(sorted(poses))})")
    ee = {b: poses[b][:3, 3] for b in ROBOT_BODIES if b in poses}
    out = [object_fields(ee, poses[o]) for o in objects]
    return np.concatenate(out) if out else np.zeros(0)


def side_names(side: Side, joints: Sequence[str]) -> list[str]:
    return [f"{side}/{j}" for j in joints]
