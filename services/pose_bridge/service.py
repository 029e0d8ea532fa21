"""Wiring: the Vision Pro stream (gRPC client thread) -> FramePipeline -> bunny/vision/hands."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import deque

import numpy as np

from bunny import keys
from bunny.bus import Bus
from bunny.logs import Flapping, RateLimiter, fields
from bunny.messages import HandTrackingFrame
from bunny.service import Service, main
from bunny.visionpro.replay import ReplayWriter
from bunny_services.pose_bridge.client import Backoff, StreamClient, handshake, local_ipv4_towards
from bunny_services.pose_bridge.config import PoseBridgeConfig
from bunny_services.pose_bridge.convert import Rejected
from bunny_services.pose_bridge.tracking import FramePipeline, StaleWatch


class PoseBridge(Service[PoseBridgeConfig]):
    """Vision Pro hand tracking (the app's gRPC stream) -> HandTrackingFrame on bunny/vision/hands."""

    name = "pose-bridge"
    runs_any_robot = True  # it knows nothing of the robot
    config_model = PoseBridgeConfig

    def __init__(self, config: PoseBridgeConfig, bus: Bus) -> None:
        super().__init__(config, bus)
        # what close() releases, safe before start() (which may fail half-way)
        self.client: StreamClient | None = None
        self.recorder: ReplayWriter | None = None

    def start(self) -> None:
        cfg = self.config
        self.pub = self.bus.publisher(keys.HAND_FRAMES)
        self.pipeline = FramePipeline(cfg.limits, cfg.tracking_lost_after_s, self.counters)
        self.stale = StaleWatch(cfg.stale_after_s)
        self._stale_lock = threading.Lock()
        self._limiter = RateLimiter(period_s=1.0)
        #: stale/live: a hiccup is logged as it happens, a stream that flaps (a loaded machine) once it settles
        self._flapping = Flapping(window_s=5.0)
        #: receive -> publish returned, ns, since the last stats (bounded).
        self._latency_ns: list[int] = []
        self._window_t0 = time.monotonic()
        self._window_frames = 0
        self._window_messages = 0
        self.last_frame: HandTrackingFrame | None = None
        #: ("stale" | "resumed", time.monotonic_ns()) of the latest transitions (tests, diagnostics).
        self.stale_events: deque[tuple[str, int]] = deque(maxlen=1000)
        self.recorder = ReplayWriter(cfg.record_path) if cfg.record_path else None
        client_ip = str(cfg.client_ip) if cfg.client_ip else local_ipv4_towards(cfg.host, cfg.port)
        host = f"[{cfg.host}]" if ":" in cfg.host else cfg.host  # an IPv6 literal
        self.client = StreamClient(
            f"{host}:{cfg.port}", handshake(client_ip, cfg.version_code), self._on_message,
            Backoff(cfg.backoff_initial_s, cfg.backoff_max_s), on_state=self._on_stream_state)
        self.client.start()  # never blocks start-up on a headset
        self.log.info("connecting to the Vision Pro", extra=fields(target=self.client.target, client_ip=client_ip))

    # -- receive thread
    def _on_message(self, raw: bytes, receive_ns: int) -> None:
        try:
            self._window_messages += 1
            result = self.pipeline.process(raw, receive_ns)
            if isinstance(result, HandTrackingFrame):
                self.pub.put(result)
                done_ns = time.time_ns()
                if len(self._latency_ns) < 100_000:
                    self._latency_ns.append(done_ns - receive_ns)
                self._window_frames += 1
                self.last_frame = result
                with self._stale_lock:
                    if self.stale.on_pose(time.monotonic_ns()):
                        self._resumed()
                if self.recorder is not None:
                    self.recorder.write(result)
            elif isinstance(result, Rejected):
                self._log_limited(f"rejected/{result.reason}", "rejected a message from the Vision Pro",
                                  reason=result.reason, detail=result.detail)
        except Exception as exc:  # the receive thread must survive anything
            self.counters.inc("errors/receive")
            self._log_limited("errors/receive", "cannot handle a message", error=repr(exc)[:300])

    def _on_stream_state(self, state: str, detail: str) -> None:
        self.counters.inc(f"stream/{state}")
        level = self.log.info if state == "connected" else self.log.warning
        ok, suppressed = self._limiter.allow(f"stream/{state}")
        if ok:
            target = self.client.target if self.client is not None else ""
            level("stream %s", state, extra=fields(detail=detail, target=target, suppressed=suppressed))

    def _log_limited(self, key: str, text: str, **kv: object) -> None:
        ok, suppressed = self._limiter.allow(key)
        if ok:
            self.log.warning(text, extra=fields(suppressed=suppressed, **kv))

    def _resumed(self) -> None:
        now_ns = time.monotonic_ns()
        self.stale_events.append(("resumed", now_ns))
        if self.state != "stopping":
            self.state = "running"
        if self._flapping.change("live", now_ns * 1e-9):
            self.log.info("stream live")

    # -- watchdog
    def run(self, stop: threading.Event) -> None:
        # Wakes at the staleness deadline (pushed forward by every new pose), else every
        # check_period_s: exact detection without polling at a high rate next to the hot path.
        period_s = self.config.check_period_s
        silent_ns = int(self.config.silent_reconnect_after_s * 1e9)
        timeout_s = period_s
        while not stop.wait(timeout_s):
            now = time.monotonic_ns()
            with self._stale_lock:
                became_stale = self.stale.check(now)
                self.state = "degraded" if self.stale.stale else "running"
                deadline = self.stale.deadline_ns()
            timeout_s = period_s if deadline is None else min(period_s, max((deadline - now) * 1e-9, 0.0005))
            if became_stale:
                self.stale_events.append(("stale", now))
                self.counters.inc("stream/stale")
                if self._flapping.change("stale", now * 1e-9):
                    self.log.warning("stream stale", extra=fields(
                        no_new_pose_ms=round((now - (self.stale.last_pose_ns or now)) * 1e-6, 1)))
            if (flaps := self._flapping.settled(now * 1e-9)) is not None:
                self.log.warning("stream %s; it flapped between stale and live: %d changes in %.1f s not logged "
                                 "(counted in stream/stale)", flaps.state, flaps.changes, flaps.span_s,
                                 extra=fields(changes=flaps.changes, span_s=round(flaps.span_s, 1)))
            client = self.client
            if client is not None and client.connected and now - client.last_message_ns > silent_ns:
                self.counters.inc("stream/silent_reconnect")
                self.log.warning("stream silent: reconnecting",
                                 extra=fields(silent_s=self.config.silent_reconnect_after_s))
                client.drop_connection()

    def gauges(self) -> dict[str, float]:
        now = time.monotonic()
        span = max(now - self._window_t0, 1e-6)
        lat = np.asarray(self._latency_ns, dtype=np.float64) * 1e-6
        self._latency_ns = []
        out = {
            "stream_stale": float(self.stale.stale),
            "connected": float(self.client is not None and self.client.connected),
            "frames_per_s": self._window_frames / span,
            "messages_per_s": self._window_messages / span,
            "left_tracked": float(bool(self.last_frame and self.last_frame.left.tracked)),
            "right_tracked": float(bool(self.last_frame and self.last_frame.right.tracked)),
        }
        if lat.size:
            out["receive_to_publish_p50_ms"] = float(np.percentile(lat, 50))
            out["receive_to_publish_p99_ms"] = float(np.percentile(lat, 99))
        if self.stale.last_pose_ns is not None:
            out["last_pose_age_ms"] = (time.monotonic_ns() - self.stale.last_pose_ns) * 1e-6
        self._window_t0, self._window_frames, self._window_messages = now, 0, 0
        return out

    def take_latencies_ns(self) -> list[int]:
        """Receive -> publish latencies since the last call (benchmark helper)."""
        out, self._latency_ns = self._latency_ns, []
        return out

    def close(self) -> None:
        if self.client is not None:
            self.client.stop()
        if self.recorder is not None:
            self.recorder.close()


def cli(argv: list[str] | None = None) -> int:
    """``bunny pose-bridge [--host H] [--port P] [--record FILE] [common service options]``."""
    conveniences = {"--host": "host", "--port": "port", "--record": "record_path"}
    pre = argparse.ArgumentParser(add_help=False)
    for flag in conveniences:
        pre.add_argument(flag)
    known, rest = pre.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    for flag, key in conveniences.items():
        value = getattr(known, flag[2:])
        if value is not None:
            rest += ["--set", f"{key}={value}"]
    parser = argparse.ArgumentParser(prog="bunny pose-bridge", description=PoseBridge.__doc__)
    parser.add_argument("--host", help="the Vision Pro's address (same as --set host=...)")
    parser.add_argument("--port", help="its port, default 12345 (--set port=...)")
    parser.add_argument("--record", metavar="FILE", help="also write every frame to a replay file (.jsonl[.gz])")
    return main(PoseBridge, rest, parser)
