"""``bunny demo``: the whole system in simulation, as separate processes, recorded and summarised.

Simulated Vision Pro (a scripted bimanual operator) -> pose-bridge -> hand-retarget and
arm-control -> robot-driver (MuJoCo) -> haptics-driver (into the glove firmware running in
simavr when it is built here) and the recorder, all through a Zenoh router, supervised as by
``bunny up``. It records one MCAP episode and ends with a summary: the rate of every stream,
end-to-end latency (Vision Pro frame received -> robot-driver applying the command computed
from it, traced by sequence numbers), solver times, tracking errors, haptic frames, where the
recording is, and whether the pipeline did its job.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bunny import keys
from bunny.bus import Bus, BusConfig, Received, RequestError
from bunny.codec import DecodeError, decode
from bunny.errors import BunnyError
from bunny.messages import (
    SIDES,
    ArmJointCommand,
    EpisodeRequest,
    EpisodeStatus,
    HandJointCommand,
    HandTrackingFrame,
    Message,
    ServiceStats,
)
from bunny.sched import process_scheduling
from bunny.service import DEFAULT_ROBOT
from bunny.stat_names import ArmControlGauge as ArmGauge
from bunny.stat_names import BusCounter, HandRetargetGauge, HapticsGauge, per_key, per_side
from bunny_services.registry import CONTROL_PATH, PIPELINE
from bunny_services.tools.testing import free_tcp_port
from bunny_services.tools.up import (
    NICE,
    ProcessSpec,
    RestartPolicy,
    Supervisor,
    Topology,
    colocate_arg,
    for_robot,
    parse_sets,
    robot_arg,
    stack,
    view_port_free,
)

SERVICES = (*PIPELINE, "visionpro-sim")
#: Foxglove's usual WebSocket port.
VIEW_PORT = 8765
_REPO = Path(__file__).resolve().parent.parent


class StartupError(BunnyError, RuntimeError):
    """The pipeline did not come up: a service crash-loops, or is not running in time."""


#: The streams the demo decodes: new poses, and the commands and applied commands traced back to them.
_TRACED = frozenset([keys.HAND_FRAMES.key] + [topic(side=s).key for topic in (
    keys.HAND_COMMAND, keys.ARM_COMMAND, keys.APPLIED_ARM, keys.APPLIED_HAND) for s in SIDES])


class Trace:
    """Everything the demo observes on the bus (Zenoh threads write, the main thread reads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counts: dict[str, int] = defaultdict(int)
        self.frame_rx_ns: dict[int, int] = {}
        self.applied_ns: dict[str, dict[int, int]] = {f"{k}/{s}": {} for k in ("arm", "hand") for s in SIDES}
        self.command_ns: dict[str, dict[int, int]] = {f"{k}/{s}": {} for k in ("arm", "hand") for s in SIDES}
        self.stats: dict[str, ServiceStats] = {}
        self.stats_at_window: dict[str, ServiceStats] = {}

    def on_payload(self, key: str, payload: bytes, received_ns: int) -> None:
        """A sample of a traced stream (the others' rates come from their publishers' counters:
        the demo's own load, and the router's copies for it, are on the machine it measures)."""
        msg: Message | None = None
        try:
            msg = decode(payload)
        except DecodeError:
            pass  # the services count their own rejections
        with self.lock:
            self.counts[key] += 1
            if isinstance(msg, HandTrackingFrame):
                self.frame_rx_ns[msg.seq] = msg.receive_stamp_ns
            elif isinstance(msg, ArmJointCommand | HandJointCommand) and msg.source_seq >= 0:
                kind = "arm" if isinstance(msg, ArmJointCommand) else "hand"
                stage = self.applied_ns if "/applied/" in key else self.command_ns
                stage[f"{kind}/{msg.side}"].setdefault(msg.source_seq, msg.stamp_ns)

    def on_stats(self, r: Received[ServiceStats]) -> None:
        with self.lock:
            self.stats[r.msg.service] = r.msg

    def sent_rates(self) -> dict[str, float]:
        """Each data stream's rate [Hz] over the timed window, from its publisher's own count
        (``sent/<key>`` in its stats, ~1 s apart)."""
        out: dict[str, float] = {}
        sent = f"{BusCounter.SENT}/{keys.ROOT}/"
        with self.lock:
            for name, now in self.stats.items():
                before = self.stats_at_window.get(name)
                if before is None or now.stamp_ns <= before.stamp_ns:
                    continue
                dt_s = (now.stamp_ns - before.stamp_ns) * 1e-9
                for counter, n in now.counters.items():
                    if counter.startswith(sent) and "/@" not in counter:
                        out[counter.removeprefix(f"{BusCounter.SENT}/")] = (n - before.counters.get(counter, 0)) / dt_s
        return dict(sorted(out.items()))

    def start_window(self) -> None:
        """Forget the poses so far: what is measured from now on is the timed window's."""
        with self.lock:
            self.stats_at_window = dict(self.stats)
            self.frame_rx_ns.clear()
            for stage in (self.applied_ns, self.command_ns):
                for seqs in stage.values():
                    seqs.clear()

    def arm_solvers_building(self) -> bool:
        """arm-control builds its compiled solvers in the background (a robot's first run on a machine)."""
        with self.lock:
            st = self.stats.get("arm-control")
            return st is not None and any(st.gauges.get(per_side(s, ArmGauge.SOLVER_BUILDING), 0.0) for s in SIDES)

    def running(self) -> set[str]:
        """The services whose latest stats say they are running (or degraded, working)."""
        with self.lock:
            return {name for name, st in self.stats.items() if st.state in ("running", "degraded")}

    def reach(self, path: str, from_ns: int, to_ns: int) -> tuple[int, int]:
        """(frames seen received within [from_ns, to_ns], of them applied on every side of ``path``)."""
        with self.lock:
            seen = [seq for seq, t in self.frame_rx_ns.items() if from_ns <= t <= to_ns]
            applied = sum(all(seq in self.applied_ns[f"{path}/{s}"] for s in SIDES) for seq in seen)
            return len(seen), applied

    def latencies_ms(self, path: str, until: str = "applied", since: str = "frame") -> list[float]:
        """Per new pose that got that far: ``since`` (frame received, or the command computed from
        it published) -> ``until`` (command published, or first applied by robot-driver), ms."""
        with self.lock:
            stage = {"applied": self.applied_ns, "command": self.command_ns}
            out = []
            for s in SIDES:
                start = self.frame_rx_ns if since == "frame" else stage[since][f"{path}/{s}"]
                out += [(t - start[seq]) * 1e-6 for seq, t in stage[until][f"{path}/{s}"].items() if seq in start]
            return out


def _glove_boards(tmp: Path) -> tuple[list[ProcessSpec], list[str]]:
    """The glove firmware in simavr, one board per hand, when the firmware can be built here."""
    build = _REPO / "firmware" / "build.sh"
    if not build.exists() or shutil.which("avr-gcc") is None:
        return [], []
    try:
        out = subprocess.run(["bash", str(build)], capture_output=True, text=True, timeout=300, check=True)
    except (subprocess.SubprocessError, OSError):
        return [], []
    build_dir = Path(out.stdout.strip().splitlines()[-1])
    specs, sets = [], []
    for side in SIDES:
        link = tmp / f"glove-{side}"
        specs.append(ProcessSpec(f"glove-{side}", (str(build_dir / "glove_sim"), str(build_dir / "haptic_glove.elf"),
                                                   "--link", str(link)), helper=True, nice=NICE["glove"]))
        sets.append(f"boards.{side}.port={link}")
    return specs, sets


def cpu_s(pid: int | None) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _pct(xs: list[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def run(script: str, duration_s: float, out_dir: Path, *, quiet: bool = False,
        sets: dict[str, list[str]] | None = None, realtime: bool = False,
        topology: Topology = "direct", colocate: Sequence[str] = CONTROL_PATH,
        robot: str | None = None, build_wait_s: float = 600.0, view_port: int | None = VIEW_PORT) -> dict[str, Any]:
    """``view_port``: the live view's (Foxglove WebSocket) port; None: no view."""
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    avp_port = free_tcp_port()
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="bunny-demo-"))
    with_view = view_port is not None and view_port_free(view_port)
    if view_port is not None and not with_view:
        say(f"port {view_port} is taken: the demo runs without its live view (--view-port another, or --no-view)")
    names, left_out = for_robot([n for n in SERVICES if n != "visionpro-sim"] + (["view"] if with_view else []), robot)
    boards, board_sets = _glove_boards(tmp) if "haptics-driver" in names else ([], [])

    # arm-control compiles its solvers once, in the background on a fresh install (uncompiled until then)
    ours = {
        "haptics-driver": [*board_sets, f"calibration.directory={tmp / 'calibration'}", "calibration.duration_s=2.0"],
        "recorder": [f"output_dir={out_dir}"],
        "pose-bridge": [f"port={avp_port}"],
        "view": [f"port={view_port}"],
    }
    extra = sets or {}
    services = stack(endpoint, names, router=True,
                     sets={n: ours.get(n, []) + extra.get(n, []) for n in {*ours, *extra}}, realtime=realtime,
                     topology=topology, colocate=colocate, robot=robot)
    haptics = next((i for i, s in enumerate(services) if s.name == "haptics-driver"), len(services))
    specs = [
        # the gloves' serial links exist before the driver opens them
        *services[:haptics], *boards, *services[haptics:],
        ProcessSpec("visionpro-sim", (sys.executable, "-m", "bunny_services.cli", "visionpro-sim",
                                      "--port", str(avp_port), "--script", script, "--loop"), stdout_to_stderr=True),
    ]
    say(f"starting {len(specs)} processes, router {endpoint}, {topology} topology"
        + ("" if boards else " (no emulated glove: needs a checkout's firmware/ and the AVR toolchain)"))
    sup = Supervisor(specs, RestartPolicy(initial_s=0.5, max_s=2.0))
    trace = Trace()
    summary: dict[str, Any] = {"router": endpoint, "topology": topology, "colocate": list(colocate), "script": script,
                               "emulated_glove": bool(boards), "robot": robot or DEFAULT_ROBOT,
                               "left_out": left_out, "view": f"ws://127.0.0.1:{view_port}" if with_view else None}
    t_start = time.monotonic()
    sup.start()
    try:
        with Bus.open(BusConfig(connect=[endpoint], open_timeout_s=30), "demo") as bus:
            alive: set[str] = set()
            bus.watch_alive(keys.ALL_ALIVE, lambda k, up: alive.add(k.split("/")[2]) if up else None)
            for key in sorted(_TRACED):
                bus.subscribe_payloads(key, trace.on_payload)
            bus.subscribe(keys.ALL_STATS, trace.on_stats)
            wanted = set(names)
            deadline = time.monotonic() + 90
            # running, not only alive: a service's token is up while it still starts (arm-control
            # builds its solvers then), and the teleoperation window should not wait for it
            while not (wanted <= alive and wanted <= trace.running()) and time.monotonic() < deadline:
                sup.poll()
                if looping := sup.crash_loops():  # it will not come up: say why now, not after the wait
                    raise StartupError("; ".join(f"{name} fails at start: {error}" for name, error in looping.items()))
                time.sleep(0.1)
            summary["startup_s"] = round(time.monotonic() - t_start, 2)
            summary["alive"] = sorted(alive)
            if missing := wanted - trace.running():
                raise StartupError(f"not running after {summary['startup_s']} s: {', '.join(sorted(missing))}")
            say(f"alive after {summary['startup_s']} s: {', '.join(sorted(alive))}")
            # A robot's first run on a machine: arm-control compiles its solvers (minutes) while the
            # uncompiled ones run, too slowly to keep up; the teleoperation window waits for them.
            t_build, said = time.monotonic(), 0.0
            while trace.arm_solvers_building() and time.monotonic() - t_build < build_wait_s:
                if time.monotonic() - said >= 30:
                    said = time.monotonic()
                    say(f"arm-control compiles its solvers for this robot (once per machine): "
                        f"{time.monotonic() - t_build:.0f} s so far ...")
                sup.poll()
                time.sleep(0.5)
            summary["solver_build_wait_s"] = round(time.monotonic() - t_build, 1)
            status = bus.request(keys.EPISODE_RPC,
                                 EpisodeRequest(action="start", task=f"demo-{script}", operator="visionpro-sim"),
                                 timeout_s=5)
            say(f"recording {status.path}; operator script '{script}' for {duration_s:g} s ...")
            cpu0 = {name: cpu_s(pid) for name, pid in sup.pids().items()}
            trace.start_window()  # latencies of the timed window only (not of start-up or a solver build)
            t0, window_start_ns = time.monotonic(), time.time_ns()
            while time.monotonic() - t0 < duration_s:
                sup.poll()
                time.sleep(0.2)
                if not quiet and int(time.monotonic() - t0) % 5 == 0:
                    n = sum(trace.counts.values())
                    print(f"\r  {time.monotonic() - t0:5.1f} s  {n} messages", end="", flush=True)
            elapsed, window_end_ns = time.monotonic() - t0, time.time_ns()
            say("")
            cpu = {name: round(100 * (cpu_s(pid) - cpu0.get(name, 0.0)) / elapsed, 1)
                   for name, pid in sup.pids().items()}
            summary["scheduling"] = {name: process_scheduling(pid) for name, pid in sup.pids().items() if pid}
            final: EpisodeStatus | None = None
            try:
                final = bus.request(keys.EPISODE_RPC, EpisodeRequest(action="stop", success=None), timeout_s=10)
            except RequestError as exc:  # the run's measurements still stand; the recording is unknown
                summary["error"] = f"the recorder did not confirm the episode: {exc}"
            summary.update(_summarise(trace, cpu, final, sup.restarts(), (window_start_ns, window_end_ns)))
    except (RequestError, StartupError) as exc:  # a service that does not answer or start: reported, not raised
        summary["error"] = str(exc)
        say(f"error: {exc}")
    finally:
        summary["exit_codes"] = sup.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    summary["ok"] = _ok(summary)
    if "latency_ms" in summary:
        summary["targets"] = targets(summary, realtime=realtime)
    return summary


def _summarise(trace: Trace, cpu: dict[str, float], final: EpisodeStatus | None,
               restarts: dict[str, int], window_ns: tuple[int, int]) -> dict[str, Any]:
    arm, hand = trace.latencies_ms("arm"), trace.latencies_ms("hand")
    # the last half second's frames may still be on their way when this runs: left out
    reach = {path: trace.reach(path, window_ns[0], window_ns[1] - 500_000_000) for path in ("arm", "hand")}
    with trace.lock:  # the bus's threads still write: messages flow until the services stop
        stats = dict(trace.stats)
        frames = len(trace.frame_rx_ns)
        reached = {path: len({seq for s in SIDES for seq in trace.applied_ns[f"{path}/{s}"]})
                   for path in ("arm", "hand")}
    g = {name: st.gauges for name, st in stats.items()}
    c = {name: st.counters for name, st in stats.items()}
    arm_g, hand_g, haptics_g = (g.get(name, {}) for name in ("arm-control", "hand-retarget", "haptics-driver"))
    haptics_c = c.get("haptics-driver", {})
    return {
        "rates_hz": {k: round(v, 1) for k, v in trace.sent_rates().items()},
        "latency_ms": {path: {"p50": _pct(x, 50), "p99": _pct(x, 99), "n": len(x)} for path, x in
                       (("hand", hand), ("arm", arm))},
        # the two stages of each path: frame -> command published, command -> applied
        "stages_ms": {f"{path}/{a}->{b}": _pct(trace.latencies_ms(path, until=b, since=a), 50)
                      for path in ("hand", "arm") for a, b in (("frame", "command"), ("command", "applied"))},
        "frames": frames,
        # pose-bridge's own count (its stats of ~1 s before the end): the demo's subscriber, at
        # normal priority, can miss frames that the real-time pipeline still carried
        "frames_published": int(c.get("pose-bridge", {}).get(per_key(BusCounter.SENT, keys.HAND_FRAMES.key), 0)),
        "frames_reaching_robot": reached,
        # every new pose reaching the robot: of the frames the demo saw in the timed window, the
        # share whose commands both arms (hands) applied
        "poses_applied": {path: {"seen": n, "applied_pct": round(100 * k / n, 2) if n else None}
                          for path, (n, k) in reach.items()},
        "solver_ms": {
            "arm-control": {s: (arm_g.get(per_side(s, ArmGauge.SOLVE_MS_P50)),
                                arm_g.get(per_side(s, ArmGauge.SOLVE_MS_P99))) for s in SIDES},
            "hand-retarget": {s: (hand_g.get(per_side(s, HandRetargetGauge.SOLVE_MS_P50)),
                                  hand_g.get(per_side(s, HandRetargetGauge.SOLVE_MS_P99))) for s in SIDES},
        },
        "tracking": {s: {"pos_err_mm": 1000 * arm_g.get(per_side(s, ArmGauge.POS_ERR_M), float("nan")),
                         "rot_err_deg": float(np.degrees(arm_g.get(per_side(s, ArmGauge.ROT_ERR_RAD), float("nan")))),
                         "min_sphere_dist_mm": 1000 * arm_g.get(per_side(s, ArmGauge.MIN_SPHERE_DIST_M), float("nan")),
                         "sigma_min": arm_g.get(per_side(s, ArmGauge.SIGMA_MIN))} for s in SIDES},
        "arm_engaged": bool(arm_g.get(ArmGauge.ENGAGED, 0.0)),
        "haptic_frames": {s: int(haptics_c.get(per_key(BusCounter.SENT, keys.HAPTIC_COMMAND(side=s).key), 0))
                          for s in SIDES},  # (sent since the driver started)
        "solver_compiled": {s: arm_g.get(per_side(s, ArmGauge.SOLVER_COMPILED)) for s in SIDES},
        "glove_boards": {s: {"connected": haptics_g.get(per_side(s, HapticsGauge.BOARD_CONNECTED)),
                             "frames_bad": haptics_g.get(per_side(s, HapticsGauge.BOARD_FRAMES_BAD))} for s in SIDES},
        "rejections": {name: {k: v for k, v in cs.items()
                              if k.startswith((BusCounter.REJECTED, BusCounter.CALLBACK_ERROR))}
                       for name, cs in c.items()},
        "cpu_percent": cpu,
        "restarts": restarts,
        "recording": {"path": final.path, "messages": final.messages, "dropped": final.dropped,
                      "bytes": final.bytes_written} if final is not None else
                     {"path": None, "messages": 0, "dropped": None, "bytes": 0},
    }


def _ok(s: dict[str, Any]) -> bool:
    """The pipeline did its job: every service up, most new poses reached the hands and arm
    commands reached the arms (they engage only after the operator's hands held still), nothing
    lost by the recorder, every process stopped cleanly."""
    if "latency_ms" not in s or "error" in s:
        return False
    frames = max(1, s["frames"])
    return (set(SERVICES) - {"visionpro-sim", *s.get("left_out", [])} <= set(s["alive"])
            and s["frames_reaching_robot"]["hand"] >= 0.5 * frames
            and s["frames_reaching_robot"]["arm"] >= 0.1 * frames
            and s["recording"]["dropped"] == 0 and s["recording"]["messages"] > 0
            and all(code in (0, -15) for code in s["exit_codes"].values()))


#: The pipeline's speed targets (benchmarks, not tests: a loaded machine misses them without a
#: fault): end to end latency p50 / p99 per path (normal priority, and with ``--realtime``), new
#: poses applied on both sides, and CPU in % of one core.
LATENCY_TARGETS_MS = {False: (3.0, 10.0), True: (2.0, 5.0)}
APPLIED_TARGET_PCT = 99.5
CPU_TARGETS_PCT = {"control path": 40.0, "all": 100.0}


def targets(s: dict[str, Any], *, realtime: bool) -> dict[str, dict[str, Any]]:
    """Each target with what was measured and whether it is met."""
    p50_max, p99_max = LATENCY_TARGETS_MS[realtime]
    out: dict[str, dict[str, Any]] = {}

    def check(name: str, measured: float | None, limit: float, at_least: bool = False) -> None:
        met = measured is not None and measured == measured and (measured >= limit if at_least else measured <= limit)
        out[name] = {"measured": measured, "target": f"{'≥' if at_least else '≤'} {limit:g}", "met": met}

    for path in ("hand", "arm"):
        lat = s["latency_ms"][path]
        check(f"{path} p50 ms", lat["p50"], p50_max)
        check(f"{path} p99 ms", lat["p99"], p99_max)
        check(f"{path} poses applied %", s["poses_applied"][path]["applied_pct"], APPLIED_TARGET_PCT, at_least=True)
    cpu = s["cpu_percent"]
    # a process of several services (``a+b``) counts for the control path if one of them is on it
    control = sum(pct for name, pct in cpu.items() if set(name.split("+")) & set(CONTROL_PATH))
    check("control path cpu %", control, CPU_TARGETS_PCT["control path"])
    check("all cpu %", sum(cpu.values()), CPU_TARGETS_PCT["all"])
    return out


def _fmt(x: float | None, unit: str = "") -> str:
    return "-" if x is None or x != x else f"{x:.2f}{unit}"


def _print(s: dict[str, Any]) -> None:
    print("\n=== bunny demo summary ===")
    if "latency_ms" not in s:
        print(f"pipeline          FAILED: {s.get('error', 'no summary')}; exit codes {s.get('exit_codes')}")
        return
    print(f"operator script   {s['script']} (simulated Vision Pro), router {s['router']} ({s['topology']}), "
          f"start-up {s.get('startup_s', '-')} s")
    print(f"robot             {s['robot']}" + (f" (left out, they run {DEFAULT_ROBOT} only: "
                                               f"{', '.join(s['left_out'])})" if s["left_out"] else ""))
    print("streams (Hz)      " + "\n                  ".join(f"{k:<36} {v:7.1f}" for k, v in s["rates_hz"].items()))
    for path in ("hand", "arm"):
        lat = s["latency_ms"][path]
        print(f"latency {path:<5}     Vision Pro frame received -> applied by robot-driver: "
              f"p50 {_fmt(lat['p50'], ' ms')}, "
              f"p99 {_fmt(lat['p99'], ' ms')} ({lat['n']} poses); applied on both sides: "
              f"{_fmt(s['poses_applied'][path]['applied_pct'], ' %')} of {s['poses_applied'][path]['seen']} new poses")
    print("stages (p50)      " + ", ".join(f"{k} {_fmt(v, ' ms')}" for k, v in s["stages_ms"].items()))
    for svc, sides in s["solver_ms"].items():
        print(f"solver {svc:<14} " + ", ".join(f"{side} p50 {_fmt(v[0], ' ms')} p99 {_fmt(v[1], ' ms')}"
                                              for side, v in sides.items()))
    if s.get("solver_build_wait_s", 0) >= 1:
        print(f"solvers           waited {s['solver_build_wait_s']:.0f} s for arm-control's first build of its solvers")
    if not all(s.get("solver_compiled", {}).values()):
        print("solvers           arm-control ran its uncompiled solvers (codegen off, no compiler, or a build "
              "still running past --build-wait)")
    for side, t in s["tracking"].items():
        print(f"arm {side:<5} tracking  position error {_fmt(t['pos_err_mm'], ' mm')}, "
              f"rotation {_fmt(t['rot_err_deg'], '°')}, "
              f"closest spheres {_fmt(t['min_sphere_dist_mm'], ' mm')}, σmin {_fmt(t['sigma_min'])}")
    print(f"haptics           frames {s['haptic_frames']}, emulated glove boards: "
          + ("; ".join(f"{k}: connected={v['connected']}" for k, v in s["glove_boards"].items())
             if s["emulated_glove"]
             else "none (the haptics-driver is left out)" if "haptics-driver" in s["left_out"]
             else "none (needs a checkout's firmware/ and the AVR toolchain: bash firmware/ci.sh)"))
    print(f"cpu (% of a core) {s['cpu_percent']}")
    if "targets" in s:
        print("targets           " + "\n                  ".join(
            f"{name:<24} {_fmt(t['measured'])} ({t['target']}): {'met' if t['met'] else 'NOT MET'}"
            for name, t in s["targets"].items()))
    print("scheduling        " + ", ".join(f"{name} {'/'.join(f'{n}×{p}' for p, n in threads.items())}"
                                           for name, threads in s.get("scheduling", {}).items()))
    if any(s["rejections"].values()):
        print(f"rejections        {s['rejections']}")
    rec = s["recording"]
    print(f"recording         {rec['path']} ({rec['messages']} messages, {rec['dropped']} dropped, "
          f"{rec['bytes'] / 2**20:.1f} MiB)")
    print("                  open it in Foxglove (File > Open local file) with the layout deploy/foxglove/layout.json")
    if s.get("view"):
        print(f"live view         {s['view']} (Foxglove: Open connection > Foxglove WebSocket; same layout)")
    print(f"processes         exit codes {s['exit_codes']}, restarts {s['restarts']}")
    print(f"pipeline          {'OK' if s['ok'] else 'FAILED'}" + (f": {s['error']}" if "error" in s else ""))


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bunny demo", description=__doc__.splitlines()[0])
    parser.add_argument("--script", default="handover", help="operator script of the simulated Vision Pro")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of teleoperation (default 20)")
    parser.add_argument("--out", type=Path, default=Path("recordings"), help="where the episode is written")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--set-for", action="append", default=[], metavar="SERVICE:KEY=VALUE",
                        help="a setting for one service, e.g. robot-driver:control_hz=500")
    parser.add_argument("--realtime", action="store_true",
                        help="the control path at real-time priority, as `bunny up --realtime` (needs spare cores)")
    parser.add_argument("--topology", choices=["direct", "routed"], default="direct",
                        help="direct (default): the services send to one another; routed: through the router")
    parser.add_argument("--colocate", default=",".join(CONTROL_PATH), metavar="SERVICES",
                        help="comma-separated services that run as one process (`bunny group`; "
                             f"default {','.join(CONTROL_PATH)}; none: each alone)")
    parser.add_argument("--robot", metavar="NAME_OR_FILE", help=f"the robot (default {DEFAULT_ROBOT}; bunny robots "
                        "list); services that run the default robot only would be left out")
    parser.add_argument("--build-wait", type=float, default=600.0, metavar="S",
                        help="wait up to this long for arm-control's first build of its solvers (default 600 s)")
    parser.add_argument("--view-port", type=int, default=VIEW_PORT,
                        help=f"the live view's port (Foxglove WebSocket on the loopback, default {VIEW_PORT})")
    parser.add_argument("--no-view", action="store_true", help="no live view")
    args = parser.parse_args(argv)
    summary = run(args.script, args.duration, args.out, quiet=args.json, sets=parse_sets(args.set_for),
                  realtime=args.realtime, topology=args.topology, colocate=colocate_arg(args.colocate),
                  robot=robot_arg(args.robot), build_wait_s=args.build_wait,
                  view_port=None if args.no_view else args.view_port)
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        _print(summary)
    return 0 if summary["ok"] else 1
