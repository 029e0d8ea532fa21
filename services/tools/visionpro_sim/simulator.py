"""A simulated Vision Pro: a gRPC server that behaves like the "Tracking Streamer" app.

    bunny visionpro-sim --script grasp --loop            # port 12345, 200 messages/s, 90 new poses/s
    bunny visionpro-sim --list-scripts
    bunny visionpro-sim --replay session.jsonl --loop    # recorded tracking (see replay.py)

Like the app it serves ``/handtracking.HandTrackingService/StreamHandUpdates`` on plain-text
HTTP/2, answers a request whose handshake version code is below 20500 (an old client, or no
handshake) with an empty update every 0.5 s, and otherwise streams ``rate_hz`` messages a second
of which ``new_pose_hz`` are new poses (the rest repeat the last one byte for byte). Before a
hand first appears all its matrices are identity; while it is "lost" its wrist and joints
freeze at the last tracked pose. Each stream plays its script from the start; without ``loop``
the stream ends cleanly after the script (a client then reconnects and it starts again).
"""

from __future__ import annotations

import argparse
import bisect
import functools
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from types import FrameType
from typing import Protocol

import grpc
import numpy as np
import yaml

from bunny.human_hand import N_JOINTS, joint_poses
from bunny.logs import fields, setup_logging
from bunny.messages import SIDES
from bunny.service import ConfigError, load_config
from bunny.visionpro import MATRIX_FIELDS, MIN_STREAMING_VERSION, WEBRTC_INFO_REQUEST
from bunny.visionpro import handtracking_pb2 as pb
from bunny.visionpro import handtracking_pb2_grpc as pb_grpc
from bunny.visionpro.replay import ReplayFrame, read_replay
from bunny_services.tools.visionpro_sim.config import SimulatorConfig
from bunny_services.tools.visionpro_sim.scripts import SCRIPTS, Script

log = logging.getLogger("bunny.visionpro-sim")

_IDENTITY_JOINTS = np.tile(np.eye(4), (N_JOINTS, 1, 1))


def build_update(T_avp_head: np.ndarray, T_avp_wrist: dict[str, np.ndarray],
                 T_wrist_joints: dict[str, np.ndarray]) -> pb.HandUpdate:
    """Poses -> the app's HandUpdate.

    Written as wire bytes into a cached layout (every float present) and parsed once: the same
    message as one built field by field (tested), at a tenth of the cost of 55 Matrix4x4 objects.
    """
    def rows(T: np.ndarray) -> np.ndarray:  # matrices -> (k, 16), row-major as on the wire
        return np.asarray(T, dtype=np.float64).reshape(-1, 16)

    joints = [rows(T_wrist_joints[side]) for side in SIDES]
    offsets, template = _update_layout(len(joints[0]), len(joints[1]))
    values = np.concatenate([rows(T_avp_wrist["left"]), joints[0], rows(T_avp_wrist["right"]), joints[1],
                             rows(T_avp_head)])
    buf = template.copy()
    buf[offsets] = values.astype("<f4").view(np.uint8).reshape(-1, 4)
    return pb.HandUpdate.FromString(buf.tobytes())


_Wire = tuple[bytes, list[int]]  # a message's bytes and the offsets of its float slots


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | 0x80 if n else low)
        if not n:
            return bytes(out)


def _concat(*parts: _Wire) -> _Wire:
    data, offsets = b"", []
    for part, part_offsets in parts:
        offsets += [len(data) + o for o in part_offsets]
        data += part
    return data, offsets


def _field(number: int, body: _Wire) -> _Wire:
    head = _varint(number << 3 | 2) + _varint(len(body[0]))  # wire type 2: length-delimited
    return head + body[0], [len(head) + o for o in body[1]]


def _matrix_wire() -> _Wire:
    data, offsets = bytearray(), []
    for number in range(1, len(MATRIX_FIELDS) + 1):  # m00..m33: fields 1..16, wire type 5 (fixed32)
        data += _varint(number << 3 | 5)
        offsets.append(len(data))
        data += bytes(4)
    return bytes(data), offsets


@functools.lru_cache(maxsize=8)
def _update_layout(n_left: int, n_right: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (k, 4) of each float's bytes, template bytes) of a HandUpdate with these joint counts."""
    def hand(n: int) -> _Wire:  # Hand: wristMatrix = 1, skeleton = 2 (jointMatrices = 1, repeated)
        return _concat(_field(1, _matrix_wire()), _field(2, _concat(*[_field(1, _matrix_wire())] * n)))

    data, offsets = _concat(_field(1, hand(n_left)), _field(2, hand(n_right)), _field(3, _matrix_wire()))
    return np.asarray(offsets)[:, None] + np.arange(4), np.frombuffer(data, dtype=np.uint8).copy()


class PoseSource(Protocol):
    """What one stream plays: poses as a function of time since the stream started."""

    duration_s: float

    def pose_id(self, t_s: float, last_id: int | None) -> int:
        """Which pose to send at ``t_s`` after ``last_id`` (a change means a new pose)."""

    def update(self, pose_id: int) -> pb.HandUpdate: ...


class ScriptedSource:
    """A script through the human hand model, with the app's tracking-loss behaviour."""

    def __init__(self, script: Script, *, new_pose_hz: float, tremor_mm: float, hand_scale: float, loop: bool) -> None:
        self.script = script
        self.duration_s = script.duration_s
        self._hz = new_pose_hz
        self._tremor_mm = tremor_mm
        self._scale = hand_scale
        self._loop = loop
        # Until first seen: identity; while lost: frozen at the last tracked pose.
        self._last_wrist: dict[str, np.ndarray] = {s: np.eye(4) for s in SIDES}
        self._last_joints: dict[str, np.ndarray] = {s: _IDENTITY_JOINTS for s in SIDES}

    def pose_id(self, t_s: float, last_id: int | None) -> int:
        return math.floor(t_s * self._hz)  # by the clock: a late tick skips a pose, as the app does

    def update(self, pose_id: int) -> pb.HandUpdate:
        t = pose_id / self._hz
        if self._loop:
            t %= self.duration_s
        scene = self.script.at(t, self._tremor_mm)
        for side in SIDES:
            hand = scene.hand(side)
            if hand.visible:
                self._last_wrist[side] = hand.T_avp_wrist
                self._last_joints[side] = joint_poses(hand.angles_rad, side, scale=self._scale)
        return build_update(scene.T_avp_head, self._last_wrist, self._last_joints)


class ReplaySource:
    """Recorded frames at their recorded spacing."""

    def __init__(self, frames: list[ReplayFrame], *, loop: bool) -> None:
        t0 = frames[0].t_ns
        self._t_s = [(f.t_ns - t0) * 1e-9 for f in frames]
        self._frames = frames
        gap = float(np.median(np.diff(self._t_s))) if len(frames) > 1 else 1 / 90
        self.duration_s = self._t_s[-1] + gap
        self._loop = loop

    def pose_id(self, t_s: float, last_id: int | None) -> int:
        cycle, t = divmod(t_s, self.duration_s) if self._loop else (0, t_s)
        due = int(cycle) * len(self._frames) + max(bisect.bisect_right(self._t_s, t) - 1, 0)
        # Every recorded frame, in order: frames recorded closer together than a message period
        # (a receive burst) go out on consecutive messages instead of being skipped.
        return due if last_id is None else min(due, last_id + 1)

    def update(self, pose_id: int) -> pb.HandUpdate:
        f = self._frames[pose_id % len(self._frames)]
        return build_update(f.T_avp_head, f.T_avp_wrist, f.T_wrist_joints)


class Stats:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.streams_total = 0
        self.streams_active = 0
        self.messages = 0
        self.new_poses = 0


class Servicer(pb_grpc.HandTrackingServiceServicer):
    def __init__(self, config: SimulatorConfig, stop: threading.Event, stats: Stats,
                 frames: list[ReplayFrame] | None, source: Callable[[], PoseSource] | None = None) -> None:
        self.config = config
        self.stop = stop
        self.stats = stats
        self.frames = frames
        self.source = source

    def _source(self) -> PoseSource:
        cfg = self.config
        if self.source is not None:
            return self.source()
        if self.frames is not None:
            return ReplaySource(self.frames, loop=cfg.loop)
        return ScriptedSource(SCRIPTS[cfg.script], new_pose_hz=cfg.new_pose_hz, tremor_mm=cfg.tremor_mm,
                              hand_scale=cfg.hand_scale, loop=cfg.loop)

    def StreamHandUpdates(self, request: pb.HandUpdate, context: grpc.ServicerContext) -> Iterator[pb.HandUpdate]:
        peer = context.peer()
        head = request.Head
        with self.stats.lock:
            self.stats.streams_total += 1
            self.stats.streams_active += 1
        try:
            if head.m00 == WEBRTC_INFO_REQUEST:  # the app answers once and closes
                log.info("WebRTC info request: answered and closed", extra=fields(peer=peer))
                yield pb.HandUpdate()
                return
            if head.m30 < MIN_STREAMING_VERSION:  # the app's gate for clients without the handshake
                log.warning("old client (no handshake): empty updates", extra=fields(peer=peer, version=head.m30))
                while context.is_active() and not self.stop.is_set():
                    yield pb.HandUpdate()
                    self.stop.wait(0.5)
                return
            client_ip = ".".join(str(int(v)) for v in (head.m01, head.m02, head.m03, head.m10))
            log.info("stream started", extra=fields(peer=peer, client_ip=client_ip, version=int(head.m30)))
            yield from self._stream(context)
            log.info("stream ended", extra=fields(peer=peer))
        finally:
            with self.stats.lock:
                self.stats.streams_active -= 1

    def _stream(self, context: grpc.ServicerContext) -> Iterator[pb.HandUpdate]:
        source = self._source()
        period_s = 1.0 / self.config.rate_hz
        t0 = time.monotonic()
        k, last_id = 0, None
        msg = pb.HandUpdate()
        while context.is_active():
            delay = t0 + k * period_s - time.monotonic()
            if delay > 0 and self.stop.wait(delay):
                return
            if self.stop.is_set():
                return
            t = time.monotonic() - t0
            pose = source.pose_id(t, last_id)
            if not self.config.loop and t >= source.duration_s and pose == last_id:
                return  # a clean end of stream, once everything was sent
            new = pose != last_id
            if new:
                msg, last_id = source.update(pose), pose
            with self.stats.lock:
                self.stats.messages += 1
                self.stats.new_poses += new
            yield msg  # a repeat is the same message: identical bytes, as the app sends
            k += 1
            behind = (time.monotonic() - t0) / period_s - k
            if behind > 5:  # fell behind (a busy machine): skip ahead instead of bursting
                k += int(behind)


class Simulator:
    """The server, embeddable (tests) or run by :func:`cli`."""

    def __init__(self, config: SimulatorConfig, source: Callable[[], PoseSource] | None = None) -> None:
        """``source``: makes what each stream plays (a live operator, say) instead of the config's
        script or replay."""
        if source is None and config.replay is None and config.script not in SCRIPTS:
            raise ConfigError(f"unknown script {config.script!r}; available: {', '.join(SCRIPTS)}")
        self.config = config
        self.stop_event = threading.Event()
        self.stats = Stats()
        frames = read_replay(config.replay) if config.replay else None
        self._pool = futures.ThreadPoolExecutor(max_workers=config.max_streams + 2, thread_name_prefix="visionpro-sim")
        self._server = grpc.server(self._pool, maximum_concurrent_rpcs=config.max_streams)
        pb_grpc.add_HandTrackingServiceServicer_to_server(
            Servicer(config, self.stop_event, self.stats, frames, source), self._server)
        self._started = False
        self.port = self._server.add_insecure_port(f"{config.host}:{config.port}")
        if self.port == 0:
            raise OSError(f"cannot listen on {config.host}:{config.port}")

    def start(self) -> Simulator:
        if not self._started:
            self._server.start()
            self._started = True
        return self

    def stop(self, grace_s: float | None = None) -> None:
        """Stop serving; ``grace_s=None`` drops every stream at once (like killing the app)."""
        done = self._server.stop(grace_s)  # first: a killed app ends no stream cleanly
        self.stop_event.set()
        done.wait(5.0)
        self._pool.shutdown(wait=True, cancel_futures=True)  # grpc leaves its pool's threads running

    def __enter__(self) -> Simulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------------- command line
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bunny visionpro-sim", description=__doc__.splitlines()[0])
    p.add_argument("--script", help="scripted operator motion (see --list-scripts)")
    p.add_argument("--list-scripts", action="store_true", help="list the scripts and exit")
    p.add_argument("--replay", metavar="FILE", help="replay a recording (.jsonl, .jsonl.gz or recorder .mcap)")
    p.add_argument("--loop", action="store_true", help="repeat forever (else each stream ends after the script)")
    p.add_argument("--rate", type=float, metavar="HZ", help="messages per second (default 200)")
    p.add_argument("--new-pose-rate", type=float, metavar="HZ", help="new poses per second (default 90)")
    p.add_argument("--host", help="address to listen on (default 127.0.0.1; 0.0.0.0 for the network)")
    p.add_argument("--port", type=int, help="port (default 12345; 0: any free port)")
    p.add_argument("--tremor-mm", type=float, help="tremor amplitude (default 0.5)")
    p.add_argument("--duration", type=float, metavar="S", help="exit after this many seconds")
    p.add_argument("--config", metavar="FILE", help="YAML config file")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], help="override one setting")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.add_argument("--log-format", choices=["text", "json"])
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    return p


def cli(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.list_scripts:
        for s in SCRIPTS.values():
            print(f"{s.name:<14} {s.duration_s:4.1f} s  {s.description}")
        return 0
    overrides = list(args.set)
    for flag, key in (("script", "script"), ("replay", "replay"), ("rate", "rate_hz"), ("new_pose_rate", "new_pose_hz"),
                      ("host", "host"), ("port", "port"), ("tremor_mm", "tremor_mm"), ("duration", "duration_s"),
                      ("log_level", "log_level"), ("log_format", "log_format")):
        value = getattr(args, flag)
        if value is not None:
            overrides.append(f"{key}={value}")
    if args.loop:
        overrides.append("loop=true")
    try:
        config = load_config(SimulatorConfig, file=args.config, overrides=overrides)  # type: ignore[type-var]
        if args.print_config:
            print(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False), end="")
            return 0
        setup_logging(config.log_level, config.log_format)  # type: ignore[arg-type]
        sim = Simulator(config)
    except (ConfigError, OSError, ValueError) as exc:
        print(f"bunny visionpro-sim: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    sim.start()
    what = f"replay {config.replay}" if config.replay else f"script {config.script}"
    print(f"visionpro-sim listening on {config.host}:{sim.port} ({what}, {config.rate_hz:g} messages/s, "
          f"{config.new_pose_hz:g} new poses/s{', loop' if config.loop else ''})", flush=True)
    t_end = None if config.duration_s is None else time.monotonic() + config.duration_s
    last = (0, 0)
    while not stop.wait(1.0 if t_end is None else max(0.0, min(1.0, t_end - time.monotonic()))):
        with sim.stats.lock:
            now = (sim.stats.messages, sim.stats.new_poses)
            active = sim.stats.streams_active
        log.debug("sending", extra=fields(streams=active, messages_per_s=now[0] - last[0], new_per_s=now[1] - last[1]))
        last = now
        if t_end is not None and time.monotonic() >= t_end:
            break
    sim.stop(0.2)
    log.info("stopped", extra=fields(streams=sim.stats.streams_total, messages=sim.stats.messages,
                                     new_poses=sim.stats.new_poses))
    return 0


__all__ = ["PoseSource", "ReplaySource", "ScriptedSource", "Simulator", "build_update", "cli"]
