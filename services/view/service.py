"""Wiring: every stream and the services' stats from the bus into the live view; its controls
make the same requests on the bus as the command line (bunny record, bunny control, bunny estop)."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, Field

from bunny import keys
from bunny.bus import Bus, Received, RequestError
from bunny.messages import (
    ArmInitRequest,
    CalibrateRequest,
    ClutchRequest,
    CommandReply,
    EmergencyStop,
    EmergencyStopRequest,
    EpisodeRequest,
    EpisodeStatus,
    Message,
    ReleaseRequest,
    ServiceStats,
)
from bunny.robots.robotfile import load_robot
from bunny.service import Service, main
from bunny.stat_names import BusCounter, per_key
from bunny_services.view.config import ViewConfig, is_loopback
from bunny_services.view.live import Control, LiveView, ViewSettings


class EpisodeStart(BaseModel):
    task: str = Field(default="", max_length=200, description="The task's name, stored with the episode")
    operator: str = Field(default="", max_length=200)
    notes: str = Field(default="", max_length=2000)


class EpisodeStop(BaseModel):
    success: bool | None = Field(default=None, description="Whether the task succeeded (stored with the episode)")
    notes: str = Field(default="", max_length=2000)


class EmergencyStopCall(BaseModel):
    reason: str = Field(default="foxglove", min_length=1, max_length=200)


class View(Service[ViewConfig]):
    """Serves the running system live in Foxglove (WebSocket), with the operator's controls."""

    name = "view"
    config_model = ViewConfig
    runs_any_robot = True

    def start(self) -> None:
        c = self.config
        cert = Path(c.tls_cert_file).read_bytes() if c.tls_cert_file else None
        key = Path(c.tls_key_file).read_bytes() if c.tls_key_file else None
        self.estop_pub = self.bus.publisher(keys.ESTOP)
        self.live = LiveView(ViewSettings(host=c.host, port=c.port, rate_hz=c.rate_hz, max_streams=c.max_streams,
                                          backlog_messages=c.backlog_messages, tls_cert=cert, tls_key=key,
                                          name=f"bunny/{c.instance}"),
                             self.counters, robot=load_robot(c.robot), controls=self._controls() if c.controls else [],
                             feed=_BusFeed(self.bus, lambda key, payload, t_ns: self.live.submit(key, payload, t_ns)))
        self.shown = [zenoh.KeyExpr(k) for k in c.key_exprs]
        self._sent_keys: set[str] = set()  # every `sent/<key>` counter seen in a stats report
        if not is_loopback(c.host):
            self.log.warning("the view is exposed on %s:%d (%s): anyone who reaches it sees every stream and may "
                             "call the operator controls", c.host, self.live.port, "wss" if cert else "ws, unencrypted")
        self.bus.subscribe_payloads(keys.ALL_STATS.key, self.live.submit)  # the health channels, always
        self.bus.subscribe(keys.ALL_STATS, self._on_stats)
        self.log.info("live view on %s://%s:%d (Foxglove: open a WebSocket connection)",
                      "wss" if cert else "ws", c.host, self.live.port)

    def _on_stats(self, r: Received[ServiceStats]) -> None:
        """Colours from every report; and the streams its service sends, which the view may show."""
        self.live.observe_stats(r.msg, r.received_ns)
        for name in r.msg.counters:
            if name.startswith(SENT) and name not in self._sent_keys:
                self._sent_keys.add(name)
                key = name[len(SENT):]
                if any(zenoh.KeyExpr(key).intersects(shown) for shown in self.shown):
                    self.live.discover(key)

    def run(self, stop: threading.Event) -> None:
        self.live.run(stop)

    def gauges(self) -> dict[str, float]:
        live = getattr(self, "live", None)
        if live is None:
            return {}
        return {"port": float(live.port), "subscriptions": float(live.listener.subscriptions),
                "streams_taken": float(len(live.feeding)),
                "streams_replaced": float(live.mailbox.replaced), "pump_s": round(live.convert_s, 3)}

    def close(self) -> None:
        live = getattr(self, "live", None)
        if live is not None:
            live.close()

    # -- the controls: the CLI's requests
    def _controls(self) -> list[Control]:
        def episode(action: str) -> Control:
            request = EpisodeStart if action == "start" else EpisodeStop
            return Control(f"/episode/{ {'start': 'start', 'stop': 'stop_keep', 'discard': 'stop_discard'}[action]}",
                           request, EpisodeStatus,
                           lambda r: self._ask(keys.EPISODE_RPC, EpisodeRequest(action=action, **r.model_dump())),  # type: ignore[arg-type]
                           f"recorder: {action} an episode")

        return [
            episode("start"), episode("stop"), episode("discard"),
            Control("/arm/init", ArmInitRequest, CommandReply, lambda r: self._ask(keys.ARM_INIT_RPC, r),
                    "arm-control: re-initialise the human-to-robot alignment (mode)"),
            Control("/clutch", ClutchRequest, CommandReply, lambda r: self._ask(keys.CLUTCH_RPC, r),
                    "arm-control: engaged true follows, false pauses"),
            Control("/estop", EmergencyStopCall, CommandReply, self._estop,
                    "robot-driver: stop all motion now (published, then asked)"),
            Control("/estop/release", ReleaseRequest, CommandReply, lambda r: self._ask(keys.RELEASE_RPC, r),
                    "robot-driver: release the emergency stop"),
            Control("/haptics/recalibrate", CalibrateRequest, CommandReply, lambda r: self._ask(keys.CALIBRATE_RPC, r),
                    "haptics-driver: redo the tactile zero calibration (side, or both)"),
        ]

    def _ask(self, rpc: keys.Rpc[Any, Any], request: Message) -> Message:
        try:
            return self.bus.request(rpc, request, timeout_s=self.config.request_timeout_s)
        except RequestError as exc:  # nobody answered: the caller sees why
            if rpc.reply is EpisodeStatus:
                raise ValueError(f"{rpc.server} did not answer: {exc}") from None
            return CommandReply(ok=False, detail=f"{rpc.server} did not answer: {exc}")

    def _estop(self, call: EmergencyStopCall) -> Message:
        """As ``bunny estop``: published first (every robot-driver obeys it), then asked."""
        self.estop_pub.put(EmergencyStop(stamp_ns=time.time_ns(), reason=call.reason))
        self.log.warning("emergency stop from the view: %s", call.reason)
        return self._ask(keys.ESTOP_RPC, EmergencyStopRequest(reason=call.reason))


class _BusFeed:
    """The live view's subscriptions: one per stream it takes."""

    def __init__(self, bus: Bus, callback: Callable[[str, bytes, int], None]) -> None:
        self.bus, self.callback = bus, callback

    def open(self, key: str) -> object:
        return self.bus.subscribe_payloads(key, self.callback)

    def close(self, handle: object) -> None:
        self.bus.unsubscribe(handle)  # type: ignore[arg-type]


SENT = per_key(BusCounter.SENT, "")


def cli(argv: list[str] | None = None) -> int:
    """``bunny view [--port P] [--host H] [common service options]``."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--port")
    pre.add_argument("--host")
    known, rest = pre.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    for flag in ("port", "host"):
        if getattr(known, flag) is not None:
            rest += ["--set", f"{flag}={getattr(known, flag)}"]
    parser = argparse.ArgumentParser(prog="bunny view", description=View.__doc__)
    parser.add_argument("--port", help="the WebSocket port, default 8765 (--set port=...)")
    parser.add_argument("--host", help="the address to bind, default 127.0.0.1 (--set host=...; another than "
                        "loopback needs --set expose=true)")
    return main(View, rest, parser)
