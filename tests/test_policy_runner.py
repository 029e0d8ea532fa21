"""policy-runner: a policy drives the robot through arm-control's and hand-retarget's checks; the clutch takes over.

Policies here are plain Python objects named by ``module:attribute`` (this module). The robot is
a perfect one on the bus (its state is the last command), so what moves is what the services
commanded. A LeRobot checkpoint, trained by lerobot's own trainer, runs through the worker in
``tests/test_export_lerobot.py``'s lerobot venv.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from recorded import LEROBOT_PYTHON, record, toy_pose

from bunny import keys
from bunny.bus import CONTROL, Received
from bunny.features import ACTION, ENVIRONMENT, STATE
from bunny.messages import (
    ArmJointCommand,
    BodyPose,
    ClutchRequest,
    ControlSource,
    HandJointCommand,
    JointState,
    PolicyTarget,
    SceneState,
    ServiceStats,
    TactileFrame,
)
from bunny.robots.robotfile import load_robot
from bunny.service import ServiceThread
from bunny_services.arm_control.config import ArmControlConfig
from bunny_services.arm_control.service import ArmControl
from bunny_services.hand_retarget.config import HandRetargetConfig
from bunny_services.hand_retarget.service import HandRetarget
from bunny_services.policy_runner.config import PolicyRunnerConfig
from bunny_services.policy_runner.observation import Latest, ObservationMap
from bunny_services.policy_runner.policy import ActionChunks, Feature, PolicyError
from bunny_services.policy_runner.service import PolicyRunner
from bunny_services.tools.control import cli as control_cli
from bunny_services.tools.episodes.lerobot import export_lerobot
from bunny_services.tools.testing import wait_for

ROBOT = load_robot("xarm7-ability")
SIDES = ("left", "right")
Q_HOME = np.array([0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0])
STATE_NAMES = [f"{s}/{j}" for s in SIDES for j in (*ROBOT.arm[s].joint_names, *ROBOT.hands[s].full_joint_names)]
ACTION_NAMES = [f"{s}/{j}" for s in SIDES for j in (*ROBOT.arm[s].joint_names, *ROBOT.hands[s].joint_names)]
LEFT_J1 = ACTION_NAMES.index("left/joint1")
HAND_MID = {s: (ROBOT.hands[s].lower_rad + ROBOT.hands[s].upper_rad) / 2 for s in SIDES}  # halfway closed


class Reach:
    """Drives left joint1 to +0.3 rad from home and closes both hands halfway; everything else at home."""

    name, fps = "reach", 20.0

    def __init__(self, robot: object = None) -> None:
        self.inputs = {STATE: Feature(STATE, (len(STATE_NAMES),), tuple(STATE_NAMES))}
        self.action = Feature(ACTION, (len(ACTION_NAMES),), tuple(ACTION_NAMES))
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def target(self) -> np.ndarray:
        a = np.zeros(len(ACTION_NAMES))
        for s in SIDES:
            base = ACTION_NAMES.index(f"{s}/joint1")
            a[base:base + 7] = Q_HOME
            a[base + 7:base + 13] = HAND_MID[s]
        a[LEFT_J1] = 0.3
        return a

    def infer(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        self.calls += 1
        return np.tile(self.target(), (4, 1))  # a chunk of 4 steps


class LeftHanded(Reach):
    """Reach with the left side only (a one-handed task's policy): names no right joint."""

    name = "left-handed"

    def __init__(self, robot: object = None) -> None:
        super().__init__(robot)
        self.left = [i for i, n in enumerate(ACTION_NAMES) if n.startswith("left/")]
        self.action = Feature(ACTION, (len(self.left),), tuple(ACTION_NAMES[i] for i in self.left))

    def infer(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return super().infer(observation)[:, self.left]


class NaNs(Reach):
    name = "nans"

    def infer(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.full((2, len(ACTION_NAMES)), np.nan)


class Beyond(Reach):
    name = "beyond"

    def infer(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        a = self.target()
        a[LEFT_J1] = 9.0  # far outside joint1's range
        return a


class Slow(Reach):
    name, fps = "slow", 50.0

    def infer(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        time.sleep(0.06)  # 3 periods at 50 Hz
        return super().infer(observation)


class OtherRobot(Reach):
    name = "other"

    def __init__(self, robot: object = None) -> None:
        super().__init__(robot)
        self.inputs = {STATE: Feature(STATE, (2,), ("left/shoulder_pan", "left/elbow"))}


def broken(robot: object) -> object:
    raise PolicyError("this checkpoint is broken on purpose")


# ----------------------------------------------------------------------------- pure logic
def test_ensembled_chunks_weight_the_oldest_most_and_receding_runs_n_steps_then_asks() -> None:
    ens = ActionChunks("ensemble", ensemble_m=0.5)
    ens.add(0, np.array([[0.0], [10.0], [20.0]]))
    assert ens.action(0) == pytest.approx([0.0])
    ens.add(1, np.array([[1.0], [2.0]]))
    w = np.exp(-0.5 * np.arange(2))
    assert ens.action(1) == pytest.approx([(w[0] * 10.0 + w[1] * 1.0) / w.sum()])  # ACT: exp(-m i), oldest i = 0
    assert ens.action(3) is None  # nothing covers step 3: hold
    rec = ActionChunks("receding", n_action_steps=2)
    assert rec.needs_inference(0)
    rec.add(0, np.array([[0.0], [1.0], [2.0], [3.0]]))
    assert not rec.needs_inference(1) and rec.action(1) == pytest.approx([1.0])
    assert rec.needs_inference(2)


def test_features_are_matched_to_the_robot_by_name_and_a_mismatch_names_what_the_robot_has() -> None:
    m = ObservationMap.build(Reach(), ROBOT)
    assert m.state is not None and m.state[:2] == [("left", "arm", 0), ("left", "arm", 1)]
    with pytest.raises(PolicyError, match=r"names left/shoulder_pan, left/elbow, which the robot has not; its "
                                          r"state's joints are left/joint1, left/joint2"):
        ObservationMap.build(OtherRobot(), ROBOT)
    unnamed = Reach()
    unnamed.inputs = {STATE: Feature(STATE, (5,))}
    with pytest.raises(PolicyError, match="has 5 values and no names; the robot's state's joints are 34"):
        ObservationMap.build(unnamed, ROBOT)
    # a state with the touch sensors appended (bunny export --tactile-in-state) reads them from TactileFrame
    touch = Reach()
    sensors = [f"left/{n}" for n in ROBOT.spec.hands["left"].sensor_names]
    touch.inputs = {STATE: Feature(STATE, (36,), (*STATE_NAMES, sensors[0], sensors[5]))}
    m = ObservationMap.build(touch, ROBOT)
    latest = Latest()
    for side in SIDES:
        latest.states[side] = JointState(side=side, stamp_ns=1, seq=0, arm_q_rad=np.full(7, 0.1),
                                         arm_dq_rad_s=np.zeros(7), arm_effort_nm=np.zeros(7),
                                         hand_q_rad=np.full(10, 0.2), hand_dq_rad_s=np.zeros(10),
                                         hand_effort=np.zeros(10))
    assert m.missing(latest) == "tactile left"
    latest.tactile["left"] = TactileFrame(side="left", stamp_ns=1, seq=0, fsr_counts=np.arange(30, dtype=np.uint16))
    obs = m.observation(latest)[STATE]
    assert m.missing(latest) is None and obs.shape == (36,) and list(obs[-2:]) == [0.0, 5.0]
    # the objects by position only (bunny export --object-fields x,y,z): those columns of their poses
    seen = Reach()
    seen.inputs = {**seen.inputs, ENVIRONMENT: Feature(ENVIRONMENT, (4,), ("toy/x", "toy/y", "toy/z", "bin/x"))}
    m = ObservationMap.build(seen, ROBOT)
    T_toy, T_bin = np.eye(4), np.eye(4)
    T_toy[:3, 3], T_bin[:3, 3] = (0.6, -0.25, 0.05), (0.5, 0.0, 0.0)
    latest.scene = SceneState(stamp_ns=1, seq=0, sim_time_s=0.0, bodies=[BodyPose(name="toy", T_world_body=T_toy),
                                                                     BodyPose(name="bin", T_world_body=T_bin)])
    assert m.observation(latest)[ENVIRONMENT] == pytest.approx([0.6, -0.25, 0.05, 0.5])
    # ... and where an object is from the right hand (--object-fields right_ee_dx,...), from the ee in the scene
    seen.inputs = {**seen.inputs, ENVIRONMENT: Feature(ENVIRONMENT, (2,), ("toy/right_ee_dx", "toy/right_ee_dy"))}
    m = ObservationMap.build(seen, ROBOT)
    T_ee = np.eye(4)
    T_ee[:3, 3] = (0.5, -0.2, 0.1)
    latest.scene = SceneState(stamp_ns=1, seq=0, sim_time_s=0.0, bodies=[
        BodyPose(name="toy", T_world_body=T_toy), BodyPose(name="right_ee", T_world_body=T_ee)])
    assert m.observation(latest)[ENVIRONMENT] == pytest.approx([0.1, -0.05])
    seen.inputs = {ENVIRONMENT: Feature(ENVIRONMENT, (1,), ("toy/yaw",))}
    with pytest.raises(PolicyError, match="'toy/yaw': an environment name is <object>/<field>"):
        ObservationMap.build(seen, ROBOT)
    half = Reach()
    half.action = Feature(ACTION, (3,), ("left/joint1", "left/joint2", "left/joint3"))
    with pytest.raises(PolicyError, match="drives part of the left side only: it lacks left/joint4"):
        ObservationMap.build(half, ROBOT)


# ----------------------------------------------------------------------------- the runner alone
class Bench:
    """A bus with joint states at 100 Hz, a control source saying the policy drives, and what comes out."""

    def __init__(self, router, policy: str, **cfg: object) -> None:  # type: ignore[no-untyped-def]
        self.bus = router.client("bench")
        self.targets: dict[str, list[PolicyTarget]] = defaultdict(list)
        self.stats: list[ServiceStats] = []
        self.lock = threading.Lock()
        for s in SIDES:
            self.bus.subscribe(keys.POLICY_TARGET(side=s), self._on_target)
        self.bus.subscribe(keys.STATS(service="policy-runner", instance="t"), lambda r: self.stats.append(r.msg))
        self.states = {s: self.bus.publisher(keys.JOINT_STATE(side=s), qos=CONTROL) for s in SIDES}
        self.source = self.bus.publisher(keys.CONTROL_SOURCE)
        self.name = str(cfg.get("name") or policy.rsplit(":", 1)[-1].lower())
        self.scene = self.bus.publisher(keys.SIM_SCENE)
        self.tactile = {s: self.bus.publisher(keys.TACTILE(side=s)) for s in SIDES}
        self.cfg = PolicyRunnerConfig.model_validate({
            "bus": router.client_config().model_dump(), "instance": "t", "stats_period_s": 0.2, "start": False,
            "policy": policy if "/" in policy else f"test_policy_runner:{policy}", **cfg})
        self.drive = True  # the control source it publishes: the policy drives, or the operator took over
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._feed, daemon=True)

    def _on_target(self, r: Received[PolicyTarget]) -> None:
        with self.lock:
            self.targets[r.msg.side].append(r.msg)

    def _feed(self) -> None:
        seq = 0
        while not self._stop.wait(0.01):
            seq += 1
            for s in SIDES:
                self.states[s].put(joint_state(s, Q_HOME, np.zeros(10), seq))
                self.tactile[s].put(TactileFrame(side=s, stamp_ns=time.time_ns(), seq=seq,
                                                 fsr_counts=np.zeros(30, np.uint16)))
            if seq % 10 == 1:
                self.source.put(ControlSource(stamp_ns=time.time_ns(), source="policy" if self.drive else "teleop",
                                              policy=self.name if self.drive else "",
                                              reason="request" if self.drive else "operator clutch"))
            if seq % 2 == 0:
                self.scene.put(SceneState(stamp_ns=time.time_ns(), seq=seq, sim_time_s=seq * 0.01, bodies=[
                    BodyPose(name="toy", T_world_body=toy_pose(seq * 0.01))]))

    def __enter__(self) -> Bench:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def counters(self) -> dict[str, int]:
        return self.stats[-1].counters if self.stats else {}


def joint_state(side: str, q_arm: np.ndarray, q_hand: np.ndarray, seq: int) -> JointState:
    return JointState(side=side, stamp_ns=time.time_ns(), seq=seq, arm_q_rad=q_arm, arm_dq_rad_s=np.zeros(7),
                      arm_effort_nm=np.zeros(7), hand_q_rad=q_hand, hand_dq_rad_s=np.zeros(10),
                      hand_effort=np.zeros(10))


@pytest.mark.parametrize("policy, counter", [("NaNs", "rejected/bad_action"), ("Beyond", "rejected/out_of_limits")])
def test_non_finite_or_out_of_range_actions_are_held_and_counted_never_sent(router, policy: str,  # type: ignore[no-untyped-def]
                                                                            counter: str) -> None:
    with Bench(router, policy) as bench, ServiceThread(PolicyRunner, bench.cfg):
        wait_for(lambda: bench.counters().get(counter, 0) >= 10, timeout_s=10, what=counter)
        assert bench.counters().get("targets/published", 0) == 0
    assert not bench.targets["left"] and not bench.targets["right"]


def test_inference_slower_than_the_rate_is_counted_and_the_runner_keeps_going(router) -> None:  # type: ignore[no-untyped-def]
    with Bench(router, "Slow") as bench, ServiceThread(PolicyRunner, bench.cfg):
        wait_for(lambda: bench.counters().get("inference/over_period", 0) >= 5, timeout_s=10, what="late steps")
        wait_for(lambda: len(bench.targets["left"]) >= 5, timeout_s=5, what="targets all the same")
    gauges = bench.stats[-1].gauges
    assert gauges["inference_ms_p50"] >= 55


@pytest.mark.parametrize("policy, why", [("OtherRobot", "which the robot has not"), ("broken", "broken on purpose")])
def test_a_policy_that_does_not_fit_or_load_leaves_the_runner_up_degraded_and_silent(router, policy: str,  # type: ignore[no-untyped-def]
                                                                                     why: str, caplog) -> None:
    with Bench(router, policy) as bench, ServiceThread(PolicyRunner, bench.cfg) as svc:
        wait_for(lambda: len(bench.stats) >= 3, timeout_s=10, what="stats")
        assert svc.service.state == "degraded" and why in svc.service.error
        assert bench.stats[-1].gauges["loaded"] == 0.0 and bench.counters()["policy/load_failed"] == 1
    assert not bench.targets["left"]
    assert any(why in r.getMessage() for r in caplog.records)


def test_each_rollout_is_recorded_as_an_episode_tagged_with_the_policy_and_how_it_ended(router,  # type: ignore[no-untyped-def]
                                                                                       tmp_path: Path) -> None:
    from bunny_services.recorder.config import RecorderConfig
    from bunny_services.recorder.service import Recorder
    from bunny_services.tools.episodes.episode_file import read_episode

    rec_cfg = RecorderConfig(bus=router.client_config(), instance="r", output_dir=str(tmp_path), min_free_disk_mb=1)
    with ServiceThread(Recorder, rec_cfg), Bench(router, "Reach", record_task="pick-place") as bench, \
            ServiceThread(PolicyRunner, bench.cfg):
        wait_for(lambda: len(bench.targets["left"]) >= 20, timeout_s=10, what="a rollout")
        bench.drive = False  # the operator takes over
        wait_for(lambda: bench.counters().get("rollouts/taken_over") == 1, timeout_s=5, what="the takeover")
        wait_for(lambda: len(list(tmp_path.glob("*.mcap"))) == 1 and read_episode(
            next(tmp_path.glob("*.mcap"))).result, timeout_s=10, what="the finished episode")
    ep = read_episode(next(tmp_path.glob("*.mcap")))
    assert ep.task == "pick-place" and ep.info["operator"] == "policy:reach" and ep.info["notes"] == "policy rollout"
    assert "policy rollout; ended: operator clutch" in ep.result["notes"]
    assert len(ep.streams[keys.POLICY_TARGET(side="left").key].messages) >= 20  # what the policy asked, recorded


def test_an_unknown_module_or_a_non_policy_is_a_clear_error(router) -> None:  # type: ignore[no-untyped-def]
    from bunny_services.policy_runner.policy import load_policy

    with pytest.raises(PolicyError, match="does not load: No module named 'no_such_module'"):
        load_policy("no_such_module:x", robot=ROBOT)
    with pytest.raises(PolicyError, match=r"neither a directory \(a LeRobot checkpoint\) nor module:attribute"):
        load_policy("/no/such/dir", robot=ROBOT)
    with pytest.raises(PolicyError, match="is a int, which has not name, fps, inputs"):
        load_policy("test_policy_runner:LEFT_J1", robot=ROBOT)


# ----------------------------------------------------------------------------- through arm-control and hand-retarget
class PerfectRobot:
    """State = the last command, published at 100 Hz (arm and hand), like robot-driver's joint states."""

    def __init__(self, router) -> None:  # type: ignore[no-untyped-def]
        self.bus = router.client("robot")
        self.q = {s: Q_HOME.copy() for s in SIDES}
        self.hand = {s: np.zeros(10) for s in SIDES}
        self.arm_cmds: dict[str, list[ArmJointCommand]] = defaultdict(list)
        self.hand_cmds: dict[str, list[HandJointCommand]] = defaultdict(list)
        self.sources: list[ControlSource] = []
        self.lock = threading.Lock()
        self.pubs = {s: self.bus.publisher(keys.JOINT_STATE(side=s), qos=CONTROL) for s in SIDES}
        for s in SIDES:
            self.bus.subscribe(keys.ARM_COMMAND(side=s), self._on_arm)
            self.bus.subscribe(keys.HAND_COMMAND(side=s), self._on_hand)
        self.bus.subscribe(keys.CONTROL_SOURCE, lambda r: self.sources.append(r.msg))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_arm(self, r: Received[ArmJointCommand]) -> None:
        with self.lock:
            assert np.all(np.isfinite(r.msg.q_rad))
            self.q[r.msg.side] = r.msg.q_rad
            self.arm_cmds[r.msg.side].append(r.msg)

    def _on_hand(self, r: Received[HandJointCommand]) -> None:
        with self.lock:
            self.hand[r.msg.side] = r.msg.q_full_rad
            self.hand_cmds[r.msg.side].append(r.msg)

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(0.01):
            seq += 1
            with self.lock:
                for s in SIDES:
                    self.pubs[s].put(joint_state(s, self.q[s], self.hand[s], seq))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def test_a_policy_drives_through_the_checks_until_the_operator_clutch_takes_over(router, capsys) -> None:  # type: ignore[no-untyped-def]
    robot = PerfectRobot(router)
    common = {"bus": router.client_config().model_dump(), "stats_period_s": 0.2}
    arm_cfg = ArmControlConfig.model_validate({**common, "solver": {"codegen": False}})
    hand_cfg = HandRetargetConfig.model_validate(common)
    runner_cfg = PolicyRunnerConfig.model_validate({**common, "instance": "t", "policy": "test_policy_runner:Reach"})
    runner_stats: list[ServiceStats] = []
    robot.bus.subscribe(keys.STATS(service="policy-runner", instance="t"), lambda r: runner_stats.append(r.msg))
    try:
        with ServiceThread(ArmControl, arm_cfg, start_timeout_s=120), ServiceThread(HandRetarget, hand_cfg), \
                ServiceThread(PolicyRunner, runner_cfg):
            # the runner asks to drive; arm-control grants it and says so on the control source
            wait_for(lambda: any(s.source == "policy" and s.policy == "reach" for s in robot.sources),
                     timeout_s=20, what="the policy to drive")
            # the left arm goes to joint1 = 0.3 under the speed limit; the hands close halfway
            wait_for(lambda: abs(robot.q["left"][0] - 0.3) < 1e-3, timeout_s=20, what="left joint1 at the target")
            wait_for(lambda: bool(robot.hand_cmds["right"]) and np.allclose(
                robot.hand_cmds["right"][-1].q_active_rad, HAND_MID["right"], atol=1e-3), timeout_s=10,
                what="the hands at the target")
            with robot.lock:
                q1 = [c.q_rad[0] for c in robot.arm_cmds["left"]]
                assert all(c.source_seq >= 0 for c in robot.arm_cmds["left"][-5:])  # the policy's targets
            assert np.max(np.diff(q1)) < 0.05  # stepped under arm-control's speed cap, not jumped
            assert np.allclose(robot.q["right"], Q_HOME, atol=1e-6)
            # the operator's clutch: the policy stops at once, the arms hold where it left them
            reply = robot.bus.request(keys.CLUTCH_RPC, ClutchRequest(engaged=False))
            assert reply.ok and "taken over from the policy" in reply.detail
            wait_for(lambda: robot.sources[-1].source == "teleop" and robot.sources[-1].reason == "operator clutch",
                     timeout_s=5, what="the control source back to teleop")
            wait_for(lambda: runner_stats and runner_stats[-1].gauges["driving"] == 0.0, timeout_s=5,
                     what="the runner to stop driving")
            published = runner_stats[-1].counters["targets/published"]
            time.sleep(0.6)
            assert runner_stats[-1].counters["targets/published"] == published  # not one more target
            assert runner_stats[-1].counters["rollouts/taken_over"] == 1
            with robot.lock:
                assert all(c.source_seq == -1 for c in robot.arm_cmds["left"][-5:])  # arm-control's holds
                assert robot.q["left"][0] == pytest.approx(0.3, abs=1e-3)
            # the operator hands back to the policy from the command line: it drives again, a new rollout
            connect = ["--connect", router.endpoint]
            assert control_cli([*connect, "status"]) == 0
            assert "teleop (last change: operator clutch" in capsys.readouterr().out
            assert control_cli([*connect, "policy", "reach"]) == 0
            wait_for(lambda: runner_stats[-1].counters.get("rollouts/started") == 2 and
                     runner_stats[-1].counters["targets/published"] > published, timeout_s=10, what="a second rollout")
    finally:
        robot.stop()


def test_a_one_handed_policy_drives_its_side_and_the_other_holds_counted_apart(router) -> None:  # type: ignore[no-untyped-def]
    robot = PerfectRobot(router)
    common = {"bus": router.client_config().model_dump(), "stats_period_s": 0.2}
    arm_cfg = ArmControlConfig.model_validate({**common, "solver": {"codegen": False}})
    runner_cfg = PolicyRunnerConfig.model_validate({**common, "instance": "one",
                                                    "policy": "test_policy_runner:LeftHanded"})
    arm_stats: list[ServiceStats] = []
    robot.bus.subscribe(keys.STATS(service="arm-control", instance=arm_cfg.instance), lambda r: arm_stats.append(r.msg))
    try:
        with ServiceThread(ArmControl, arm_cfg, start_timeout_s=120), ServiceThread(PolicyRunner, runner_cfg):
            wait_for(lambda: abs(robot.q["left"][0] - 0.3) < 1e-3, timeout_s=20, what="left joint1 at the target")
            wait_for(lambda: len(robot.arm_cmds["right"]) >= 10, timeout_s=5, what="the right arm's holds")
            with robot.lock:
                assert all(c.source_seq == -1 for c in robot.arm_cmds["right"][-10:])  # arm-control holds it
                assert np.allclose(robot.q["right"], Q_HOME, atol=1e-6)
            before = arm_stats[-1].counters  # (teleop's holds before the policy was granted are in it)
            time.sleep(0.6)
            after = arm_stats[-1].counters
            for name, more in (("right/hold/undriven", True), ("right/hold", False), ("left/hold", False)):
                assert (after.get(name, 0) > before.get(name, 0) + 5) is more, name  # held, but not a fault
    finally:
        robot.stop()


# ----------------------------------------------------------------------------- a LeRobot checkpoint
@pytest.fixture(scope="module")
def act_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ACT trained by lerobot's own trainer (2 steps, a small model) on an exported dataset: a real checkpoint."""
    if not LEROBOT_PYTHON.exists():
        pytest.skip(f"no lerobot venv at {LEROBOT_PYTHON} (see .ci/run)")
    d = tmp_path_factory.mktemp("act")
    episodes = [record(d / f"{i}.mcap", i, camera=False) for i in range(2)]
    export_lerobot(episodes, d / "demos", fps=10, images=False)
    out = d / "train"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(d / "hf"),
           "WANDB_MODE": "disabled"}
    proc = subprocess.run([str(LEROBOT_PYTHON.parent / "lerobot-train"), "--dataset.repo_id=bunny/demos",
                           f"--dataset.root={d / 'demos'}", "--policy.type=act", "--policy.device=cpu",
                           "--policy.push_to_hub=false", "--policy.dim_model=32", "--policy.n_heads=2",
                           "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
                           "--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.use_vae=false",
                           "--steps=2", "--batch_size=4", "--num_workers=0", "--save_freq=2", "--wandb.enable=false",
                           f"--output_dir={out}"], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.mark.timeout(600)  # the first to use the trained checkpoint: lerobot's trainer starts in ~20 s
def test_a_lerobot_checkpoint_loads_in_its_worker_with_the_datasets_names_and_rate(act_run: Path) -> None:
    from bunny_services.policy_runner.lerobot_client import LeRobotPolicy

    policy = LeRobotPolicy(act_run, python=str(LEROBOT_PYTHON), step_timeout_s=30)
    try:
        assert policy.type == "act" and policy.fps == 10.0 and policy.name == "train@last"
        assert policy.torch_threads == 1  # one thread, not one per core beside the pipeline
        assert set(policy.inputs) == {STATE, "observation.environment_state", "observation.tactile"}
        assert policy.inputs[STATE].names == tuple(STATE_NAMES)
        assert policy.action.names == tuple(ACTION_NAMES)
        m = ObservationMap.build(policy, ROBOT)
        assert m.objects == ["toy"]
        obs = {STATE: np.zeros(34, np.float32), "observation.environment_state": np.r_[toy_pose(0)[:3, 3], 1, 0, 0, 0],
               "observation.tactile": np.zeros(30, np.float32)}
        actions = policy.infer({k: np.asarray(v, np.float32) for k, v in obs.items()})
        assert actions.shape == (10, 26) and np.all(np.isfinite(actions))  # one chunk, unnormalised
        with pytest.raises(PolicyError, match="failed this step: KeyError"):
            policy.infer({"observation.tactile": np.zeros(30, np.float32)})
        assert policy.infer({k: np.asarray(v, np.float32) for k, v in obs.items()}).shape == (10, 26)  # it stays
    finally:
        policy.close()


@pytest.mark.timeout(600)
def test_the_runner_drives_with_a_lerobot_checkpoint(router, act_run: Path) -> None:  # type: ignore[no-untyped-def]
    with Bench(router, str(act_run), name="bench-act", policy_python=str(LEROBOT_PYTHON), inference_timeout_s=5.0,
               limit_tolerance_rad=10.0) as bench, ServiceThread(PolicyRunner, bench.cfg, start_timeout_s=120):
        wait_for(lambda: len(bench.targets["left"]) >= 5 and len(bench.targets["right"]) >= 5, timeout_s=60,
                 what="targets from the checkpoint")
        wait_for(lambda: bool(bench.stats) and "inference_ms_p50" in bench.stats[-1].gauges, timeout_s=5,
                 what="inference timing")
    t = bench.targets["left"][-1]
    assert t.arm_q_rad.shape == (7,) and t.hand_q_active_rad.shape == (6,) and np.all(np.isfinite(t.arm_q_rad))


def test_a_checkpoint_that_does_not_load_is_a_clear_error(tmp_path: Path) -> None:
    from bunny_services.policy_runner.lerobot_client import LeRobotPolicy

    if not LEROBOT_PYTHON.exists():
        pytest.skip(f"no lerobot venv at {LEROBOT_PYTHON} (see .ci/run)")
    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))  # weights missing
    with pytest.raises(PolicyError, match=r"does not load: "):
        LeRobotPolicy(tmp_path, python=str(LEROBOT_PYTHON))
    with pytest.raises(PolicyError, match="holds no LeRobot checkpoint"):
        LeRobotPolicy(tmp_path / "nothing", python=str(LEROBOT_PYTHON))


# ----------------------------------------------------------------------------- the task suite
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_bunny_eval_runs_a_policy_through_the_pipeline_on_a_seed_and_judges_it(tmp_path: Path) -> None:
    """``bunny eval --systems policy``: policy-runner drives (every service a process), the suite's checks judge."""
    import sys

    from bunny_services.tools.episodes.episode_file import read_episode

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-m", "bunny_services.cli", "eval", "--tasks", "lift-box", "--trials", "1",
                          "--seed", "3", "--systems", "policy", "--policy", "test_policy_runner:Reach", "--no-codegen",
                          "--json", "--out", str(tmp_path)], capture_output=True, text=True, timeout=280, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    (trial,) = json.loads(out.stdout)["trials"]
    assert trial["system"] == "policy" and trial["seed"] == 3 and not trial["success"]  # Reach lifts nothing
    p50, p99 = trial["inference_ms"]  # policy-runner's inference time, reported with the trial
    assert 0 < p50 <= p99 < 1000
    ep = read_episode(Path(trial["recording"]), keys={keys.POLICY_TARGET(side="left").key, keys.CONTROL_SOURCE.key})
    assert len(ep.streams[keys.POLICY_TARGET(side="left").key].messages) > 20  # it drove
    assert {m["source"] for m in ep.streams[keys.CONTROL_SOURCE.key].messages} >= {"policy"}
