"""The episode state machine: idle <-> recording, driven by EpisodeRequests.

| request | idle | recording |
| --- | --- | --- |
| start (task, operator) | new file `<output_dir>/<UTC time>_<task>.mcap`, -> recording | refused: already recording |
| mark (success, notes) | refused | success/notes kept for the file's metadata |
| stop (success?, notes?) | refused | file finished (metadata `episode_result`), -> idle |
| discard | refused | file finished and deleted, -> idle |

Every request gets an EpisodeStatus back (``detail`` says what happened or why not). A writer
failure (disk space low, I/O error) ends the episode by itself: the file is finished and kept.
Pure logic: no bus (the service wires requests and messages in).
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bunny.messages import EpisodeRequest, EpisodeStatus, ServiceStats
from bunny_services.recorder.writer import EpisodeWriter, Item, WriterSettings, metadata_strings

log = logging.getLogger("bunny.recorder.episodes")

FORMAT = "bunny-episode/1"


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()[:48] or "episode"


@dataclass
class Episode:
    episode_id: str
    path: Path
    task: str
    operator: str
    init_mode: str
    start_ns: int
    writer: EpisodeWriter
    success: bool | None = None
    notes: list[str] = field(default_factory=list)


class EpisodeManager:
    """Owns at most one recording episode at a time. Thread-safe."""

    def __init__(self, output_dir: Path, settings: WriterSettings, *,
                 metadata: Callable[[], dict[str, dict[str, Any]]] = dict,
                 attachments: Callable[[], dict[str, bytes]] = dict,
                 default_init_mode: str = "",
                 writer_factory: Callable[[Path, WriterSettings], EpisodeWriter] = EpisodeWriter) -> None:
        self.output_dir = Path(output_dir)
        self.settings = settings
        self._metadata = metadata
        self._attachments = attachments
        self._default_init_mode = default_init_mode
        self._writer_factory = writer_factory
        self._lock = threading.Lock()
        self.episode: Episode | None = None
        self.last: EpisodeStatus = EpisodeStatus(state="idle")
        self.episodes_saved = 0

    # -- data path (subscriber threads): no lock, one attribute read
    def submit(self, item: Item) -> bool:
        episode = self.episode
        return episode.writer.submit(item) if episode is not None else False

    def observe_stats(self, stats: ServiceStats, t_ns: int) -> None:
        episode = self.episode
        if episode is not None:
            episode.writer.observe_stats(stats, t_ns)

    # -- requests
    def handle(self, req: EpisodeRequest) -> EpisodeStatus:
        with self._lock:
            if req.action == "start":
                return self._start(req)
            ep = self.episode
            if ep is None:
                return self._idle(f"{req.action} refused: not recording")
            if req.action == "mark":
                self._mark(ep, req)
                return self._status(ep, f"marked success={ep.success}")
            return self._end(ep, req.action == "discard", req.success, req.notes, "request")

    def poll(self) -> EpisodeStatus | None:
        """End an episode whose writer stopped by itself (disk low, I/O error)."""
        with self._lock:
            ep = self.episode
            if ep is not None and ep.writer.finished.is_set():
                return self._end(ep, False, None, "", f"writer: {ep.writer.failure}")
        return None

    def close(self) -> EpisodeStatus | None:
        """Shutdown (SIGTERM): finish the file in progress."""
        with self._lock:
            if self.episode is not None:
                return self._end(self.episode, False, None, "", "shutdown")
        return None

    def status(self) -> EpisodeStatus:
        with self._lock:
            return self._status(self.episode, self.last.detail) if self.episode is not None else self.last

    # -- internals (lock held)
    def _start(self, req: EpisodeRequest) -> EpisodeStatus:
        if self.episode is not None:
            return self._status(self.episode, f"start refused: already recording {self.episode.episode_id}")
        start_ns = time.time_ns()
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(start_ns / 1e9))
        base = f"{stamp}_{slug(req.task)}"
        episode_id, n = base, 1
        while (self.output_dir / f"{episode_id}.mcap").exists():
            n += 1
            episode_id = f"{base}-{n}"
        path = self.output_dir / f"{episode_id}.mcap"
        init_mode = req.init_mode or self._default_init_mode
        writer = self._writer_factory(path, self.settings)
        metadata = {
            "episode": metadata_strings({
                "format": FORMAT, "episode_id": episode_id, "task": req.task, "operator": req.operator,
                "init_mode": init_mode, "start_ns": str(start_ns), "host": socket.gethostname(),
                "notes": req.notes}),
            **{name: metadata_strings(data) for name, data in self._metadata().items()},
        }
        try:
            writer.start(metadata, self._attachments())
        except OSError as exc:
            log.error("cannot start episode %s: %s", episode_id, exc)
            return self._idle(f"start failed: {exc}")
        self.episode = Episode(episode_id, path, req.task, req.operator, init_mode, start_ns, writer,
                               notes=[req.notes] if req.notes else [])
        log.info("recording %s", path)
        return self._status(self.episode, "recording")

    @staticmethod
    def _mark(ep: Episode, req: EpisodeRequest) -> None:
        if req.success is not None:
            ep.success = req.success
        if req.notes:
            ep.notes.append(req.notes)

    def _end(self, ep: Episode, discard: bool, success: bool | None, notes: str, reason: str) -> EpisodeStatus:
        self.episode = None  # submits from now on go nowhere
        if success is not None:
            ep.success = success
        if notes:
            ep.notes.append(notes)
        stop_ns = time.time_ns()
        ep.writer.finish({"episode_result": metadata_strings({
            "success": "" if ep.success is None else json.dumps(ep.success),
            "notes": "\n".join(ep.notes), "stop_ns": str(stop_ns),
            "duration_s": f"{(stop_ns - ep.start_ns) * 1e-9:.3f}", "stopped_by": reason})})
        status = EpisodeStatus(
            state="idle", episode_id=ep.episode_id, path=str(ep.path), task=ep.task[:4096],
            elapsed_s=max(0.0, (stop_ns - ep.start_ns) * 1e-9), messages=ep.writer.messages,
            messages_on_disk=ep.writer.messages_on_disk, dropped=ep.writer.dropped,
            bytes_written=ep.writer.bytes_written, success=ep.success, detail="", episodes_saved=self.episodes_saved)
        if discard:
            ep.path.unlink(missing_ok=True)
            detail = "discarded"
            log.info("discarded %s", ep.path)
        else:
            self.episodes_saved += 1
            status = status.model_copy(update={"episodes_saved": self.episodes_saved})
            detail = f"saved ({reason})" + (f"; {ep.writer.failure}" if ep.writer.failure else "")
            log.info("saved %s: %d messages, %d dropped", ep.path, ep.writer.messages, ep.writer.dropped)
        self.last = status.model_copy(update={"detail": detail[:4096]})
        return self.last

    def _idle(self, detail: str) -> EpisodeStatus:
        return self.last.model_copy(update={"detail": detail[:4096]})

    def _status(self, ep: Episode, detail: str) -> EpisodeStatus:
        w = ep.writer
        return EpisodeStatus(state="recording", episode_id=ep.episode_id, path=str(ep.path),
                             task=ep.task, elapsed_s=max(0.0, w.elapsed_s), messages=w.messages,
                             messages_on_disk=w.messages_on_disk, dropped=w.dropped, bytes_written=w.bytes_written,
                             success=ep.success, detail=detail[:4096], episodes_saved=self.episodes_saved)
