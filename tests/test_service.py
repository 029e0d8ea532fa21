"""The service lifecycle: config layering, fixed-rate loops, stats, in-process and subprocess runs."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bunny import exitreport, keys
from bunny.bus import Bus, BusConfig
from bunny.logs import Flapping, Flaps
from bunny.loop import RateLoop
from bunny.messages import ServiceStats
from bunny.service import ConfigError, Service, ServiceConfig, ServiceThread, load_config, run_group
from bunny_services import cli
from bunny_services.monitor.config import MonitorConfig
from bunny_services.monitor.health import HealthTable, render_table
from bunny_services.monitor.service import Monitor
from bunny_services.tools.testing import InProcessRouter, ServiceProcess, free_tcp_port, wait_for


# ----------------------------------------------------------------------------- config
def test_config_layers_defaults_then_file_then_environment_then_overrides(tmp_path) -> None:  # type: ignore[no-untyped-def]
    file = tmp_path / "monitor.yaml"
    file.write_text("print_period_s: 5\nbus:\n  connect: [tcp/10.1.1.1:7447]\nexpect: [a, b]\n")
    env = {"BUNNY_PRINT_PERIOD_S": "3", "BUNNY_BUS__MODE": "peer", "BUNNY_UNRELATED": "x"}
    cfg = load_config(MonitorConfig, file=file, environ=env, overrides=["print_period_s=0.5", "output=jsonl"])
    assert cfg.print_period_s == 0.5  # override beats environment beats file
    assert cfg.bus.mode == "peer"  # environment, nested with __
    assert cfg.bus.connect == ["tcp/10.1.1.1:7447"]  # file
    assert cfg.expect == ["a", "b"] and cfg.output == "jsonl"
    assert cfg.stats_period_s == 1.0  # default


@pytest.mark.parametrize("overrides, problem", [
    (["print_period_s=-1"], "greater than 0"),
    (["no_such_setting=1"], "Extra inputs"),
    (["print_period_s"], "not KEY=VALUE"),
    (["instance=has/slash"], "pattern"),
])
def test_bad_config_is_a_clear_config_error(overrides: list[str], problem: str) -> None:
    with pytest.raises(ConfigError, match=problem):
        load_config(MonitorConfig, environ={}, overrides=overrides)


def test_an_unreadable_config_file_names_the_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError, match=r"nope\.yaml"):
        load_config(ServiceConfig, file=tmp_path / "nope.yaml", environ={})


# ----------------------------------------------------------------------------- loops
def test_rate_loop_keeps_its_rate_and_reports_period_statistics() -> None:
    loop, stop, ticks = RateLoop(200.0), threading.Event(), 0
    t0 = time.monotonic()
    while ticks < 100 and loop.wait(stop):
        ticks += 1
    elapsed = time.monotonic() - t0
    stats = loop.take_stats()
    assert stats.ticks == 100 and stats.overruns == 0
    assert 0.45 < elapsed < 0.75  # 99 periods of 5 ms, with slack for a loaded CI machine
    assert 4.0 < stats.period_p50_ms < 6.5
    assert loop.take_stats().ticks == 0  # a new window


def test_rate_loop_counts_overruns_and_skips_ahead_instead_of_bursting() -> None:
    loop, stop = RateLoop(100.0), threading.Event()
    loop.wait(stop)
    time.sleep(0.035)  # work that overran 3 deadlines
    t0 = time.monotonic()
    loop.wait(stop)
    loop.wait(stop)
    assert time.monotonic() - t0 > 0.003  # the second wait slept: no burst of catch-up ticks
    assert loop.take_stats().overruns == 1


def test_rate_loop_wakes_early_for_new_input_without_moving_its_ticks() -> None:
    loop, stop, wake = RateLoop(10.0), threading.Event(), threading.Event()
    assert loop.wait(stop, wake) and not loop.woken  # the first tick
    t0 = time.monotonic()
    threading.Timer(0.02, wake.set).start()
    assert loop.wait(stop, wake) and loop.woken and not wake.is_set()  # early, and the event consumed
    assert time.monotonic() - t0 < 0.07
    assert loop.wait(stop, wake) and not loop.woken  # the tick still comes on its 100 ms schedule
    assert 0.08 < time.monotonic() - t0 < 0.2
    assert loop.take_stats().ticks == 2  # wakes are not ticks


def test_rate_loop_returns_at_once_when_stopped() -> None:
    loop, stop = RateLoop(0.5), threading.Event()
    assert loop.wait(stop)
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert not loop.wait(stop)
    assert time.monotonic() - t0 < 0.5


# ----------------------------------------------------------------------------- health table
def test_health_table_marks_gone_and_stale_services() -> None:
    table = HealthTable(stale_after_s=1.0)
    table.on_alive("bunny/@alive/arm-control/lab1", True)
    table.on_alive("bunny/@alive/recorder/lab1", True)
    table.on_stats(ServiceStats(service="arm-control", instance="lab1", stamp_ns=1, uptime_s=5, state="running",
                                counters={"rejected/bunny/vision/hands": 3}), now_s=10.0)
    table.on_stats(ServiceStats(service="recorder", instance="lab1", stamp_ns=1, uptime_s=5, state="running"),
                   now_s=7.0)
    table.on_alive("bunny/@alive/recorder/lab1", False)
    rows = {r["service"]: r for r in table.rows(now_s=10.5)}
    assert rows["arm-control"]["state"] == "running"
    assert rows["recorder"]["state"] == "gone"
    assert table.rows(now_s=12.0)[0]["state"] == "stale"
    assert "rejected/bunny/vision/hands=3" in render_table(table.rows(now_s=10.5))


# ----------------------------------------------------------------------------- in-process
def test_monitor_in_process_sees_a_service_token_and_its_stats(router: InProcessRouter) -> None:
    cfg = MonitorConfig(bus=router.client_config(), instance="t", print_period_s=60)
    fake = router.client("fake")
    with ServiceThread(Monitor, cfg) as svc:
        fake.declare_alive(keys.alive("hand-retarget", "lab1"))
        pub = fake.publisher(keys.STATS(service="hand-retarget", instance="lab1"))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            pub.put(ServiceStats(service="hand-retarget", instance="lab1", stamp_ns=time.time_ns(),
                                 uptime_s=1.0, state="degraded"))
            rows = {r["service"]: r for r in svc.service.table.rows(time.monotonic())}
            if rows.get("hand-retarget", {}).get("state") == "degraded":
                break
            time.sleep(0.02)
        assert rows["hand-retarget"]["alive"] and rows["hand-retarget"]["state"] == "degraded"
        assert "monitor" in svc.service.table.alive_services()  # its own token


def test_every_service_publishes_stats_periodically_with_its_loops(router: InProcessRouter) -> None:
    watcher = router.client("watcher")
    got: list[ServiceStats] = []
    watcher.subscribe(keys.STATS(service="monitor", instance="s1"), lambda r: got.append(r.msg))
    cfg = MonitorConfig(bus=router.client_config(), instance="s1", stats_period_s=0.05, print_period_s=60)
    with ServiceThread(Monitor, cfg):
        deadline = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert len(got) >= 3
    deadline = time.monotonic() + 5  # the last report is on its way through the router when the thread ends
    while got[-1].state != "stopping" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert got[0].state == "running" and got[-1].state == "stopping"  # a last report on the way out
    assert got[-1].uptime_s >= got[0].uptime_s


# ----------------------------------------------------------------------------- subprocesses
def test_monitor_subprocess_reports_services_and_exits_cleanly_on_sigterm(router: InProcessRouter) -> None:
    fake = router.client("fake")
    fake.declare_alive(keys.alive("pose-bridge", "lab1"))
    args = ["monitor", "--connect", router.endpoint, "--set", "output=jsonl", "--set", "print_period_s=0.1"]
    with ServiceProcess(args) as proc:
        line = proc.read_stdout_until(lambda ln: '"pose-bridge"' in ln and '"monitor"' in ln)
        services = {r["service"]: r for r in json.loads(line)["services"]}
        assert services["pose-bridge"]["alive"]
        code, seconds = proc.terminate()
    assert code == 0
    assert seconds < 2.0


def test_monitor_with_expectations_exits_nonzero_when_a_service_is_missing(router: InProcessRouter) -> None:
    args = ["monitor", "--connect", router.endpoint, "--set", "duration_s=0.5", "--set", "expect=[arm-control]"]
    with ServiceProcess(args) as proc:
        assert proc.proc.wait(20) == 1
        assert "arm-control" in proc.stderr_tail()


def test_router_subprocess_routes_between_clients_and_stops_on_sigterm() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ServiceProcess(["router", "--listen", endpoint, "--set", "stats_period_s=0.1"]) as proc:
        cfg = BusConfig(connect=[endpoint])
        with Bus.open(cfg, "a") as a, Bus.open(cfg, "b") as b:
            got: list[ServiceStats] = []
            b.subscribe(keys.STATS(service="router", instance="*"), lambda r: got.append(r.msg))
            deadline = time.monotonic() + 10
            while not any(s.gauges.get("sessions/client", 0) >= 2 for s in got):
                assert time.monotonic() < deadline, "no stats from the router"
                time.sleep(0.02)
            del a
        code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0


def test_a_service_started_before_its_router_waits_and_then_joins() -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    args = ["monitor", "--connect", endpoint, "--set", "output=jsonl", "--set", "print_period_s=0.1"]
    with ServiceProcess(args) as proc:
        time.sleep(1.0)
        assert proc.proc.poll() is None  # still waiting, not crashed
        with InProcessRouter(port=port):
            proc.read_stdout_until(lambda ln: '"monitor"' in ln, timeout_s=15)
            code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0


def test_print_config_shows_the_resolved_settings() -> None:
    with ServiceProcess(["monitor", "--connect", "tcp/127.0.0.1:9", "--print-config"]) as proc:
        out, _ = proc.proc.communicate(timeout=20)
    assert proc.proc.returncode == 0
    assert "tcp/127.0.0.1:9" in out and "print_period_s" in out


def test_sigterm_while_the_router_is_unreachable_still_exits_within_2_s() -> None:
    args = ["monitor", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}"]
    with ServiceProcess(args) as proc:
        time.sleep(1.5)  # inside its join-retry loop
        code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0


# ----------------------------------------------------------------------------- a start that fails
class _HalfStart(Service[ServiceConfig]):
    """Declares a publisher, then fails, as a service whose start() meets a bad file or device."""

    name = "half-start"
    config_model = ServiceConfig
    closed = False

    def start(self) -> None:
        self.pub = self.bus.publisher(keys.STATS(service="half-start-extra", instance="t"))
        raise FileNotFoundError("no such file: /nonexistent/replay.jsonl\n(and a second line of detail)")

    def gauges(self) -> dict[str, float]:
        return {"x": float(self.never_set)}  # type: ignore[attr-defined]  # what start() did not get to create

    def close(self) -> None:
        type(self).closed = True


def test_a_start_that_fails_half_way_is_reported_once_closed_and_never_asked_for_gauges(
        router: InProcessRouter, caplog: pytest.LogCaptureFixture) -> None:
    got: list[ServiceStats] = []
    router.client("watcher").subscribe(keys.STATS(service="half-start", instance="t"), lambda r: got.append(r.msg))
    with pytest.raises(FileNotFoundError), ServiceThread(_HalfStart,
                                                         ServiceConfig(bus=router.client_config(), instance="t")):
        pass
    assert _HalfStart.closed  # what start() took is released
    assert "cannot publish stats" not in caplog.text  # gauges() of a half-started service is never called
    wait_for(lambda: bool(got), 5)
    assert got[-1].state == "stopping" and got[-1].gauges == {}


def test_every_service_can_be_closed_before_its_start(router: InProcessRouter) -> None:
    """close() after a start() that failed at its first line releases nothing and raises nothing."""
    bus = router.client("closer")
    for name, (module, _) in cli.SERVICES.items():
        classes = [c for c in vars(importlib.import_module(module)).values()
                   if isinstance(c, type) and issubclass(c, Service) and c is not Service and c.__module__ == module]
        for cls in classes:
            cls(cls.config_model(), bus).close()
        assert classes or name == "visionpro-sim", name  # the simulated headset is a tool, not a Service


def test_the_exit_report_names_the_error_in_one_line_and_where_it_was_raised(tmp_path: Path) -> None:
    try:
        raise TypeError("add_geom(): incompatible function arguments. The following argument types are supported:\n"
                        + "    1. (self, ...) -> None\n" * 60)
    except TypeError as exc:
        line = exitreport.one_line(exc)
    assert line.startswith("TypeError: add_geom(): incompatible function arguments.")
    assert "\n" not in line and "test_service.py:" in line and len(line) < 400
    path = tmp_path / "r.json"
    exitreport.write(False, FileNotFoundError("gone"), environ={exitreport.ENV: str(path)})
    assert exitreport.read(path) == exitreport.ExitReport(ran=False, error="FileNotFoundError: gone")
    assert exitreport.read(tmp_path / "none.json") is None  # killed: no report
    exitreport.write(True, environ={})  # no supervisor asked: nothing written, nothing raised


def test_a_service_program_reports_a_failed_start_and_a_bad_config_to_its_supervisor(
        router: InProcessRouter, tmp_path: Path) -> None:
    report = tmp_path / "exit.json"
    env = {**os.environ, exitreport.ENV: str(report)}
    bad_file = subprocess.run([sys.executable, "-m", "bunny_services.cli", "pose-bridge", "--connect", router.endpoint,
                               "--set", "record_path=/nonexistent/dir/replay.jsonl"],
                              env=env, capture_output=True, text=True, timeout=60)
    assert bad_file.returncode == 1
    got = exitreport.read(report)
    assert got is not None and not got.ran
    assert got.error is not None and got.error.startswith("FileNotFoundError:") and "replay.jsonl" in got.error
    assert "AttributeError" not in bad_file.stderr  # close() and the last stats of a half-started service
    bad_config = subprocess.run([sys.executable, "-m", "bunny_services.cli", "pose-bridge", "--set", "port=x"],
                                env=env, capture_output=True, text=True, timeout=60)
    assert bad_config.returncode == 2
    got = exitreport.read(report)
    assert got is not None and not got.ran and got.error is not None and got.error.startswith("ConfigError: ")
    assert "port" in got.error


# ----------------------------------------------------------------------------- logs
def test_a_flapping_condition_logs_its_first_change_pair_then_one_summary_when_it_settles() -> None:
    flap = Flapping(window_s=5.0, burst=2, report_s=60.0)
    assert flap.change("stale", 0.0) and flap.change("live", 0.05)  # a hiccup: both lines
    logged = [flap.change(state, 0.2 + 0.1 * i) for i, state in enumerate(["stale", "live"] * 10)]
    assert not any(logged)  # then it flaps: counted, not logged
    assert flap.settled(3.0) is None  # still flapping
    assert flap.settled(2.1 + 5.0) == Flaps("live", 20, pytest.approx(1.9))  # quiet for 5 s: where it ended, how many
    assert flap.settled(8.0) is None  # said once
    assert flap.change("stale", 30.0)  # much later: a new hiccup is logged again


def test_a_condition_that_never_settles_is_summarised_every_report_period() -> None:
    flap = Flapping(window_s=5.0, burst=2, report_s=60.0)
    t, reports = 0.0, []
    while t < 130.0:
        flap.change("stale" if int(t * 10) % 2 else "live", t)
        if (s := flap.settled(t)) is not None:
            reports.append(s)
        t += 0.1
    assert len(reports) == 2 and all(r.changes > 500 for r in reports)


def test_an_error_that_introduces_its_remedy_keeps_it_in_the_one_line() -> None:
    exc = ImportError("The 'mujoco' package is installed, but its core bindings are missing. Repair it with:\n"
                      "  pip install --force-reinstall --no-deps mujoco mujoco-core mujoco-studio")
    assert exitreport.one_line(exc) == ("ImportError: The 'mujoco' package is installed, but its core bindings are "
                                        "missing. Repair it with: pip install --force-reinstall --no-deps mujoco "
                                        "mujoco-core mujoco-studio")


# ----------------------------------------------------------------------------- a group of services
class _Sender(Service[ServiceConfig]):
    """Publishes a probe message every 20 ms until stopped."""

    name = "group-sender"
    config_model = ServiceConfig
    session: object = None

    def start(self) -> None:
        type(self).session = self.bus.session

    def run(self, stop: threading.Event) -> None:
        pub = self.bus.publisher(keys.STATS(service="group-probe", instance="t"))
        while not stop.wait(0.02):
            pub.put(ServiceStats(service="group-probe", instance="t", stamp_ns=time.time_ns(), uptime_s=0.0,
                                 state="running"))


class _Receiver(Service[ServiceConfig]):
    """Ends (and so ends its group) with exit code 3 once it has received a probe."""

    name = "group-receiver"
    config_model = ServiceConfig
    session: object = None

    def start(self) -> None:
        type(self).session = self.bus.session
        self.got = threading.Event()
        self.bus.subscribe(keys.STATS(service="group-probe", instance="t"), lambda r: self.got.set())

    def run(self, stop: threading.Event) -> None:
        if self.got.wait(10):
            self.exit_code = 3


def test_a_group_shares_one_session_delivers_between_its_members_and_ends_when_one_ends(
        router: InProcessRouter) -> None:
    config = ServiceConfig(bus=router.client_config(), instance="t")
    assert run_group([(_Sender, config), (_Receiver, config)], threading.Event()) == 3  # got a probe; ended all
    assert _Receiver.session is _Sender.session is not None  # one Zenoh session for both


def test_a_group_refuses_members_on_different_buses_and_a_service_twice(router: InProcessRouter) -> None:
    config = ServiceConfig(bus=router.client_config(), instance="t")
    other = ServiceConfig(bus=router.client_config().model_copy(update={"mode": "peer"}), instance="t")
    with pytest.raises(ConfigError, match="bus settings differ"):
        run_group([(_Sender, config), (_Receiver, other)], threading.Event())
    with pytest.raises(ConfigError, match="each once"):
        run_group([(_Sender, config), (_Sender, config)], threading.Event())
