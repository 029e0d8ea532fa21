"""The system across two machines, and a 2 s partition between them.

Two hosts are network namespaces made here, joined by a veth pair with link-local addresses
(169.254.77.1 robot host, 169.254.77.2 compute host, a /30 that no router forwards):

- robot host:   bunny router (tcp/169.254.77.1:7447), robot-driver (MuJoCo), haptics-driver
                (no boards), recorder, and an observer that logs what robot-driver applies;
- compute host: visionpro-sim (the headset, on the compute host's loopback), pose-bridge,
                arm-control, hand-retarget, all clients of the router across the veth.

Checked: arm commands computed on the compute host move the simulated arms on the robot host;
while the veth is down for 2 s the robot holds within its watchdog time (applied targets
frozen, joints settle); when the link returns it resumes, with no applied step larger than its
velocity caps. Needs root and `ip netns` (skipped otherwise, with the reason).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

ROBOT_IP, COMPUTE_IP, PREFIX = "169.254.77.1", "169.254.77.2", 30
ROUTER = f"tcp/{ROBOT_IP}:7447"
ARM_V_MAX_RAD_S = np.array([0.8, 0.8, 0.8, 0.8, 1.0, 1.0, 1.5])  # robot-driver's default caps
WATCHDOG_S = 0.1  # robot-driver's safety.command_timeout_s
PARTITION_S = 2.0
CONTROL_TICK_S = 1 / 200  # robot-driver's control_hz


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


def _netns_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "needs the `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    probe = f"bunny-probe-{os.getpid()}"
    made = _ip("netns", "add", probe)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


_REASON = _netns_unavailable()
pytestmark = pytest.mark.skipif(_REASON is not None, reason=_REASON or "")

# Logs, on the robot host, every applied arm command and joint state robot-driver publishes
# and every arm command that arrives from the compute host, one JSON line each.
OBSERVER = textwrap.dedent("""
    import json, signal, sys, threading, time
    from bunny import keys
    from bunny.bus import Bus, BusConfig
    from bunny.messages import ArmJointCommand, JointState
    out = open(sys.argv[2], "w", buffering=1)
    lock = threading.Lock()
    def log(kind):
        def on(r):
            m = r.msg
            row = {"k": kind, "side": m.side, "t": r.received_ns, "s": m.stamp_ns}
            if kind != "state":
                row["seq"] = m.source_seq
            if kind == "state":
                row["q"], row["dq"] = m.arm_q_rad.tolist(), m.arm_dq_rad_s.tolist()
            else:
                row["q"] = m.q_rad.tolist()
            with lock:
                out.write(json.dumps(row) + "\\n")
        return on
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with Bus.open(BusConfig(connect=[sys.argv[1]]), "observer") as bus:
        for side in ("left", "right"):
            bus.subscribe(keys.APPLIED_ARM(side=side), log("applied"))
            bus.subscribe(keys.ARM_COMMAND(side=side), log("command"))
            bus.subscribe(keys.JOINT_STATE(side=side), log("state"))
        print("observing", flush=True)
        stop.wait()
""")


@dataclass
class Host:
    """A network namespace standing in for one machine, and the programs started in it."""

    ns: str
    logs: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def run(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = open(self.logs / f"{self.ns}-{name}.log", "wb")  # a file: a full pipe would stall it
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns, *argv], stdout=log, stderr=subprocess.STDOUT,
                                env=env)
        log.close()
        self.procs[name] = proc
        return proc

    def service(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        return self.run(name, [sys.executable, "-m", "bunny_services.cli", name, *args])

    def sh(self, *argv: str) -> None:
        done = _ip("netns", "exec", self.ns, *argv)
        assert done.returncode == 0, done.stderr

    def log_tail(self, name: str) -> str:
        return (self.logs / f"{self.ns}-{name}.log").read_text(errors="replace")[-1500:]

    def stop_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@dataclass
class TwoHosts:
    robot: Host
    compute: Host
    veth_robot: str
    veth_compute: str


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[TwoHosts]:
    tag = f"{os.getpid() % 100000}"
    robot, compute = Host(f"bunny-robot-{tag}", tmp_path), Host(f"bunny-compute-{tag}", tmp_path)
    pair = TwoHosts(robot, compute, f"bnyr{tag}", f"bnyc{tag}")
    try:
        for host in (robot, compute):
            done = _ip("netns", "add", host.ns)
            assert done.returncode == 0, done.stderr
            host.sh("ip", "link", "set", "lo", "up")
        # The veth pair is created inside the robot namespace and one end moved: nothing of it
        # ever exists in this machine's own namespace.
        robot.sh("ip", "link", "add", pair.veth_robot, "type", "veth", "peer", "name", pair.veth_compute)
        robot.sh("ip", "link", "set", pair.veth_compute, "netns", compute.ns)
        robot.sh("ip", "addr", "add", f"{ROBOT_IP}/{PREFIX}", "dev", pair.veth_robot)
        compute.sh("ip", "addr", "add", f"{COMPUTE_IP}/{PREFIX}", "dev", pair.veth_compute)
        robot.sh("ip", "link", "set", pair.veth_robot, "up")
        compute.sh("ip", "link", "set", pair.veth_compute, "up")
        yield pair
    finally:
        compute.stop_all()
        robot.stop_all()
        for host in (robot, compute):
            _ip("netns", "del", host.ns)


def _rows(path: Path) -> list[dict]:
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # the last line may be half written
            pass
    return rows


def _series(rows: list[dict], kind: str, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(receive times ns, stamps ns, q) of one kind and side, in stamp order."""
    sel = sorted((r for r in rows if r["k"] == kind and r["side"] == side), key=lambda r: r["s"])
    if not sel:
        return np.zeros(0), np.zeros(0), np.zeros((0, 7))
    return (np.array([r["t"] for r in sel]), np.array([r["s"] for r in sel]),
            np.array([r["q"] for r in sel]))


@pytest.mark.slow
def test_pipeline_across_two_hosts_survives_a_2s_partition(hosts: TwoHosts, tmp_path: Path) -> None:
    robot, compute = hosts.robot, hosts.compute
    observed = tmp_path / "observed.jsonl"
    light = ["--set", "stats_period_s=1"]

    # -- robot host
    robot.service("router", "--listen", ROUTER)
    time.sleep(1.0)
    robot.service("robot-driver", "--connect", ROUTER, "--set", "sim.viewer=off", *light)
    robot.service("haptics-driver", "--connect", ROUTER, "--set", "calibration.on_start=load", *light)
    robot.service("recorder", "--connect", ROUTER, "--set", f"output_dir={tmp_path / 'recordings'}", *light)
    observer = robot.run("observer", [sys.executable, "-c", OBSERVER, ROUTER, str(observed)])
    # -- compute host (visionpro-sim is the headset: it speaks gRPC on the compute host's loopback)
    compute.run("visionpro-sim", [sys.executable, "-m", "bunny_services.cli", "visionpro-sim",
                                  "--set", "script=handover", "--set", "loop=true",
                                  "--set", "rate_hz=60", "--set", "new_pose_hz=60"])
    compute.service("pose-bridge", "--connect", ROUTER, *light)
    compute.service("arm-control", "--connect", ROUTER, "--set", "solver.codegen=false",
                    "--set", "teleop.stable_hold_s=0.3", *light)
    compute.service("hand-retarget", "--connect", ROUTER, *light)

    def alive_or_fail() -> None:
        for host in (robot, compute):
            for name, proc in host.procs.items():
                assert proc.poll() is None, f"{host.ns} {name} exited {proc.returncode}:\n{host.log_tail(name)}"

    def following(side: str) -> bool:
        """arm-control follows the operator (commands from frames, not holds) and the arm moves."""
        rows = _rows(observed)
        tracked = [r["t"] for r in rows if r["k"] == "command" and r["side"] == side and r["seq"] >= 0]
        if not tracked:
            return False
        t, _, q = _series(rows, "applied", side)
        recent = q[t >= t[-1] - 0.5e9]
        return len(recent) > 5 and float(np.ptp(recent, axis=0).max()) > 5e-3 and t[-1] - tracked[0] > 1e9

    # 1. Arm commands computed from the operator's hands on the compute host move the arms on
    # the robot host (the only way a command with a frame's seq can reach the robot host).
    deadline = time.monotonic() + 75.0
    while not (observed.exists() and (following("right") or following("left"))):
        alive_or_fail()
        assert time.monotonic() < deadline, "the arms never followed: " + compute.log_tail("arm-control")
        time.sleep(0.25)
    side = "right" if following("right") else "left"

    def moving_now() -> bool:  # the script has pauses: cut while this arm is moving
        t, _, q = _series(_rows(observed), "applied", side)
        recent = q[t >= t[-1] - 0.3e9]
        return len(recent) > 3 and float(np.ptp(recent, axis=0).max()) > 1e-3

    deadline = time.monotonic() + 15.0
    while not moving_now():
        assert time.monotonic() < deadline, "the arm never moved again"
        time.sleep(0.05)

    # 2. Partition the hosts for 2 s while the arm is moving.
    t_down = time.time_ns()
    compute.sh("ip", "link", "set", hosts.veth_compute, "down")
    t_cut = time.time_ns()  # the link is down once `ip` returns
    time.sleep(PARTITION_S)
    compute.sh("ip", "link", "set", hosts.veth_compute, "up")
    t_up = time.time_ns()

    # 3. It resumes: applied targets move again once commands flow.
    deadline = time.monotonic() + 15.0
    while True:
        t, _, q = _series(_rows(observed), "applied", side)
        after = q[t > t_up]
        if len(after) > 5 and float(np.abs(after - after[0]).max()) > 1e-3:
            break
        alive_or_fail()
        assert time.monotonic() < deadline, "motion never resumed after the partition"
        time.sleep(0.25)
    resumed_after_s = (t[t > t_up][int(np.argmax(np.abs(after - after[0]).max(axis=1) > 1e-3))] - t_up) * 1e-9
    print(f"motion resumed {resumed_after_s:.2f} s after the link came back")
    time.sleep(1.0)
    alive_or_fail()
    observer.send_signal(signal.SIGTERM)
    observer.wait(5)

    rows = _rows(observed)
    t, stamps, q = _series(rows, "applied", side)
    _, s_state, _ = _series(rows, "state", side)
    dq = np.array([r["dq"] for r in sorted((r for r in rows if r["k"] == "state" and r["side"] == side),
                                          key=lambda r: r["s"])])
    # Hold: from one watchdog period (+ 50 ms: processes here lag) after the last command that
    # crossed before the cut until the link came back, every applied target is the same: no
    # drift, no extrapolation. (Windows by robot-driver's own stamps and the robot host's
    # receive times: this 2-core machine may delay any one process.)
    crossed = [r for r in rows if r["k"] == "command" and r["side"] == side and r["t"] < t_up]
    last_cmd = max(r["t"] for r in crossed)
    # Nothing made after the cut crossed it: by the commands' own stamps, as the robot host's
    # receive times lag by however long its observer waits for the CPU (0.48 s once in CI).
    assert max(r["s"] for r in crossed) < t_cut, "commands kept arriving through the partition"
    frozen = q[(stamps > last_cmd + (WATCHDOG_S + 0.05) * 1e9) & (stamps < t_up)]
    assert len(frozen) > 10, "robot-driver stopped publishing during the partition"
    assert float(np.abs(frozen - frozen[0]).max()) < 1e-9
    # ... and it was moving right before, so the hold is the watchdog's doing.
    before = q[(stamps > t_down - 0.5e9) & (stamps < t_down)]
    assert float(np.ptp(before, axis=0).max()) > 1e-4
    # The joints come to rest while holding (the servo settles within ~0.3 s).
    settled = dq[(s_state > last_cmd + 0.6e9) & (s_state < t_up)]
    assert len(settled) > 10 and float(np.abs(settled).max()) < 0.02
    # Smooth throughout (before, during, after): no applied step beyond the velocity caps. The
    # caps hold per control tick; a stamp is taken when a state goes out, up to a tick off the
    # tick that computed it at either end, hence the two ticks of slack.
    allowed = ARM_V_MAX_RAD_S * (np.diff(stamps)[:, None] * 1e-9 + 2 * CONTROL_TICK_S)
    steps = np.abs(np.diff(q, axis=0))
    assert np.all(steps <= allowed), f"a step of {float((steps / allowed).max()):.2f} x the cap"
    # Measured speeds stay near the caps too (the servo may overshoot the ramp briefly).
    assert float((np.abs(dq) / ARM_V_MAX_RAD_S).max()) < 1.5
