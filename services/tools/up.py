"""``bunny up``: the services as separate processes, supervised.

A service that exits on its own is restarted with exponential backoff (reported on stderr and
counted); SIGINT/SIGTERM stop every process in reverse start order (SIGTERM, then SIGKILL after
a grace period). A service that keeps failing before it ever runs (``RestartPolicy.crash_loop_after``
times in a row) is a crash loop: said once, plainly, with its error (``bunny.exitreport``); it
is still restarted with backoff, as systemd would. The restart policy is pure logic
(:class:`RestartPolicy`); :class:`Supervisor` owns the processes.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from bunny import exitreport
from bunny.logs import fields, setup_logging
from bunny.service import DEFAULT_ROBOT
from bunny_services.registry import BY_NAME, CONTROL_PATH, DEPLOYED, PIPELINE, REALTIME

log = logging.getLogger("bunny.up")

#: How the services' data travels. ``routed``: every message through the router (a client each).
#: ``direct``: the services are Zenoh peers that meet through the router (its gossip) and then
#: send to one another over their own loopback links, one hop instead of two. The router still
#: serves clients (the monitor, ``bunny demo``'s tracing) and liveliness. On a loaded 2-core
#: machine the router's hop was most of the hand path's latency (``benchmarks/README.md``).
Topology = Literal["direct", "routed"]


def default_topology(endpoint: str) -> Topology:
    """``direct`` for a plain-TCP router on the loopback (every service on this host), else
    ``routed``: across hosts, and over TLS, where the router's access control must see every
    command (the secure variant), the data goes through the router."""
    scheme, host = _scheme_host(endpoint)
    if scheme != "tcp":
        return "routed"
    try:
        return "direct" if host == "localhost" or ipaddress.ip_address(host.strip("[]")).is_loopback else "routed"
    except ValueError:
        return "routed"


def _scheme_host(endpoint: str) -> tuple[str, str]:
    """``tcp/127.0.0.1:7447`` -> ``("tcp", "127.0.0.1")`` (an IPv6 host keeps its brackets)."""
    scheme, _, address = endpoint.partition("/")
    return scheme, address.rsplit(":", 1)[0]


def _peer_listen(endpoint: str) -> str:
    """Where a ``direct`` peer listens: a free port on the router's loopback address."""
    return f"tcp/{_scheme_host(endpoint)[1]}:0"


@dataclass(frozen=True)
class ProcessSpec:
    """One supervised program: ``command`` is a full argv (a bunny service or any helper)."""

    name: str
    command: tuple[str, ...]
    #: A helper that reads commands on stdin (it gets a pipe that stays open) and whose stdout is
    #: not for the operator (discarded), such as the emulated glove board.
    helper: bool = False
    #: Niceness added at start (see ``NICE``): > 0 yields the CPU to the services.
    nice: int = 0
    #: Its stdout goes to stderr, with the logs: the caller's own stdout stays clean (``--json``).
    stdout_to_stderr: bool = False

    @classmethod
    def bunny(cls, name: str, *args: str) -> ProcessSpec:
        return cls(name, (sys.executable, "-m", "bunny_services.cli", name, *args))


#: Scheduling: stand-ins for hardware that has its own processor in reality (the emulated glove
#: boards: an AVR each) yield the CPU to the services. The recorder does not: niced, it fell
#: seconds behind on a loaded 2-core machine (a backlog to drain at stop, lost on a kill).
#: The live view is a viewing aid: it yields the CPU to the pipeline too (on the 2-core VM, at
#: normal priority its 10-20 % of a core raised the arm path's p50 by half: benchmarks/bench_view.py).
#: Raising niceness needs no privileges.
NICE: dict[str, int] = {"glove": 10, "view": 10}


@dataclass(frozen=True)
class RestartPolicy:
    """Backoff after a crash: ``initial_s`` doubling up to ``max_s``; a run that lasted
    ``stable_after_s`` counts as healthy and resets the backoff. ``crash_loop_after`` exits in a
    row, each before the program ever ran, make a crash loop."""

    initial_s: float = 0.5
    max_s: float = 10.0
    stable_after_s: float = 30.0
    crash_loop_after: int = 3

    def delay_s(self, consecutive_failures: int) -> float:
        return min(self.max_s, self.initial_s * 2 ** max(0, consecutive_failures - 1))

    def failures_after(self, previous_failures: int, ran_for_s: float) -> int:
        return 1 if ran_for_s >= self.stable_after_s else previous_failures + 1

    def start_failures_after(self, previous: int, report: exitreport.ExitReport | None, ran_for_s: float) -> int:
        """Exits in a row that came before the program ran: its report says so; a program that
        left none (killed, or not a bunny program) counts if it exited within ``stable_after_s``."""
        never_ran = not report.ran if report is not None else ran_for_s < self.stable_after_s
        return previous + 1 if never_ran else 0


@dataclass
class _Child:
    spec: ProcessSpec
    proc: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    failures: int = 0
    restart_at: float | None = None
    restarts: int = 0
    exit_codes: list[int] = field(default_factory=list)
    #: Exits in a row before it ever ran (``RestartPolicy.start_failures_after``).
    start_failures: int = 0
    #: Why it last exited: its own report's error, else the exit code or signal.
    last_error: str | None = None


class Supervisor:
    def __init__(self, specs: Sequence[ProcessSpec], policy: RestartPolicy = RestartPolicy(), *,
                 env: dict[str, str] | None = None, stop_grace_s: float = 5.0) -> None:
        self.policy = policy
        self.stop_grace_s = stop_grace_s
        self._env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self._children = [_Child(s) for s in specs]
        self._lock = threading.Lock()
        self._reports = Path(tempfile.mkdtemp(prefix="bunny-exits-"))  # one exit report per child

    def start(self) -> None:
        for child in self._children:
            self._spawn(child)

    def poll(self) -> None:
        """Notice exits and do due restarts (call it a few times a second)."""
        now = time.monotonic()
        with self._lock:
            for child in self._children:
                if child.proc is not None and (code := child.proc.poll()) is not None:
                    ran_for = now - child.started_at
                    child.failures = self.policy.failures_after(child.failures, ran_for)
                    child.exit_codes.append(code)
                    report = exitreport.read(self._report_path(child))
                    child.start_failures = self.policy.start_failures_after(child.start_failures, report, ran_for)
                    child.last_error = report.error if report is not None and report.error else _exit_text(code)
                    delay = self.policy.delay_s(child.failures)
                    child.proc, child.restart_at = None, now + delay
                    log.warning("%s exited (code %s after %.1f s); restarting in %.1f s",
                                child.spec.name, code, ran_for, delay,
                                extra=fields(service=child.spec.name, code=code, restart_in_s=delay))
                    if child.start_failures == self.policy.crash_loop_after:  # once per crash loop
                        log.error("%s fails at start (%d times in a row): %s; still restarting with backoff",
                                  child.spec.name, child.start_failures, child.last_error,
                                  extra=fields(service=child.spec.name, error=child.last_error))
                elif child.proc is None and child.restart_at is not None and now >= child.restart_at:
                    child.restarts += 1
                    self._spawn(child)

    def pids(self) -> dict[str, int | None]:
        with self._lock:
            return {c.spec.name: (c.proc.pid if c.proc else None) for c in self._children}

    def restarts(self) -> dict[str, int]:
        with self._lock:
            return {c.spec.name: c.restarts for c in self._children}

    def crash_loops(self) -> dict[str, str]:
        """The programs in a crash loop (they failed ``crash_loop_after`` times in a row before
        ever running) and their last error."""
        with self._lock:
            return {c.spec.name: c.last_error or "?" for c in self._children
                    if c.start_failures >= self.policy.crash_loop_after}

    def stop(self) -> dict[str, int | None]:
        """SIGTERM in reverse order, SIGKILL whatever is left after the grace period."""
        with self._lock:
            running = [(c, c.proc) for c in reversed(self._children) if c.proc is not None]
            for child, proc in running:
                child.restart_at = None
                proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + self.stop_grace_s
            codes: dict[str, int | None] = {}
            for child, proc in running:
                try:
                    codes[child.spec.name] = proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.error("%s ignored SIGTERM for %.0f s: killing it", child.spec.name, self.stop_grace_s)
                    proc.kill()
                    codes[child.spec.name] = proc.wait()
                if proc.stdin is not None:
                    proc.stdin.close()
                child.proc = None
            for child in self._children:
                child.restart_at = None
        shutil.rmtree(self._reports, ignore_errors=True)
        return codes

    def _report_path(self, child: _Child) -> Path:
        return self._reports / f"{child.spec.name}.json"

    def _spawn(self, child: _Child) -> None:
        helper = child.spec.helper
        report = self._report_path(child)
        report.unlink(missing_ok=True)  # a report is this run's, never the previous one's
        self._reports.mkdir(exist_ok=True)
        child.proc = subprocess.Popen(child.spec.command, env={**self._env, exitreport.ENV: str(report)},
                                      stdin=subprocess.PIPE if helper else None,
                                      stdout=subprocess.DEVNULL if helper else
                                      2 if child.spec.stdout_to_stderr else None)  # 2: our stderr's descriptor
        if child.spec.nice:
            # at once, before the child's interpreter starts threads (Linux niceness is per thread,
            # inherited by the threads it creates)
            try:
                os.setpriority(os.PRIO_PROCESS, child.proc.pid, os.getpriority(os.PRIO_PROCESS, 0) + child.spec.nice)
            except OSError as exc:
                log.warning("cannot renice %s: %s", child.spec.name, exc)
        child.started_at, child.restart_at = time.monotonic(), None
        log.info("started %s (pid %d)", child.spec.name, child.proc.pid,
                 extra=fields(service=child.spec.name, pid=child.proc.pid))


def _exit_text(code: int) -> str:
    if code >= 0:
        return f"exit code {code}"
    try:
        return f"killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"killed by signal {-code}"


def for_robot(names: Sequence[str], robot: str | None) -> tuple[list[str], list[str]]:
    """(the services of ``names`` that run ``robot``, those left out: they run the default robot only)."""
    if robot is None or robot == DEFAULT_ROBOT:
        return list(names), []
    out = [n for n in names if n in BY_NAME and not BY_NAME[n].any_robot]
    return [n for n in names if n not in out], out


def stack(endpoint: str, names: Sequence[str], *, router: bool, sets: dict[str, list[str]],
          realtime: bool = False, topology: Topology | None = None,
          colocate: Sequence[str] = (), robot: str | None = None) -> list[ProcessSpec]:
    """The processes of ``names`` (in PIPELINE order), all joined to ``endpoint``; ``realtime``:
    the control path at its ``REALTIME`` priority; ``topology`` (default: ``default_topology``):
    how the services of ``PIPELINE`` exchange data (helpers such as the monitor stay clients);
    ``colocate``: services that run as one process (``bunny group``, named ``a+b+c``, where
    the first of them would start); ``robot``: the robot every service runs (a shipped robot's
    name or a robot file; :func:`for_robot` says which services can). A setting in ``sets`` still wins."""
    default = default_topology(endpoint)
    topology = topology or default
    if topology == "direct" and default != "direct":
        raise ValueError(f"the direct topology needs a plain-TCP router on the loopback, not {endpoint}")
    unknown = [n for n in colocate if n not in PIPELINE or n == "router"]
    if unknown:
        raise ValueError(f"only pipeline services other than the router can share a process, not {unknown}")
    peer = ["bus.mode=peer", f'bus.listen=["{_peer_listen(endpoint)}"]'] if topology == "direct" else []
    ordered = [n for n in PIPELINE if n in names] + [n for n in names if n not in PIPELINE]
    group = [n for n in ordered if n in colocate]

    def settings(name: str) -> list[str]:
        own = peer if name in PIPELINE and name != "router" else []
        rt = ["scheduling.policy=rr", f"scheduling.priority={REALTIME[name]}"] if realtime and name in REALTIME else []
        which = [f"robot={robot}"] if robot is not None and name in BY_NAME else []
        return [*own, *rt, *which, *sets.get(name, [])]

    specs = []
    for name in ordered:
        if name == "router":
            if router:
                specs.append(ProcessSpec.bunny("router", "--listen", endpoint, *_flags("--set", settings(name))))
        elif len(group) > 1 and name in group:
            if name == group[0]:
                per_member = [f"{n}:{kv}" for n in group for kv in settings(n)]
                command = ProcessSpec.bunny("group", ",".join(group), "--connect", endpoint,
                                            *_flags("--set-for", per_member)).command
                specs.append(ProcessSpec("+".join(group), command))
        else:
            spec = ProcessSpec.bunny(name, "--connect", endpoint, *_flags("--set", settings(name)))
            specs.append(replace(spec, nice=NICE.get(name, 0)))
    return specs


def _flags(flag: str, values: Sequence[str]) -> list[str]:
    return [a for v in values for a in (flag, v)]


def view_port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether the live view could listen on ``port`` (another program, a second demo, may hold it)."""
    import socket

    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server binds: TIME_WAIT is no owner
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def robot_arg(text: str | None) -> str | None:
    """``--robot``: a shipped robot's name, or a robot file (made absolute: the services may start
    elsewhere); it must load here, before anything starts."""
    if text is None:
        return None
    from bunny.robots.robotfile import RobotFileError, load_robot, shipped_robots

    value = text if text in shipped_robots() else str(Path(text).resolve())
    try:
        load_robot(value)
    except RobotFileError as exc:
        raise SystemExit(f"--robot {text}: {exc}") from None
    return value


def colocate_arg(text: str) -> list[str]:
    """``--colocate``: comma-separated services, or ``none``."""
    return [] if text.strip() == "none" else [n for n in text.split(",") if n]


def by_service(items: Sequence[str], flag: str, value: str = "VALUE") -> dict[str, list[str]]:
    """``SERVICE:<value>`` items (``--set-for``, ``--config-for``) by service; ValueError names the flag."""
    out: dict[str, list[str]] = {}
    for item in items:
        name, sep, rest = item.partition(":")
        if not sep or not name or not rest or (value == "KEY=VALUE" and "=" not in rest):
            raise ValueError(f"{flag} wants SERVICE:{value}, got {item!r}")
        out.setdefault(name, []).append(rest)
    return out


def parse_sets(items: Sequence[str]) -> dict[str, list[str]]:
    """``SERVICE:KEY=VALUE`` items (``--set-for``) by service."""
    try:
        return by_service(items, "--set-for", "KEY=VALUE")
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bunny up", description=__doc__.splitlines()[0])
    parser.add_argument("--endpoint", default="tcp/127.0.0.1:7447",
                        help="the router's endpoint (it listens there unless --no-router)")
    parser.add_argument("--no-router", action="store_true", help="use a router that runs elsewhere")
    parser.add_argument("--only", help=f"comma-separated services (default: {','.join(PIPELINE)})")
    parser.add_argument("--without", default="", help="comma-separated services to leave out")
    parser.add_argument("--with", dest="extra", default="",
                        help="extra commands to supervise, e.g. visionpro-sim, monitor")
    parser.add_argument("--set-for", action="append", default=[], metavar="SERVICE:KEY=VALUE",
                        help="a setting for one service, e.g. arm-control:solver.codegen=false")
    parser.add_argument("--realtime", action="store_true",
                        help="the control path at real-time priority (SCHED_RR; needs spare cores and the privilege)")
    parser.add_argument("--topology", choices=["direct", "routed"],
                        help="direct: the services send to one another (peers); routed: through the router "
                             "(default: direct with a router on the loopback, else routed)")
    parser.add_argument("--colocate", default=",".join(CONTROL_PATH), metavar="SERVICES",
                        help="comma-separated services that run as one process on one Zenoh session "
                             f"(`bunny group`; default {','.join(CONTROL_PATH)}; none: each alone)")
    parser.add_argument("--robot", metavar="NAME_OR_FILE", help=f"the robot (default {DEFAULT_ROBOT}; bunny robots "
                        "list); services that run the default robot only are left out")
    parser.add_argument("--log-format", choices=["text", "json"], default="text")
    parser.add_argument("--no-view", action="store_true", help="no live view (bunny view, on by default: Foxglove "
                        "WebSocket on 127.0.0.1:8765)")
    args = parser.parse_args(argv)
    names = args.only.split(",") if args.only else [n for n in DEPLOYED if not (args.no_view and n == "view")]
    names = [n for n in names + [e for e in args.extra.split(",") if e] if n and n not in args.without.split(",")]
    names, left_out = for_robot(names, robot_arg(args.robot))
    try:
        specs = stack(args.endpoint, names, router=not args.no_router, sets=parse_sets(args.set_for),
                      realtime=args.realtime, topology=args.topology,
                      colocate=colocate_arg(args.colocate), robot=robot_arg(args.robot))
    except ValueError as exc:
        raise SystemExit(f"bunny up: {exc}") from None
    setup_logging("info", args.log_format)
    if left_out:
        log.warning("left out, they run the %s robot only: %s", DEFAULT_ROBOT, ", ".join(left_out))
    sup = Supervisor(specs)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sup.start()
    while not stop.wait(0.2):
        sup.poll()
    codes = sup.stop()
    log.info("stopped: %s; restarts: %s", codes, sup.restarts())
    return 0 if all(c in (0, -signal.SIGTERM) for c in codes.values()) else 1
