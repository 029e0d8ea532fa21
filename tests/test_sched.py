"""Real-time scheduling of the control path: set before any thread, inherited by all, best effort."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading

import pytest
from pydantic import ValidationError

from bunny.sched import (
    Scheduling,
    apply_scheduling,
    lower_this_thread,
    process_scheduling,
    run_at_normal_priority,
)
from bunny_services.registry import PIPELINE, REALTIME
from bunny_services.tools.testing import free_tcp_port, wait_for
from bunny_services.tools.up import stack


def _rt_permitted() -> bool:
    """Whether this machine lets a process of ours take SCHED_RR (root, CAP_SYS_NICE or RLIMIT_RTPRIO)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def test_normal_scheduling_changes_nothing(caplog: pytest.LogCaptureFixture) -> None:
    before = os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)
    assert apply_scheduling(Scheduling(), logging.getLogger("t"))
    assert (os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)) == before
    assert not caplog.records


def test_a_refused_real_time_request_warns_and_the_service_runs_on(monkeypatch: pytest.MonkeyPatch,
                                                                   caplog: pytest.LogCaptureFixture) -> None:
    def refuse(*_: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert not apply_scheduling(Scheduling(policy="rr", priority=20), logging.getLogger("t"))
    assert "real-time scheduling (rr 20) refused: Operation not permitted" in caplog.text
    assert "RLIMIT_RTPRIO >= 20" in caplog.text
    caplog.clear()
    monkeypatch.setattr(os, "setpriority", refuse)
    assert not apply_scheduling(Scheduling(nice=-5), logging.getLogger("t"))
    assert "scheduling (normal nice -5) refused" in caplog.text and "RLIMIT_NICE >= 25" in caplog.text


@pytest.mark.parametrize("bad", [{"policy": "idle"}, {"priority": 0}, {"priority": 100}, {"nice": -21}, {"x": 1}])
def test_bad_scheduling_settings_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        Scheduling.model_validate(bad)


def test_every_thread_of_a_process_is_counted_by_its_policy() -> None:
    threads = process_scheduling(os.getpid())
    assert sum(threads.values()) == len(os.listdir(f"/proc/{os.getpid()}/task"))
    assert threads.get("normal", 0) >= 1  # the main thread (libraries may set their own threads')
    assert process_scheduling(2**22 + 1) == {}  # no such process


def test_realtime_stack_puts_the_control_path_at_its_priorities_and_a_set_still_wins() -> None:
    specs = {s.name: s.command for s in stack("tcp/127.0.0.1:1", list(PIPELINE), router=True, realtime=True,
                                               sets={"arm-control": ["scheduling.priority=5"]})}
    assert REALTIME["robot-driver"] > REALTIME["arm-control"] > REALTIME["haptics-driver"]
    assert "router" not in REALTIME and "recorder" not in REALTIME  # they batch and buffer
    for name, command in specs.items():
        settings = [command[i + 1] for i, a in enumerate(command) if a == "--set"]
        if name in REALTIME:
            assert "scheduling.policy=rr" in settings
            want = 5 if name == "arm-control" else REALTIME[name]
            assert settings[-1] == f"scheduling.priority={want}"
        else:
            assert not any(s.startswith("scheduling.") for s in settings), name
    plain = stack("tcp/127.0.0.1:1", list(PIPELINE), router=True, sets={})
    assert not any("scheduling.policy=rr" in s.command for s in plain)


def test_a_real_time_service_runs_every_thread_it_starts_at_its_priority() -> None:
    """The router program with ``scheduling.policy=rr``: its Zenoh threads, started after the
    policy was set, have it too. Where the machine refuses real-time, it says so and runs."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "bunny_services.cli", "router", "--listen", endpoint,
                             "--set", "scheduling.policy=rr", "--set", "scheduling.priority=3"],
                            stderr=subprocess.PIPE, text=True)
    try:
        lines: list[str] = []
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "running" in line:
                break
        log = "".join(lines)
        if _rt_permitted():
            assert "scheduling: rr 3" in log
            wait_for(lambda: len(os.listdir(f"/proc/{proc.pid}/task")) > 3, 10)
            threads = process_scheduling(proc.pid)
            assert threads.get("rr 3", 0) >= sum(threads.values()) - 3, threads  # all but a few started before
            assert os.sched_getscheduler(proc.pid) == os.SCHED_RR
        else:
            assert "real-time scheduling (rr 3) refused" in log
            assert process_scheduling(proc.pid).get("rr 3") is None
    finally:
        proc.terminate()
        assert proc.wait(10) == 0


def test_a_real_time_services_compiler_and_builder_thread_run_at_normal_priority() -> None:
    """A child forked by a real-time thread inherits its policy; one started through
    ``run_at_normal_priority`` (arm-control's solver builds) does not, and errors still reach
    the caller."""
    if not _rt_permitted():
        pytest.skip("this machine refuses real-time scheduling to this user")
    probe = [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"]
    seen: dict[str, str] = {}

    def real_time_thread() -> None:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(2))  # this thread only
        seen["plain"] = subprocess.run(probe, capture_output=True, text=True, check=True).stdout.strip()
        seen["normal"] = run_at_normal_priority(probe, capture_output=True, text=True, check=True).stdout.strip()
        seen["thread_after"] = str(os.sched_getscheduler(0))  # the caller keeps its own
        try:
            run_at_normal_priority([sys.executable, "-c", "raise SystemExit(3)"], check=True)
        except subprocess.CalledProcessError as exc:
            seen["error"] = str(exc.returncode)
        lower_this_thread()  # a background build thread's first step
        seen["lowered"] = str(os.sched_getscheduler(0))

    t = threading.Thread(target=real_time_thread)
    t.start()
    t.join()
    rr, other = str(os.SCHED_RR), str(os.SCHED_OTHER)
    assert seen == {"plain": rr, "normal": other, "thread_after": rr, "error": "3", "lowered": other}
