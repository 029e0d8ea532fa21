"""Collision spheres (``spheres.yaml``) and the rule for which sphere pairs to check.

``spheres.yaml`` lists, per link, spheres ``{center_m: [x, y, z], radius_m: r}`` in that link's
frame, under the sections ``xarm7``, ``ability_hand_right`` and ``ability_hand_left``. Link
names are those of the Pinocchio/MuJoCo models (``bimanual`` adds ``left_``/``right_``).

Adjacency rule of :func:`collision_pairs`: bodies welded together (no joint between them, e.g.
the hand ``base`` and ``link7``) count as one moving body; a pair of spheres is skipped when both
lie on the same moving body or on moving bodies that are parent and child.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources
from typing import Any, Literal

import yaml

from bunny.messages import SIDES, Side

from .description import SCENE_PREFIX, Robot, bimanual, robot

SPHERES_FILE = "spheres.yaml"
#: A pair that never separates further than this over the joint range is the robot's structure
#: (shoulder spheres two links apart, link 6 beside the thumb's base), not a collision: the
#: adjacency rule extended by measurement (arm-control's planning model and the clearance referee).
STRUCTURAL_PAIR_M = 0.08
_SECTIONS = {
    "arm": ("xarm7",),
    "hand": ("ability_hand_{side}",),
    "arm_hand": ("xarm7", "ability_hand_{side}"),
}


@dataclass(frozen=True)
class Sphere:
    """A collision sphere: ``center_m`` in the frame of ``link`` (metres), ``radius_m``."""

    link: str
    center_m: tuple[float, float, float]
    radius_m: float


@functools.cache
def _raw() -> dict[str, Any]:
    text = resources.files(__package__).joinpath(SPHERES_FILE).read_text()
    data = yaml.safe_load(text)
    if data.get("format_version") != 1:
        raise ValueError(f"{SPHERES_FILE}: unsupported format_version {data.get('format_version')}")
    return data


def _section(name: str, prefix: str = "") -> list[Sphere]:
    out = []
    for link, items in _raw()[name].items():
        for it in items:
            xyz = [float(x) for x in it["center_m"]]
            if len(xyz) != 3:
                raise ValueError(f"{SPHERES_FILE}: {link}: center_m needs 3 numbers")
            out.append(Sphere(prefix + link, (xyz[0], xyz[1], xyz[2]), float(it["radius_m"])))
    return out


def load_spheres(
    model: Literal["arm", "hand", "arm_hand", "bimanual"] = "arm_hand", side: Side = "right"
) -> list[Sphere]:
    """Spheres of ``arm``, ``hand``, ``arm_hand`` (of ``side``) or ``bimanual`` (both sides,
    left first, names prefixed ``left_``/``right_``)."""
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")
    if model == "bimanual":
        return [
            Sphere(SCENE_PREFIX[sd] + s.link, s.center_m, s.radius_m)
            for sd in SIDES
            for s in load_spheres("arm_hand", sd)
        ]
    if model not in _SECTIONS:
        raise ValueError(f"unknown model {model!r} (arm, hand, arm_hand, bimanual)")
    return [s for sec in _SECTIONS[model] for s in _section(sec.format(side=side))]


def _robots(model: str) -> tuple[Robot, ...]:
    if model == "bimanual":
        return bimanual().robots()
    return (robot(model, "right"),)  # the tree's structure is the same for both sides


def moving_body_parents(model: str = "arm_hand") -> dict[str, tuple[str, str | None]]:
    """link -> (its moving body, the parent moving body or None), welded bodies merged."""
    out: dict[str, tuple[str, str | None]] = {}
    for rob in _robots(model):
        for b in rob.bodies:  # topological order: parents are already known
            if b.parent is None:
                out[b.name] = (b.name, None)
            elif b.joint is None:
                out[b.name] = out[b.parent]
            else:
                out[b.name] = (b.name, out[b.parent][0])
    return out


def links_adjacent(a: str, b: str, model: str = "arm_hand") -> bool:
    """True if links ``a`` and ``b`` move together or are joined by one joint."""
    tree = moving_body_parents(model)
    (ma, pa), (mb, pb) = tree[a], tree[b]
    return ma == mb or pa == mb or pb == ma


def collision_pairs(spheres: list[Sphere], model: str = "arm_hand") -> list[tuple[int, int]]:
    """Index pairs ``(i, j)``, ``i < j``, of spheres to check for collisions: every pair except
    those on the same moving body or on parent-child moving bodies (see module doc)."""
    tree = moving_body_parents(model)
    missing = {s.link for s in spheres} - tree.keys()
    if missing:
        raise ValueError(f"spheres on links not in model {model!r}: {sorted(missing)}")
    return pairs_by_link([s.link for s in spheres], tree)


def pairs_by_link(links: list[str], tree: dict[str, tuple[str, str | None]]) -> list[tuple[int, int]]:
    """The pair rule on any sphere list given each sphere's link: ``(i, j)``, ``i < j``, unless
    both links move together or are joined by one joint (``tree`` from :func:`moving_body_parents`)."""
    pairs = []
    for i, link_i in enumerate(links):
        mi, pi = tree[link_i]
        for j in range(i + 1, len(links)):
            mj, pj = tree[links[j]]
            if mi == mj or pi == mj or pj == mi:
                continue
            pairs.append((i, j))
    return pairs
