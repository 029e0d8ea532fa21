"""pose-bridge end to end on loopback: the simulated Vision Pro (or a hostile server) over real gRPC,
the bridge as a service, frames on a real in-process Zenoh router."""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures

import grpc
import numpy as np
from test_pose_bridge_logic import bad_inputs

from bunny import keys
from bunny.bus import Bus
from bunny.human_hand import joint_poses, open_hand
from bunny.messages import HandTrackingFrame, ServiceStats
from bunny.service import ServiceThread
from bunny.visionpro import handtracking_pb2 as pb
from bunny.visionpro.replay import read_replay
from bunny_services.pose_bridge.config import PoseBridgeConfig
from bunny_services.pose_bridge.service import PoseBridge
from bunny_services.tools.testing import InProcessRouter, ServiceProcess, free_tcp_port
from bunny_services.tools.visionpro_sim.config import SimulatorConfig
from bunny_services.tools.visionpro_sim.scripts import PALM_DOWN, avp_anchor_from_world_wrist
from bunny_services.tools.visionpro_sim.simulator import Simulator, build_update


def _until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.002)


class Frames:
    """Every HandTrackingFrame on the bus, with its arrival time."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.items: list[tuple[float, HandTrackingFrame]] = []
        bus.subscribe(keys.HAND_FRAMES, lambda r: self.items.append((time.monotonic(), r.msg)))


def _bridge_config(router: InProcessRouter, port: int, instance: str, **kw: object) -> PoseBridgeConfig:
    return PoseBridgeConfig(bus=router.client_config(), instance=instance, port=port, **kw)  # type: ignore[arg-type]


def _sim(port: int, **kw: object) -> Simulator:
    return Simulator(SimulatorConfig(port=port, loop=True, **kw)).start()  # type: ignore[arg-type]


def _events_after(bridge: PoseBridge, kind: str, t_ns: int) -> list[int]:
    return [t for k, t in list(bridge.stale_events) if k == kind and t > t_ns]


# ----------------------------------------------------------------------------- rate and duplicates
def test_with_the_simulator_at_200_messages_and_90_new_poses_the_bridge_publishes_90_frames_a_second(
        router: InProcessRouter) -> None:
    port = free_tcp_port()
    sim_args = ["visionpro-sim", "--script", "grasp", "--loop", "--port", str(port)]
    with ServiceProcess(sim_args) as sim:
        sim.read_stdout_until(lambda line: "listening" in line, timeout_s=30)
        frames = Frames(router.client("watch"))
        with ServiceThread(PoseBridge, _bridge_config(router, port, "rate")) as svc:
            bridge: PoseBridge = svc.service
            _until(lambda: len(frames.items) > 20, 10, "frames")
            time.sleep(0.5)
            n0, m0, t0 = len(frames.items), bridge.counters.get("messages"), time.monotonic()
            time.sleep(3.0)
            n1, m1, t1 = len(frames.items), bridge.counters.get("messages"), time.monotonic()
            window = [f for _, f in frames.items[n0:n1]]

            # A real kill (SIGKILL) of the simulated headset mid-stream: stale within 150 ms.
            t_kill = time.monotonic_ns()
            sim.proc.kill()
            _until(lambda: bool(_events_after(bridge, "stale", t_kill)), 2, "stale after SIGKILL")
            stale_ms = (_events_after(bridge, "stale", t_kill)[0] - t_kill) * 1e-6
    frames_per_s, messages_per_s = (n1 - n0) / (t1 - t0), (m1 - m0) / (t1 - t0)
    assert 85 <= frames_per_s <= 95, frames_per_s
    assert 170 <= messages_per_s <= 215, messages_per_s  # the repeats reached the bridge and were dropped
    # In order and none twice. Frames travel on the CONTROL QoS, which drops rather than queues
    # when a subscriber stalls (latest wins for control), so a CPU-starved run may lose a rare
    # one on the bus: allowed, but no more than 1 in 100.
    gaps = np.diff([f.seq for f in window])
    assert np.all(gaps >= 1), gaps
    assert int(np.sum(gaps - 1)) <= len(window) // 100, gaps
    content = {f.left.T_avp_wrist.tobytes() + f.right.T_wrist_joints.tobytes() + f.T_avp_head.tobytes()
               for f in window}
    assert len(content) == len(window)  # no duplicate poses
    assert all(f.left.tracked and f.right.tracked for f in window)
    assert stale_ms <= 150, stale_ms


# ----------------------------------------------------------------------------- kill and restart
def _resources() -> tuple[int, int]:
    return len(os.listdir("/proc/self/task")), len(os.listdir("/proc/self/fd"))


def test_kill_and_restart_the_simulator_20_times(router: InProcessRouter) -> None:
    port = free_tcp_port()
    rng = random.Random(4)
    sim = _sim(port, script="idle")
    stale_ms: list[float] = []
    reconnect_ms: list[float] = []
    with ServiceThread(PoseBridge, _bridge_config(router, port, "restart")) as svc:
        bridge: PoseBridge = svc.service
        t_up = 0
        baseline = None
        try:
            for i in range(20):
                _until(lambda t=t_up: bool(_events_after(bridge, "resumed", t)), 5, f"resume {i}")
                if i > 0:
                    reconnect_ms.append((_events_after(bridge, "resumed", t_up)[0] - t_up) * 1e-6)
                time.sleep(0.08)  # a short burst of stream
                if i == 3:
                    baseline = _resources()
                t_kill = time.monotonic_ns()
                sim.stop()  # every stream dropped at once, as when the app dies
                _until(lambda t=t_kill: bool(_events_after(bridge, "stale", t)), 2, f"stale {i}")
                stale_ms.append((_events_after(bridge, "stale", t_kill)[0] - t_kill) * 1e-6)
                assert bridge.state == "degraded"
                time.sleep(rng.uniform(0.02, 0.25))  # the headset is away
                sim = _sim(port, script="idle")
                t_up = time.monotonic_ns()
            _until(lambda: bool(_events_after(bridge, "resumed", t_up)), 5, "the last resume")
            reconnect_ms.append((_events_after(bridge, "resumed", t_up)[0] - t_up) * 1e-6)
            seq_before = bridge.pipeline.seq
            _until(lambda: bridge.pipeline.seq > seq_before + 20, 2, "frames after the last restart")
            assert bridge.state == "running"
            after = _resources()
        finally:
            sim.stop()
    assert len(stale_ms) == 20 and len(reconnect_ms) == 20
    assert max(stale_ms) <= 150, stale_ms
    assert max(reconnect_ms) <= 1000, reconnect_ms
    assert baseline is not None
    assert after[0] <= baseline[0] + 2 and after[1] <= baseline[1] + 4, (baseline, after)  # threads, fds


# ----------------------------------------------------------------------------- hostile server
def _good(i: int) -> bytes:
    """A distinct valid update; some carry right-hand extras and row-3 codes (sanitised, not rejected)."""
    angles = open_hand() + 0.01 * i
    wrists = {s: avp_anchor_from_world_wrist(np.array([0.4, 0.2 if s == "left" else -0.2, 1.0]), PALM_DOWN, s)
              for s in ("left", "right")}
    update = build_update(np.eye(4), wrists, {s: joint_poses(angles, s) for s in ("left", "right")})  # type: ignore[arg-type]
    if i % 3 == 1:
        update.right_hand.skeleton.jointMatrices.append(pb.Matrix4x4(m00=666.0, m01=0.0))
        update.right_hand.wristMatrix.m31 = 42.0
    return update.SerializeToString()


class HostileServer:
    """A gRPC server at the app's path that streams whatever bytes it is given once `go` is set
    (at once unless `held`), then idles."""

    def __init__(self, messages: list[bytes], held: bool = False) -> None:
        self.messages = messages
        self.go = threading.Event()
        if not held:
            self.go.set()
        self.stop = threading.Event()
        self._pool = futures.ThreadPoolExecutor(max_workers=4)
        self.server = grpc.server(self._pool)
        handler = grpc.unary_stream_rpc_method_handler(
            self._stream, request_deserializer=pb.HandUpdate.FromString, response_serializer=None)
        self.server.add_generic_rpc_handlers([grpc.method_handlers_generic_handler(
            "handtracking.HandTrackingService", {"StreamHandUpdates": handler})])
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.server.start()

    def _stream(self, request: pb.HandUpdate, context: grpc.ServicerContext) -> Iterator[bytes]:
        while not self.go.wait(0.05):
            if self.stop.is_set() or not context.is_active():
                return
        for raw in self.messages:
            yield raw
            # at the headset's pace (90 Hz): frames go out on a dropping (CONTROL) QoS, and a burst
            # every 3 ms lost some on the way to the watcher on a loaded machine
            time.sleep(0.011)
        while context.is_active() and not self.stop.wait(0.05):
            pass

    def close(self) -> None:
        self.stop.set()
        self.server.stop(None).wait(5)
        self._pool.shutdown(wait=True)


def test_a_hostile_server_cannot_crash_the_bridge_or_make_it_publish_bad_frames(router: InProcessRouter) -> None:
    bad = bad_inputs()
    messages: list[bytes] = []
    for i, (_, raw) in enumerate(bad):
        messages += [_good(i), raw]
    messages.append(_good(len(bad)))
    expected = {}
    for reason, _ in bad:
        expected[f"rejected/{reason}"] = expected.get(f"rejected/{reason}", 0) + 1
    server = HostileServer(messages, held=True)
    watch = router.client("watch")
    frames = Frames(watch)
    stats: list[ServiceStats] = []
    watch.subscribe(keys.STATS(service="pose-bridge", instance="hostile"), lambda r: stats.append(r.msg))
    try:
        # The server idles after its script; a long silence limit keeps a slow (loaded) run on one stream.
        with ServiceThread(PoseBridge, _bridge_config(router, server.port, "hostile", silent_reconnect_after_s=60.0,
                                                      stats_period_s=0.1)) as svc:
            bridge: PoseBridge = svc.service
            # The script starts once the bridge's stats reach the watcher: its subscriptions, declared
            # before, have then reached the bridge too, and no frame goes out before they have.
            _until(lambda: bool(stats), 15, "the bridge's stats at the watcher")
            server.go.set()
            _until(lambda: bridge.counters.get("messages") >= len(messages), 10, "every message handled")
            _until(lambda: len(frames.items) >= len(bad) + 1, 15, "the good frames on the bus")  # (a loaded machine)
            time.sleep(0.1)
            counters = bridge.counters.snapshot()
            assert svc._thread.is_alive() and bridge.client.connected  # still up, same stream
    finally:
        server.close()
    assert {k: v for k, v in counters.items() if k.startswith("rejected/")} == expected
    assert counters["frames"] == len(bad) + 1 == len(frames.items)
    assert counters["stream/connected"] == 1 and "errors/receive" not in counters
    assert counters["extras_ignored"] == len([i for i in range(len(bad) + 1) if i % 3 == 1])
    assert not any(k.startswith("rejected/") for k in watch.counters.snapshot())  # every frame decoded
    for _, f in frames.items:
        for T in (f.left.T_world_wrist, f.left.T_wrist_joints, f.right.T_world_wrist, f.right.T_wrist_joints,
                  f.T_world_head, f.T_avp_head):
            assert np.isfinite(T).all() and np.all(T[..., 3, :] == [0, 0, 0, 1])
    assert [f.seq for _, f in frames.items] == list(range(len(bad) + 1))


# ----------------------------------------------------------------------------- start-up, stats, process
def test_start_up_never_waits_for_a_headset_and_stats_say_degraded(router: InProcessRouter) -> None:
    port = free_tcp_port()  # nothing listens yet
    watch = router.client("watch")
    stats: list[ServiceStats] = []
    watch.subscribe(keys.STATS(service="pose-bridge", instance="nohead"), lambda r: stats.append(r.msg))
    frames = Frames(watch)
    t0 = time.monotonic()
    with ServiceThread(PoseBridge, _bridge_config(router, port, "nohead", stats_period_s=0.1)) as svc:
        assert time.monotonic() - t0 < 5.0  # the bus join, not a headset
        _until(lambda: svc.service.counters.get("stream/unreachable") >= 2, 5, "retries")
        _until(lambda: any(s.state == "degraded" and s.gauges.get("stream_stale") == 1.0 for s in stats), 5,
               "degraded stats")
        with _sim(port, script="pinch"):
            _until(lambda: len(frames.items) > 10, 5, "frames once the headset is there")
            _until(lambda: any(s.state == "running" and s.gauges.get("frames_per_s", 0) > 30 for s in stats), 5,
                   "running stats")
    assert any(s.gauges.get("receive_to_publish_p99_ms", -1) >= 0 for s in stats)
    _until(lambda: stats[-1].state == "stopping", 5, "the last report, on its way through the router")


def test_the_bridge_program_publishes_records_and_exits_cleanly_on_sigterm(
        router: InProcessRouter, tmp_path) -> None:  # type: ignore[no-untyped-def]
    port = free_tcp_port()
    frames = Frames(router.client("watch"))
    record = tmp_path / "rec.jsonl.gz"
    args = ["pose-bridge", "--connect", router.endpoint, "--port", str(port), "--record", str(record),
            "--set", "instance=proc"]
    with _sim(port, script="grasp") as _, ServiceProcess(args) as proc:
        _until(lambda: len(frames.items) > 30, 30, "frames from the bridge process")
        code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0, proc.stderr_tail()
    assert len(read_replay(record)) >= len(frames.items) > 30  # finished on SIGTERM, every frame in it


def test_record_then_replay_end_to_end_and_reconnect_after_a_clean_end(router: InProcessRouter, tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "session.jsonl"
    port = free_tcp_port()
    recorded_frames = Frames(router.client("watch1"))
    with _sim(port, script="pinch"), ServiceThread(
            PoseBridge, _bridge_config(router, port, "rec", record_path=str(path))):
        _until(lambda: len(recorded_frames.items) > 60, 5, "frames to record")
    recorded = read_replay(path)
    assert len(recorded) >= 60
    assert np.array_equal(recorded[0].T_wrist_joints["left"], recorded_frames.items[0][1].left.T_wrist_joints)

    port2 = free_tcp_port()
    replayed = Frames(router.client("watch2"))
    with Simulator(SimulatorConfig(port=port2, replay=str(path))) as _, ServiceThread(
            PoseBridge, _bridge_config(router, port2, "play")) as svc:
        # Without --loop each stream ends cleanly after the recording; the bridge reconnects.
        _until(lambda: svc.service.counters.get("stream/ended") >= 2, 10, "two clean ends")
        assert svc.service.counters.get("stream/connected") >= 2
    key = {r.T_avp_head.tobytes() + r.T_avp_wrist["right"].tobytes() + r.T_wrist_joints["left"].tobytes(): i
           for i, r in enumerate(recorded)}
    order = [key.get(f.T_avp_head.tobytes() + f.right.T_avp_wrist.tobytes() + f.left.T_wrist_joints.tobytes())
             for _, f in replayed.items]
    assert None not in order  # every replayed pose is a recorded one, bit for bit
    assert order[: len(recorded)] == list(range(len(recorded)))  # all of them, in the recorded order


def test_a_silent_open_stream_is_dropped_and_reconnected(router: InProcessRouter) -> None:
    server = HostileServer([_good(0)])  # one message, then an open stream that says nothing
    try:
        cfg = _bridge_config(router, server.port, "silent", silent_reconnect_after_s=0.3)
        with ServiceThread(PoseBridge, cfg) as svc:
            _until(lambda: svc.service.counters.get("stream/connected") >= 2, 5, "a reconnect")
            assert svc.service.counters.get("stream/silent_reconnect") >= 1
            assert svc.service.counters.get("frames") == 1  # the same message again is a duplicate
    finally:
        server.close()
