"""How long a message waits for the interpreter lock while another thread of its process computes.

Every service has a loop thread and Zenoh callback threads in one interpreter: a frame or a
command that arrives while the loop runs Python (a solve's surroundings, a recording's
conversion) waits for the lock up to the thread switch interval. This runs, for each interval,
a process with one thread busy in short numpy operations and a Zenoh subscriber timing every
sample from its put (another process, 90 a second) to its callback, with the interval set as
every service sets it (``bunny.sched.apply_scheduling``, ``scheduling.gil_switch_s``).

    python benchmarks/bench_gil_handoff.py                      # 5 ms (Python's default), then 0.5 ms
    python benchmarks/bench_gil_handoff.py --intervals 0.005 0.001 0.0005 --count 900
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from bunny.sched import Scheduling, apply_scheduling
from bunny_services.tools.testing import free_tcp_port


def _session(endpoints: dict[str, list[str]]) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in endpoints.items():
        conf.insert_json5(f"{key}/endpoints", json.dumps(value))
    return zenoh.open(conf)


def publisher(endpoint: str, count: int) -> None:
    session = _session({"connect": [endpoint]})
    time.sleep(2.0)  # the peers meet
    pub = session.declare_publisher("bench/gil", express=True)
    for _ in range(count):
        pub.put(str(time.time_ns()).encode())
        time.sleep(1 / 90)
    os._exit(0)  # (a Zenoh session's close at exit can hang)


def receiver(interval_s: float, count: int) -> None:
    apply_scheduling(Scheduling(gil_switch_s=interval_s), logging.getLogger("bench"))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = _session({"listen": [endpoint]})
    waits_ms: list[float] = []

    def on_sample(sample: zenoh.Sample) -> None:
        waits_ms.append((time.time_ns() - int(sample.payload.to_bytes())) * 1e-6)

    session.declare_subscriber("bench/gil", on_sample)
    stop = threading.Event()

    def busy() -> None:  # Python holding the lock, as a control loop between its compiled calls
        x = np.zeros(7)
        while not stop.is_set():
            for _ in range(200):
                x = x * 0.5 + 1.0

    worker = threading.Thread(target=busy)
    worker.start()
    subprocess.run([sys.executable, __file__, "--publish", endpoint, "--count", str(count)], check=True)
    stop.set()
    worker.join()
    w = np.array(waits_ms[50:])  # (the first ones include the peers' first exchange)
    print(json.dumps({"interval_ms": interval_s * 1e3, "samples": len(w), "p50_ms": round(float(np.median(w)), 3),
                      "p99_ms": round(float(np.percentile(w, 99)), 3)}), flush=True)
    os._exit(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--intervals", type=float, nargs="+", default=[0.005, 0.0005], help="switch intervals [s]")
    ap.add_argument("--count", type=int, default=900, help="samples per interval (90 a second)")
    ap.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--receive", type=float, metavar="INTERVAL_S", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publish:
        publisher(args.publish, args.count)
    if args.receive is not None:
        receiver(args.receive, args.count)
    for interval in args.intervals:  # a process each: the interval is the interpreter's
        out = subprocess.run([sys.executable, __file__, "--receive", str(interval), "--count", str(args.count)],
                             capture_output=True, text=True, check=True, timeout=args.count / 90 + 60).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"switch interval {r['interval_ms']:5.2f} ms: put -> callback p50 {r['p50_ms']:.2f} ms, "
              f"p99 {r['p99_ms']:.2f} ms ({r['samples']} samples, one thread busy in Python)")


if __name__ == "__main__":
    main()
