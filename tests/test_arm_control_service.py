"""arm-control as a service through the in-process router: frames and joint states in, commands out."""

from __future__ import annotations

import threading
import time

import numpy as np

from bunny import keys
from bunny.bus import CONTROL
from bunny.messages import (
    ArmInitRequest,
    ArmJointCommand,
    ClutchRequest,
    HandPose,
    HandTrackingFrame,
    JointState,
    ServiceStats,
)
from bunny.robots.description import XARM7_TELEOP_V_MAX_RAD_S
from bunny.service import ServiceThread
from bunny.stat_names import ArmControlCounter, per_side
from bunny_services.arm_control.config import ArmControlConfig
from bunny_services.arm_control.controller import arm_models
from bunny_services.arm_control.service import ArmControl
from bunny_services.arm_control.teleop import EventKind
from bunny_services.tools.testing import ServiceProcess

Q_HOME = np.array([0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0])


def hand(p: np.ndarray, tracked: bool = True) -> HandPose:
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # palm down, fingers forward
    T[:3, 3] = p
    return HandPose(tracked=tracked, T_world_wrist=T, T_avp_wrist=np.eye(4),
                    T_wrist_joints=np.tile(np.eye(4), (27, 1, 1)))


def frame(seq: int, pl: np.ndarray, pr: np.ndarray, left_tracked: bool = True) -> HandTrackingFrame:
    now = time.time_ns()
    return HandTrackingFrame(seq=seq, capture_stamp_ns=now, receive_stamp_ns=now, left=hand(pl, left_tracked),
                             right=hand(pr), T_world_head=np.eye(4), T_avp_head=np.eye(4))


def state(side: str, q: np.ndarray, seq: int) -> JointState:
    z7, z10 = np.zeros(7), np.zeros(10)
    return JointState(side=side, stamp_ns=time.time_ns(), seq=seq, arm_q_rad=q, arm_dq_rad_s=z7, arm_effort_nm=z7,
                      hand_q_rad=z10, hand_dq_rad_s=z10, hand_effort=z10)


def test_service_follows_the_wrists_and_obeys_clutch_init_and_staleness(router) -> None:  # type: ignore[no-untyped-def]
    cfg = ArmControlConfig.model_validate({
        "bus": router.client_config().model_dump(), "stats_period_s": 0.2, "solver": {"codegen": False},
        "teleop": {"stable_hold_s": 0.2, "filter_pos_alpha": 1.0, "filter_rot_alpha": 1.0, "stale_after_s": 0.15},
    })
    bus = router.client("test")
    cmds: dict[str, list[ArmJointCommand]] = {"left": [], "right": []}
    lock = threading.Lock()
    pubs = {s: bus.publisher(keys.JOINT_STATE(side=s), qos=CONTROL) for s in cmds}
    seqs = {"left": 0, "right": 0}

    def on_cmd(r) -> None:  # type: ignore[no-untyped-def]  # a perfect robot: the state is the command
        with lock:
            cmds[r.msg.side].append(r.msg)
            seqs[r.msg.side] += 1
        pubs[r.msg.side].put(state(r.msg.side, r.msg.q_rad, seqs[r.msg.side]))

    for s in cmds:
        bus.subscribe(keys.ARM_COMMAND(side=s), on_cmd)
    stats: list[ServiceStats] = []
    bus.subscribe(keys.STATS(service="arm-control", instance=cfg.instance), lambda r: stats.append(r.msg))
    frames = bus.publisher(keys.HAND_FRAMES)
    pl, pr = np.array([0.3, 0.3, 1.1]), np.array([0.3, -0.2, 1.1])
    with ServiceThread(ArmControl, cfg, start_timeout_s=60):
        for _ in range(20):
            for s in cmds:
                pubs[s].put(state(s, Q_HOME, 0))
            time.sleep(0.02)
        seq = 0

        def send(n: int, dl=(0.0, 0.0, 0.0), left_tracked: bool = True) -> None:  # type: ignore[no-untyped-def]
            nonlocal seq
            for k in range(n):
                seq += 1
                frames.put(frame(seq, pl + np.multiply(dl, (k + 1) / n), pr, left_tracked))
                time.sleep(1 / 90)
            deadline = time.monotonic() + 3.0  # let the service catch up with the last frame
            while time.monotonic() < deadline:
                with lock:
                    if cmds["right"] and cmds["right"][-1].source_seq == seq:
                        break
                time.sleep(0.01)

        send(45)  # held still for 0.5 s: engaged
        T0 = arm_models("left").fine.T_world_ee(Q_HOME)
        send(90, dl=(0.06, 0.0, 0.0))  # left wrist 6 cm forward over 1 s
        pl = pl + np.array([0.06, 0.0, 0.0])
        send(60)  # and held there
        with lock:
            last = cmds["left"][-1]
            assert last.source_seq == seq
        T = arm_models("left").fine.T_world_ee(last.q_rad)
        assert abs((T[0, 3] - T0[0, 3]) - 0.06) < 0.005  # followed in +x
        assert np.linalg.norm(T[1:3, 3] - T0[1:3, 3]) < 0.005
        # right arm did not move
        Tr = arm_models("right").fine.T_world_ee(cmds["right"][-1].q_rad)
        assert np.linalg.norm(Tr[:3, 3] - arm_models("right").fine.T_world_ee(Q_HOME)[:3, 3]) < 0.005

        # clutch: pause, move, the arm holds; resume: no jump
        reply = bus.request(keys.CLUTCH_RPC, ClutchRequest(engaged=False))
        assert reply.ok and reply.detail == "paused"
        with lock:
            n0 = len(cmds["left"])
        send(30, dl=(-0.1, 0.0, 0.0))
        with lock:
            held = [c.q_rad for c in cmds["left"][n0 + 2:]]
        assert held and all(np.array_equal(q, held[0]) for q in held)
        reply = bus.request(keys.CLUTCH_RPC, ClutchRequest(engaged=True))
        assert reply.detail == "engaged"
        pl = pl + np.array([-0.1, 0.0, 0.0])
        send(10)
        with lock:
            q_after = cmds["left"][-1].q_rad
        assert np.abs(q_after - held[0]).max() < 1e-3  # resumed where it was

        # an untracked left hand: the left arm holds, the right still gets commands
        with lock:
            n0 = len(cmds["left"])
        send(20, dl=(0.05, 0, 0), left_tracked=False)
        with lock:
            assert all(np.array_equal(c.q_rad, q_after) for c in cmds["left"][n0:])

        # stale stream: hold commands (source_seq -1) keep coming
        time.sleep(0.5)
        with lock:
            assert cmds["left"][-1].source_seq == -1 and np.array_equal(cmds["left"][-1].q_rad, q_after)

        # re-initialise on request
        reply = bus.request(keys.ARM_INIT_RPC, ArmInitRequest(mode="align_center", motion_scale=0.5))
        assert reply.ok and "align_center" in reply.detail
        time.sleep(0.3)
    # Every step, holds and the 6 cm move included, keeps to v_max over its plan stamps' interval:
    # the timeline robot-driver judges speed on (the send stamps bunch with the solves' jitter).
    v_max = XARM7_TELEOP_V_MAX_RAD_S
    for s in cmds:
        plan_s = np.array([c.plan_stamp_ns for c in cmds[s]]) * 1e-9
        q = np.array([c.q_rad for c in cmds[s]])
        assert np.all(np.diff(plan_s) > 0)
        assert np.all(np.abs(np.diff(q, axis=0)) <= v_max * np.diff(plan_s)[:, None] + 1e-9)
    gauges = stats[-1].gauges
    for name in ("left/solve_ms_p50", "left/min_sphere_dist_m", "left/sigma_min", "left/iterations",
                 "right/solve_ms_p99", "right/active_terms"):
        assert name in gauges, sorted(gauges)
    assert gauges["left/min_sphere_dist_m"] >= min(cfg.safety.margin_m, cfg.safety.env_margin_m)
    assert stats[-1].counters.get("requests/clutch") == 2
    # the declared names readers use (bunny eval, bunny demo): holds counted per side, events by kind
    counters = stats[-1].counters
    assert counters.get(per_side("left", ArmControlCounter.HOLD), 0) > 0
    assert counters.get(f"events/{EventKind.TRACKING_LOST}") == 1 and counters.get(f"events/{EventKind.ENGAGED}") == 1


def test_cli_prints_its_config() -> None:
    from bunny_services.arm_control.service import cli

    assert cli(["--print-config", "--set", "solver.kind=ipopt"]) == 0


def test_the_program_follows_frames_and_exits_cleanly_on_sigterm(router) -> None:  # type: ignore[no-untyped-def]
    """``bunny arm-control`` as its own process: frames + joint states in, solved commands out."""
    bus = router.client("operator")
    cmds: dict[str, list[ArmJointCommand]] = {"left": [], "right": []}
    lock = threading.Lock()

    def on_cmd(r) -> None:  # type: ignore[no-untyped-def]
        with lock:
            cmds[r.msg.side].append(r.msg)

    for s in cmds:
        bus.subscribe(keys.ARM_COMMAND(side=s), on_cmd)
    pubs = {s: bus.publisher(keys.JOINT_STATE(side=s), qos=CONTROL) for s in cmds}
    frames = bus.publisher(keys.HAND_FRAMES)
    args = ["arm-control", "--connect", router.endpoint, "--set", "solver.codegen=false",
            "--set", "teleop.stable_hold_s=0.2", "--set", "teleop.filter_pos_alpha=1.0"]
    pl, pr = np.array([0.3, 0.3, 1.1]), np.array([0.3, -0.2, 1.1])
    with ServiceProcess(args) as proc:
        seq, q = 0, {s: Q_HOME.copy() for s in cmds}
        deadline = time.monotonic() + 60.0  # start-up builds the models and solvers (a few s)
        moved = False
        while not moved and time.monotonic() < deadline and proc.proc.poll() is None:
            with lock:  # a perfect robot: the measured state is the last command
                for s in cmds:
                    if cmds[s] and cmds[s][-1].source_seq >= 0:
                        q[s] = cmds[s][-1].q_rad
            for s in cmds:
                pubs[s].put(state(s, q[s], seq))
            seq += 1
            # held still (engages after 0.2 s), then the left wrist goes 5 cm forward
            with lock:
                n_solved = len([c for c in cmds["left"] if c.source_seq >= 0])
            dl = np.array([0.05, 0.0, 0.0]) if n_solved > 40 else np.zeros(3)
            frames.put(frame(seq, pl + dl, pr))
            time.sleep(1 / 90)
            moved = bool(np.abs(q["left"] - Q_HOME).max() > 0.01)
        assert moved, proc.stderr_tail()
        code, took_s = proc.terminate()
    assert code == 0 and took_s < 2.0
    with lock:
        for s in cmds:
            per_frame = [c for c in cmds[s] if c.source_seq >= 0]
            assert per_frame and all(0 < c.source_seq <= seq for c in per_frame)
            assert all(np.all(np.isfinite(c.q_rad)) for c in cmds[s])
        T0 = arm_models("left").fine.T_world_ee(Q_HOME)
        T = arm_models("left").fine.T_world_ee(cmds["left"][-1].q_rad)
    assert T[0, 3] - T0[0, 3] > 0.005  # the left ee went forward, as the wrist did
