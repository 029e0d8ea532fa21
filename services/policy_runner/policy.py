"""A policy, as policy-runner sees it: named features in, a chunk of actions out (pure logic, no bus).

A policy is either any Python object with this interface, named by ``module:attribute`` (the
attribute is the policy, or a callable that returns it, called with the ``Robot``), or a LeRobot
checkpoint directory, run in a worker process of the Python that has lerobot (``lerobot_worker.py``).

Action chunks: a policy returns (H, D) actions for the steps from the one it was asked at. With
``ensemble`` every step asks, and the action for a step is ACT's temporal ensemble of every chunk
that covers it (weights ``exp(-m i)``, ``i = 0`` the oldest); with ``receding`` the first
``n_action_steps`` of a chunk are executed before the next is asked for (Diffusion Policy's).
"""

from __future__ import annotations

import importlib
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from bunny.errors import BunnyError

Chunking = Literal["ensemble", "receding"]


class PolicyError(BunnyError, ValueError):
    """A policy that cannot be loaded or does not fit the robot (the message says why and what fits)."""


@dataclass(frozen=True)
class Feature:
    """One input or output: its name (``observation.state``), shape, and element names when it has them."""

    key: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.names is not None and len(self.names) != math.prod(self.shape):
            raise PolicyError(f"feature {self.key}: {len(self.names)} names for shape {self.shape}")


@runtime_checkable
class Policy(Protocol):
    name: str
    fps: float
    inputs: dict[str, Feature]
    action: Feature

    def reset(self) -> None:
        """A new rollout begins (clear any history)."""

    def infer(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Actions (H, D) (or one, (D,)) from this step on, for ``observation`` keyed as ``inputs``."""


def load_policy(spec: str, *, robot: Any, python: str | None = None, device: str = "cpu",
                timeout_s: float = 1.0, torch_threads: int = 1) -> Policy:
    """``module:attribute`` or a LeRobot checkpoint directory (``config.json`` and weights); ``timeout_s``: the
    longest a LeRobot worker's step may take (an in-process policy is timed, not interrupted);
    ``torch_threads``: a LeRobot worker's CPU threads (0: torch's default)."""
    path = Path(spec).expanduser()
    if path.is_dir():
        from .lerobot_client import LeRobotPolicy

        return LeRobotPolicy(path, python=python, device=device, step_timeout_s=timeout_s,
                             torch_threads=torch_threads)
    if ":" not in spec:
        raise PolicyError(f"policy {spec!r} is neither a directory (a LeRobot checkpoint) nor module:attribute")
    module_name, attr = spec.split(":", 1)
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise PolicyError(f"policy {spec!r} does not load: {exc}") from exc
    policy = obj(robot) if callable(obj) and not isinstance(obj, Policy) else obj
    if not isinstance(policy, Policy):
        raise PolicyError(f"policy {spec!r} is a {type(policy).__name__}, which has not name, fps, inputs, action, "
                          "reset() and infer()")
    return policy


@dataclass
class ActionChunks:
    """One action per step from the chunks a policy returns (``ensemble`` or ``receding``)."""

    chunking: Chunking
    ensemble_m: float = 0.01
    n_action_steps: int = 8
    _chunks: deque[tuple[int, np.ndarray]] = field(default_factory=deque)  # (first step, (H, D))

    def reset(self) -> None:
        self._chunks.clear()

    def needs_inference(self, step: int) -> bool:
        if self.chunking == "ensemble" or not self._chunks:
            return True
        start, chunk = self._chunks[-1]
        return step - start >= min(self.n_action_steps, len(chunk))

    def add(self, step: int, actions: np.ndarray) -> None:
        chunk = np.atleast_2d(np.asarray(actions, dtype=float))
        if self.chunking == "receding":
            self._chunks.clear()
        self._chunks.append((step, chunk))
        while self._chunks and self._chunks[0][0] + len(self._chunks[0][1]) <= step:
            self._chunks.popleft()

    def action(self, step: int) -> np.ndarray | None:
        """The action for ``step`` (None: no chunk covers it: hold)."""
        covering = [c[step - s] for s, c in self._chunks if s <= step < s + len(c)]
        if not covering:
            return None
        if self.chunking == "receding":
            return covering[-1]
        w = np.exp(-self.ensemble_m * np.arange(len(covering)))  # the oldest chunk first, weight 1
        return np.asarray((w[:, None] * np.stack(covering)).sum(0) / w.sum())
