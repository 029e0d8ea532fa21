"""``bunny eval``: the task suite through the whole pipeline, ours against the public code's approach.

For each system the services run as separate processes through a Zenoh router (as ``bunny up``
starts them): robot-driver (MuJoCo), arm-control, hand-retarget, pose-bridge and the recorder.
The scripted operator (:mod:`.operator`) lives in this process behind a simulated Vision Pro
(the real gRPC stream that pose-bridge connects to) and watches the scene through the
robot-driver's ground truth (``bunny/sim/scene``). Per trial: reset the simulation with the
task's layout for that seed, re-initialise arm-control, record an episode, let the operator play
the task, check success, and measure.

Metrics per trial: success, time to success, episode length and ΔQpos (as ``bunny report``
computes them from the recorded episode), and safety events: arm commands the robot-driver
clamped (outside the joint range, or faster than its speed caps), arm-control holds and safety
back-offs, and the robot's least clearance over the trial (self, arm-arm and table: the robot's own
collision spheres at its measured joints, ``bunny.robots.clearance``, the same referee for both systems).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import shutil
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from bunny import keys
from bunny.bus import Bus, BusConfig, Received
from bunny.errors import BunnyError, InternalError
from bunny.keys import Rpc
from bunny.messages import (
    SIDES,
    ArmInitRequest,
    CommandReply,
    EpisodeRequest,
    JointState,
    Message,
    ObjectPlacement,
    ResetRequest,
    SceneState,
    ServiceStats,
    Side,
    SourceRequest,
)
from bunny.robots.clearance import ArmHandQ, Clearance
from bunny.robots.robotfile import load_robot
from bunny.service import DEFAULT_ROBOT
from bunny.stat_names import (
    SAFETY_CHECKS,
    ArmControlCounter,
    ArmControlGauge,
    is_arm_clamp,
    per_side,
    safety_backoff_by,
)
from bunny_services.registry import PIPELINE
from bunny_services.tools.episodes.report import episode_row
from bunny_services.tools.testing import free_tcp_port
from bunny_services.tools.up import RestartPolicy, Supervisor, parse_sets, robot_arg, stack
from bunny_services.tools.visionpro_sim.config import SimulatorConfig
from bunny_services.tools.visionpro_sim.scripts import Script
from bunny_services.tools.visionpro_sim.simulator import ScriptedSource, Simulator

from .operator import ScriptedOperator, World
from .suite import SUCCESS_HOLD_S, TASKS, Grasp, Task

#: ``--set`` overrides per system. The baseline is the public code's approach: one damped
#: least-squares IK step per frame with no collision or singularity terms and no safety filter,
#: and all ten hand joints optimised independently (the four-bar coupling ignored).
SYSTEMS: dict[str, dict[str, tuple[str, ...]]] = {
    "ours": {"arm-control": (), "hand-retarget": ()},
    # a learned policy (``--policy``) through policy-runner, on ours' arm-control and hand-retarget
    "policy": {"arm-control": (), "hand-retarget": ()},
    "baseline": {"arm-control": ("solver.kind=dls", "terms.collision=false", "terms.environment=false",
                                 "terms.singularity=false", "safety.plan_speed_fraction=1"),
                 "hand-retarget": ("variant=free",)},
}
SERVICES = tuple(n for n in PIPELINE if n != "haptics-driver")  # the task suite has no gloves
POLICY_NAME = "eval-policy"  # the name policy-runner drives under in the suite
ENGAGE_WAIT_S = 2.2  # arm-control engages after the hands held still 1 s
#: Services up and arm-control's compiled solvers built: ~10 min of gcc on 2 cores for a robot not in the cache.
START_TIMEOUT_S = 1200.0
RECORDER_TIMEOUT_S = 60.0  # episode start/stop requests


@dataclass
class TrialResult:
    task: str
    system: str
    seed: int
    success: bool
    time_s: float | None
    duration_s: float
    ep_len: int
    delta_qpos_rad: float
    clamped: int
    holds: int
    backoffs: int
    min_sphere_m: float
    steps: list[tuple[str, float]] = field(default_factory=list)
    recording: str = ""
    #: the policy system: policy-runner's inference time, p50 and p99 over its last 512 inferences
    inference_ms: tuple[float, float] | None = None
    #: the back-offs by the check that refused the solver's step (self, other, env, hand, sigma), both arms
    backoffs_by: dict[str, int] = field(default_factory=dict)


class _Trace:
    """What one trial saw on the bus (Zenoh threads write; the trial reads under the lock)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.reset()
        self.stats: dict[str, ServiceStats] = {}

    def reset(self) -> None:
        with self.lock:
            self.q: dict[Side, list[ArmHandQ]] = {s: [] for s in SIDES}

    def on_state(self, r: Received[JointState]) -> None:
        with self.lock:
            self.q[r.msg.side].append((r.msg.arm_q_rad, r.msg.hand_q_rad))

    def on_stats(self, r: Received[ServiceStats]) -> None:
        with self.lock:
            self.stats[r.msg.service] = r.msg

    def services(self) -> set[str]:
        """Services that published stats (they do once started: solvers built, queryables up)."""
        with self.lock:
            return set(self.stats)

    def safety_counts(self) -> np.ndarray:
        """Totals so far of (arm commands the robot-driver clamped (outside the range or too
        fast), arm-control holds, arm-control safety back-offs): subtract two to get a trial's."""
        with self.lock:
            driver, arm = self.stats.get("robot-driver"), self.stats.get("arm-control")
            clamped = 0 if driver is None else sum(v for k, v in driver.gauges.items() if is_arm_clamp(k))
            holds, backoffs = (0, 0) if arm is None else (
                sum(arm.counters.get(per_side(s, n), 0) for s in SIDES)
                for n in (ArmControlCounter.HOLD, ArmControlCounter.SAFETY_BACKOFF))
            return np.array([clamped, holds, backoffs], dtype=np.int64)

    def solvers_building(self) -> bool:
        """arm-control still builds a compiled solver in the background (the uncompiled one serves
        meanwhile: minutes of slower ticks that no trial should be timed on)."""
        with self.lock:
            arm = self.stats.get("arm-control")
            return arm is not None and any(arm.gauges.get(per_side(s, ArmControlGauge.SOLVER_BUILDING), 0.0) > 0
                                           for s in SIDES)

    def backoffs_by(self) -> Counter[str]:
        """arm-control's back-offs so far by the check that refused, both arms together."""
        with self.lock:
            arm = self.stats.get("arm-control")
            counters = {} if arm is None else arm.counters
            return Counter({check: int(sum(counters.get(safety_backoff_by(s, check), 0) for s in SIDES))
                            for check in SAFETY_CHECKS})


Q = TypeVar("Q", bound=Message)
R = TypeVar("R", bound=Message)

class EvalError(BunnyError, RuntimeError):
    """The pipeline did not come up, or a service refused a request of the trial."""


class Pipeline:
    """The services of one system as processes, the operator behind a simulated Vision Pro."""

    def __init__(self, system: str, out_dir: Path, *, codegen: bool, robot: str | None = None,
                 policy: str | None = None, policy_python: str | None = None,
                 extra_sets: dict[str, list[str]] | None = None) -> None:
        if system == "policy" and not policy:
            raise EvalError("the policy system needs --policy (a LeRobot checkpoint directory or module:attribute)")
        self.system = system
        self.robot = robot
        self.grasp = Grasp.of(load_robot(robot or DEFAULT_ROBOT))  # the scripted operator's, for this hand
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.operator = ScriptedOperator()
        live = Script("operator", "the scripted task operator", math.inf, self.operator.at)
        sim_cfg = SimulatorConfig(port=free_tcp_port())
        self.vision_pro = Simulator(sim_cfg, source=lambda: ScriptedSource(
            live, new_pose_hz=sim_cfg.new_pose_hz, tremor_mm=sim_cfg.tremor_mm, hand_scale=1.0, loop=False))
        sets = {
            "robot-driver": ["sim.viewer=false"],
            "arm-control": [f"solver.codegen={str(codegen).lower()}", *SYSTEMS[system]["arm-control"]],
            "hand-retarget": list(SYSTEMS[system]["hand-retarget"]),
            "recorder": [f"output_dir={out_dir}"],
            "pose-bridge": [f"port={sim_cfg.port}"],
        }
        self.services = SERVICES
        if system == "policy":
            self.services = (*SERVICES, "policy-runner")
            sets["policy-runner"] = [f"policy={policy}", "start=false", f"name={POLICY_NAME}",
                                     *([f"policy_python={policy_python}"] if policy_python else [])]
        for name, items in (extra_sets or {}).items():  # --set-for: on top of the system's own
            sets.setdefault(name, []).extend(items)
        quiet = {name: ["log_level=warning", *sets.get(name, [])] for name in self.services}  # warnings and errors
        self.supervisor = Supervisor(stack(self.endpoint, self.services, router=True, sets=quiet, robot=robot),
                                     RestartPolicy(initial_s=0.5, max_s=2.0))
        self.trace = _Trace()
        self._world: World | None = None
        self._world_lock = threading.Lock()
        self._bus: Bus | None = None

    @property
    def bus(self) -> Bus:
        if self._bus is None:
            raise InternalError("the pipeline's bus is open inside its with block only")
        return self._bus

    def __enter__(self) -> Pipeline:
        self.vision_pro.start()
        self.supervisor.start()
        try:
            self._bus = Bus.open(BusConfig(connect=[self.endpoint], open_timeout_s=30), "eval")
            alive: set[str] = set()
            self.bus.watch_alive(keys.ALL_ALIVE, lambda k, up: alive.add(k.split("/")[2]) if up else None)
            self.bus.subscribe(keys.SIM_SCENE, self._on_scene)
            self.bus.subscribe(keys.ALL_STATS, self.trace.on_stats)
            for side in SIDES:
                self.bus.subscribe(keys.JOINT_STATE(side=side), self.trace.on_state)
            deadline = time.monotonic() + START_TIMEOUT_S  # a first run compiles arm-control's solvers
            wanted = set(self.services) - {"router"}
            said = False
            while ((building := self.trace.solvers_building()) or not wanted <= alive
                   or not wanted <= self.trace.services() or self.world() is None):
                if time.monotonic() > deadline:
                    missing = (wanted - alive) | (wanted - self.trace.services())
                    if building and not missing:
                        raise EvalError(f"arm-control's solvers still building after {START_TIMEOUT_S:.0f} s")
                    raise EvalError(f"services not up after {START_TIMEOUT_S:.0f} s: missing {sorted(missing)}")
                if building and not said:
                    print("waiting for arm-control's compiled solvers (a first run builds them: minutes)",
                          file=sys.stderr, flush=True)
                    said = True
                self.supervisor.poll()
                if looping := self.supervisor.crash_loops():  # it will not come up: say why now
                    raise EvalError("; ".join(f"{name} fails at start: {error}" for name, error in looping.items()))
                time.sleep(0.1)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bus is not None:
            self._bus.close()
            self._bus = None
        self.supervisor.stop()
        self.vision_pro.stop()

    def _on_scene(self, r: Received[SceneState]) -> None:
        w = World(r.msg.sim_time_s, {b.name: b.T_world_body for b in r.msg.bodies})
        with self._world_lock:
            self._world = w
        self.operator.observe(w)

    def world(self) -> World | None:
        with self._world_lock:
            return self._world

    def _request(self, rpc: Rpc[Q, R], req: Q, timeout_s: float = 10.0) -> R:
        out = self.bus.request(rpc, req, timeout_s=timeout_s)
        if isinstance(out, CommandReply) and not out.ok:
            raise EvalError(f"{rpc.key}: {out.detail}")
        return out

    def trial(self, task: Task, seed: int) -> TrialResult:
        op = self.operator
        op.rest()
        layout = task.layout_for(seed)
        placements = [ObjectPlacement(name=n, pos_m=p, quat_wxyz=q) for n, (p, q) in layout.items()]
        self._request(keys.RESET_RPC, ResetRequest(seed=seed, layout=placements))
        self._request(keys.ARM_INIT_RPC, ArmInitRequest(mode=task.init_mode))
        time.sleep(ENGAGE_WAIT_S)
        start = self.world()
        if start is None:  # __enter__ waited for the first scene, and it is never unset
            raise InternalError("no scene state after start")
        self._request(keys.EPISODE_RPC,
                      EpisodeRequest(action="start", task=task.name, operator=f"scripted ({self.system})",
                                     notes=f"seed {seed}", init_mode=task.init_mode),
                      timeout_s=RECORDER_TIMEOUT_S)
        counts0, by0 = self.trace.safety_counts(), self.trace.backoffs_by()
        self.trace.reset()
        t0 = time.monotonic()
        if self.system == "policy":  # the policy drives from here, the operator's hands at rest
            self._request(keys.SOURCE_RPC, SourceRequest(source="policy", policy=POLICY_NAME))
        else:
            op.play(task.steps(self.grasp))
        since: float | None = None
        success_t: float | None = None
        while time.monotonic() - t0 < task.time_limit_s:
            time.sleep(0.02)
            now = time.monotonic()
            w = self.world()
            ok = w is not None and task.success(w, start, self.grasp)
            if ok and since is None:
                since = now
            elif not ok:
                since = None
            if since is not None and now - since >= SUCCESS_HOLD_S and (success_t is None or task.at_end):
                success_t = since - t0
            if op.finished.is_set() and (since is None or now - since >= SUCCESS_HOLD_S):
                break
            if self.system == "policy" and success_t is not None and not task.at_end:
                break
        if self.system == "policy":
            self._request(keys.SOURCE_RPC, SourceRequest(source="teleop"))
        # judged at the end: it must still hold when the operator is done
        success = success_t is not None and (not task.at_end or since is not None)
        if not success:
            success_t = None
        # (the recorder closes the episode file first: on a loaded machine that can take longer
        # than a command's usual timeout)
        status = self._request(keys.EPISODE_RPC, EpisodeRequest(action="stop", success=success),
                               timeout_s=RECORDER_TIMEOUT_S)
        time.sleep(1.1)  # one more stats period: counters up to the end of the trial
        # Counted before the episode is read back: reading it takes seconds of this process's
        # CPU, which starves the simulated Vision Pro's stream, and arm-control then holds (every
        # hold in the tables before this was one of these, after its episode had ended).
        clamped, holds, backoffs = (int(n) for n in self.trace.safety_counts() - counts0)
        backoffs_by = dict(self.trace.backoffs_by() - by0)
        with self.trace.lock:
            q = {s: list(v) for s, v in self.trace.q.items()}
            runner = self.trace.stats.get("policy-runner")
        inference_ms = None
        if runner is not None and "inference_ms_p50" in runner.gauges:
            inference_ms = (runner.gauges["inference_ms_p50"], runner.gauges["inference_ms_p99"])
        row = episode_row(Path(status.path))
        return TrialResult(task.name, self.system, seed, success, success_t, row.duration_s, row.ep_len,
                           row.delta_qpos_rad, clamped, holds, backoffs, min_clearance_m(q, robot=self.robot),
                           list(op.step_log), status.path, inference_ms, backoffs_by)


@functools.cache
def _clearance(robot: str | None = None) -> Clearance:  # one per process and robot, built on first use (~2 s)
    return Clearance(None if robot is None else load_robot(robot))


def min_clearance_m(q: dict[Side, list[ArmHandQ]], every: int = 4, robot: str | None = None) -> float:
    """The robot's least clearance over a trial's measured states (every ``every``-th of them)."""
    n = min(len(q["left"]), len(q["right"]))
    return min((_clearance(robot).measure({s: q[s][k] for s in SIDES}).min_m for k in range(0, n, every)),
               default=math.inf)


# ---------------------------------------------------------------------------- the suite
def run(tasks: list[str], trials: int, seed: int, systems: list[str], out_dir: Path, *,
        codegen: bool = True, quiet: bool = False, robot: str | None = None, policy: str | None = None,
        policy_python: str | None = None, sets: dict[str, list[str]] | None = None) -> list[TrialResult]:
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    results: list[TrialResult] = []
    for system in systems:
        say(f"[{system}] starting the pipeline ...")
        with Pipeline(system, out_dir / system, codegen=codegen, robot=robot, policy=policy,
                      policy_python=policy_python, extra_sets=sets) as pipe:
            for name in tasks:
                for k in range(trials):
                    r = pipe.trial(TASKS[name], seed + k)
                    results.append(r)
                    say(f"[{system}] {name} seed {r.seed}: {'success' if r.success else 'FAIL'}"
                        f"{f' in {r.time_s:.1f} s' if r.time_s is not None else ''}; "
                        f"ΔQpos {r.delta_qpos_rad * 1e3:.1f} mrad,"
                        f" clamped {r.clamped}, holds {r.holds}, min sphere {r.min_sphere_m * 1e3:.0f} mm"
                        + (f", back-offs {r.backoffs} (by {_by(r.backoffs_by)})" if r.backoffs else "")
                        + f" (last step: {r.steps[-1][0] if r.steps else '-'})")
    return results


def _by(counts: dict[str, int]) -> str:
    return ", ".join(f"{check} {n}" for check, n in sorted(counts.items(), key=lambda kv: -kv[1]))


def table(results: list[TrialResult]) -> list[dict[str, Any]]:
    rows = []
    groups: dict[tuple[str, str], list[TrialResult]] = defaultdict(list)
    for r in results:
        groups[(r.system, r.task)].append(r)
    for (system, task), rs in groups.items():
        times = [r.time_s for r in rs if r.time_s is not None]
        rows.append({
            "system": system, "task": task, "success": sum(r.success for r in rs), "trials": len(rs),
            "time_s": float(np.mean(times)) if times else None,
            "ep_len": float(np.mean([r.ep_len for r in rs])),
            "delta_qpos_mrad": float(np.mean([r.delta_qpos_rad for r in rs]) * 1e3),
            "clamped": int(sum(r.clamped for r in rs)), "holds": int(sum(r.holds for r in rs)),
            "backoffs": int(sum(r.backoffs for r in rs)),
            "min_sphere_mm": float(min(r.min_sphere_m for r in rs) * 1e3),
            "seeds": [r.seed for r in rs],
            "inference_ms_p50": _median_of([r.inference_ms[0] for r in rs if r.inference_ms]),
            "inference_ms_p99": max((r.inference_ms[1] for r in rs if r.inference_ms), default=None),
        })
    return rows


def _median_of(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def render(rows: list[dict[str, Any]]) -> str:
    out = []
    for system in dict.fromkeys(r["system"] for r in rows):
        out.append(f"\n{system}")
        out.append(f"  {'task':<12} {'success':>8} {'time s':>7} {'EpLen':>6} {'ΔQpos mrad':>11} "
                   f"{'clamped':>8} {'holds':>6} {'backoffs':>9} {'min sphere mm':>14}")
        for r in (r for r in rows if r["system"] == system):
            t = "-" if r["time_s"] is None else f"{r['time_s']:.1f}"
            out.append(f"  {r['task']:<12} {r['success']:>4}/{r['trials']:<3} {t:>7} {r['ep_len']:>6.0f} "
                       f"{r['delta_qpos_mrad']:>11.2f} {r['clamped']:>8} {r['holds']:>6} {r['backoffs']:>9} "
                       f"{r['min_sphere_mm']:>14.1f}")
        seeds = sorted({s for r in rows if r["system"] == system for s in r["seeds"]})
        out.append(f"  seeds: {seeds}")
        for r in (r for r in rows if r["system"] == system and r["inference_ms_p50"] is not None):
            out.append(f"  {r['task']}: inference p50 {r['inference_ms_p50']:.1f} ms (median of trials), "
                       f"p99 {r['inference_ms_p99']:.1f} ms (worst trial)")
    return "\n".join(out)


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bunny eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--trials", type=int, default=10, help="trials per task (seeds seed .. seed+trials-1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--systems", nargs="+", default=["ours", "baseline"], choices=list(SYSTEMS),
                    help="ours, the baseline, and/or a learned policy (policy: needs --policy)")
    ap.add_argument("--policy", metavar="DIR_OR_ENTRY", help="the policy system's policy: a LeRobot checkpoint "
                    "directory (a training run's output) or module:attribute")
    ap.add_argument("--policy-python", metavar="PYTHON", help="the Python with lerobot that runs a checkpoint")
    ap.add_argument("--out", type=Path, default=None, help="keep the recorded episodes here (default: a temp dir)")
    ap.add_argument("--no-codegen", action="store_true", help="arm-control without compiled solvers (no C build)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--robot", metavar="NAME_OR_FILE", help="the robot (default xarm7-ability; bunny robots list): "
                    "the scripted operator's grasps are the Ability hand's")
    ap.add_argument("--set-for", action="append", default=[], metavar="SERVICE:KEY=VALUE",
                    help="a setting for one service in every system, on top of the system's own "
                         "(to compare a setting side by side), e.g. arm-control:safety.plan_speed_fraction=1")
    args = ap.parse_args(argv)
    sets = parse_sets(args.set_for)
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="bunny-eval-"))
    try:
        results = run(args.tasks, args.trials, args.seed, args.systems, out_dir, codegen=not args.no_codegen,
                      quiet=args.json, robot=robot_arg(args.robot), policy=args.policy,
                      policy_python=args.policy_python, sets=sets)
    finally:
        if args.out is None:
            shutil.rmtree(out_dir, ignore_errors=True)
    rows = table(results)
    if args.json:
        print(json.dumps({"tasks": rows, "trials": [asdict(r) for r in results]}, indent=2))
    else:
        print(render(rows))
    return 0


if __name__ == "__main__":
    sys.exit(cli())
