"""The lifecycle every service shares.

A service is a class with a pydantic config model and four hooks::

    class Echo(Service[EchoConfig]):
        name = "echo"
        config_model = EchoConfig

        def start(self) -> None:            # declare publishers/subscribers on self.bus
            ...
        def run(self, stop) -> None:        # optional main loop; default: wait for stop
            ...
        def gauges(self) -> dict[str, float]:   # optional values for ServiceStats
            ...
        def close(self) -> None:            # optional: release what start() took
            ...

:func:`main` turns it into a program: config from YAML, environment and CLI; structured
logging; the bus; a liveliness token; ServiceStats every ``stats_period_s``; SIGINT/SIGTERM ->
clean exit (well under 2 s). :class:`ServiceThread` runs the same service in-process (tests).
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any, ClassVar, Generic, Literal, TypeVar

import yaml
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bunny import exitreport, keys
from bunny.bus import Bus, BusConfig, BusError, Counters
from bunny.errors import BunnyError
from bunny.logs import fields, setup_logging
from bunny.loop import RateLoop
from bunny.messages import ServiceStats
from bunny.sched import Scheduling, apply_scheduling

ENV_PREFIX = "BUNNY_"
_KEY_CHUNK = re.compile(r"[^A-Za-z0-9_.-]")


def default_instance() -> str:
    """Instance name: the host name, made safe for a key-expression chunk."""
    return _KEY_CHUNK.sub("-", socket.gethostname()) or "local"


#: The robot every service runs unless told otherwise (a shipped robot file, bunny.robots.robotfile).
DEFAULT_ROBOT = "xarm7-ability"


class ServiceConfig(BaseModel):
    """Settings every service has. Services subclass this and add their own."""

    model_config = ConfigDict(extra="forbid")

    bus: BusConfig = Field(default_factory=BusConfig)
    instance: str = Field(default_factory=default_instance, pattern=r"^[A-Za-z0-9_.-]+$")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["text", "json"] = "text"
    stats_period_s: float = Field(default=1.0, gt=0)
    scheduling: Scheduling = Field(default_factory=Scheduling, description="CPU scheduling of the process "
                                   "(real-time for the control path; applied by the program, not in tests)")
    robot: str = Field(default=DEFAULT_ROBOT, min_length=1, description="The robot: a shipped robot's name "
                       "(bunny robots list) or a robot file")


C = TypeVar("C", bound=ServiceConfig)


class ConfigError(BunnyError, ValueError):
    """A configuration that cannot be loaded; the message says which source and key."""


# --------------------------------------------------------------------------- config loading
def load_config(
    model: type[C],
    *,
    file: str | Path | None = None,
    environ: dict[str, str] | None = None,
    overrides: Sequence[str] = (),
) -> C:
    """Build a config: defaults < YAML file < ``BUNNY_*`` environment < ``key.sub=value`` overrides.

    Environment names nest with double underscores: ``BUNNY_BUS__CONNECT='[tcp/10.0.0.2:7447]'``
    sets ``bus.connect``. Values (environment and overrides) are parsed as YAML scalars/lists.
    """
    # Layers merge onto the model's own defaults, so a partial override (say bus.listen) keeps
    # the rest of a service-specific default (a router's bus.mode) intact.
    data: dict[str, Any] = model().model_dump()
    if file is not None:
        try:
            loaded = yaml.safe_load(Path(file).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"cannot read config file {file}: {exc}") from exc
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {file} must hold a mapping, not {type(loaded).__name__}")
        _merge(data, loaded)
    env = os.environ if environ is None else environ
    for name, raw in sorted(env.items()):
        if name.startswith(ENV_PREFIX) and name != "BUNNY_CONFIG":
            path = name[len(ENV_PREFIX):].lower().split("__")
            if path[0] in model.model_fields:
                _set_path(data, path, _parse_value(raw, name))
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} is not KEY=VALUE")
        _set_path(data, key.split("."), _parse_value(raw, key))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"invalid {model.__name__}:\n{exc}") from exc


def _merge(into: dict[str, Any], layer: dict[str, Any]) -> None:
    for key, value in layer.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def _parse_value(raw: str, where: str) -> Any:
    try:
        return yaml.safe_load(raw) if raw.strip() else raw
    except yaml.YAMLError as exc:
        raise ConfigError(f"{where}: cannot parse {raw!r}: {exc}") from exc


def _set_path(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = node[part] = {}
        node = child
    node[path[-1]] = value


# --------------------------------------------------------------------------- the service base
class Service(Generic[C]):
    """Base of every service: subclasses set ``name`` and ``config_model`` and override hooks."""

    name: ClassVar[str]
    config_model: ClassVar[type[ServiceConfig]]
    #: Whether the service runs any robot file's robot (``robot``): it builds what it knows of the
    #: robot from the file, or knows nothing of the robot. One that does not runs the default robot
    #: only, and refuses another before anything starts.
    runs_any_robot: ClassVar[bool] = False

    def __init__(self, config: C, bus: Bus) -> None:
        self.config = config
        self.bus = bus
        self.counters: Counters = bus.counters
        self.log = logging.getLogger(f"bunny.{self.name}")
        self.loops: dict[str, RateLoop] = {}
        self.state: Literal["starting", "running", "degraded", "stopping"] = "starting"
        #: start() returned: what it creates exists. Until then the lifecycle never asks for
        #: gauges(), and close() must cope with a start() that failed half-way.
        self.started = False
        #: What the program exits with after a clean stop (a service may set it non-zero).
        self.exit_code = 0

    def start(self) -> None:
        """Declare publishers, subscribers and queryables. Must not block."""

    def run(self, stop: threading.Event) -> None:
        """The main loop; returns when ``stop`` is set. Default: nothing but waiting."""
        stop.wait()

    def gauges(self) -> dict[str, float]:
        """Current values reported in ServiceStats."""
        return {}

    def close(self) -> None:
        """Release what start() took (the bus closes its own handles). Also called when start()
        raised half-way: release only what exists, never raise over the start's error."""


class _Lifecycle:
    """Owns one service instance from bus open to bus close."""

    def __init__(self, cls: type[Service[Any]], config: ServiceConfig, stop: threading.Event,
                 session: zenoh.Session | None = None) -> None:
        self.cls = cls
        self.config = config
        self.stop = stop
        #: A session shared with the other services of this process (:func:`run_group`), or None:
        #: the service opens its own.
        self._session = session
        self.started = threading.Event()
        self.service: Service[Any] | None = None
        #: The exception that ended the service, if one did.
        self.error: BaseException | None = None
        self._t0 = time.monotonic()

    def run(self) -> None:
        log = logging.getLogger(f"bunny.{self.cls.name}")
        bus = self._open_bus(log)
        if bus is None:
            return
        with bus:
            service = self.cls(self.config, bus)
            self.service = service
            stats_pub = bus.publisher(keys.STATS(service=self.cls.name, instance=self.config.instance))
            bus.declare_alive(keys.alive(self.cls.name, self.config.instance))
            stats_thread = threading.Thread(target=self._publish_stats, args=(service, stats_pub),
                                            name=f"{self.cls.name}-stats", daemon=True)
            try:
                service.start()
                service.started = True
                service.state = "running"
                stats_thread.start()
                self.started.set()
                log.info("running", extra=fields(instance=self.config.instance))
                service.run(self.stop)
            finally:
                self.stop.set()
                service.state = "stopping"
                if stats_thread.is_alive():
                    stats_thread.join(timeout=1.0)
                self._send_stats(service, stats_pub)
                try:
                    service.close()
                except Exception:
                    if service.started:
                        raise
                    log.exception("close() after a failed start() raised")  # the start's error is the one to report
                finally:
                    log.info("stopped", extra=fields(uptime_s=round(time.monotonic() - self._t0, 3)))

    def _open_bus(self, log: logging.Logger) -> Bus | None:
        """Join the bus, retrying while a router is not up yet; None if stopped first."""
        if self._session is not None:
            return Bus(self._session, self.cls.name, owns_session=False)
        return open_bus_retrying(self.config.bus, self.cls.name, self.stop, log)

    def _publish_stats(self, service: Service[Any], pub: Any) -> None:
        while not self.stop.wait(self.config.stats_period_s):
            self._send_stats(service, pub)

    def _send_stats(self, service: Service[Any], pub: Any) -> None:
        try:
            gauges = service.gauges() if service.started else {}  # after a failed start: nothing to gauge
            pub.put(ServiceStats(
                service=self.cls.name,
                instance=self.config.instance,
                stamp_ns=time.time_ns(),
                uptime_s=time.monotonic() - self._t0,
                state=service.state,
                counters=service.counters.snapshot(),
                gauges=gauges,
                loops={name: loop.take_stats() for name, loop in service.loops.items()},
            ))
        except Exception:  # stats must never take a service down
            logging.getLogger(f"bunny.{self.cls.name}").exception("cannot publish stats")


class ServiceThread:
    """Runs a service in a thread of this process (for tests and embedding)::

        with ServiceThread(Monitor, config) as svc:
            svc.service ...
    """

    def __init__(self, cls: type[Service[Any]], config: ServiceConfig, *, start_timeout_s: float = 10.0) -> None:
        self._stop = threading.Event()
        self._life = _Lifecycle(cls, config, self._stop)
        self._thread = threading.Thread(target=self._run, name=f"service-{cls.name}", daemon=True)
        self._start_timeout_s = start_timeout_s
        self.error: BaseException | None = None

    def _run(self) -> None:
        try:
            self._life.run()
        except BaseException as exc:  # surfaced to the test through .error and stop()
            self.error = exc
            self._life.started.set()

    @property
    def service(self) -> Any:
        return self._life.service

    def __enter__(self) -> ServiceThread:
        self._thread.start()
        if not self._life.started.wait(self._start_timeout_s):
            self.stop()
            raise TimeoutError(f"{self._life.cls.name} did not start")
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise TimeoutError(f"{self._life.cls.name} did not stop within {timeout_s} s")
        if self.error is not None:
            raise self.error


# --------------------------------------------------------------------------- command line
def add_common_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", default=os.environ.get("BUNNY_CONFIG"),
                        help="YAML config file (default: $BUNNY_CONFIG)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override one setting, e.g. --set stats_period_s=0.5 (repeatable)")
    parser.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh mode")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append", help="Zenoh endpoint to listen on")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    parser.add_argument("--log-format", choices=["text", "json"])
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    parser.add_argument("--robot", metavar="NAME_OR_FILE", help=f"the robot (default {DEFAULT_ROBOT}; "
                        "bunny robots list)")


def config_from_args(model: type[C], args: argparse.Namespace) -> C:
    overrides = list(args.set)
    if args.mode:
        overrides.append(f"bus.mode={args.mode}")
    if args.connect:
        overrides.append(f"bus.connect=[{', '.join(args.connect)}]")
    if args.listen:
        overrides.append(f"bus.listen=[{', '.join(args.listen)}]")
    if args.log_level:
        overrides.append(f"log_level={args.log_level}")
    if args.log_format:
        overrides.append(f"log_format={args.log_format}")
    if args.robot:
        overrides.append(f"robot={args.robot}")
    return load_config(model, file=args.config, overrides=overrides)


def check_robot(cls: type[Service[Any]], config: ServiceConfig) -> None:
    """Refuse, before anything starts, a robot a service cannot run: another robot than the default
    for a service that does not read robot files yet."""
    if config.robot != DEFAULT_ROBOT and not cls.runs_any_robot:
        raise ConfigError(f"{cls.name} runs the {DEFAULT_ROBOT} robot only (it does not read robot files "
                          f"yet), not robot={config.robot}")


def main(cls: type[Service[Any]], argv: Sequence[str] | None = None,
         parser: argparse.ArgumentParser | None = None) -> int:
    """Run ``cls`` as a program until SIGINT/SIGTERM. Returns the exit code."""
    parser = parser or argparse.ArgumentParser(prog=f"bunny {cls.name}", description=cls.__doc__)
    add_common_args(parser)
    args = parser.parse_args(argv)
    try:
        config = config_from_args(cls.config_model, args)
        check_robot(cls, config)
    except ConfigError as exc:
        print(f"bunny {cls.name}: {exc}", file=sys.stderr)
        exitreport.write(False, "ConfigError: " + " ".join(str(exc).split()))
        return 2
    if args.print_config:
        print(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False), end="")
        return 0
    setup_logging(config.log_level, config.log_format)
    # before any thread starts: the bus's and the service's threads inherit it
    apply_scheduling(config.scheduling, logging.getLogger(f"bunny.{cls.name}"))
    stop = _stop_on_signals(logging.getLogger(f"bunny.{cls.name}"))
    life = _Lifecycle(cls, config, stop)
    # The service runs in a worker thread so the main thread stays free to take signals
    # (a Zenoh call in progress would otherwise delay them).
    worker = threading.Thread(target=_guarded, args=(life,), name=cls.name)
    worker.start()
    while worker.is_alive():
        worker.join(0.1)
    exitreport.write(life.started.is_set(), life.error)
    if life.error is not None:
        return 1
    return life.service.exit_code if life.service is not None else 0


def main_group(members: Sequence[tuple[type[Service[Any]], ServiceConfig]]) -> int:
    """Run several services as one program until SIGINT/SIGTERM (:func:`run_group`); the process
    takes its members' most urgent scheduling. Returns the exit code."""
    if not members:
        raise ConfigError("a group needs at least one service")
    first = members[0][1]
    setup_logging(first.log_level, first.log_format)
    log = logging.getLogger("bunny.group")
    apply_scheduling(max((c.scheduling for _, c in members), key=_urgency), log)
    return run_group(members, _stop_on_signals(log))


def run_group(members: Sequence[tuple[type[Service[Any]], ServiceConfig]], stop: threading.Event) -> int:
    """Run several services as components of one process, on one Zenoh session, until ``stop``
    (as ROS 2 composition runs nodes in one process). Messages between them take Zenoh's
    in-process path: no socket, no transport thread; each still decodes and validates what it
    receives, and keeps its own liveliness token, stats, counters and threads. A member that ends,
    or fails, ends them all (a supervisor restarts the group). Their bus settings must agree (one
    session). Returns the exit code: 1 if a member failed, else the highest a member asked for."""
    names = [cls.name for cls, _ in members]
    if not names or len(set(names)) != len(names):
        raise ConfigError(f"a group runs one or more services, each once, got {names}")
    for cls, config in members:
        check_robot(cls, config)
    bus_config = members[0][1].bus
    for cls, config in members[1:]:
        if config.bus != bus_config:
            raise ConfigError(f"a group shares one bus session: {cls.name}'s bus settings differ from "
                              f"{members[0][0].name}'s ({config.bus.model_dump()} != {bus_config.model_dump()})")
    group_bus = open_bus_retrying(bus_config, "+".join(names), stop, logging.getLogger("bunny.group"))
    if group_bus is None:
        return 0
    lives = [_Lifecycle(cls, config, stop, group_bus.session) for cls, config in members]
    workers = [threading.Thread(target=_guarded, args=(life,), name=life.cls.name) for life in lives]
    try:
        for worker in workers:
            worker.start()
        for worker in workers:
            while worker.is_alive():
                worker.join(0.1)
    finally:
        group_bus.close()  # after every member has closed its own handles
    failed = [(life.cls.name, life.error) for life in lives if life.error is not None]
    exitreport.write(all(life.started.is_set() for life in lives),
                     f"{failed[0][0]}: {exitreport.one_line(failed[0][1])}" if failed else None)
    if failed:
        return 1
    return max((life.service.exit_code for life in lives if life.service is not None), default=0)


def _urgency(s: Scheduling) -> tuple[int, int]:
    """Real-time before normal, then the higher priority (or the lower niceness)."""
    return (1, s.priority) if s.policy != "normal" else (0, -s.nice)


def _stop_on_signals(log: logging.Logger) -> threading.Event:
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop


def open_bus_retrying(config: BusConfig, name: str, stop: threading.Event, log: logging.Logger) -> Bus | None:
    """Join the bus, retrying while a router is not up yet; None if ``stop`` was set first."""
    # Short attempts: a blocked zenoh.open cannot see the stop event, and SIGTERM must end
    # the process within 2 s even while the router is down.
    attempt = config.model_copy(update={"open_timeout_s": min(0.5, config.open_timeout_s)})
    backoff_s = 0.2
    while not stop.is_set():
        try:
            return Bus.open(attempt, name)
        except BusError as exc:
            log.warning("bus not reachable, retrying", extra=fields(error=str(exc), retry_s=backoff_s))
            if stop.wait(backoff_s):
                break
            backoff_s = min(backoff_s * 2, 5.0)
    return None


def _guarded(life: _Lifecycle) -> None:
    try:
        life.run()
    except Exception as exc:
        logging.getLogger(f"bunny.{life.cls.name}").exception("service failed: %s", exitreport.one_line(exc))
        life.error = exc
        life.stop.set()
