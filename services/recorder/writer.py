"""One MCAP file per episode, written by exactly one thread behind a bounded queue.

The plain MCAP writer is not thread-safe (concurrent writes silently lose messages), so Zenoh's
subscriber threads only ``submit`` into a queue bounded in messages and in bytes; one writer
thread converts and writes. A full queue drops the message and counts it (never blocks Zenoh: a
blocked callback stalls the whole session). Loss after ``kill -9`` is bounded by closing and
flushing a chunk at most ``chunk_max_age_s`` after its first message; ``recover`` rebuilds a file
from the completed chunks, and ``messages_on_disk`` counts what is in them (what a status
acknowledges). ``finish`` drains the queue for at most ``drain_s``, then counts what is left as
dropped and closes the file: a stop fits the service manager's deadline (systemd, compose).

Per message: MCAP ``log_time`` = receive time, ``publish_time`` = the Zenoh source timestamp (the
receive time if absent), ``sequence`` = the message's ``seq`` (else ``source_seq``, else a
per-channel counter; mod 2**32 as MCAP stores it); the capture time is in the message itself.
Channels: ``/<key>`` in the JSON form (:mod:`.jsonform`), plus the derived Foxglove channels.
No bus, no Zenoh here.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from bunny import jsonform
from bunny.foxglove import FoxgloveConverter, schema_of
from bunny.jsonform import MCAP_PROFILE
from bunny.messages import Message, ServiceStats
from bunny.robots.robotfile import Robot

log = logging.getLogger("bunny.recorder.writer")

_STOP = object()


@dataclass(frozen=True, slots=True)
class Item:
    key: str
    msg: Message
    sent_ns: int | None
    received_ns: int
    #: The payload's size as received (what the queue's byte bound counts).
    size_bytes: int = 0


@dataclass
class KeyStats:
    """Accounting of one key: what was written, dropped, and missing by sequence number."""

    written: int = 0
    dropped: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    seq_gaps: int = 0  # messages missing before they reached the recorder
    seq_backwards: int = 0  # a publisher restarted or reordered


@dataclass
class WriterSettings:
    chunk_size_bytes: int = 512 * 1024
    chunk_max_age_s: float = 0.25
    queue_max_messages: int = 50_000
    #: Camera frames are up to 16 MiB each: the queue is bounded in bytes as well.
    queue_max_bytes: int = 512 * 2**20
    #: The longest a finish drains the queue before it counts the rest as dropped and closes.
    drain_s: float = 6.0
    min_free_disk_bytes: int = 500 * 2**20
    disk_check_period_s: float = 1.0
    fsync: bool = False
    foxglove: bool = True
    viz_rate_hz: float = 30.0
    robot: Robot | None = None  # whose kinematics draw the 3D scene (None: the project's)


def free_disk_bytes(path: Path) -> int:
    return shutil.disk_usage(path).free


class EpisodeWriter:
    """Writes one episode file. ``start`` → ``submit``… → ``finish`` (from any thread)."""

    def __init__(self, path: Path, settings: WriterSettings, *,
                 free_bytes: Callable[[Path], int] = free_disk_bytes) -> None:
        self.path = Path(path)
        self.settings = settings
        self._free_bytes = free_bytes
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=settings.queue_max_messages)
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._lock = threading.Lock()
        self._accepting = False
        self.keys: dict[str, KeyStats] = {}
        self.messages = 0
        self.viz_messages = 0
        self.viz_errors = 0
        self.dropped = 0
        #: Messages in chunks flushed to the file: what survives a kill -9 (``recover``).
        self.messages_on_disk = 0
        self._queued_bytes = 0
        self._drain_until: float | None = None
        self.failure: str | None = None
        self.finished = threading.Event()
        self._final_metadata: dict[str, dict[str, str]] = {}
        self._converter = FoxgloveConverter(settings.viz_rate_hz, settings.robot) if settings.foxglove else None

    # -- public API (any thread)
    def start(self, metadata: dict[str, dict[str, str]], attachments: dict[str, bytes] | None = None) -> None:
        """Open the file (never overwrites), write header, metadata and attachments, start the thread."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        free = self._free_bytes(self.path.parent)
        if free < self.settings.min_free_disk_bytes:
            raise OSError(f"only {free / 2**20:.0f} MiB free in {self.path.parent} "
                          f"(need {self.settings.min_free_disk_bytes / 2**20:.0f} MiB)")
        self._file = open(self.path, "xb")  # closed by the writer thread
        self._mcap = Writer(self._file, chunk_size=self.settings.chunk_size_bytes,
                            compression=CompressionType.ZSTD)
        self._mcap.start(profile=MCAP_PROFILE, library="bunny-recorder")
        for name, meta in metadata.items():
            self._mcap.add_metadata(name, meta)
        now = time.time_ns()
        for name, data in (attachments or {}).items():
            self._mcap.add_attachment(now, now, name, "application/yaml", data)
        self._mcap.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._counters: dict[str, int] = {}
        self._t0 = time.monotonic()
        self._accepting = True
        self._thread.start()

    def submit(self, item: Item) -> bool:
        """Queue one message; False (and counted as dropped) if the queue is full or stopped."""
        if not self._accepting:
            return False
        with self._lock:
            room = self._queued_bytes + item.size_bytes <= self.settings.queue_max_bytes
            if room:
                self._queued_bytes += item.size_bytes
        if room:
            try:
                self._queue.put_nowait(item)
                return True
            except queue.Full:
                pass
        with self._lock:
            if room:
                self._queued_bytes -= item.size_bytes
            self.dropped += 1
            self._stats(item.key).dropped += 1
        return False

    def observe_stats(self, stats: ServiceStats, t_ns: int) -> None:
        """A service's stats (not written): the 3D scene's arms turn red or amber after a clamp or a hold."""
        if self._converter is not None:
            self._converter.tint.observe(stats, t_ns)

    def finish(self, metadata: dict[str, dict[str, str]] | None = None) -> None:
        """Stop accepting, write what is queued (for at most ``drain_s``; the rest is counted as
        dropped), the final metadata and the summary; close."""
        self._final_metadata = metadata or {}
        self._accepting = False
        if self._thread.is_alive():
            self._drain_until = time.monotonic() + self.settings.drain_s
            self._queue.put(_STOP)
            timeout_s = self.settings.drain_s + 3.0  # + closing: the summary, the index, fsync
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise TimeoutError(f"writer of {self.path} did not finish within {timeout_s} s")

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self._t0

    @property
    def bytes_written(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    def accounting(self) -> dict[str, dict[str, int | None]]:
        with self._lock:
            return {k: vars(s).copy() for k, s in sorted(self.keys.items())}

    # -- the writer thread
    def _stats(self, key: str) -> KeyStats:
        stats = self.keys.get(key)
        if stats is None:
            stats = self.keys[key] = KeyStats()
        return stats

    def _run(self) -> None:
        unflushed_since: float | None = None
        next_disk_check = time.monotonic() + self.settings.disk_check_period_s
        try:
            while True:
                try:
                    item = self._queue.get(timeout=0.05)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                now = time.monotonic()
                if item is not None:
                    with self._lock:
                        self._queued_bytes -= item.size_bytes
                    self._write(item)
                    if unflushed_since is None:
                        unflushed_since = now
                if self._drain_until is not None and now > self._drain_until:
                    self.failure = (f"stopped draining after {self.settings.drain_s:g} s: "
                                    f"{self._queue.qsize()} queued messages not written (counted as dropped)")
                    log.error("%s: %s", self.path, self.failure)
                    break
                if unflushed_since is not None and now - unflushed_since >= self.settings.chunk_max_age_s:
                    self._flush()
                    unflushed_since = None
                if now >= next_disk_check:
                    next_disk_check = now + self.settings.disk_check_period_s
                    free = self._free_bytes(self.path.parent)
                    if free < self.settings.min_free_disk_bytes:
                        self.failure = f"disk space low: {free / 2**20:.0f} MiB free"
                        log.error("stopping the recording of %s: %s", self.path, self.failure)
                        break
        except Exception as exc:  # an I/O error: keep what is written, say why
            self.failure = f"{type(exc).__name__}: {exc}"
            log.exception("writer of %s failed", self.path)
        finally:
            self._accepting = False
            self._close()

    def _close(self) -> None:
        # Whatever is still queued (a failure, or submits racing the stop) is counted, not hidden.
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                with self._lock:
                    self.dropped += 1
                    self._stats(item.key).dropped += 1
        try:
            final = dict(self._final_metadata)
            result = dict(final.get("episode_result", {}))
            result.update(messages=str(self.messages), dropped=str(self.dropped),
                          accounting=json.dumps(self.accounting()))
            if self.failure:
                result["writer_failure"] = self.failure
            final["episode_result"] = result
            for name, data in final.items():
                self._mcap.add_metadata(name, data)
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self.messages_on_disk = self.messages
        except Exception as exc:
            self.failure = self.failure or f"cannot finish: {type(exc).__name__}: {exc}"
            log.exception("cannot finish %s", self.path)
        finally:
            self._file.close()
            self.finished.set()

    def _flush(self) -> None:
        self._mcap.flush()  # the chunk in progress, then the stream
        if self.settings.fsync:
            os.fsync(self._file.fileno())
        self.messages_on_disk = self.messages

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._mcap.register_schema(name, encoding, data)
        return sid

    def _channel_id(self, topic: str, schema_id: int, encoding: str, metadata: dict[str, str]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self._mcap.register_channel(topic, encoding, schema_id, metadata)
        return cid

    def _write(self, item: Item) -> None:
        msg, cls = item.msg, type(item.msg)
        topic = "/" + item.key
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schema_id(cls.SCHEMA, "jsonschema", jsonform.json_form_schema_bytes(cls))
            cid = self._channel_id(topic, sid, "json", {
                "key": item.key, "bunny_schema": cls.SCHEMA,
                "bunny_version": f"{cls.VERSION[0]}.{cls.VERSION[1]}"})
        seq = getattr(msg, "seq", None)
        with self._lock:
            stats = self._stats(item.key)
            if seq is not None:
                if stats.last_seq is not None:
                    if seq > stats.last_seq + 1:
                        stats.seq_gaps += seq - stats.last_seq - 1
                    elif seq <= stats.last_seq:
                        stats.seq_backwards += 1
                if stats.first_seq is None:
                    stats.first_seq = seq
                stats.last_seq = seq
            stats.written += 1
        if seq is None:
            source = getattr(msg, "source_seq", -1)
            seq = source if source >= 0 else self._counters.get(topic, 0)
        self._counters[topic] = self._counters.get(topic, 0) + 1
        publish_ns = item.sent_ns if item.sent_ns is not None else item.received_ns
        self._mcap.add_message(cid, log_time=item.received_ns, data=jsonform.to_json(msg),
                               publish_time=publish_ns, sequence=seq & 0xFFFFFFFF)
        self.messages += 1
        if self._converter is not None:
            try:
                derived = list(self._converter.convert(item.key, msg, item.received_ns))
            except Exception:  # a viewing aid must never cost the recording
                self.viz_errors += 1
                log.warning("cannot convert %s for Foxglove", item.key, exc_info=self.viz_errors == 1)
                derived = []
            for viz in derived:
                vcid = self._channels.get(viz.topic)
                if vcid is None:
                    vcid = self._channel_id(viz.topic, self._schema_id(*schema_of(viz.schema)), "protobuf", {})
                self._mcap.add_message(vcid, log_time=item.received_ns, data=viz.data,
                                       publish_time=publish_ns, sequence=0)
                self.viz_messages += 1


def metadata_strings(data: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata holds strings: JSON-encode anything that is not one."""
    return {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in data.items()}


__all__ = ["EpisodeWriter", "Item", "KeyStats", "WriterSettings", "metadata_strings"]
