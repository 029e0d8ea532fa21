"""``bunny control``: who drives the robot, from the command line (arm-control's source and clutch).

    bunny control status                 # the control source: teleop, or policy NAME (and why)
    bunny control policy NAME            # let policy-runner's policy NAME drive (from where the arms are)
    bunny control teleop                 # back to the operator (teleop re-anchors where the arms are)
    bunny control clutch off|on          # pause / resume following; while a policy drives: take over

Exit status 0 when arm-control accepted (or, for status, answered), 1 otherwise.
"""

from __future__ import annotations

import argparse
import threading
from collections.abc import Sequence

from bunny import keys
from bunny.bus import Bus, BusConfig, BusError, Received, RequestError
from bunny.messages import ClutchRequest, ControlSource, SourceRequest


def cli(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bunny control", description="who drives the robot: teleop or a policy")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="the router (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh config (the secure variant's client config)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for arm-control")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("status", help="the control source arm-control publishes")
    pol = sub.add_parser("policy", help="let a policy drive")
    pol.add_argument("name", help="the policy's name (policy-runner logs it at start)")
    sub.add_parser("teleop", help="back to the operator")
    clutch = sub.add_parser("clutch", help="pause (off) or resume (on) following; takes over from a policy")
    clutch.add_argument("state", choices=("on", "off"))
    args = p.parse_args(argv)
    config = BusConfig(connect=args.connect, zenoh_config=args.zenoh_config, open_timeout_s=max(args.timeout, 1.0))
    try:
        with Bus.open(config, "operator") as bus:
            if args.command == "status":
                return _status(bus, args.timeout)
            if args.command == "clutch":
                reply = bus.request(keys.CLUTCH_RPC, ClutchRequest(engaged=args.state == "on"), timeout_s=args.timeout)
            else:
                req = SourceRequest(source="policy", policy=args.name) if args.command == "policy" else \
                    SourceRequest(source="teleop")
                reply = bus.request(keys.SOURCE_RPC, req, timeout_s=args.timeout)
    except (BusError, RequestError) as exc:
        print(f"bunny control: {exc}")
        return 1
    print(f"{'ok' if reply.ok else 'refused'}: {reply.detail}")
    return 0 if reply.ok else 1


def _status(bus: Bus, timeout_s: float) -> int:
    got: list[ControlSource] = []
    done = threading.Event()

    def on_source(r: Received[ControlSource]) -> None:
        got.append(r.msg)
        done.set()

    bus.subscribe(keys.CONTROL_SOURCE, on_source)
    if not done.wait(timeout_s):
        print(f"bunny control: no control source within {timeout_s:g} s (is arm-control running?)")
        return 1
    s = got[0]
    print(f"{s.source}{' ' + s.policy if s.policy else ''} (last change: {s.reason or '-'}; {s.changes} changes)")
    return 0
