"""Reading episode files back: metadata and the JSON channels as time-stamped numpy streams."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader


@dataclass
class Stream:
    """Every message of one key, in capture-time order: ``t_ns`` and one list per field."""

    key: str
    schema: str
    t_ns: np.ndarray
    log_ns: np.ndarray
    messages: list[dict[str, Any]]

    def column(self, name: str, dtype: Any = float) -> np.ndarray:
        return np.asarray([m[name] for m in self.messages], dtype=dtype)


@dataclass
class EpisodeFile:
    path: Path
    metadata: dict[str, dict[str, str]]
    streams: dict[str, Stream] = field(default_factory=dict)

    @property
    def info(self) -> dict[str, str]:
        return self.metadata.get("episode", {})

    @property
    def result(self) -> dict[str, str]:
        return self.metadata.get("episode_result", {})

    @property
    def task(self) -> str:
        return self.info.get("task", "")

    @property
    def success(self) -> bool | None:
        value = self.result.get("success", "")
        return None if value == "" else bool(json.loads(value))


def _capture_ns(msg: dict[str, Any], log_ns: int) -> int:
    for name in ("stamp_ns", "capture_stamp_ns"):
        if name in msg:
            return int(msg[name])
    return log_ns


def read_episode(path: Path, keys: set[str] | Callable[[str], bool] | None = None) -> EpisodeFile:
    """Metadata and JSON streams of an episode (``keys``: only these bus keys, or those it accepts)."""
    wanted = keys if callable(keys) or keys is None else keys.__contains__
    path = Path(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        raw: dict[str, tuple[str, list[int], list[int], list[dict[str, Any]]]] = {}
        summary = reader.get_summary()
        # only the wanted JSON channels' messages are yielded (a file cut short has no summary: all are)
        topics = None if summary is None else [
            c.topic for c in summary.channels.values() if c.message_encoding == "json"
            and (wanted is None or wanted(c.metadata.get("key", c.topic.lstrip("/"))))]
        for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            if channel.message_encoding != "json":
                continue
            key = channel.metadata.get("key", channel.topic.lstrip("/"))
            if wanted is not None and not wanted(key):
                continue
            entry = raw.setdefault(key, (schema.name if schema else "", [], [], []))
            msg = json.loads(message.data)
            entry[1].append(_capture_ns(msg, message.log_time))
            entry[2].append(message.log_time)
            entry[3].append(msg)
    episode = EpisodeFile(path, metadata)
    for key, (schema_name, t, log, msgs) in raw.items():
        order = np.argsort(np.asarray(t, dtype=np.int64), kind="stable")
        episode.streams[key] = Stream(key, schema_name, np.asarray(t, dtype=np.int64)[order],
                                      np.asarray(log, dtype=np.int64)[order], [msgs[i] for i in order])
    return episode
