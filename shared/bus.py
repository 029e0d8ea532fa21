"""A thin typed layer over zenoh-python: the only place that touches Zenoh.

    with Bus.open(BusConfig(connect=["tcp/127.0.0.1:7447"]), name="arm-control") as bus:
        pub = bus.publisher(keys.ARM_COMMAND(side="left"))      # the topic carries type and QoS
        frames = bus.latest(keys.HAND_FRAMES)                   # control loops
        bus.subscribe(keys.JOINT_STATE(side="left"), on_state)  # callbacks
        bus.serve(keys.ARM_INIT_RPC, on_init)                   # requests

A malformed payload on any key is counted (``counters["rejected/<key>"]``), logged at a limited
rate, and dropped: it never reaches a callback and never kills a subscriber. An exception in a
user callback is caught, counted and logged the same way.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, Literal, TypeVar

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from bunny.codec import DecodeError, decode, encode
from bunny.errors import BunnyError
from bunny.logs import RateLimiter, fields
from bunny.messages import Message
from bunny.stat_names import BusCounter, per_key

if TYPE_CHECKING:
    from bunny.keys import Rpc, Topic

M = TypeVar("M", bound=Message)
Q = TypeVar("Q", bound=Message)
R = TypeVar("R", bound=Message)

log = logging.getLogger("bunny.bus")


class BusError(BunnyError, RuntimeError):
    """The bus could not do what was asked (open, request)."""


class RequestError(BusError):
    """A request got no valid reply: timeout, no server, an error reply or a bad payload."""


# --------------------------------------------------------------------------- config
class BusConfig(BaseModel):
    """Where and how a service joins the bus.

    With a Zenoh config file (``zenoh_config``, else ``$ZENOH_CONFIG``) the file decides, and
    ``mode``/``connect``/``listen`` override it only where they are set (not None). Without a
    file, unset values mean a client of the router on ``tcp/127.0.0.1:7447``. Multicast
    scouting stays off unless enabled here.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] | None = None
    connect: list[str] | None = None
    listen: list[str] | None = None
    zenoh_config: str | None = Field(default=None, description="Path of a Zenoh JSON5 config file")
    multicast_scouting: bool = False
    open_timeout_s: float = Field(default=5.0, gt=0, description="Give up joining after this long")

    def to_zenoh(self) -> zenoh.Config:
        path = self.zenoh_config or os.environ.get("ZENOH_CONFIG")
        cfg = zenoh.Config.from_file(path) if path else zenoh.Config()
        mode: str | None = self.mode
        connect = self.connect
        if not path:
            mode, connect = mode or DEFAULT_MODE, DEFAULT_CONNECT if connect is None else connect
        if mode is not None:
            cfg.insert_json5("mode", json.dumps(mode))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(connect))
        if self.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(self.listen))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        cfg.insert_json5("scouting/delay", "0")
        # Stamp every sample at the source: receivers can measure age without trusting payloads.
        cfg.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
        if json.loads(cfg.get_json("mode")) == "client":
            # bounded joins: the service lifecycle retries, and SIGTERM must not wait on a join
            cfg.insert_json5("connect/timeout_ms", json.dumps(int(self.open_timeout_s * 1000)))
        return cfg


#: Without a Zenoh config file: a client of the router on this host.
DEFAULT_MODE = "client"
DEFAULT_CONNECT = ["tcp/127.0.0.1:7447"]


# --------------------------------------------------------------------------- QoS
@dataclass(frozen=True)
class Qos:
    """How a stream is sent."""

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool


#: Commands and anything a control loop waits on: newest wins, never queued behind data.
CONTROL = Qos(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, express=True)
#: Measurements and everything the recorder must not lose: block rather than drop.
DATA = Qos(zenoh.Priority.DATA, zenoh.CongestionControl.BLOCK, express=False)
#: Stats and status: droppable, low priority.
BACKGROUND = Qos(zenoh.Priority.BACKGROUND, zenoh.CongestionControl.DROP, express=False)


def encoding_of(cls: type[Message]) -> zenoh.Encoding:
    return zenoh.Encoding(f"application/msgpack;{cls.SCHEMA}")


# --------------------------------------------------------------------------- counters
class Counters:
    """Thread-safe named event counters (reported in ServiceStats)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


# --------------------------------------------------------------------------- handles
@dataclass(frozen=True, slots=True)
class Received(Generic[M]):
    """A decoded message with when it was sent (source HLC stamp) and received, in ns."""

    msg: M
    key: str
    sent_ns: int | None
    received_ns: int
    payload: bytes = b""  # the bytes as received (lossless recording keeps fields a newer minor adds)

    @property
    def age_s(self) -> float:
        return (time.time_ns() - (self.sent_ns or self.received_ns)) * 1e-9


class Publisher(Generic[M]):
    """Publishes messages of one type on one key."""

    def __init__(self, zpub: zenoh.Publisher, cls: type[M], key: str, counters: Counters) -> None:
        self._zpub = zpub
        self._cls = cls
        self.key = key
        self._counters = counters

    def put(self, msg: M) -> None:
        if type(msg) is not self._cls:
            raise TypeError(f"{self.key} carries {self._cls.__name__}, not {type(msg).__name__}")
        self._zpub.put(encode(msg))
        self._counters.inc(per_key(BusCounter.SENT, self.key))

    @property
    def has_subscribers(self) -> bool:
        status: Any = self._zpub.matching_status  # a MatchingStatus (zenoh's stub says bool)
        return bool(status.matching)

    def close(self) -> None:
        self._zpub.undeclare()


class Latest(Generic[M]):
    """Latest-only subscription (a ring of one): what a fixed-rate control loop reads.

    :meth:`get` returns the newest valid message seen so far (or None), never blocks, and never
    returns a message older than one already returned. Its ``received_ns`` is when the sample
    *arrived* (wall clock), not when :meth:`get` decoded it: a command that waited for a busy
    loop shows its true age. With ``wake``, every arriving sample also sets that event (a loop
    waiting on it reacts at once); decoding happens in :meth:`get`, on the reader's thread.
    """

    def __init__(self, bus: Bus, key: str, cls: type[M], wake: threading.Event | None = None) -> None:
        self._bus = bus
        self._cls = cls
        self.key = key
        self._last: Received[M] | None = None
        self._wake = wake
        self._slot: tuple[zenoh.Sample, int] | None = None  # the newest sample not yet taken, and its arrival
        self._slot_lock = threading.Lock()
        self._sub = bus.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrived_ns = time.time_ns()
        with self._slot_lock:
            self._slot = (sample, arrived_ns)  # replaces any not yet taken
        if self._wake is not None:
            self._wake.set()

    def get(self) -> Received[M] | None:
        with self._slot_lock:
            slot, self._slot = self._slot, None
        if slot is not None:
            received = self._bus._decode(slot[0], self._cls, slot[1])
            if received is not None:
                self._last = received
        return self._last

    def close(self) -> None:
        self._sub.undeclare()


@dataclass(frozen=True, slots=True)
class Replied(Generic[M]):
    """One server's reply to a request, and which session sent it (its Zenoh id)."""

    replier: str
    reply: M


def _replier(reply: zenoh.Reply) -> str:
    rid = reply.replier_id
    return "?" if rid is None else str(rid.zid)


def _summary(msg: Message) -> str:
    text = ", ".join(f"{k}={v!r}" for k, v in msg.model_dump().items())
    return text if len(text) <= 120 else text[:119] + "…"


# --------------------------------------------------------------------------- the bus
class Bus:
    """One Zenoh session with typed publishers, subscribers, request/reply and liveliness."""

    def __init__(self, session: zenoh.Session, name: str, counters: Counters | None = None, *,
                 owns_session: bool = True) -> None:
        self.session = session
        #: False: the session is shared with other services of this process (``run_group``);
        #: closing this bus releases its own handles and leaves the session to its owner.
        self._owns_session = owns_session
        self.name = name
        self.counters = counters or Counters()
        self._limiter = RateLimiter(period_s=1.0)
        self._handles: list[Any] = []
        self._closed = False

    @classmethod
    def open(cls, config: BusConfig, name: str, counters: Counters | None = None) -> Bus:
        """Join the bus. Raises BusError if no router answers within ``open_timeout_s``."""
        try:
            session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as exc:
            raise BusError(f"cannot join the bus (mode {config.mode or 'from config'}, "
                           f"connect={config.connect}): {exc}") from exc
        return cls(session, name, counters)

    # -- context manager: sessions are always closed (zenoh-python hangs at exit otherwise)
    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for handle in reversed(self._handles):
            try:
                handle.undeclare()
            except Exception:  # already gone with a failed session: nothing left to release
                pass
        self._handles.clear()
        if self._owns_session:
            self.session.close()

    # -- publish / subscribe
    def publisher(self, topic: Topic[M], *, qos: Qos | None = None) -> Publisher[M]:
        """Publishes ``topic``'s messages with its QoS (``qos`` overrides it: benchmarks, tests)."""
        qos = qos or topic.qos
        zpub = self.session.declare_publisher(
            topic.key,
            encoding=encoding_of(topic.type),
            priority=qos.priority,
            congestion_control=qos.congestion,
            express=qos.express,
        )
        self._handles.append(zpub)
        return Publisher(zpub, topic.type, topic.key, self.counters)

    def subscribe(self, topic: Topic[M], callback: Callable[[Received[M]], None]) -> zenoh.Subscriber[None]:
        """Calls ``callback`` on a Zenoh thread for every valid message of ``topic`` (never
        concurrently). A topic whose key is a pattern (``keys.STATS.pattern``) takes every key it matches."""
        return self._subscribe(topic.key, topic.type, callback)

    def subscribe_any(self, key_expr: str, callback: Callable[[Received[Message]], None]) -> zenoh.Subscriber[None]:
        """Every valid message of any known type on ``key_expr`` (a recorder, a tracer)."""
        return self._subscribe(key_expr, None, callback)

    def subscribe_payloads(self, key_expr: str, callback: Callable[[str, bytes, int], None]) -> zenoh.Subscriber[None]:
        """``callback(key, payload, received_ns)`` for every sample on ``key_expr``, not decoded: for
        a consumer that keeps the latest of each stream and decodes only what it uses (the live
        view decodes ~20 of a stream's 100 messages a second, and none while nobody watches)."""
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            self.counters.inc(per_key(BusCounter.RECEIVED, key))
            try:
                callback(key, sample.payload.to_bytes(), time.time_ns())
            except Exception:
                self._reject(key, BusCounter.CALLBACK_ERROR, "callback raised", exc_info=True)

        sub = self.session.declare_subscriber(key_expr, on_sample)
        self._handles.append(sub)
        return sub

    def unsubscribe(self, sub: zenoh.Subscriber[None]) -> None:
        """Undeclare one subscription before the bus closes (a consumer that follows its readers)."""
        if sub in self._handles:
            self._handles.remove(sub)
            sub.undeclare()

    def _subscribe(self, key: str, cls: type[M] | None,
                   callback: Callable[[Received[M]], None]) -> zenoh.Subscriber[None]:
        def on_sample(sample: zenoh.Sample) -> None:
            received = self._decode(sample, cls)
            if received is None:
                return
            try:
                callback(received)
            except Exception:
                self._reject(str(sample.key_expr), BusCounter.CALLBACK_ERROR, "callback raised", exc_info=True)

        sub = self.session.declare_subscriber(key, on_sample)
        self._handles.append(sub)
        return sub

    def latest(self, topic: Topic[M], wake: threading.Event | None = None) -> Latest[M]:
        latest = Latest(self, topic.key, topic.type, wake)
        self._handles.append(latest._sub)
        return latest

    # -- request / reply
    def serve(self, rpc: Rpc[Q, R], handler: Callable[[Q], R]) -> zenoh.Queryable[None]:
        """Answer ``rpc``'s requests; a bad request or a handler error gets an error reply."""
        key, cls = rpc.key, rpc.request

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            try:
                request = decode(payload.to_bytes() if payload is not None else b"", cls)
            except DecodeError as exc:
                self._reject(key, BusCounter.REJECTED, str(exc))
                query.reply_err(str(exc))
                return
            try:
                reply = handler(request)
            except Exception as exc:
                self._reject(key, BusCounter.HANDLER_ERROR, f"handler raised: {exc}", exc_info=True)
                query.reply_err(f"{type(exc).__name__}: {exc}")
                return
            query.reply(key, encode(reply), encoding=encoding_of(type(reply)))

        queryable = self.session.declare_queryable(key, on_query)
        self._handles.append(queryable)
        return queryable

    def request(self, rpc: Rpc[Q, R], request: Q, *, timeout_s: float = 2.0) -> R:
        """Send one request and return its server's valid reply. Raises RequestError, also when
        more than one server answers: a key has one server, and a second one (an impostor, a
        stale duplicate) is named rather than trusted. Every server got the request all the same
        (:meth:`request_all`)."""
        replies = self.request_all(rpc, request, timeout_s=timeout_s)
        if len({r.replier for r in replies}) > 1:
            said = "; ".join(f"{r.replier}: {_summary(r.reply)}" for r in replies)
            raise RequestError(f"{rpc.key}: {len(replies)} servers answered, expected one: {said}")
        return replies[0].reply

    def request_all(self, rpc: Rpc[Q, R], request: Q, *, timeout_s: float = 2.0) -> list[Replied[R]]:
        """Send one request to every server of ``rpc`` and return each one's valid reply (at least
        one). Raises RequestError on no reply within ``timeout_s``, an error reply or a bad one.

        The query goes to all matching queryables (not Zenoh's default, the best match alone,
        which any session could take with a ``complete`` queryable) and keeps every reply (no
        consolidation, which would keep one per key). Zenoh answers at once with nothing while no
        queryable is known for the key (a service still starting, or its declaration not yet
        propagated): the request is sent again until ``timeout_s``. Nothing ran on a server in
        that case, so resending is safe.
        """
        key, reply_cls = rpc.key, rpc.reply
        payload, encoding = encode(request), encoding_of(type(request))
        deadline = time.monotonic() + timeout_s
        while (remaining_s := deadline - time.monotonic()) > 0:
            out: list[Replied[R]] = []
            for reply in self.session.get(key, payload=payload, timeout=remaining_s, encoding=encoding,
                                          target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE):
                replier = _replier(reply)
                if reply.ok is None:
                    detail = reply.err.payload.to_string() if reply.err is not None else "?"
                    raise RequestError(f"{key}: error reply from {replier}: {detail}")
                try:
                    out.append(Replied(replier, decode(reply.ok.payload.to_bytes(), reply_cls)))
                except DecodeError as exc:
                    raise RequestError(f"{key}: bad reply from {replier}: {exc}") from exc
            if out:
                return out
            time.sleep(min(0.02, max(0.0, deadline - time.monotonic())))
        raise RequestError(f"{key}: no reply within {timeout_s} s (is the service running?)")

    # -- liveliness
    def declare_alive(self, key: str) -> zenoh.LivelinessToken:
        token = self.session.liveliness().declare_token(key)
        self._handles.append(token)
        return token

    def watch_alive(self, key: str, callback: Callable[[str, bool], None]) -> zenoh.Subscriber[None]:
        """``callback(key, alive)`` for every token matching ``key``, existing ones included."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._reject(key, BusCounter.CALLBACK_ERROR, "liveliness callback raised", exc_info=True)

        sub = self.session.liveliness().declare_subscriber(key, on_sample, history=True)
        self._handles.append(sub)
        return sub

    # -- internals
    def _decode(self, sample: zenoh.Sample, cls: type[M] | None, received_ns: int | None = None) -> Received[M] | None:
        """``sample`` decoded; ``received_ns``: when it arrived (default: now)."""
        received_ns = time.time_ns() if received_ns is None else received_ns
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        try:
            msg = decode(payload, cls)
        except DecodeError as exc:
            self._reject(key, BusCounter.REJECTED, str(exc))
            return None
        stamp = sample.timestamp
        sent_ns = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else None
        self.counters.inc(per_key(BusCounter.RECEIVED, key))
        return Received(msg, key, sent_ns, received_ns, payload)

    def _reject(self, key: str, what: BusCounter, detail: str, exc_info: bool = False) -> None:
        self.counters.inc(per_key(what, key))
        ok, suppressed = self._limiter.allow(per_key(what, key))
        if ok:
            log.warning("%s on %s: %s", what, key, detail, exc_info=exc_info,
                        extra=fields(key=key, what=what, suppressed=suppressed))
