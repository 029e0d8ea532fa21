"""robot-driver simulation speed: ``python benchmarks/bench_robot_driver.py [--seconds S] [--json]``.

1. Free-running physics: the full scene (two arms + hands + objects), mj_step timed one by one
   (median, p99 in µs) and the free-running real-time factor (simulated s / wall s).
2. Paced: the backend's real-time physics thread with the safety layer and ``apply``/
   ``read_state`` at the control rate (what the service does, minus the bus) for ``--seconds``;
   reports the achieved real-time factor (target >= 1.0), dropped steps and tick periods.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import mujoco
import numpy as np

from bunny.loop import RateLoop
from bunny_services.robot_driver.config import RobotDriverConfig
from bunny_services.robot_driver.drivers.base import SideTargets
from bunny_services.robot_driver.drivers.mujoco_sim import MujocoSim
from bunny_services.robot_driver.safety import GuardConfig, SafetyController
from bunny_services.robot_driver.scene import build_scene
from bunny_services.robot_driver.service import measured


def free_running(steps: int) -> dict[str, float]:
    m = build_scene()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    times = np.empty(steps)
    for i in range(steps):
        t0 = time.perf_counter_ns()
        mujoco.mj_step(m, d)
        times[i] = time.perf_counter_ns() - t0
    us = times * 1e-3
    return {"step_p50_us": float(np.percentile(us, 50)), "step_p99_us": float(np.percentile(us, 99)),
            "step_max_us": float(us.max()), "free_realtime_factor": m.opt.timestep / (us.mean() * 1e-6),
            "physics_hz": 1.0 / m.opt.timestep}


def paced(seconds: float) -> dict[str, float]:
    cfg = RobotDriverConfig(sim={"viewer": False})
    sim = MujocoSim(cfg)
    sim.connect()
    lim = {s: (v.arm, v.hand) for s, v in sim.limits().items()}
    safety = SafetyController(lim, GuardConfig())
    safety.start(measured(sim.read_state()))
    home = sim.home_q_rad.copy()
    loop, stop = RateLoop(cfg.control_hz), threading.Event()
    t0 = time.monotonic()
    sim_t0 = sim.time_s
    while loop.wait(stop):
        now = time.monotonic()
        if now - t0 > seconds:
            break
        for g in safety.sides.values():  # both arms and hands moving all the time
            g.arm.command(home + 0.3 * np.sin(now * 2.0), now)
            g.hand.command(np.array([0.6, 0.6, 0.6, 0.6, 0.6, -0.6]) * (1 + np.sin(now * 3.0)) / 2, now)
        applied = safety.tick(now, 1.0 / cfg.control_hz)
        sim.apply({s: SideTargets(*a) for s, a in applied.items()})
        sim.read_state()
    wall = time.monotonic() - t0
    stats = loop.take_stats()
    out = {"paced_realtime_factor": (sim.time_s - sim_t0) / wall, "dropped_steps": float(sim.dropped_steps),
           "control_hz": cfg.control_hz, "control_period_p50_ms": stats.period_p50_ms,
           "control_period_p99_ms": stats.period_p99_ms, "control_overruns": float(stats.overruns),
           "seconds": wall}
    sim.disconnect()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    result = {**free_running(args.steps), **paced(args.seconds)}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"physics {result['physics_hz']:.0f} Hz, both arms + hands + objects")
    print(f"mj_step: median {result['step_p50_us']:.1f} us, p99 {result['step_p99_us']:.1f} us, "
          f"max {result['step_max_us']:.1f} us; free-running {result['free_realtime_factor']:.1f}x real time")
    print(f"paced with control loop at {result['control_hz']:.0f} Hz for {result['seconds']:.1f} s: "
          f"real-time factor {result['paced_realtime_factor']:.3f} "
          f"({'MET' if result['paced_realtime_factor'] >= 0.99 else 'NOT MET'} >= 1.0), "
          f"dropped steps {result['dropped_steps']:.0f}; control period median "
          f"{result['control_period_p50_ms']:.2f} ms, p99 {result['control_period_p99_ms']:.2f} ms, "
          f"overruns {result['control_overruns']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
