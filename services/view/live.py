"""The live view's logic: the latest message of every stream, converted as the recorder converts
it (:mod:`bunny.foxglove`, :mod:`bunny.jsonform`), onto the Foxglove WebSocket server's channels;
operator controls as the protocol's services. No bus here: the wiring feeds ``submit`` and gives
each control the call that makes its request.

Why the pipeline does not pay for a view nobody watches: the view takes a stream from the bus only
while a viewer subscribes to one of its channels. It learns which streams exist from the services'
stats (each counts what it sends, ``sent/<key>``: :meth:`LiveView.discover`), takes each new
stream's first message to advertise its channels, and lets go of it again.

Why the control path never waits for a viewer: bus callbacks only put the payload, undecoded, into
a mailbox that keeps the latest per stream (a dict: O(1), bounded in streams); one pump thread
decodes and converts at most ``rate_hz`` messages a second per stream; the SDK queues at most
``backlog`` messages per client and drops a slow client's oldest.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import foxglove
from foxglove.websocket import (
    Capability,
    ChannelView,
    Client,
    MessageSchema,
    ServerListener,
    Service,
    ServiceRequest,
    ServiceSchema,
)
from pydantic import BaseModel, ValidationError

from bunny import jsonform
from bunny.bus import Counters
from bunny.codec import DecodeError, decode
from bunny.foxglove import FoxgloveConverter, schema_of
from bunny.messages import Message, ServiceStats
from bunny.robots.robotfile import Robot

log = logging.getLogger("bunny.view")


class Mailbox:
    """The latest payload per stream (key), for at most ``max_keys`` streams."""

    def __init__(self, max_keys: int) -> None:
        self.max_keys = max_keys
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[bytes, int]] = {}
        self._known: set[str] = set()
        self.replaced = 0  # messages a newer one replaced before the pump took them
        self.refused = 0  # messages of streams beyond max_keys

    def put(self, key: str, payload: bytes, t_ns: int) -> bool:
        with self._lock:
            if key not in self._known:
                if len(self._known) >= self.max_keys:
                    self.refused += 1
                    return False
                self._known.add(key)
            if key in self._latest:
                self.replaced += 1
            self._latest[key] = (payload, t_ns)
        return True

    def take(self) -> dict[str, tuple[bytes, int]]:
        with self._lock:
            out, self._latest = self._latest, {}
        return out


@dataclass(frozen=True)
class Control:
    """One operator control: a Foxglove service ``name`` whose JSON request is a ``request`` model
    and whose answer is what ``call`` returns (the service's reply on the bus)."""

    name: str
    request: type[BaseModel]
    reply: type[Message]
    call: Callable[[Any], Message]
    summary: str


class _Listener(ServerListener):
    """Counts who subscribes to what (the SDK's ServerListener protocol)."""

    def __init__(self, counters: Counters) -> None:
        self.counters = counters
        self.subscriptions = 0
        self._lock = threading.Lock()

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self.subscriptions += 1
        self.counters.inc("viewer/subscribe")

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self.subscriptions = max(0, self.subscriptions - 1)


class Feed(Protocol):
    """How the view takes one stream from the bus and lets it go (the wiring's subscriptions)."""

    def open(self, key: str) -> object: ...

    def close(self, handle: object) -> None: ...


@dataclass
class ViewSettings:
    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 20.0
    max_streams: int = 256
    backlog_messages: int = 256
    tls_cert: bytes | None = None
    tls_key: bytes | None = None
    name: str = "bunny"
    discover_s: float = 2.0  # a new stream is taken this long to learn the channels it gives


class LiveView:
    """The WebSocket server, its channels and services, and the pump that feeds them."""

    def __init__(self, settings: ViewSettings, counters: Counters, robot: Robot | None = None,
                 controls: list[Control] | None = None, feed: Feed | None = None) -> None:
        self.settings = settings
        self.counters = counters
        self.mailbox = Mailbox(settings.max_streams)
        # the converter's own limit stays above the pump's: the pump's tick is the viewer's rate
        self.converter = FoxgloveConverter(viz_rate_hz=4 * settings.rate_hz, robot=robot)
        self.context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        self._derived: dict[str, set[str]] = {}  # key -> the topics it produced
        self.controls = {c.name: c for c in controls or []}
        self.listener = _Listener(counters)
        self.server = foxglove.start_server(
            name=settings.name, host=settings.host, port=settings.port, context=self.context,
            capabilities=[Capability.Services] if self.controls else [], server_listener=self.listener,
            supported_encodings=["json"], services=[self._service(c) for c in self.controls.values()],
            message_backlog_size=settings.backlog_messages, tls_cert=settings.tls_cert, tls_key=settings.tls_key)
        self.port = self.server.port
        self.convert_s = 0.0  # pump time spent converting and logging (the view's own cost)
        self.feed = feed  # None: the wiring submits every stream itself
        self._discovered: set[str] = set()  # streams that exist (advertised or about to be)
        # of those, the ones still taken to learn their channels: key -> until when (None: no message yet)
        self._pending: dict[str, float | None] = {}
        self._feeds: dict[str, object] = {}  # key -> its open subscription
        self._discover_lock = threading.Lock()

    # -- bus side (any thread; never blocks)
    def submit(self, key: str, payload: bytes, t_ns: int) -> None:
        if not self.mailbox.put(key, payload, t_ns):
            self.counters.inc("dropped/streams")

    def discover(self, key: str) -> None:
        """A stream exists (a service said it sends it): taken until its channels are advertised."""
        with self._discover_lock:
            if key in self._discovered:
                return
            if len(self._discovered) >= self.settings.max_streams:
                self.counters.inc("dropped/streams")
                return
            self._discovered.add(key)
            self._pending[key] = None

    def observe_stats(self, stats: ServiceStats, t_ns: int) -> None:
        """Every stats report (the arms' colours need each, not the latest)."""
        self.converter.tint.observe(stats, t_ns)

    # -- the pump
    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.settings.rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            next_t = max(next_t + period, time.monotonic())
            self.pump()
            stop.wait(max(0.0, next_t - time.monotonic()))

    def pump(self) -> int:
        """Convert and send the latest message of every stream; returns how many were sent."""
        t0 = time.perf_counter()
        self._follow_viewers()
        sent = 0
        for key, (payload, t_ns) in self.mailbox.take().items():
            try:
                sent += self._send(key, payload, t_ns)
            except DecodeError:  # the bus counts its own rejections; the view counts what it left out
                self.counters.inc("rejected/undecodable")
            except Exception:  # a viewing aid must never stop: count and go on
                self.counters.inc("errors/convert")
                log.warning("cannot show %s", key, exc_info=self.counters.get("errors/convert") == 1)
        self.convert_s += time.perf_counter() - t0
        return sent

    def _follow_viewers(self) -> None:
        """Take from the bus exactly the streams whose channels someone watches, and the new ones."""
        if self.feed is None:
            return
        now = time.monotonic()
        with self._discover_lock:
            for key in [k for k, until in self._pending.items() if until is not None and until < now]:
                del self._pending[key]
            wanted = set(self._pending) | {key for key in self._discovered & self._derived.keys()
                                           if self._watched(key, self._channels["/" + key])}
        for key in wanted - self._feeds.keys():
            try:
                self._feeds[key] = self.feed.open(key)
                self.counters.inc("feed/open")
            except Exception:  # the bus refused (closing, access control): try again next tick
                self.counters.inc("errors/feed")
                log.warning("cannot take %s from the bus", key, exc_info=self.counters.get("errors/feed") == 1)
        for key in self._feeds.keys() - wanted:
            self.feed.close(self._feeds.pop(key))
            self.counters.inc("feed/close")

    @property
    def topics(self) -> set[str]:
        """Every channel advertised so far."""
        return set(self._channels)

    def streams_of(self, topic: str) -> set[str]:
        """The streams a channel's messages come from."""
        return {key for key, topics in self._derived.items() if topic in topics or topic == "/" + key}

    @property
    def feeding(self) -> set[str]:
        """The streams taken from the bus now."""
        return set(self._feeds)

    def _send(self, key: str, payload: bytes, t_ns: int) -> int:
        topic = "/" + key
        json_channel = self._channels.get(topic)
        if json_channel is not None and not self._watched(key, json_channel) and not self._learning(key):
            self.counters.inc("skipped/no_viewer")
            return 0  # nobody looks: not even decoded (its first ones advertised the channels)
        msg: Message = decode(payload)
        if json_channel is None:
            cls = type(msg)
            json_channel = self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=cls.SCHEMA, encoding="jsonschema",
                                              data=jsonform.json_form_schema_bytes(cls)),
                message_encoding="json", context=self.context,
                metadata={"key": key, "bunny_schema": cls.SCHEMA})
        sent = 0
        if json_channel.has_sinks():
            json_channel.log(jsonform.to_json(msg), log_time=t_ns)
            sent += 1
        topics = self._derived.setdefault(key, set())
        with self._discover_lock:
            if self._pending.get(key, 0.0) is None:  # its first message: a few more show what it derives
                self._pending[key] = time.monotonic() + self.settings.discover_s
        for viz in self.converter.convert(key, msg, t_ns):
            channel = self._channels.get(viz.topic)
            if channel is None:
                name, encoding, data = schema_of(viz.schema)
                channel = self._channels[viz.topic] = foxglove.Channel(
                    viz.topic, schema=foxglove.Schema(name=name, encoding=encoding, data=data),
                    message_encoding="protobuf", context=self.context)
            topics.add(viz.topic)
            if channel.has_sinks():
                channel.log(viz.data, log_time=t_ns)
                sent += 1
        self.counters.inc("sent", sent)
        return sent

    def _learning(self, key: str) -> bool:
        with self._discover_lock:
            return key in self._pending

    def _watched(self, key: str, json_channel: foxglove.Channel) -> bool:
        return json_channel.has_sinks() or any(self._channels[t].has_sinks() for t in self._derived.get(key, ()))

    # -- controls
    def _service(self, control: Control) -> Service:
        schema = ServiceSchema(
            control.name,
            request=MessageSchema(encoding="json", schema=foxglove.Schema(
                name=control.request.__name__, encoding="jsonschema",
                data=json.dumps(control.request.model_json_schema()).encode())),
            response=MessageSchema(encoding="json", schema=foxglove.Schema(
                name=control.reply.SCHEMA, encoding="jsonschema",
                data=jsonform.json_form_schema_bytes(control.reply))))
        return Service(control.name, schema=schema, handler=lambda req: self._call(control, req))

    def _call(self, control: Control, req: ServiceRequest) -> bytes:
        """One call from a viewer. A request that does not parse raises: the SDK returns the
        message to the caller as the call's error."""
        self.counters.inc(f"control/{control.name}")
        try:
            if req.encoding not in ("json", ""):
                raise ValueError(f"requests are JSON, not {req.encoding}")
            payload = bytes(req.payload).strip() or b"{}"
            request = control.request.model_validate_json(payload)
        except (ValidationError, ValueError) as exc:
            self.counters.inc(f"control_rejected/{control.name}")
            raise ValueError(f"{control.name}: bad request: {exc}") from None
        log.info("control %s from viewer %s: %s", control.name, req.client_id, payload[:200].decode(errors="replace"))
        return jsonform.to_json(control.call(request))

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop serving. The SDK's stop waits for every client's closing handshake, which a viewer
        that never reads never completes: it gets ``timeout_s``, then the process goes on exiting."""
        stopper = threading.Thread(target=self.server.stop, name="view-stop", daemon=True)
        stopper.start()
        stopper.join(timeout_s)
        if stopper.is_alive():
            log.warning("viewers that do not read held the server's stop for %.1f s: leaving them", timeout_s)
