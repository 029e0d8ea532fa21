"""The README's first command: the whole pipeline in simulation, recorded, with a truthful summary."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bunny_services.tools.testing import free_tcp_port


@pytest.mark.slow
def test_bunny_demo_runs_the_pipeline_records_an_episode_and_stops_cleanly(tmp_path: Path) -> None:
    # uncompiled arm solvers: no minutes of gcc (a fresh CI machine's first build) inside a timed test
    view_port = free_tcp_port()
    out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "demo", "--duration", "8",
                          "--set-for", "arm-control:solver.codegen=false", "--view-port", str(view_port),
                          "--out", str(tmp_path), "--json"], capture_output=True, text=True, timeout=240)
    assert out.stdout.strip(), out.stderr[-3000:]
    s = json.loads(out.stdout)  # --json: stdout is the one summary object, nothing else
    assert s["ok"], {k: s.get(k) for k in ("alive", "frames", "frames_reaching_robot", "recording", "exit_codes")}
    assert out.returncode == 0
    assert {"router", "robot-driver", "arm-control", "hand-retarget", "pose-bridge", "haptics-driver",
            "recorder", "view"} <= set(s["alive"])
    assert s["view"] == f"ws://127.0.0.1:{view_port}"  # the live view, on by default
    assert s["rates_hz"]["bunny/vision/hands"] > 60  # ~90 new poses a second from the simulated headset
    assert s["topology"] == "direct"  # one host: the services send to one another
    for path in ("hand", "arm"):
        assert s["latency_ms"][path]["n"] > 0 and s["latency_ms"][path]["p50"] > 0
        applied = s["poses_applied"][path]
        assert applied["seen"] > 100 and 0 < applied["applied_pct"] <= 100
    assert min(s["haptic_frames"].values()) > 0
    assert all(code in (0, -15) for code in s["exit_codes"].values())
    # the default is normal scheduling (--realtime is a choice for machines with spare cores)
    assert not any(p.startswith("rr") for threads in s["scheduling"].values() for p in threads)
    # the control path is one process by default (`bunny group`), each service with its threads
    assert s["colocate"] == ["pose-bridge", "hand-retarget", "arm-control"]
    assert sum(s["scheduling"]["arm-control+hand-retarget+pose-bridge"].values()) > 3
    with open(s["recording"]["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic for c in summary.channels.values()}
    assert {"/bunny/vision/hands", "/bunny/robot/left/applied/arm", "/bunny/hand/right/command"} <= topics


@pytest.mark.slow
def test_bunny_demo_runs_a_robot_no_one_here_wrote_from_its_robot_file(tmp_path: Path) -> None:
    """The xArm7 with the LEAP hands (their makers' URDFs): every service runs it (the haptics-driver
    feels at the LEAP fingertips), commands reach both arms and hands and haptic frames flow, the
    recording's /tf carries the LEAP hand's links."""
    from robot_files import xarm7_leap

    robot = xarm7_leap(tmp_path)
    out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "demo", "--duration", "8", "--robot", str(robot),
                          "--set-for", "arm-control:solver.codegen=false",
                          "--out", str(tmp_path / "rec"), "--json"], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip(), out.stderr[-3000:]
    s = json.loads(out.stdout)
    assert s["ok"], {k: s.get(k) for k in ("error", "alive", "frames", "frames_reaching_robot", "recording",
                                           "exit_codes", "left_out")}
    assert s["robot"] == str(robot) and s["left_out"] == []
    assert {"router", "robot-driver", "arm-control", "hand-retarget", "pose-bridge", "recorder",
            "haptics-driver"} <= set(s["alive"])
    assert all(n > 0 for n in s["haptic_frames"].values())
    for path in ("hand", "arm"):
        assert s["poses_applied"][path]["applied_pct"] > 0
    with open(s["recording"]["path"], "rb") as f:
        reader = make_reader(f)
        tf = next(reader.iter_messages(topics=["/tf"]))[2].data
    assert b"/hand_thumb_tip_head" in tf  # the LEAP hand's fingertip frame, drawn from its URDF


@pytest.mark.slow
def test_a_service_that_fails_at_start_stops_the_demo_within_seconds_naming_it_and_its_error(tmp_path: Path) -> None:
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "demo", "--duration", "8",
                          "--set-for", "pose-bridge:record_path=/nonexistent/dir/replay.jsonl",
                          "--set-for", "arm-control:solver.codegen=false", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    took_s = time.monotonic() - t0
    assert out.returncode == 1
    failed = next(line for line in out.stdout.splitlines() if line.startswith("pipeline"))
    # the control path is one process (a group): its report names the member that failed
    assert "+pose-bridge fails at start: pose-bridge: FileNotFoundError:" in failed and "replay.jsonl" in failed, failed
    assert took_s < 45, took_s  # not the 90 s start-up wait (7-9 s measured)
    assert "AttributeError" not in out.stderr  # a half-started service closes cleanly
    assert not list(tmp_path.iterdir())  # no episode was started


def test_the_summary_says_which_speed_targets_are_met() -> None:
    from bunny_services.tools.demo import targets

    s = {"latency_ms": {"hand": {"p50": 2.5, "p99": 9.0}, "arm": {"p50": 4.0, "p99": 12.0}},
         "poses_applied": {"hand": {"applied_pct": 99.7}, "arm": {"applied_pct": 99.0}},
         "cpu_percent": {"pose-bridge": 10.0, "hand-retarget": 10.0, "arm-control": 25.0, "robot-driver": 40.0}}
    t = targets(s, realtime=False)
    assert t["hand p50 ms"]["met"] and t["hand p99 ms"]["met"] and t["hand poses applied %"]["met"]
    assert not t["arm p50 ms"]["met"] and not t["arm p99 ms"]["met"] and not t["arm poses applied %"]["met"]
    assert t["control path cpu %"] == {"measured": 45.0, "target": "≤ 40", "met": False}
    assert t["all cpu %"]["met"]  # 85 %
    strict = targets(s, realtime=True)  # --realtime: p50 <= 2 ms, p99 <= 5 ms
    assert not strict["hand p50 ms"]["met"] and not strict["hand p99 ms"]["met"]
    s["latency_ms"]["hand"]["p50"] = float("nan")
    assert not targets(s, realtime=False)["hand p50 ms"]["met"]
