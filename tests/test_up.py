"""`bunny up`: services as supervised processes; faults survived (kill -9, router restart)."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from bunny import keys
from bunny.bus import Bus, BusConfig
from bunny.exitreport import ExitReport
from bunny_services.tools.testing import InProcessRouter, ServiceProcess, free_tcp_port, wait_for
from bunny_services.tools.up import ProcessSpec, RestartPolicy, Supervisor, default_topology, stack
from bunny_services.tools.up import cli as up_cli


def test_restart_backoff_doubles_to_its_cap_and_a_long_healthy_run_resets_it() -> None:
    p = RestartPolicy(initial_s=0.5, max_s=4.0, stable_after_s=30.0)
    assert [p.delay_s(n) for n in (1, 2, 3, 4, 5)] == [0.5, 1.0, 2.0, 4.0, 4.0]
    assert p.failures_after(3, ran_for_s=2.0) == 4  # crash loop: back off further
    assert p.failures_after(3, ran_for_s=60.0) == 1  # it ran fine for a while: start over


def test_exits_before_the_program_ever_ran_make_a_crash_loop_and_a_run_ends_it() -> None:
    p = RestartPolicy(stable_after_s=30.0, crash_loop_after=3)
    never_ran, ran = ExitReport(ran=False, error="TypeError: x"), ExitReport(ran=True)
    n = 0
    for _ in range(3):
        n = p.start_failures_after(n, never_ran, ran_for_s=60.0)  # its report says it never ran, however long it tried
    assert n == p.crash_loop_after
    assert p.start_failures_after(n, ran, ran_for_s=1.0) == 0  # it ran (then failed): not a start failure
    assert p.start_failures_after(0, None, ran_for_s=2.0) == 1  # no report (killed, or not ours): a quick exit
    assert p.start_failures_after(2, None, ran_for_s=60.0) == 0


def test_a_service_that_fails_at_start_is_a_crash_loop_said_once_with_its_error(
        router: InProcessRouter, caplog: pytest.LogCaptureFixture) -> None:
    spec = ProcessSpec.bunny("pose-bridge", "--connect", router.endpoint, "--set",
                             "record_path=/nonexistent/dir/replay.jsonl")
    sup = Supervisor([spec], RestartPolicy(initial_s=0.1, max_s=0.2, crash_loop_after=3))
    sup.start()
    try:
        wait_for(lambda: (sup.poll(), sup.crash_loops())[1], 60)
        error = sup.crash_loops()["pose-bridge"]
        assert error.startswith("FileNotFoundError:") and "replay.jsonl" in error and "\n" not in error
        wait_for(lambda: (sup.poll(), sup.restarts()["pose-bridge"] >= 5)[1], 60)  # still restarted, with backoff
    finally:
        sup.stop()
    said = [r.getMessage() for r in caplog.records if "fails at start" in r.getMessage()]
    assert len(said) == 1 and "pose-bridge fails at start (3 times in a row): FileNotFoundError" in said[0]


def test_the_stack_starts_the_router_first_and_joins_everyone_to_it() -> None:
    specs = stack("tcp/127.0.0.1:1", ["recorder", "router", "robot-driver"], router=True,
                  sets={"robot-driver": ["sim.realtime=true"]}, topology="routed")
    assert [s.name for s in specs] == ["router", "robot-driver", "recorder"]
    assert specs[0].command[-2:] == ("--listen", "tcp/127.0.0.1:1")
    assert specs[1].command[-4:] == ("--connect", "tcp/127.0.0.1:1", "--set", "sim.realtime=true")


def test_on_one_host_the_services_are_direct_peers_and_helpers_stay_clients_of_the_router() -> None:
    specs = {s.name: s.command for s in stack("tcp/127.0.0.1:1", ["router", "robot-driver", "monitor"],
                                               router=True, sets={})}
    assert specs["robot-driver"][-4:] == ("--set", "bus.mode=peer", "--set", 'bus.listen=["tcp/127.0.0.1:0"]')
    assert "bus.mode=peer" not in specs["router"] and "bus.mode=peer" not in specs["monitor"]


def test_across_hosts_and_over_tls_the_data_goes_through_the_router() -> None:
    assert default_topology("tcp/127.0.0.1:7447") == default_topology("tcp/[::1]:7447") == "direct"
    assert default_topology("tcp/10.0.0.1:7447") == "routed"
    assert default_topology("tls/127.0.0.1:7447") == "routed"  # the secure variant's access control sees all
    assert "bus.mode=peer" not in stack("tcp/10.0.0.1:7447", ["robot-driver"], router=False, sets={})[0].command
    with pytest.raises(ValueError, match="loopback"):
        stack("tcp/10.0.0.1:7447", ["robot-driver"], router=False, sets={}, topology="direct")
    with pytest.raises(SystemExit, match="loopback"):  # `bunny up` says so before starting anything
        up_cli(["--endpoint", "tcp/10.0.0.1:7447", "--no-router", "--topology", "direct"])


@pytest.fixture(params=["direct", "routed"])
def supervised(request):  # type: ignore[no-untyped-def]
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    specs = stack(endpoint, ["router", "robot-driver", "monitor"], router=True, sets={}, topology=request.param)
    sup = Supervisor(specs, RestartPolicy(initial_s=0.2, max_s=1.0))
    sup.start()
    stop_polling = threading.Event()

    def poll() -> None:
        while not stop_polling.wait(0.05):
            sup.poll()

    poller = threading.Thread(target=poll, daemon=True)
    buses: list[Bus] = []
    try:  # whatever fails from here on, the supervised processes are stopped (never left behind)
        # a client of the router (as the monitor and the demo are) and, with the direct topology,
        # a peer of the services (as the services are to one another)
        configs = {"client": BusConfig(connect=[endpoint], open_timeout_s=30)}  # the router's own start-up
        if request.param == "direct":
            configs["peer"] = BusConfig(connect=[endpoint], mode="peer", listen=["tcp/127.0.0.1:0"])
        states: dict[str, list[float]] = {}
        for role, config in configs.items():
            buses.append(bus := Bus.open(config, f"test-{role}"))
            arrivals = states[role] = []
            bus.subscribe(keys.JOINT_STATE(side="left"), lambda r, a=arrivals: a.append(time.monotonic()))
        alive: set[str] = set()
        buses[0].watch_alive(keys.ALL_ALIVE,
                             lambda k, up: alive.add(k.split("/")[2]) if up else alive.discard(k.split("/")[2]))
        poller.start()
        wait_for(lambda: {"router", "robot-driver", "monitor"} <= alive
                         and all(len(a) > 10 for a in states.values()), 60)
        yield sup, states, alive
    finally:
        stop_polling.set()
        if poller.is_alive():
            poller.join()
        for bus in buses:
            bus.close()
        codes = sup.stop()
        assert all(c == 0 for c in codes.values()), codes  # every service stopped cleanly on SIGTERM


def test_kill_9_of_one_service_restarts_it_and_the_others_keep_running(supervised) -> None:  # type: ignore[no-untyped-def]
    sup, states, alive = supervised
    before = sup.pids()
    os.kill(before["monitor"], signal.SIGKILL)
    wait_for(lambda: sup.pids()["monitor"] not in (None, before["monitor"]), 10)
    wait_for(lambda: "monitor" in alive, 20)
    after = sup.pids()
    assert after["router"] == before["router"] and after["robot-driver"] == before["robot-driver"]
    assert sup.restarts()["monitor"] == 1
    n = len(states["client"])
    wait_for(lambda: len(states["client"]) > n + 50, 5)  # the robot never stopped publishing


def test_after_a_router_restart_every_service_reconnects_and_the_stream_resumes_within_2_s(supervised) -> None:  # type: ignore[no-untyped-def]
    sup, states, alive = supervised
    before = sup.pids()
    killed_at = time.monotonic()
    os.kill(before["router"], signal.SIGKILL)
    wait_for(lambda: sup.pids()["router"] not in (None, before["router"]), 10)
    n = len(states["client"])
    resumed_after = wait_for(lambda: len(states["client"]) > n + 10, 10)
    assert resumed_after < 2.0 + 0.5, resumed_after  # + the new router's own start-up
    wait_for(lambda: "router" in alive, 10)
    if "peer" in states:  # peers that already met keep their own links: no gap at all
        during = [t for t in states["peer"] if t >= killed_at - 0.05]
        assert len(during) > 10 and max(b - a for a, b in itertools.pairwise(during)) < 0.2
    after = sup.pids()
    assert after["robot-driver"] == before["robot-driver"] and after["monitor"] == before["monitor"]
    assert sup.restarts() == {"router": 1, "robot-driver": 0, "monitor": 0}


def test_bunny_up_stops_every_process_on_sigterm() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "bunny_services.cli", "up", "--endpoint", endpoint,
                             "--only", "router,monitor"], stderr=subprocess.PIPE, text=True)
    try:
        with Bus.open(BusConfig(connect=[endpoint], open_timeout_s=20), "t") as bus:
            alive: set[str] = set()
            bus.watch_alive(keys.ALL_ALIVE, lambda k, up: alive.add(k.split("/")[2]) if up else None)
            wait_for(lambda: {"router", "monitor"} <= alive, 30)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert "stopped" in proc.stderr.read()  # type: ignore[union-attr]
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_process_spec_can_supervise_any_program() -> None:
    spec = ProcessSpec("sleeper", (sys.executable, "-c", "import time; time.sleep(30)"))
    sup = Supervisor([spec], stop_grace_s=5)
    sup.start()
    assert sup.pids()["sleeper"] is not None
    assert sup.stop() == {"sleeper": -signal.SIGTERM}


# ----------------------------------------------------------------------------- bunny group
def test_colocated_services_become_one_group_process_where_the_first_would_start() -> None:
    specs = stack("tcp/127.0.0.1:1", ["router", "robot-driver", "arm-control", "hand-retarget", "pose-bridge",
                                      "recorder"], router=True, sets={"arm-control": ["solver.codegen=false"]},
                  colocate=["pose-bridge", "hand-retarget", "arm-control"])
    assert [s.name for s in specs] == ["router", "robot-driver", "arm-control+hand-retarget+pose-bridge", "recorder"]
    group = specs[2].command
    assert group[3:5] == ("group", "arm-control,hand-retarget,pose-bridge")
    per_member = [group[i + 1] for i, a in enumerate(group) if a == "--set-for"]
    for name in ("arm-control", "hand-retarget", "pose-bridge"):  # each member is a direct peer, as alone
        assert f"{name}:bus.mode=peer" in per_member
    assert "arm-control:solver.codegen=false" in per_member and "pose-bridge:solver.codegen=false" not in per_member
    with pytest.raises(ValueError, match="router"):
        stack("tcp/127.0.0.1:1", ["router", "robot-driver"], router=True, sets={}, colocate=["router", "robot-driver"])


def test_a_group_runs_its_services_in_one_process_that_each_see_the_others_on_its_one_session(
        router: InProcessRouter) -> None:
    outside = router.client("outside")
    alive: set[str] = set()
    outside.watch_alive(keys.ALL_ALIVE,
                        lambda k, up: alive.add(k.split("/")[2]) if up else alive.discard(k.split("/")[2]))
    args = ["group", "hand-retarget,monitor", "--connect", router.endpoint,
            "--set-for", "monitor:output=jsonl", "--set-for", "monitor:print_period_s=0.1"]
    with ServiceProcess(args) as proc:
        # the monitor learns of hand-retarget's token and stats through the shared session itself
        line = proc.read_stdout_until(lambda ln: '"hand-retarget"' in ln and '"uptime_s"' in ln, timeout_s=20)
        services = {r["service"]: r for r in json.loads(line)["services"]}
        assert services["hand-retarget"]["alive"] and services["monitor"]["alive"]
        wait_for(lambda: {"hand-retarget", "monitor"} <= alive, 10)  # and the router sees both members
        code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0
    wait_for(lambda: not {"hand-retarget", "monitor"} & alive, 10)


def test_a_member_that_ends_ends_the_group_with_its_exit_code() -> None:
    args = ["group", "monitor,hand-retarget", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--mode", "peer",
            "--set-for", "monitor:duration_s=0.5", "--set-for", "monitor:expect=[arm-control]"]
    with ServiceProcess(args) as proc:
        assert proc.proc.wait(30) == 1  # the monitor's verdict: arm-control is missing
        assert "arm-control" in proc.stderr_tail()


def test_members_of_a_group_must_agree_on_the_bus_they_share() -> None:
    args = ["group", "monitor,hand-retarget", "--connect", "tcp/127.0.0.1:9",
            "--set-for", "hand-retarget:bus.mode=peer"]
    with ServiceProcess(args) as proc:
        assert proc.proc.wait(20) == 2
        assert "bus settings differ" in proc.stderr_tail()


def test_another_robot_goes_to_every_service_that_runs_it_and_the_others_are_left_out(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from dataclasses import replace

    from bunny_services.registry import PIPELINE
    from bunny_services.tools import up
    from bunny_services.tools.up import for_robot

    assert for_robot(list(PIPELINE), "ur5e-leap") == (list(PIPELINE), [])  # every service reads robot files
    monkeypatch.setitem(up.BY_NAME, "haptics-driver", replace(up.BY_NAME["haptics-driver"], any_robot=False))
    names, left_out = for_robot(list(PIPELINE), "ur5e-leap")  # one that did not would be left out
    assert left_out == ["haptics-driver"] and "haptics-driver" not in names
    assert for_robot(list(PIPELINE), "xarm7-ability") == (list(PIPELINE), [])
    specs = stack("tcp/127.0.0.1:7447", names, router=True, sets={}, robot="ur5e-leap", colocate=())
    for spec in specs:
        assert "robot=ur5e-leap" in spec.command, spec.name


def test_the_registry_says_which_services_run_any_robot_as_their_classes_do() -> None:
    from bunny_services.registry import SERVICES
    from bunny_services.tools.group import service_class

    for info in SERVICES:
        if info.name != "router":  # (it knows nothing of the robot, and no group takes it)
            assert service_class(info.name).runs_any_robot == info.any_robot, info.name


def test_bunny_up_refuses_a_robot_that_does_not_load_before_anything_starts(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "bad.yaml"
    bad.write_text("format: 1\nname: bad\n")
    with pytest.raises(SystemExit, match=r"--robot .*bad.yaml: .*arm: Field required"):
        up_cli(["--robot", str(bad)])


def test_per_service_flags_are_split_by_one_rule_for_up_demo_and_group() -> None:
    from bunny.service import ConfigError
    from bunny_services.tools.group import cli as group_cli
    from bunny_services.tools.up import by_service, parse_sets

    assert by_service(["arm-control:solver.codegen=false", "recorder:a=1", "arm-control:b=2"], "--set-for",
                      "KEY=VALUE") == {"arm-control": ["solver.codegen=false", "b=2"], "recorder": ["a=1"]}
    for bad in ("arm-control", "arm-control:", ":a=1", "arm-control:codegen"):
        with pytest.raises(ValueError, match="--set-for wants SERVICE:KEY=VALUE"):
            by_service([bad], "--set-for", "KEY=VALUE")
    with pytest.raises(SystemExit, match="--set-for wants SERVICE:KEY=VALUE"):  # bunny up, bunny demo
        parse_sets(["arm-control"])
    assert group_cli(["monitor", "--set-for", "monitor"]) == 2  # bunny group: a config error, exit 2
    assert issubclass(ConfigError, ValueError)
