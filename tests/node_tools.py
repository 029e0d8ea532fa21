"""The independent Node.js tools the tests run (tests/<tool>/: a package.json, its lock, a script)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest


def node_tool(folder: Path, script: str, package: str, what: str) -> list[str]:
    """``[node, folder/script]``, its packages installed from the lock first (``npm ci``) where
    ``package`` is missing; skips where node/npm are not installed."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip(f"node/npm not installed: {what} cannot run")
    if not (folder / "node_modules" / package).exists():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--prefix", str(folder)],
                       check=True, capture_output=True, timeout=300)
    return [node, str(folder / script)]
