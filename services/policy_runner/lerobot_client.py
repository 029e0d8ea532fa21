"""A LeRobot checkpoint as a ``Policy``: a worker process in the Python that has lerobot (``lerobot_worker.py``).

The worker keeps torch out of the control stack's process and its Python out of the project's pins:
policy-runner talks to it over a pipe, and a worker that hangs, dies or answers late costs a hold,
never the runner.
"""

from __future__ import annotations

import io
import json
import queue
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import IO

import numpy as np

from .policy import Feature, PolicyError

WORKER = Path(__file__).with_name("lerobot_worker.py")


class PolicyTimeout(PolicyError):
    """The worker did not answer in time (the step holds; a late answer is dropped)."""


def checkpoint_dir(path: Path) -> Path:
    """The ``pretrained_model`` folder: given, or inside a checkpoint, or the last of a training run's."""
    for candidate in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (candidate / "config.json").is_file():
            return candidate
    raise PolicyError(f"{path} holds no LeRobot checkpoint (config.json; also looked in pretrained_model/ and "
                      "checkpoints/last/pretrained_model/)")


def _name(path: Path) -> str:
    """``run/checkpoints/last/pretrained_model`` -> ``run@last``; ``x/pretrained_model`` -> ``x``; else the folder's."""
    if path.name == "pretrained_model":
        if path.parent.parent.name == "checkpoints":
            return f"{path.parent.parent.parent.name}@{path.parent.name}"
        return path.parent.name
    return path.name


def _frame(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    data = buf.getvalue()
    return struct.pack("<I", len(data)) + data


def _json(a: np.ndarray) -> object:
    return json.loads(a.tobytes().decode())


class LeRobotPolicy:
    def __init__(self, path: Path, *, python: str | None = None, device: str = "cpu",
                 load_timeout_s: float = 180.0, step_timeout_s: float = 1.0, torch_threads: int = 1) -> None:
        self.path = checkpoint_dir(path)
        self.step_timeout_s = step_timeout_s
        self.name = _name(self.path)
        self._proc = subprocess.Popen([python or sys.executable, str(WORKER), str(self.path), device,
                                       str(torch_threads)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._answers: queue.Queue[dict[str, np.ndarray] | None] = queue.Queue()
        self._lock = threading.Lock()
        self._pending = 0  # answers still owed (a late one is dropped on the next call)
        threading.Thread(target=self._read, args=(self._proc.stdout,), daemon=True, name="lerobot-worker").start()
        hello = self._answer(load_timeout_s, "loading")
        if "error" in hello:
            self.close()
            raise PolicyError(f"LeRobot checkpoint {self.path} does not load: {_json(hello['error'])}")
        h = _json(hello["hello"])
        if not isinstance(h, dict):
            raise PolicyError(f"the LeRobot worker's hello is not an object: {h!r}")
        self.type: str = h["type"]
        self.fps: float = float(h["fps"]) if h.get("fps") else 0.0  # 0: unknown (the runner's config says)
        self.torch_threads = int(h.get("torch_threads", 0))  # what the worker's torch runs with
        self.inputs = {k: Feature(k, tuple(f["shape"]), tuple(f["names"]) if f.get("names") else None)
                       for k, f in h["inputs"].items()}
        a = h["action"]
        self.action = Feature("action", tuple(a["shape"]), tuple(a["names"]) if a.get("names") else None)

    def _read(self, pipe: IO[bytes]) -> None:
        while True:
            head = pipe.read(4)
            if len(head) < 4:
                self._answers.put(None)
                return
            (n,) = struct.unpack("<I", head)
            self._answers.put(dict(np.load(io.BytesIO(pipe.read(n)), allow_pickle=False)))

    def _answer(self, timeout_s: float, what: str) -> dict[str, np.ndarray]:
        try:
            got = self._answers.get(timeout=timeout_s)
        except queue.Empty:
            raise PolicyTimeout(f"the LeRobot worker gave no answer {what} within {timeout_s:g} s") from None
        if got is None:
            raise PolicyError(f"the LeRobot worker ended (exit status {self._proc.poll()}) {what}")
        return got

    def _ask(self, arrays: dict[str, np.ndarray], timeout_s: float) -> dict[str, np.ndarray]:
        with self._lock:
            while self._pending:  # drop the answers of steps that timed out
                self._answer(timeout_s, "to an earlier step")
                self._pending -= 1
            if self._proc.stdin is None or self._proc.poll() is not None:
                raise PolicyError(f"the LeRobot worker ended (exit status {self._proc.poll()})")
            self._proc.stdin.write(_frame(arrays))
            self._proc.stdin.flush()
            self._pending += 1
            got = self._answer(timeout_s, "to this step")
            self._pending -= 1
            return got

    def reset(self) -> None:
        self._ask({"reset": np.zeros(1)}, 30.0)

    def infer(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        got = self._ask(observation, self.step_timeout_s)
        if "error" in got:
            raise PolicyError(f"the LeRobot policy failed this step: {_json(got['error'])}")
        return got["actions"]

    def close(self) -> None:
        if self._proc.poll() is None:
            if self._proc.stdin is not None:
                self._proc.stdin.close()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
