"""robot-driver through the in-process router: commands in; applied commands, joint states and
tactile frames out at their rates; bad commands counted; e-stop and reset requests; cameras;
a subprocess that stops cleanly on SIGTERM."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from bunny import keys
from bunny.bus import Latest, RequestError
from bunny.codec import encode
from bunny.messages import (
    ArmJointCommand,
    CommandReply,
    EmergencyStop,
    EmergencyStopRequest,
    HandJointCommand,
    ReleaseRequest,
    ResetRequest,
)
from bunny.robots.robotfile import load_robot
from bunny.service import ServiceThread
from bunny_services.robot_driver.config import RobotDriverConfig
from bunny_services.robot_driver.service import RobotDriver
from bunny_services.tools.testing import InProcessRouter, ServiceProcess, wait_for

HOME = np.array(load_robot("xarm7-ability").spec.arm.home_rad)


def config(router: InProcessRouter, **kw: object) -> RobotDriverConfig:
    return RobotDriverConfig(bus=router.client_config(), instance="t", stats_period_s=0.2,
                             sim={"viewer": False, **kw.pop("sim", {})}, **kw)  # type: ignore[arg-type]


def collect(bus, topic):  # type: ignore[no-untyped-def]
    got: list = []
    bus.subscribe(topic, lambda r: got.append((time.monotonic(), r.msg)))
    return got


def test_commands_in_applied_commands_states_and_touch_out_at_their_rates(router: InProcessRouter) -> None:
    c = router.client("operator")
    states = collect(c, keys.JOINT_STATE(side="left"))
    applied = collect(c, keys.APPLIED_ARM(side="left"))
    applied_hand = collect(c, keys.APPLIED_HAND(side="right"))
    touch = collect(c, keys.TACTILE(side="right"))
    arm = c.publisher(keys.ARM_COMMAND(side="left"))
    hand = c.publisher(keys.HAND_COMMAND(side="right"))
    target = HOME + np.array([0.05, -0.05, 0.05, 0.05, -0.05, 0.05, 0.1])
    hand_target = np.array([0.3, 0.3, 0.3, 0.3, 0.2, -0.2])
    with ServiceThread(RobotDriver, config(router)):
        t0 = time.monotonic()
        seq = 0
        while time.monotonic() - t0 < 2.0:
            arm.put(ArmJointCommand(side="left", stamp_ns=time.time_ns(), source_seq=seq, q_rad=target))
            hand.put(HandJointCommand(side="right", stamp_ns=time.time_ns(), source_seq=seq,
                                      q_active_rad=hand_target, q_full_rad=np.zeros(10)))
            seq += 1
            time.sleep(0.01)
    for got in (states, applied, applied_hand, touch):
        window = [t for t, _ in got if t0 + 0.5 <= t <= t0 + 1.5]
        assert len(window) >= 80, len(window)  # 100 Hz, with slack for a loaded 2-core machine
    for got in (applied, applied_hand):  # ~100 Hz of commands go out on arrival, no second copy at the ticks
        window = [t for t, _ in got if t0 + 0.5 <= t <= t0 + 1.5]
        assert len(window) <= 130, len(window)
    arrived = {m.source_seq for _, m in applied}
    assert len(arrived) >= 0.8 * seq, (len(arrived), seq)  # the commands taken are reported (latest wins: not all)
    assert np.allclose(applied[-1][1].q_rad, target)  # after the soft start: what was asked
    assert applied[-1][1].source_seq > 0
    assert np.degrees(np.abs(states[-1][1].arm_q_rad - target)).max() < 1.0
    assert np.allclose(applied_hand[-1][1].q_active_rad, hand_target)
    assert applied_hand[-1][1].q_full_rad.shape == (10,)
    assert touch[-1][1].fsr_counts.shape == (30,) and touch[-1][1].fsr_counts.max() == 0  # nothing touched
    seqs = [m.seq for _, m in states]
    assert seqs == sorted(seqs)


@pytest.mark.parametrize("on_arrival", [True, False])
def test_a_command_reaches_the_motors_as_it_arrives_not_at_the_next_tick(
        router: InProcessRouter, on_arrival: bool) -> None:
    c = router.client("operator")
    applied: dict[int, float] = {}
    c.subscribe(keys.APPLIED_ARM(side="left"), lambda r: applied.setdefault(r.msg.source_seq, time.monotonic()))
    arm = c.publisher(keys.ARM_COMMAND(side="left"))
    sent: dict[int, float] = {}
    # 20 ms ticks: at the tick a command waits 10 ms on average; on arrival, only the two hops
    cfg = config(router, control_hz=50.0, state_hz=50.0, tactile_hz=50.0, apply_on_arrival=on_arrival)
    with ServiceThread(RobotDriver, cfg):
        wait_for(lambda: len(applied) > 0)  # the driver runs (holds go out with the states)
        for seq in range(40):
            sent[seq] = time.monotonic()
            arm.put(ArmJointCommand(side="left", stamp_ns=time.time_ns(), source_seq=seq, q_rad=HOME))
            time.sleep(0.027)  # not a multiple of the tick: arrivals at every phase of it
        wait_for(lambda: 39 in applied)
    latency_ms = sorted((applied[s] - sent[s]) * 1e3 for s in sent if s in applied)
    assert len(latency_ms) >= 30  # two commands within one tick: only the newer is applied (latest wins)
    median = latency_ms[len(latency_ms) // 2]
    assert (median < 4.0) if on_arrival else (median > 4.0), latency_ms


def test_bad_commands_are_rejected_counted_and_move_nothing(router: InProcessRouter) -> None:
    c = router.client("operator")
    stats = collect(c, keys.STATS(service="robot-driver", instance="t"))
    applied = collect(c, keys.APPLIED_ARM(side="left"))
    hand = c.publisher(keys.HAND_COMMAND(side="left"))
    arm_wrong_side = c.publisher(keys.ARM_COMMAND(side="left"))
    with ServiceThread(RobotDriver, config(router)):
        for _ in range(10):  # alone, slower than the 200 Hz loop reads its ring of one
            # not a message (NaN cannot even be encoded)
            c.session.put(keys.ARM_COMMAND(side="left").key, b"\x93garbage")
            time.sleep(0.02)
        for _ in range(20):
            hand.put(HandJointCommand(side="left", stamp_ns=time.time_ns(), q_active_rad=np.zeros(5),
                                      q_full_rad=np.zeros(10)))
            arm_wrong_side.put(ArmJointCommand(side="right", stamp_ns=time.time_ns(), q_rad=HOME + 0.3))
            time.sleep(0.01)
        wait_for(lambda: any(s.counters.get("rejected/left/hand/shape", 0) >= 5 for _, s in stats))
        time.sleep(0.3)
    counters = stats[-1][1].counters
    assert counters["rejected/left/hand/shape"] >= 10
    assert counters["rejected/left/arm/side_mismatch"] >= 10
    assert counters[f"rejected/{keys.ARM_COMMAND(side='left')}"] >= 5  # the codec's count (a ring of one may skip some)
    assert all(np.allclose(m.q_rad, applied[0][1].q_rad) for _, m in applied)  # held still throughout


def test_emergency_stop_request_holds_then_release_soft_starts(router: InProcessRouter) -> None:
    c = router.client("operator")
    applied = collect(c, keys.APPLIED_ARM(side="left"))
    arm = c.publisher(keys.ARM_COMMAND(side="left"))
    with ServiceThread(RobotDriver, config(router)) as svc:
        reply = c.request(keys.ESTOP_RPC, EmergencyStopRequest(reason="test"))
        assert reply.ok and svc.service.safety.estopped
        n = len(applied)
        for _ in range(30):
            arm.put(ArmJointCommand(side="left", stamp_ns=time.time_ns(), q_rad=HOME + 0.3))
            time.sleep(0.01)
        held = [m.q_rad for _, m in applied[n:]]
        assert held and all(np.allclose(q, held[0]) for q in held)
        assert svc.service.counters.get("rejected/left/arm/estopped") > 0
        assert c.request(keys.RELEASE_RPC, ReleaseRequest(reason="ok")).ok
        for _ in range(30):
            arm.put(ArmJointCommand(side="left", stamp_ns=time.time_ns(), q_rad=HOME + 0.3))
            time.sleep(0.01)
        assert svc.service.safety.sides["left"].arm.mode == "soft_start"
        # a release on the key everyone may stop with is refused (access control tells the two apart)
        c.request(keys.ESTOP_RPC, EmergencyStopRequest(reason="again"))
        refused = c.request(keys.ESTOP_RPC, EmergencyStopRequest(reason="x", release=True))
        assert not refused.ok and "robot-driver/release" in refused.detail and svc.service.safety.estopped
        assert not np.allclose(applied[-1][1].q_rad, held[0])


def test_an_impostor_queryable_cannot_take_the_emergency_stop_from_robot_driver(router: InProcessRouter) -> None:
    c, impostor = router.client("operator"), router.client("impostor")
    taken: list[bytes] = []
    impostor.session.declare_queryable(keys.ESTOP_RPC.key, lambda q: (taken.append(b""), q.reply(
        q.key_expr, encode(CommandReply(ok=True, detail="stopped (not really)"))))[1], complete=True)
    with ServiceThread(RobotDriver, config(router)) as svc:
        # robot-driver's queryable reaches the caller's session a moment after start
        wait_for(lambda: len(c.request_all(keys.ESTOP_RPC, EmergencyStopRequest(reason="probe"))) == 2, 5)
        with pytest.raises(RequestError, match="2 servers answered"):  # the caller is told, not fooled
            c.request(keys.ESTOP_RPC, EmergencyStopRequest(reason="test"))
        assert taken and svc.service.safety.estopped  # robot-driver got it all the same


def test_a_published_emergency_stop_stops_robot_driver_without_any_reply(router: InProcessRouter) -> None:
    c = router.client("operator")
    pub = c.publisher(keys.ESTOP)
    with ServiceThread(RobotDriver, config(router)) as svc:
        wait_for(lambda: pub.has_subscribers, 5)
        pub.put(EmergencyStop(stamp_ns=time.time_ns(), reason="operator pressed stop"))
        wait_for(lambda: svc.service.safety.estopped, 2)
        assert svc.service.counters.get("estop/published") == 1


def test_bunny_estop_and_release_answer_within_100_ms_with_what_robot_driver_reports(router: InProcessRouter) -> None:
    with ServiceThread(RobotDriver, config(router)) as svc:
        out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "estop", "--connect", router.endpoint,
                              "--reason", "test", "--json"], capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        answer = json.loads(out.stdout)
        assert svc.service.safety.estopped and answer["published"]
        (reply,) = answer["replies"]
        assert reply["ok"] and reply["detail"].startswith("stopped") and reply["ms"] < 100
        out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "release", "--connect", router.endpoint,
                              "--reason", "test", "--json"], capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        (reply,) = json.loads(out.stdout)["replies"]
        assert reply["ok"] and reply["detail"].startswith("released") and reply["ms"] < 100
        assert not svc.service.safety.estopped
    out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "estop", "--connect", router.endpoint,
                          "--timeout", "0.5"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and "no robot-driver answered" in out.stdout  # published, but unconfirmed


def test_a_slow_command_decode_never_delays_the_emergency_stop(router: InProcessRouter,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Decoding happens before the control loop takes the lock the e-stop needs: however long a
    command takes to decode (a hostile body cost seconds), the stop waits for one tick's work only."""
    real_get = Latest.get

    def slow_get(self: Latest) -> object:  # type: ignore[type-arg]
        got = real_get(self)
        if self.key == keys.ARM_COMMAND(side="left").key:
            time.sleep(1.0)
        return got

    monkeypatch.setattr(Latest, "get", slow_get)
    c = router.client("operator")
    with ServiceThread(RobotDriver, config(router)) as svc:
        latencies = []
        for i in range(5):
            time.sleep(0.05 * i)
            t0 = time.perf_counter()
            assert c.request(keys.ESTOP_RPC, EmergencyStopRequest(reason="test")).ok
            latencies.append(time.perf_counter() - t0)
            c.request(keys.RELEASE_RPC, ReleaseRequest(reason="test"))
        assert svc.service.counters.get("estop") == 5
        assert max(latencies) < 0.25, latencies  # the lock held through each 1 s decode: up to 1 s


def test_a_command_stamped_long_ago_or_left_waiting_by_a_stalled_loop_never_moves_the_robot(
        router: InProcessRouter) -> None:
    c = router.client("operator")
    applied = collect(c, keys.APPLIED_ARM(side="left"))
    arm = c.publisher(keys.ARM_COMMAND(side="left"))
    far = HOME + 0.3
    with ServiceThread(RobotDriver, config(router)) as svc:
        wait_for(lambda: arm.has_subscribers, 5)
        counters = svc.service.counters
        arm.put(ArmJointCommand(side="left", stamp_ns=time.time_ns() - 500_000_000, q_rad=far))  # sent 0.5 s ago
        wait_for(lambda: counters.get("rejected/left/arm/stale_stamp") == 1, 2)
        arm.put(ArmJointCommand(side="left", stamp_ns=1, q_rad=far))  # a replay of anything old
        wait_for(lambda: counters.get("rejected/left/arm/stale_stamp") == 2, 2)
        real_apply, stalls = svc.service.driver.apply, [1]

        def stalling_apply(targets):  # type: ignore[no-untyped-def]
            if stalls:
                stalls.pop()
                time.sleep(0.5)  # the loop stalls; a command arrives meanwhile and waits
            real_apply(targets)

        svc.service.driver.apply = stalling_apply
        time.sleep(0.1)
        arm.put(ArmJointCommand(side="left", stamp_ns=time.time_ns(), q_rad=far))
        time.sleep(0.8)
        assert all(np.allclose(m.q_rad, HOME, atol=1e-9) for _, m in applied), "an old command moved the arm"


def test_a_non_finite_measurement_is_never_published_and_stops_the_robot_if_it_persists(
        router: InProcessRouter) -> None:
    c = router.client("operator")
    states = collect(c, keys.JOINT_STATE(side="left"))
    applied = collect(c, keys.APPLIED_ARM(side="left"))
    with ServiceThread(RobotDriver, config(router)) as svc:
        wait_for(lambda: len(states) > 5, 5)
        real_read = svc.service.driver.read_state

        def garbage():  # type: ignore[no-untyped-def]
            out = real_read()
            out["left"] = dataclasses.replace(out["left"], arm_q_rad=np.full(7, np.nan))
            return out

        svc.service.driver.read_state = garbage
        n = len(states)
        wait_for(lambda: svc.service.safety.estopped, 2)  # the reading stayed bad past the command timeout
        time.sleep(0.2)
        assert all(np.all(np.isfinite(m.arm_q_rad)) for _, m in states[n:])  # never forwarded
        assert svc.service.counters.get("measured/not_finite/left") > 0
        assert all(np.all(np.isfinite(m.q_rad)) for _, m in applied)
        reply = c.request(keys.RELEASE_RPC, ReleaseRequest(reason="try"))
        assert not reply.ok and "not finite" in reply.detail and svc.service.safety.estopped
        right = collect(c, keys.JOINT_STATE(side="right"))
        wait_for(lambda: len(right) > 5, 2)  # the control loop lives on


def test_reset_request_places_objects_by_seed(router: InProcessRouter) -> None:
    c = router.client("operator")
    with ServiceThread(RobotDriver, config(router)) as svc:
        assert c.request(keys.RESET_RPC, ResetRequest(seed=11)).ok
        p11 = svc.service.driver.data.body("box").xpos.copy()
        assert c.request(keys.RESET_RPC, ResetRequest(seed=12)).ok
        assert not np.allclose(svc.service.driver.data.body("box").xpos[:2], p11[:2])
        with pytest.raises(RequestError):
            c.request(keys.RESET_RPC, EmergencyStopRequest(reason="wrong type"), timeout_s=1.0)


def test_cameras_publish_jpeg_frames_when_enabled(router: InProcessRouter) -> None:
    from bunny_services.robot_driver.camera import CameraRenderer, RenderError
    from bunny_services.robot_driver.scene import build_scene

    try:
        CameraRenderer(build_scene(), 32, 32, "egl").close()
    except RenderError as exc:
        pytest.skip(f"no EGL offscreen rendering here: {exc}")
    c = router.client("operator")
    front = collect(c, keys.CAMERA(name="front"))
    top = collect(c, keys.CAMERA(name="top"))
    cams = {"enabled": True, "rate_hz": 10, "width_px": 160, "height_px": 120}
    with ServiceThread(RobotDriver, config(router, sim={"cameras": cams})):
        wait_for(lambda: len(front) >= 3 and len(top) >= 3, 10.0)
    frame = front[-1][1]
    assert frame.encoding == "jpeg" and frame.data[:2] == b"\xff\xd8" \
        and (frame.width_px, frame.height_px) == (160, 120)


def test_subprocess_publishes_states_and_stops_on_sigterm(router: InProcessRouter) -> None:
    c = router.client("operator")
    states = collect(c, keys.JOINT_STATE(side="right"))
    args = ["robot-driver", "--connect", router.endpoint, "--set", "sim.viewer=off"]
    with ServiceProcess(args) as proc:
        wait_for(lambda: len(states) >= 20, 20.0)
        code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0
