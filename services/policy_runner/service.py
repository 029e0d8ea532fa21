"""Wiring: the robot's state, touch, cameras and scene in; a policy's joint targets out, while it drives.

It drives only while arm-control's control source says so (it asks at start, ``start``); arm-control
and hand-retarget check every target as they check their own (limits, speed, collisions), so
robot-driver's safety layer applies unchanged. The operator's clutch takes over at once: the
source turns to teleop, and the runner stops publishing. Bad steps hold and are counted: an
incomplete or stale observation, a failing, late or non-finite inference, targets outside the
joint ranges. A policy that does not load or fit the robot leaves the runner up and degraded, its
reason logged and in its gauges' ``loaded`` = 0, publishing nothing.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from bunny import keys
from bunny.bus import Latest as LatestMsg
from bunny.bus import Received, RequestError
from bunny.logs import RateLimiter
from bunny.messages import (
    SIDES,
    CameraFrame,
    ControlSource,
    EpisodeRequest,
    JointState,
    PolicyTarget,
    SceneState,
    Side,
    SourceRequest,
    TactileFrame,
)
from bunny.robots.robotfile import load_robot
from bunny.service import Service, main
from bunny_services.policy_runner.config import PolicyRunnerConfig
from bunny_services.policy_runner.observation import Latest, ObservationMap
from bunny_services.policy_runner.policy import ActionChunks, Policy, PolicyError, load_policy


class PolicyRunner(Service[PolicyRunnerConfig]):
    """Runs one policy at its rate and publishes its targets for arm-control and hand-retarget to apply."""

    name = "policy-runner"
    config_model = PolicyRunnerConfig
    runs_any_robot = True

    def start(self) -> None:
        cfg = self.config
        self.robot = load_robot(cfg.robot)
        self.latest = Latest()
        self._lock = threading.Lock()
        self.source: LatestMsg[ControlSource] = self.bus.latest(keys.CONTROL_SOURCE)
        self.pubs = {s: self.bus.publisher(keys.POLICY_TARGET(side=s)) for s in SIDES}
        self._limiter = RateLimiter(period_s=2.0)
        self._infer_ms: deque[float] = deque(maxlen=512)
        self.policy: Policy | None = None
        self.error = ""
        self.driving = False
        self._granted = False
        self._seq = 0
        self._step = 0
        self._last: tuple[int, dict[Side, tuple[np.ndarray, np.ndarray]]] | None = None
        self.chunks = ActionChunks(cfg.chunking, cfg.ensemble_m, cfg.n_action_steps)
        try:
            self._load()
        except PolicyError as exc:
            self.error = str(exc)
            self.counters.inc("policy/load_failed")
            self.log.error("no policy: %s", exc)
            return
        for side in SIDES:
            self.bus.subscribe(keys.JOINT_STATE(side=side), self._on_state)
            if self.map.tactile is not None:
                self.bus.subscribe(keys.TACTILE(side=side), self._on_tactile)
        for camera in {c for c, _ in self.map.cameras.values()}:
            self.bus.subscribe(keys.CAMERA(name=camera), self._on_camera)
        if self.map.objects is not None:
            self.bus.subscribe(keys.SIM_SCENE, self._on_scene)

    def _load(self) -> None:
        cfg = self.config
        if not cfg.policy:
            raise PolicyError("no policy given (policy: a LeRobot checkpoint directory or module:attribute)")
        policy = load_policy(cfg.policy, robot=self.robot, python=cfg.policy_python, device=cfg.device,
                             timeout_s=cfg.inference_timeout_s, torch_threads=cfg.torch_threads)
        try:
            self.map = ObservationMap.build(policy, self.robot)
            self.fps = float(cfg.fps or policy.fps or 0.0)
            if self.fps <= 0:
                raise PolicyError(f"the policy {policy.name!r} names no rate (its training dataset's fps): set fps")
        except PolicyError:
            if (close := getattr(policy, "close", None)) is not None:
                close()
            raise
        if cfg.name:
            policy.name = cfg.name
        arm, hand = self.robot.arm, self.robot.hands
        self.limits = {s: ((arm[s].lower_rad, arm[s].upper_rad), (hand[s].lower_rad, hand[s].upper_rad))
                       for s in self.map.action_index}
        self.policy = policy
        self.log.info("policy %s: %d inputs (%s), %d actions at %g Hz", policy.name, len(policy.inputs),
                      ", ".join(policy.inputs), int(np.prod(policy.action.shape)), self.fps)

    # -- inputs (Zenoh threads): keep the newest
    def _on_state(self, r: Received[JointState]) -> None:
        with self._lock:
            self.latest.states[r.msg.side] = r.msg

    def _on_tactile(self, r: Received[TactileFrame]) -> None:
        with self._lock:
            self.latest.tactile[r.msg.side] = r.msg

    def _on_camera(self, r: Received[CameraFrame]) -> None:
        with self._lock:
            self.latest.cameras[r.msg.camera] = r.msg

    def _on_scene(self, r: Received[SceneState]) -> None:
        with self._lock:
            self.latest.scene = r.msg

    # -- the loop
    def run(self, stop: threading.Event) -> None:
        if self.policy is None:
            self.state = "degraded"  # up, publishing nothing: the reason is logged, counted and in error
            stop.wait()
            return
        from bunny.loop import RateLoop

        # Each step's targets are sent again at publish_hz until the next step: arm-control and hand-retarget
        # credit each command with at most a frame's worth of motion (dt_max_s), so a 10 Hz target sent once
        # would move the robot at a third of the speed the policy was trained on.
        every = max(1, round(max(self.config.publish_hz, self.fps) / self.fps))
        loop = RateLoop(self.fps * every)
        self.loops["policy"] = loop
        asked_s, tick = -1e9, 0
        while loop.wait(stop):
            tick += 1
            got = self.source.get()
            src = got.msg if got is not None else None
            driving = src is not None and src.source == "policy" and src.policy == self.policy.name
            if self.config.start and not self._granted and time.monotonic() - asked_s > 1.0 and not driving:
                asked_s = time.monotonic()
                self._ask_to_drive()
            if driving and not self.driving:
                self._begin()
            elif self.driving and not driving:
                self._end(src)
            if driving and (tick - 1) % every == 0:
                self._tick()
            elif driving:
                self._send_again()

    def _ask_to_drive(self) -> None:
        try:
            reply = self.bus.request(keys.SOURCE_RPC, SourceRequest(source="policy", policy=self.policy.name),  # type: ignore[union-attr]
                                     timeout_s=1.0)
        except RequestError as exc:  # arm-control not up yet: ask again
            self._warn("source/ask_failed", f"arm-control did not answer the request to drive: {exc}")
            return
        if reply.ok:
            self._granted = True  # asked once: after a takeover, the operator decides (bunny policy start)
            self.counters.inc("source/granted")

    def _begin(self) -> None:
        self.driving = True
        self.counters.inc("rollouts/started")
        self.policy.reset()  # type: ignore[union-attr]
        self.chunks.reset()
        self._step = 0
        self._last = None
        self.log.info("driving: policy %s", self.policy.name)  # type: ignore[union-attr]
        self._episode("start", notes="policy rollout")

    def _end(self, src: ControlSource | None) -> None:
        self.driving = False
        reason = src.reason if src is not None else "no control source"
        if src is not None and src.reason == "operator clutch":
            self.counters.inc("rollouts/taken_over")
        self.log.info("stopped driving (%s)", reason)
        self._episode("stop", notes=f"policy rollout; ended: {reason}")

    def _episode(self, action: str, notes: str) -> None:
        if not self.config.record_task:
            return
        req = EpisodeRequest(action=action, task=self.config.record_task,  # type: ignore[arg-type]
                             operator=f"policy:{self.policy.name}", notes=notes)  # type: ignore[union-attr]
        try:
            self.bus.request(keys.EPISODE_RPC, req, timeout_s=2.0)
        except RequestError as exc:
            self._warn("episode/request_failed", f"the recorder did not answer {action}: {exc}")

    def _tick(self) -> None:
        cfg, policy = self.config, self.policy
        if policy is None:
            return
        with self._lock:
            latest = Latest(dict(self.latest.states), dict(self.latest.tactile), dict(self.latest.cameras),
                            self.latest.scene)
        step, self._step = self._step, self._step + 1
        missing = self.map.missing(latest)
        if missing is not None:
            self._hold("held/no_observation", f"the observation lacks {missing}")
            return
        obs_stamp_ns = min(latest.states[s].stamp_ns for s in latest.states)
        if (time.time_ns() - obs_stamp_ns) * 1e-9 > cfg.max_obs_age_s:
            self._hold("held/stale_observation", "the joint state is older than max_obs_age_s")
            return
        if self.chunks.needs_inference(step):
            t0 = time.perf_counter()
            try:
                obs = self.map.observation(latest)
                actions = policy.infer(obs)
            except PolicyError as exc:
                self._hold("held/inference_failed", str(exc))
                return
            elapsed_s = time.perf_counter() - t0
            self._infer_ms.append(elapsed_s * 1e3)
            if elapsed_s > 1.0 / self.fps:
                self.counters.inc("inference/over_period")
            if elapsed_s > cfg.inference_timeout_s:
                self._hold("held/inference_late", f"inference took {elapsed_s * 1e3:.0f} ms")
                return
            actions = np.atleast_2d(np.asarray(actions, dtype=float))
            width = int(np.prod(policy.action.shape))
            if actions.shape[-1] != width or not np.all(np.isfinite(actions)):
                self._hold("rejected/bad_action", f"the policy returned {actions.shape} actions, finite: "
                           f"{bool(np.all(np.isfinite(actions)))}; {width} finite values expected")
                return
            self.chunks.add(step, actions)
        action = self.chunks.action(step)
        if action is None:
            self._hold("held/no_action", "no chunk covers this step")
            return
        targets = self.map.targets(action)
        tol = cfg.limit_tolerance_rad
        for side, (arm, hand) in targets.items():
            for q, (lo, hi), part in ((arm, self.limits[side][0], "arm"), (hand, self.limits[side][1], "hand")):
                if np.any(q < lo - tol) or np.any(q > hi + tol):
                    worst = int(np.argmax(np.maximum(lo - q, q - hi)))
                    self._hold("rejected/out_of_limits", f"{side} {part} joint {worst} at {q[worst]:.3f} rad is "
                               f"outside [{lo[worst]:.3f}, {hi[worst]:.3f}] by more than {tol} rad")
                    return
        self._last = (obs_stamp_ns, {s: (np.clip(arm, *self.limits[s][0]), np.clip(hand, *self.limits[s][1]))
                                     for s, (arm, hand) in targets.items()})
        self._send()

    def _send(self) -> None:
        if self._last is None:
            return
        obs_stamp_ns, targets = self._last
        now_ns = time.time_ns()
        for side, (arm, hand) in targets.items():
            self.pubs[side].put(PolicyTarget(side=side, stamp_ns=now_ns, seq=self._seq, obs_stamp_ns=obs_stamp_ns,
                                             arm_q_rad=arm, hand_q_active_rad=hand))
        self._seq += 1
        self.counters.inc("targets/published")

    def _send_again(self) -> None:
        """This step's targets once more, while they are fresh (arm-control drops them past its max age)."""
        if self._last is not None and (time.time_ns() - self._last[0]) * 1e-9 <= 2 * self.config.max_obs_age_s:
            self._send()

    def _hold(self, counter: str, why: str) -> None:
        self._last = None  # a held step sends nothing, nor again
        self.counters.inc(counter)
        self._warn(counter, f"holding: {why}")

    def _warn(self, key: str, message: str) -> None:
        ok, suppressed = self._limiter.allow(key)
        if ok:
            self.log.warning("%s%s", message, f" ({suppressed} more not logged)" if suppressed else "")

    def gauges(self) -> dict[str, float]:
        g = {"loaded": float(self.policy is not None), "driving": float(self.driving)}
        ms = np.array(self._infer_ms)
        if ms.size:
            g["inference_ms_p50"] = float(np.percentile(ms, 50))
            g["inference_ms_p99"] = float(np.percentile(ms, 99))
        return g

    def close(self) -> None:
        close = getattr(getattr(self, "policy", None), "close", None)
        if close is not None:
            close()


def cli(argv: list[str] | None = None) -> int:
    return main(PolicyRunner, argv)
