"""Wiring: data streams from the bus into episode files; episode requests; periodic status."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

from bunny import keys
from bunny.bus import Bus, Received
from bunny.messages import EpisodeRequest, EpisodeStatus, Message, ServiceStats
from bunny.robots.robotfile import load_robot
from bunny.service import Service, main
from bunny_services.recorder.config import RecorderConfig
from bunny_services.recorder.episodes import EpisodeManager
from bunny_services.recorder.writer import Item, WriterSettings


class Recorder(Service[RecorderConfig]):
    """Records every data stream into one MCAP file per episode (JSON + Foxglove schemas)."""

    name = "recorder"
    config_model = RecorderConfig
    runs_any_robot = True

    def __init__(self, config: RecorderConfig, bus: Bus) -> None:
        super().__init__(config, bus)
        c = config
        settings = WriterSettings(
            chunk_size_bytes=c.chunk_size_bytes, chunk_max_age_s=c.chunk_max_age_s,
            queue_max_messages=c.queue_max_messages, queue_max_bytes=int(c.queue_max_mb * 2**20),
            drain_s=c.stop_drain_s, min_free_disk_bytes=int(c.min_free_disk_mb * 2**20),
            disk_check_period_s=c.disk_check_period_s, fsync=c.fsync, foxglove=c.foxglove,
            viz_rate_hz=c.viz_rate_hz, robot=load_robot(c.robot))
        self._services_lock = threading.Lock()
        self._alive: dict[str, bool] = {}
        self._stats: dict[str, ServiceStats] = {}
        # no file until an episode starts: close() has nothing to finish if start() never ran
        self.episodes = EpisodeManager(Path(c.output_dir), settings, metadata=self._metadata,
                                       attachments=self._attachments, default_init_mode=c.init_mode)

    def start(self) -> None:
        c = self.config
        self.bus.watch_alive(keys.ALL_ALIVE, self._on_alive)
        self.bus.subscribe(keys.ALL_STATS, self._on_stats)
        for key_expr in c.key_exprs:
            # Any message type: the codec decodes by the schema name in the payload.
            self.bus.subscribe_any(key_expr, self._on_data)
        self.status_pub = self.bus.publisher(keys.RECORDER_STATUS)
        self.bus.serve(keys.EPISODE_RPC, self._on_request)

    def _on_data(self, r: Received[Message]) -> None:
        if not self.episodes.submit(Item(r.key, r.msg, r.sent_ns, r.received_ns, len(r.payload))) \
                and self.episodes.episode:
            self.counters.inc("dropped/queue_full")

    def _on_request(self, req: EpisodeRequest) -> EpisodeStatus:
        status = self.episodes.handle(req)
        self.log.info("episode %s: %s", req.action, status.detail)
        self._publish(status)
        return status

    def _on_alive(self, key: str, alive: bool) -> None:
        self._keep(self._alive, key.removeprefix(f"{keys.ROOT}/@alive/"), alive)

    def _on_stats(self, r: Received[ServiceStats]) -> None:
        self._keep(self._stats, f"{r.msg.service}/{r.msg.instance}", r.msg)
        self.episodes.observe_stats(r.msg, r.received_ns)

    def _keep(self, table: dict[str, Any], name: str, value: Any) -> None:
        """Any session can announce a name: the tables stop growing at ``max_services`` names."""
        with self._services_lock:
            if name in table or len(table) < self.config.max_services:
                table[name] = value
                return
        self.counters.inc("dropped/service_names")

    def _metadata(self) -> dict[str, dict[str, Any]]:
        """What the file says about the running system: our config, who is alive, their last stats."""
        with self._services_lock:
            services = {name: json.dumps({
                "alive": alive,
                "stats": self._stats[name].model_dump(mode="json") if name in self._stats else None})
                for name, alive in sorted(self._alive.items())}
        return {"recorder_config": {"json": self.config.model_dump_json()}, "services": services}

    def _attachments(self) -> dict[str, bytes]:
        out = {}
        for name in self.config.service_config_files:
            try:
                out[f"config/{Path(name).name}"] = Path(name).read_bytes()
            except OSError as exc:
                self.log.warning("cannot attach %s: %s", name, exc)
        return out

    def _publish(self, status: EpisodeStatus) -> None:
        try:
            self.status_pub.put(status)
        except Exception:  # status is a courtesy; the recording matters
            self.log.warning("cannot publish status", exc_info=True)

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(self.config.status_period_s):
            ended = self.episodes.poll()
            if ended is not None:
                self.log.error("episode ended by the writer: %s", ended.detail)
                self.state = "degraded"
            self._publish(self.episodes.status())

    def gauges(self) -> dict[str, float]:
        ep = self.episodes.episode
        return {
            "recording": float(ep is not None),
            "queue": float(ep.writer.queued) if ep else 0.0,
            "messages": float(ep.writer.messages) if ep else 0.0,
            "dropped": float(ep.writer.dropped) if ep else 0.0,
            "episodes_saved": float(self.episodes.episodes_saved),
        }

    def close(self) -> None:
        t0 = time.monotonic()
        status = self.episodes.close()
        if status is not None:
            self.log.info("finished %s on shutdown in %.2f s", status.path, time.monotonic() - t0)
            self._publish(status)


def cli(argv: list[str] | None = None) -> int:
    return main(Recorder, argv)
