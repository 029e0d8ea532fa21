"""hand-retarget as a service: frames in through a real router, commands and stats out."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from bunny import keys
from bunny.bus import DATA, Received
from bunny.human_hand import blend, fist, joint_poses, open_hand, pinch
from bunny.messages import HandJointCommand, HandPose, HandTrackingFrame, ServiceStats
from bunny.robots import HAND_ACTIVE_JOINT_NAMES, HAND_JOINT_NAMES, pip_exact_joint
from bunny.service import ServiceThread
from bunny_services.hand_retarget.config import HandRetargetConfig
from bunny_services.hand_retarget.service import HandRetarget
from bunny_services.tools.testing import InProcessRouter, ServiceProcess, wait_for

RATE_HZ = 90.0


def frame(seq: int, angles: dict[str, np.ndarray], tracked: dict[str, bool] | None = None) -> HandTrackingFrame:
    tracked = tracked or {"left": True, "right": True}
    now = 1_700_000_000_000_000_000 + seq * round(1e9 / RATE_HZ)  # capture stamps 90 Hz apart
    hands = {side: HandPose(tracked=tracked[side], T_world_wrist=np.eye(4), T_avp_wrist=np.eye(4),
                            T_wrist_joints=joint_poses(angles[side], side))  # type: ignore[arg-type]
             for side in ("left", "right")}
    return HandTrackingFrame(seq=seq, capture_stamp_ns=now, receive_stamp_ns=now, T_world_head=np.eye(4),
                             T_avp_head=np.eye(4), **hands)


class Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.commands: dict[str, list[HandJointCommand]] = {"left": [], "right": []}
        self.stats: list[ServiceStats] = []

    def on_command(self, r: Received[HandJointCommand]) -> None:
        with self.lock:
            self.commands[r.msg.side].append(r.msg)

    def on_stats(self, r: Received[ServiceStats]) -> None:
        with self.lock:
            self.stats.append(r.msg)


def config(router: InProcessRouter) -> HandRetargetConfig:
    return HandRetargetConfig(bus=router.client_config(), instance="test", stats_period_s=0.3)


def test_frames_in_commands_out_for_both_hands_at_the_input_rate_with_solve_stats(router: InProcessRouter) -> None:
    bus = router.client("operator")
    got = Collector()
    bus.subscribe(keys.HAND_COMMAND(side="left"), got.on_command)
    bus.subscribe(keys.HAND_COMMAND(side="right"), got.on_command)
    bus.subscribe(keys.STATS(service="hand-retarget", instance="test"), got.on_stats)
    # DATA (blocking) QoS: on a loaded machine CONTROL may drop frames in transport, and this
    # test is about what the service does with the frames it gets
    pub = bus.publisher(keys.HAND_FRAMES, qos=DATA)
    n = 135  # 1.5 s at 90 Hz
    frames = [frame(seq, {"left": blend(open_hand(), fist(), seq / (n - 1)),
                          "right": blend(fist(), pinch(), seq / (n - 1))}) for seq in range(n)]
    with ServiceThread(HandRetarget, config(router)):
        time.sleep(0.3)  # let the subscriptions meet through the router
        t0 = time.monotonic()
        for seq, f in enumerate(frames):
            pub.put(f)
            time.sleep(max(0.0, t0 + (seq + 1) / RATE_HZ - time.monotonic()))
        sent_s = time.monotonic() - t0
        # A frame the worker could not get to before the next one came is skipped and counted
        # (latest wins); on this shared 2-core machine (router, service and this test in one
        # process) allow a fifth of them to be.
        wait_for(lambda: len(got.commands["left"]) >= n * 0.8 and len(got.commands["right"]) >= n * 0.8,
                 what=lambda: (f"{len(got.commands['left'])}/{len(got.commands['right'])} commands for {n} "
                               f"frames sent in {sent_s:.2f} s; service counters {got.stats[-1].counters}"))
        wait_for(lambda: any("right/solve_ms_p50" in s.gauges for s in got.stats))
    wait_for(lambda: any(s.state == "stopping" for s in got.stats))  # the final stats
    with got.lock:
        for side in ("left", "right"):
            cmds = got.commands[side]
            seqs = [c.source_seq for c in cmds]
            assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # in order, one per frame
            assert len(cmds) >= n * 0.8, f"{side}: {len(cmds)} commands for {n} frames"
            for c in cmds:
                assert c.q_active_rad.shape == (6,) and c.q_full_rad.shape == (10,)
                full = dict(zip(HAND_JOINT_NAMES, c.q_full_rad, strict=True))
                assert [full[j] for j in HAND_ACTIVE_JOINT_NAMES] == list(c.q_active_rad)
                assert full["index_q2"] == pytest.approx(float(pip_exact_joint(full["index_q1"])), abs=1e-12)
        # the left hand went from open to a fist: its fingers closed
        assert got.commands["left"][0].q_active_rad[0] < 0.3 < 1.2 < got.commands["left"][-1].q_active_rad[0]
        final = next(s for s in got.stats if s.state == "stopping")
        for side in ("left", "right"):
            assert 0 < final.gauges[f"{side}/solve_ms_p50"] <= final.gauges[f"{side}/solve_ms_p99"]
        counters = final.counters
        assert counters["sent/bunny/hand/left/command"] == counters["sent/bunny/hand/right/command"] \
            == counters["frames/processed"]
        # every frame received was solved or skipped-and-counted (one may still have been pending at stop)
        done = counters["frames/processed"] + counters.get("frames/skipped_behind", 0)
        assert counters["received/bunny/vision/hands"] - 1 <= done <= counters["received/bunny/vision/hands"]


def test_an_untracked_hand_holds_its_last_command_and_is_counted(router: InProcessRouter) -> None:
    bus = router.client("operator")
    got = Collector()
    bus.subscribe(keys.HAND_COMMAND(side="right"), got.on_command)
    bus.subscribe(keys.HAND_COMMAND(side="left"), got.on_command)
    bus.subscribe(keys.STATS(service="hand-retarget", instance="test"), got.on_stats)
    pub = bus.publisher(keys.HAND_FRAMES, qos=DATA)
    angles = {"left": fist(), "right": fist()}
    with ServiceThread(HandRetarget, config(router)):
        time.sleep(0.3)
        for seq in range(40):
            pub.put(frame(seq, angles))
            time.sleep(1 / RATE_HZ)
        wait_for(lambda: len(got.commands["right"]) >= 20)  # (a loaded machine skips some)
        for seq in range(40, 60):  # right hand lost (and shown open); left still tracked
            pub.put(frame(seq, {"left": fist(), "right": open_hand()}, {"left": True, "right": False}))
            time.sleep(1 / RATE_HZ)
        wait_for(lambda: sum(c.source_seq >= 40 for c in got.commands["right"]) >= 10)
        wait_for(lambda: any(s.counters.get("right/held_untracked", 0) >= 10 for s in got.stats))
    with got.lock:
        last = [c for c in got.commands["right"] if c.source_seq < 40][-1].q_active_rad
        held = [c for c in got.commands["right"] if c.source_seq >= 40]
        assert held and all(np.array_equal(c.q_active_rad, last) for c in held)
        assert last[0] > 0.5  # it held the closing hand, not the open one it was shown untracked
        assert not any(s.counters.get("left/held_untracked", 0) for s in got.stats)


def test_the_program_runs_and_exits_cleanly_on_sigterm(router: InProcessRouter) -> None:
    bus = router.client("operator")
    got = Collector()
    bus.subscribe(keys.HAND_COMMAND(side="left"), got.on_command)
    pub = bus.publisher(keys.HAND_FRAMES)
    with ServiceProcess(["hand-retarget", "--connect", router.endpoint, "--set", "instance=proc"]) as proc:
        seq = 0
        deadline = time.monotonic() + 20.0
        while not got.commands["left"] and time.monotonic() < deadline:
            pub.put(frame(seq, {"left": pinch(), "right": pinch()}))
            seq += 1
            time.sleep(0.05)
        assert got.commands["left"], proc.stderr_tail()
        code, took_s = proc.terminate()
    assert code == 0 and took_s < 2.0


def test_the_hands_come_from_the_robot_file_a_leap_hand_too(router: InProcessRouter, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A robot file with LEAP hands (its makers' URDFs): 16 joints in its wire order, inside the URDF's
    limits, the fingers closing as the operator's do; the default robot gives the shipped hand files."""
    from robot_files import xarm7_leap

    from bunny.robots.robotfile import load_robot
    from bunny_services.hand_retarget.config import hand_spec_from_robot, load_hand_spec

    for side in ("left", "right"):  # the project's robot file is its hand files
        from_file, _ = hand_spec_from_robot(load_robot("xarm7-ability"), side)
        shipped, _ = load_hand_spec(f"{side}_ability.yaml")
        assert from_file.model_copy(update={"name": shipped.name}) == shipped
    robot_file = xarm7_leap(tmp_path)
    leap = load_robot(robot_file).hands["right"]
    bus = router.client("operator")
    got = Collector()
    bus.subscribe(keys.HAND_COMMAND(side="right"), got.on_command)
    pub = bus.publisher(keys.HAND_FRAMES, qos=DATA)
    cfg = config(router).model_copy(update={"robot": str(robot_file)})
    with ServiceThread(HandRetarget, cfg):
        time.sleep(0.3)
        for seq in range(60):
            pub.put(frame(seq, {"left": open_hand(), "right": blend(open_hand(), fist(), min(1.0, seq / 40))}))
            time.sleep(1 / RATE_HZ)
        wait_for(lambda: len(got.commands["right"]) >= 30 and got.commands["right"][-1].source_seq >= 55)
    with got.lock:
        cmds = got.commands["right"]
    assert all(c.q_active_rad.shape == (16,) and c.q_full_rad.shape == (16,) for c in cmds)
    q = np.array([c.q_active_rad for c in cmds])
    assert np.all(q >= leap.lower_rad - 1e-9) and np.all(q <= leap.upper_rad + 1e-9)
    flexion = [1, 5, 9]  # the LEAP fingers' MCP flexion joints ("1", "5", "9" in its wire order)
    assert np.all(q[-1, flexion] > q[0, flexion] + 0.5), (q[0, flexion], q[-1, flexion])
