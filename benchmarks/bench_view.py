"""The live view's cost to the pipeline: `bunny demo` four ways, side by side, alternating.

- none: `--no-view`;
- idle: the view, nobody connected;
- reading: a Foxglove client (tests/foxglove_client, @foxglove/ws-protocol) subscribed to every
  channel, reading;
- stalled: two clients subscribed to every channel that never read (their sockets paused).

Prints per mode the end-to-end latency (hand and arm: frame received -> applied by robot-driver,
p50 / p99), the poses applied, the view's CPU, all the demo's CPU, and the viewers' own CPU (Node
clients on the same 2 cores: Foxglove would run on the operator's computer).

    python benchmarks/bench_view.py --duration 20 --rounds 2
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from bunny_services.tools.demo import cpu_s  # the demo's own measure of a process's CPU

ROOT = Path(__file__).resolve().parents[1]
CLIENT = ROOT / "tests" / "foxglove_client" / "client.mjs"
MODES = ("none", "idle", "reading", "stalled")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _clients(mode: str, port: int, stop: threading.Event, out: list[dict[str, Any]]) -> None:
    """Connect the mode's clients once the view listens; leave them until ``stop``."""
    if mode in ("none", "idle"):
        return
    while not stop.is_set():
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.2)
    plans = [{"watch_s": 600}] if mode == "reading" else [{"hostile": "stall", "watch_s": 600}] * 2
    procs = [subprocess.Popen(["node", str(CLIENT), f"ws://127.0.0.1:{port}", json.dumps(p)],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True) for p in plans]
    t0, cpu0 = time.monotonic(), sum(cpu_s(p.pid) for p in procs)
    stop.wait()
    cpu = sum(cpu_s(p.pid) for p in procs) - cpu0
    for p in procs:
        p.terminate()
    out.append({"cpu_pct": 100 * cpu / max(time.monotonic() - t0, 1e-9)})



def run(mode: str, duration_s: float) -> dict[str, Any]:
    port = _free_port()
    args = [sys.executable, "-m", "bunny_services.cli", "demo", "--duration", str(duration_s), "--json",
            "--out", "/tmp/bunny-bench-view"]
    args += ["--no-view"] if mode == "none" else ["--view-port", str(port)]
    stop, clients = threading.Event(), list[dict[str, Any]]()
    helper = threading.Thread(target=_clients, args=(mode, port, stop, clients), daemon=True)
    helper.start()
    done = subprocess.run(args, capture_output=True, text=True, timeout=duration_s + 600)
    stop.set()
    helper.join(10)
    s = json.loads(done.stdout)
    lat = s["latency_ms"]
    return {"mode": mode, "ok": s["ok"],
            "hand_p50": lat["hand"]["p50"], "hand_p99": lat["hand"]["p99"],
            "arm_p50": lat["arm"]["p50"], "arm_p99": lat["arm"]["p99"],
            "hand_applied": s["poses_applied"]["hand"]["applied_pct"],
            "arm_applied": s["poses_applied"]["arm"]["applied_pct"],
            "view_cpu": s["cpu_percent"].get("view"), "all_cpu": sum(s["cpu_percent"].values()),
            "viewer_cpu": clients[0]["cpu_pct"] if clients else None}


def channel_table(duration_s: float, watch_s: float = 15.0) -> list[dict[str, Any]]:
    """What a viewer gets: one demo with the view, a client reading every channel for ``watch_s``."""
    port = _free_port()
    demo = subprocess.Popen([sys.executable, "-m", "bunny_services.cli", "demo", "--duration", str(duration_s),
                             "--json", "--out", "/tmp/bunny-bench-view", "--view-port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while True:
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        time.sleep(8.0)  # every stream learnt from the stats and advertised
        done = subprocess.run(["node", str(CLIENT), f"ws://127.0.0.1:{port}", json.dumps({"watch_s": watch_s})],
                              capture_output=True, text=True, timeout=watch_s + 60)
        got = json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        demo.wait(duration_s + 300)
    return sorted(({"topic": c["topic"], "schema": c["schemaName"], "per_s": c["count"] / watch_s,
                    "kib_per_s": c["bytes"] / watch_s / 1024} for c in got["channels"]), key=lambda c: c["topic"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--rounds", type=int, default=1, help="each mode this many times, alternating")
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--channels", action="store_true", help="instead: the channel table a reading viewer gets")
    args = parser.parse_args()
    if args.channels:
        table = channel_table(max(args.duration, 25.0))
        for c in table:
            print(f"{c['topic']:40} {c['schema']:28} {c['per_s']:7.1f}/s {c['kib_per_s']:9.1f} KiB/s")
        return 0
    modes = args.modes.split(",")
    rows = [run(m, args.duration) for _ in range(args.rounds) for m in modes]
    if args.json:
        print(json.dumps(rows))
        return 0
    fields = ("hand_p50", "hand_p99", "arm_p50", "arm_p99", "hand_applied", "arm_applied", "view_cpu", "all_cpu",
              "viewer_cpu")
    print(f"{'mode':8} " + " ".join(f"{f:>12}" for f in fields) + "   (medians of rounds; ms, %, % of a core)")
    for m in modes:
        mine = [r for r in rows if r["mode"] == m]
        vals = [statistics.median([r[f] for r in mine]) if all(r[f] is not None for r in mine) else None
                for f in fields]
        print(f"{m:8} " + " ".join(f"{v:12.2f}" if v is not None else f"{'-':>12}" for v in vals)
              + ("" if all(r["ok"] for r in mine) else "   (a run FAILED)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
