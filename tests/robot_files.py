"""Robot files for tests, made from the shipped ones: robots no one here wrote, on the project's arm."""

from __future__ import annotations

from pathlib import Path

import yaml

from bunny.robots.robotfile import ROBOTS_DIR


def xarm7_leap(folder: Path) -> Path:
    """The xArm7 (builtin) with the shipped LEAP hands, mounted as the Inspire hands are."""
    ability = yaml.safe_load((ROBOTS_DIR / "xarm7_ability.yaml").read_text())
    leap = yaml.safe_load((ROBOTS_DIR / "ur5e_leap.yaml").read_text())
    inspire = yaml.safe_load((ROBOTS_DIR / "xarm7_inspire.yaml").read_text())
    for hand in leap["hands"].values():
        hand["urdf"] = str(ROBOTS_DIR / hand["urdf"])
    path = folder / "xarm7_leap.yaml"
    path.write_text(yaml.safe_dump(ability | {"name": "xarm7-leap", "hands": leap["hands"],
                                              "mount": inspire["mount"]}))
    return path
