"""``bunny demo``: the whole system as it exists today, started, exercised, summarised, stopped.

Today that is the bus itself: a router service and the monitor as separate processes, a
two-hand tracking frame round-tripping between two more processes through that router, the
codec's speed, and a clean SIGTERM shutdown of every process. Each service that lands joins
this command (the deployment issue turns it into the full simulated pipeline).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from bunny import keys
from bunny.bench import run_bus, run_codec
from bunny.bus import Bus, BusConfig
from bunny.testing import ServiceProcess, free_tcp_port

SERVICES = ("router", "monitor")


def _wait_alive(bus: Bus, services: tuple[str, ...], timeout_s: float) -> set[str]:
    alive: set[str] = set()
    bus.watch_alive(keys.ALL_ALIVE, lambda key, up: alive.add(key.split("/")[2]) if up else None)
    deadline = time.monotonic() + timeout_s
    while not set(services) <= alive and time.monotonic() < deadline:
        time.sleep(0.05)
    return alive


def _all_running(jsonl: str, services: tuple[str, ...]) -> bool:
    states = {r["service"]: r["state"] for r in json.loads(jsonl)["services"]}
    return all(states.get(name) == "running" for name in services)


def run(count: int, rate_hz: float) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    summary: dict[str, Any] = {"router": endpoint}
    print(f"starting router on {endpoint} and the monitor, as separate processes ...", flush=True)
    with ServiceProcess(["router", "--listen", endpoint, "--set", "stats_period_s=0.5"]) as router, \
            ServiceProcess(["monitor", "--connect", endpoint, "--set", "output=jsonl",
                            "--set", "print_period_s=0.5", "--set", "stats_period_s=0.5"]) as monitor:
        with Bus.open(BusConfig(connect=[endpoint]), "demo") as bus:
            alive = _wait_alive(bus, SERVICES, timeout_s=20)
            summary["alive"] = sorted(alive)
            print(f"alive on the bus: {', '.join(sorted(alive)) or 'nothing'}", flush=True)
            print("codec: timing encode + decode of a two-hand tracking frame ...", flush=True)
            summary["codec"] = run_codec(iterations=5000, block=100)
            print(f"bus: {count} two-hand frames at {rate_hz:g} Hz, round trip through the router ...", flush=True)
            summary["bus"] = run_bus(count, rate_hz, startup_timeout_s=30, endpoint=endpoint)
        line = monitor.read_stdout_until(lambda ln: _all_running(ln, SERVICES), timeout_s=10)
        summary["health"] = {r["service"]: {"state": r["state"], "gauges": r["gauges"]}
                             for r in json.loads(line)["services"]}
        summary["shutdown"] = {}
        for name, proc in (("monitor", monitor), ("router", router)):
            code, seconds = proc.terminate()
            summary["shutdown"][name] = {"exit_code": code, "seconds": round(seconds, 3)}
    return summary


def _print(summary: dict[str, Any]) -> None:
    codec, bus = summary["codec"]["frame"], summary["bus"]
    print("\n=== bunny demo summary ===")
    print(f"router            {summary['router']}")
    for name, h in sorted(summary["health"].items()):
        gauges = ", ".join(f"{k}={v:g}" for k, v in sorted(h["gauges"].items()))
        print(f"service           {name:<10} {h['state']:<8} {gauges}")
    print(f"codec (two hands) encode {codec['encode']['median_us']:.1f} µs, decode "
          f"{codec['decode']['median_us']:.1f} µs, both {codec['encode_decode']['median_us']:.1f} µs (median)")
    print(f"bus round trip    median {bus['median_ms']:.3f} ms, p99 {bus['p99_ms']:.3f} ms, "
          f"{bus['received']}/{bus['count']} frames back, {bus['lost']} lost")
    for name, s in summary["shutdown"].items():
        print(f"shutdown          {name:<10} exit {s['exit_code']} in {s['seconds']:.2f} s (SIGTERM)")


def ok(summary: dict[str, Any]) -> bool:
    return (set(SERVICES) <= set(summary["alive"]) and summary["bus"]["lost"] == 0
            and all(s["exit_code"] == 0 for s in summary["shutdown"].values()))


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bunny demo", description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1000, help="frames to round-trip (default 1000)")
    parser.add_argument("--rate", type=float, default=200.0, help="frames per second (default 200)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)
    summary = run(args.count, args.rate)
    if args.json:
        print(json.dumps(summary))
    else:
        _print(summary)
    good = ok(summary)
    print("demo OK" if good else "demo FAILED", file=sys.stderr if not good else sys.stdout)
    return 0 if good else 1
