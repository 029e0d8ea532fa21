"""Operator tools: ``bunny record``, ``bunny recover``, ``bunny export``, ``bunny report``.

    bunny record start --task grasp-toy --operator ana --follow   # live status; Ctrl-C stops
    bunny record mark --success            bunny record stop [--success|--failure]
    bunny record discard                   bunny record status [--follow]
    bunny recover recordings/EPISODE.mcap  # after kill -9: a valid file from every completed chunk
    bunny export recordings/*.mcap --out demos.zarr --rate-hz 10
    bunny export recordings/*.mcap --format lerobot --out demos --fps 10
    bunny report recordings/*.mcap [--json]

Also ``python -m bunny_services.tools.episodes.cli <record|recover|export|report> ...``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from bunny import keys
from bunny.bus import Bus, BusConfig, BusError, Received, RequestError
from bunny.messages import SIDES, EpisodeRequest, EpisodeStatus, Side


# --------------------------------------------------------------------------- record
def status_line(status: EpisodeStatus, rate_msgs_s: float | None) -> str:
    if status.state != "recording":
        return f"idle  {status.detail}  last: {status.path or '-'}"
    m, s = divmod(status.elapsed_s, 60)
    rate = "-" if rate_msgs_s is None else f"{rate_msgs_s:,.0f}"
    mark = "" if status.success is None else f"  success={status.success}"
    return (f"REC {int(m):02d}:{s:04.1f}  {status.messages:,} msgs  {rate} msg/s  "
            f"{status.bytes_written / 2**20:.1f} MiB  dropped {status.dropped}{mark}  {status.episode_id}")


class StatusFollower:
    """Prints a live status line from the recorder's periodic EpisodeStatus."""

    def __init__(self, out: TextIO = sys.stdout) -> None:
        self.out = out
        self._last: tuple[float, int] | None = None
        self.latest: EpisodeStatus | None = None
        self._tty = bool(getattr(out, "isatty", lambda: False)())

    def __call__(self, r: Received[EpisodeStatus]) -> None:
        st, now = r.msg, time.monotonic()
        rate = None
        if self._last is not None and now > self._last[0] and st.messages >= self._last[1]:
            rate = (st.messages - self._last[1]) / (now - self._last[0])
        self._last = (now, st.messages)
        self.latest = st
        line = status_line(st, rate)
        if self._tty:
            self.out.write("\r\x1b[2K" + line)
        else:
            self.out.write(line + "\n")
        self.out.flush()


def _request(bus: Bus, req: EpisodeRequest, timeout_s: float) -> EpisodeStatus:
    return bus.request(keys.EPISODE_RPC, req, timeout_s=timeout_s)


def record_cli(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bunny record", description="Control the recorder's episodes")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--timeout-s", type=float, default=10.0, help="wait this long for the recorder's reply")
    sub = p.add_subparsers(dest="action", required=True)
    start = sub.add_parser("start", help="start an episode")
    start.add_argument("--task", required=True)
    start.add_argument("--operator", default="")
    start.add_argument("--notes", default="")
    start.add_argument("--follow", action="store_true", help="show the live status; Ctrl-C stops the episode")
    start.add_argument("--duration-s", type=float, help="stop the episode after this long")
    for name in ("stop", "mark"):
        sp = sub.add_parser(name, help=f"{name} the episode" if name == "stop" else "mark success or failure")
        g = sp.add_mutually_exclusive_group(required=name == "mark")
        g.add_argument("--success", dest="success", action="store_true", default=None)
        g.add_argument("--failure", dest="success", action="store_false")
        sp.add_argument("--notes", default="")
    sub.add_parser("discard", help="stop and delete the episode in progress")
    st = sub.add_parser("status", help="the recorder's state")
    st.add_argument("--follow", action="store_true", help="live status line until Ctrl-C")
    args = p.parse_args(argv)
    config = BusConfig(connect=args.connect or ["tcp/127.0.0.1:7447"])
    try:
        bus = Bus.open(config, "bunny-record")
    except BusError as exc:
        print(f"bunny record: {exc}", file=sys.stderr)
        return 2
    with bus:
        try:
            if args.action == "status" and not args.follow:  # the periodic status topic
                return _print_one_status(bus, args.timeout_s)
            if args.action == "status":
                return _follow(bus, None, None)
            req = EpisodeRequest(action=args.action, task=getattr(args, "task", ""),
                                 operator=getattr(args, "operator", ""),
                                 success=getattr(args, "success", None), notes=getattr(args, "notes", ""))
            status = _request(bus, req, args.timeout_s)
            print(status_line(status, None) if status.state == "recording" else f"{status.detail}: {status.path}")
            ok = _accepted(args.action, status)
            if ok and args.action == "start" and (args.follow or args.duration_s):
                return _follow(bus, args.duration_s, args.timeout_s)
            return 0 if ok else 1
        except RequestError as exc:
            print(f"bunny record: {exc}", file=sys.stderr)
            return 1


def _accepted(action: str, status: EpisodeStatus) -> bool:
    if action == "start":
        return status.state == "recording" and status.detail == "recording"
    if action == "mark":
        return status.detail.startswith("marked")
    return status.detail.startswith(("saved", "discarded"))


def _print_one_status(bus: Bus, timeout_s: float) -> int:
    got = threading.Event()
    follower = StatusFollower()
    def on_status(r: Received[EpisodeStatus]) -> None:
        follower(r)
        got.set()

    bus.subscribe(keys.RECORDER_STATUS, on_status)
    if not got.wait(timeout_s):
        print("bunny record: no status from the recorder (is it running?)", file=sys.stderr)
        return 1
    return 0


def _follow(bus: Bus, duration_s: float | None, stop_timeout_s: float | None) -> int:
    """Live status until Ctrl-C (or ``duration_s``); with ``stop_timeout_s``, then stop the episode."""
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        bus.subscribe(keys.RECORDER_STATUS, StatusFollower())
        stop.wait(duration_s)
    finally:
        signal.signal(signal.SIGINT, previous)
    print()
    if stop_timeout_s is None:
        return 0
    status = _request(bus, EpisodeRequest(action="stop"), stop_timeout_s)
    print(f"{status.detail}: {status.path} ({status.messages:,} messages, {status.dropped} dropped)")
    return 0 if _accepted("stop", status) else 1


# --------------------------------------------------------------------------- recover
def recover_cli(argv: Sequence[str] | None = None) -> int:
    from bunny_services.tools.episodes.recover import default_output, recover

    p = argparse.ArgumentParser(prog="bunny recover", description="Rebuild a valid MCAP file from a cut-short episode")
    p.add_argument("file", type=Path)
    p.add_argument("--output", "-o", type=Path, help="default: FILE.recovered.mcap")
    p.add_argument("--in-place", action="store_true", help="replace FILE (the original is kept as FILE.broken)")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    try:
        out = args.output or default_output(args.file)
        report = recover(args.file, out, overwrite=args.overwrite)
    except (OSError, ValueError) as exc:
        print(f"bunny recover: {exc}", file=sys.stderr)
        return 1
    if args.in_place:
        args.file.rename(args.file.with_name(args.file.name + ".broken"))
        Path(report.output).rename(args.file)
        report.output = str(args.file)
    state = "complete (nothing lost)" if report.complete else f"cut short ({report.stopped_at})"
    print(f"{report.output}: {report.messages} messages on {report.channels} channels; source {state}")
    return 0


# --------------------------------------------------------------------------- export
def _parse_sides(text: str | None) -> list[Side] | None:
    from bunny_services.tools.episodes.export import ExportError

    if text is None:
        return None
    sides = [t.strip() for t in text.split(",") if t.strip()]
    if not sides or any(t not in SIDES for t in sides):
        raise ExportError(f"--sides {text!r}: name left, right or both")
    return sides  # type: ignore[return-value]


def export_cli(argv: Sequence[str] | None = None) -> int:
    from bunny.robots.robotfile import RobotFileError, load_robot
    from bunny_services.tools.episodes.export import MAX_GAP_S, ExportError, export_zarr
    from bunny_services.tools.episodes.lerobot import export_lerobot
    from bunny_services.tools.episodes.ways import parse_turn

    p = argparse.ArgumentParser(prog="bunny export",
                                description="Episodes -> a training dataset: zarr (Diffusion Policy / DP3 layout) "
                                            "or a LeRobotDataset (v3.0)")
    p.add_argument("files", nargs="+", type=Path)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--format", choices=("zarr", "lerobot"), default="zarr")
    p.add_argument("--rate-hz", "--fps", dest="rate_hz", type=float, default=10.0,
                   help="export rate (the paper: 10 Hz; LeRobot needs a whole number)")
    p.add_argument("--no-images", action="store_true")
    p.add_argument("--image-size", metavar="WxH", help="resize images, e.g. 320x240")
    p.add_argument("--no-tactile", action="store_true")
    p.add_argument("--tactile-in-state", action="store_true",
                   help="lerobot: also append the touch sensors to observation.state (ACT and Diffusion Policy read "
                        "only the state and images)")
    p.add_argument("--object-fields", metavar="FIELDS",
                   help="lerobot: the sim's objects in observation.environment_state by these of x,y,z,qw,qx,qy,qz "
                        "and {left,right}_ee_d{x,y,z} (each object from that ee frame) only (e.g. x,y,z: "
                        "positions; default the seven pose fields)")
    p.add_argument("--objects", metavar="NAMES",
                   help="lerobot: only these of the sim's objects in observation.environment_state (e.g. toy,bin: "
                        "the ones the task uses; default all)")
    p.add_argument("--sides", metavar="SIDES",
                   help="only these arms and hands (left, right, or left,right; default every one recorded): "
                        "their state, action and touch. For a one-handed task, the other arm's idle jitter is "
                        "otherwise half the action a policy learns")
    p.add_argument("--only-success", action="store_true", help="skip episodes not marked successful")
    p.add_argument("--turn", action="append", default=[], metavar="JOINT=+|-",
                   help="keep only the episodes that turn this state column (e.g. right/joint5) this way: its "
                        "largest excursion from where it started; repeatable. The export says which joints turn "
                        "both ways")
    p.add_argument("--max-gap-s", type=float, default=MAX_GAP_S,
                   help="the longest hole in a stream filled by interpolation; an episode with a longer one is "
                        "left out, and said so (default %(default)s)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--robot", metavar="NAME_OR_FILE",
                   help="the robot recorded (default: the one the recorder ran, saved in each episode)")
    args = p.parse_args(argv)
    size = tuple(int(v) for v in args.image_size.lower().split("x")) if args.image_size else None
    common = dict(images=not args.no_images, image_size=size, tactile=not args.no_tactile, overwrite=args.overwrite,
                  only_success=args.only_success, max_gap_s=args.max_gap_s)
    fields = [f.strip() for f in args.object_fields.split(",")] if args.object_fields else None
    objects = [o.strip() for o in args.objects.split(",")] if args.objects else None
    try:
        common["sides"] = _parse_sides(args.sides)
        common["turns"] = [parse_turn(t) for t in args.turn]
        robot = load_robot(args.robot) if args.robot else None
        if args.format == "lerobot":
            if args.rate_hz != int(args.rate_hz):
                raise ExportError(f"--fps must be a whole number for LeRobot, not {args.rate_hz:g}")
            rep = export_lerobot(args.files, args.out, fps=int(args.rate_hz), robot=robot,
                                 state_with_tactile=args.tactile_in_state, object_fields=fields, objects=objects,
                                 **common)
        elif args.tactile_in_state or fields is not None or objects is not None:
            raise ExportError("--tactile-in-state, --object-fields and --objects are for --format lerobot")
        else:
            rep = export_zarr(args.files, args.out, rate_hz=args.rate_hz, robot=robot, **common)
    except (ExportError, RobotFileError, OSError, ValueError) as exc:
        print(f"bunny export: {exc}", file=sys.stderr)
        return 1
    for s in rep.skipped:
        print(f"bunny export: left out {s['reason']}", file=sys.stderr)
    for w in rep.warnings:
        print(f"bunny export: warning: {w}", file=sys.stderr)
    print(f"{rep.output}: {len(rep.episodes)} episodes, {rep.steps} steps at {args.rate_hz:g} Hz")
    return 0


# --------------------------------------------------------------------------- report
def report_cli(argv: Sequence[str] | None = None) -> int:
    from bunny_services.tools.episodes.export import ExportError
    from bunny_services.tools.episodes.report import report, to_json

    p = argparse.ArgumentParser(prog="bunny report",
                                description="Table 3 metrics per episode and task, tracking latency")
    p.add_argument("files", nargs="+", type=Path)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        result = report(args.files, args.rate_hz)
    except (ExportError, OSError) as exc:
        print(f"bunny report: {exc}", file=sys.stderr)
        return 1
    print(to_json(result) if args.json else result["text"])
    return 0


COMMANDS = {"record": record_cli, "recover": recover_cli, "export": export_cli, "report": report_cli}


def cli(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in COMMANDS:
        print(f"usage: python -m bunny_services.tools.episodes.cli {{{','.join(COMMANDS)}}} ...", file=sys.stderr)
        return 2
    return COMMANDS[args[0]](args[1:])


if __name__ == "__main__":
    sys.exit(cli())
