"""Wiring: tactile frames and joint states from the bus -> PWM frames to the gloves, at a fixed rate.

Per side: every TactileFrame is processed as it arrives (calibration recording, or the signal
path of processing.py with the latest JointState); the fixed-rate loop sends the newest duties
to that side's board and publishes them as HapticCommand (what was sent, zeros included).
Zeros go out whenever the input is stale, while calibrating, on stop and on shutdown; the
firmware's own 250 ms watchdog covers a host that dies without saying so.
"""

from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bunny import keys
from bunny.bus import Bus, Publisher, Received
from bunny.loop import RateLoop
from bunny.messages import (
    CalibrateRequest,
    CommandReply,
    HapticCommand,
    JointState,
    Side,
    TactileFrame,
)
from bunny.robots.robotfile import load_robot
from bunny.service import Service, main
from bunny.stat_names import HapticsGauge as Gauge
from bunny.stat_names import per_side
from bunny_services.haptics_driver.calibration import Baseline, CalibrationError, CalibrationRecorder
from bunny_services.haptics_driver.config import HapticsDriverConfig
from bunny_services.haptics_driver.layout import HandLayout, hand_layout
from bunny_services.haptics_driver.processing import HapticProcessor, ProcessingParams
from bunny_services.haptics_driver.protocol import encode_set_pwm
from bunny_services.haptics_driver.serial_link import SerialLink


@dataclass
class _Hand:
    """Everything about one side; guarded by ``lock`` (bus callbacks vs the loop vs requests)."""

    side: Side
    layout: HandLayout
    processor: HapticProcessor
    link: SerialLink | None
    lock: threading.Lock = field(default_factory=threading.Lock)
    joints: Received[JointState] | None = None
    joints_at_s: float = -1e9
    recorder: CalibrationRecorder | None = None
    calibration_ends_s: float = 0.0
    pwm: np.ndarray | None = None
    pwm_seq: int = -1
    pwm_at_s: float = -1e9
    stale: bool = True
    frame_seq: int = 0


class HapticsDriver(Service[HapticsDriverConfig]):
    """Robot fingertip touch -> vibration on the operator's fingertips (PWM over serial)."""

    name = "haptics-driver"
    config_model = HapticsDriverConfig
    runs_any_robot = True  # its hands' sensors, joints and glove mapping come from the robot file

    def __init__(self, config: HapticsDriverConfig, bus: Bus) -> None:
        super().__init__(config, bus)
        # what close() turns off, safe before start() (which may fail half-way): no hand yet
        self.hands: dict[Side, _Hand] = {}
        self.publishers: dict[Side, Publisher[HapticCommand]] = {}
        self._off_sent = False

    def start(self) -> None:
        cfg = self.config
        p = cfg.processing
        params = ProcessingParams(p.lowpass_cutoff_hz, p.threshold_counts, p.threshold_noise_k, p.full_scale_counts)
        robot = load_robot(cfg.robot)
        layouts = {side: hand_layout(cfg, robot, side) for side in dict.fromkeys(cfg.sides)}  # all checked first
        for side, layout in layouts.items():
            if layout.unfed:
                self.log.info("%s glove: no sensor of the %s hand for the %s motor(s): they stay off", side,
                              robot.name, ", ".join(layout.unfed))
            board = cfg.boards.get(side)
            link = None
            if board is not None and board.port:
                link = SerialLink(board.port, board.baud, reconnect_s=cfg.reconnect_s)
            hand = _Hand(side, layout, HapticProcessor(params, layout.motors), link)
            self.hands[side] = hand
            self.publishers[side] = self.bus.publisher(keys.HAPTIC_COMMAND(side=side))
            if cfg.calibration.on_start == "load" and self._load(hand):
                pass
            else:
                self._begin_calibration(hand)
            self.bus.subscribe(keys.JOINT_STATE(side=side), functools.partial(self._on_joints, hand))
            self.bus.subscribe(keys.TACTILE(side=side), functools.partial(self._on_tactile, hand))
        self.bus.serve(keys.CALIBRATE_RPC, self._on_calibrate)

    # -- calibration --------------------------------------------------------------------------
    def calibration_path(self, side: Side) -> Path:
        return Path(self.config.calibration.directory).expanduser() / f"{side}.json"

    def _load(self, hand: _Hand) -> bool:
        path = self.calibration_path(hand.side)
        if not path.exists():
            return False
        try:
            baseline = Baseline.load(path)
            if (baseline.n_joints, baseline.n_sensors) != (hand.layout.n_joints, hand.layout.n_sensors):
                raise CalibrationError(f"{path} is for a hand of {baseline.n_joints} joints and {baseline.n_sensors} "
                                       f"sensors, not this one's {hand.layout.n_joints} and {hand.layout.n_sensors}")
        except CalibrationError as exc:
            self.counters.inc(f"calibration/load_failed/{hand.side}")
            self.log.error("%s; calibrating instead", exc)
            return False
        hand.processor.set_baseline(baseline)
        self.log.info("loaded calibration %s (%d samples)", path, baseline.n_samples)
        return True

    @staticmethod
    def _recorder(hand: _Hand) -> CalibrationRecorder:
        return CalibrationRecorder(hand.layout.groups, hand.layout.n_joints, hand.layout.n_sensors)

    def _begin_calibration(self, hand: _Hand) -> None:
        with hand.lock:
            hand.recorder = self._recorder(hand)
            hand.calibration_ends_s = time.monotonic() + self.config.calibration.duration_s
        self.log.info("calibrating %s hand for %.1f s: move the fingers, touch nothing",
                      hand.side, self.config.calibration.duration_s)

    def _finish_calibration(self, hand: _Hand) -> None:
        cal = self.config.calibration
        with hand.lock:
            recorder = hand.recorder
            if recorder is None or time.monotonic() < hand.calibration_ends_s or len(recorder) < cal.min_samples:
                return
            try:
                baseline = recorder.fit(bin_rad=cal.bin_rad, min_samples=cal.min_samples)
            except CalibrationError as exc:
                self.counters.inc(f"calibration/failed/{hand.side}")
                self.log.error("calibration of %s failed: %s; recording again", hand.side, exc)
                hand.recorder = self._recorder(hand)
                return
            baseline.meta.update(side=hand.side, created_ns=str(time.time_ns()))
            hand.processor.set_baseline(baseline)
            hand.recorder = None
        try:
            baseline.save(self.calibration_path(hand.side))
        except OSError as exc:
            self.counters.inc(f"calibration/save_failed/{hand.side}")
            self.log.error("cannot save calibration of %s: %s", hand.side, exc)
        self.counters.inc(f"calibration/done/{hand.side}")
        self.log.info("calibrated %s hand: %d samples, threshold %.1f counts", hand.side,
                      baseline.n_samples, hand.processor.threshold_counts)

    def _on_calibrate(self, request: CalibrateRequest) -> CommandReply:
        sides = list(self.hands) if request.side is None else [request.side]
        unknown = [s for s in sides if s not in self.hands]
        if unknown:
            return CommandReply(ok=False, detail=f"side {unknown[0]} is not driven here (sides: {list(self.hands)})")
        for side in sides:
            self._begin_calibration(self.hands[side])
        return CommandReply(ok=True, detail=f"calibrating {', '.join(sides)} for "
                                            f"{self.config.calibration.duration_s:.1f} s: touch nothing")

    # -- inputs (Zenoh threads) ---------------------------------------------------------------
    def _on_joints(self, hand: _Hand, received: Received[JointState]) -> None:
        q = received.msg.hand_q_rad
        if q.shape != (hand.layout.n_joints,):
            self.counters.inc(f"rejected/joint_shape/{hand.side}")
            return
        hand.joints, hand.joints_at_s = received, time.monotonic()

    def _on_tactile(self, hand: _Hand, received: Received[TactileFrame]) -> None:
        now = time.monotonic()
        msg = received.msg
        if msg.side != hand.side:
            self.counters.inc(f"rejected/wrong_side/{hand.side}")
            return
        if msg.fsr_counts.shape != (hand.layout.n_sensors,):  # another hand's frame
            self.counters.inc(f"rejected/tactile_shape/{hand.side}")
            return
        joints = hand.joints
        if joints is None or now - hand.joints_at_s > self.config.stale_after_s:
            # No pose, no baseline: the frame cannot be interpreted.
            self.counters.inc(f"stale/joint_state/{hand.side}")
            return
        q = joints.msg.hand_q_rad
        with hand.lock:
            if hand.recorder is not None:
                hand.recorder.add(q, msg.fsr_counts)
                return
            pwm = hand.processor.step(msg.fsr_counts, q, msg.stamp_ns)
            hand.pwm, hand.pwm_seq, hand.pwm_at_s = pwm, msg.seq, now

    # -- the loop -----------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        loop = RateLoop(self.config.rate_hz)
        self.loops["send"] = loop
        try:
            while loop.wait(stop):
                for hand in self.hands.values():
                    self._finish_calibration(hand)
                    self._send(hand)
        finally:
            self._all_off()

    def _current(self, hand: _Hand) -> tuple[np.ndarray, int]:
        n = len(self.config.motors)
        with hand.lock:
            if hand.recorder is not None or hand.pwm is None:
                return np.zeros(n, np.uint8), -1
            stale = time.monotonic() - hand.pwm_at_s > self.config.stale_after_s
            if stale != hand.stale:
                hand.stale = stale
                if stale:
                    self.counters.inc(f"stale/tactile/{hand.side}")
                    self.log.warning("%s tactile input stale: motors off", hand.side)
            return (np.zeros(n, np.uint8), -1) if stale else (hand.pwm, hand.pwm_seq)

    def _send(self, hand: _Hand) -> None:
        pwm, source_seq = self._current(hand)
        stamp_ns = time.time_ns()
        if hand.link is not None:
            hand.frame_seq = (hand.frame_seq + 1) & 0xFF
            hand.link.send(encode_set_pwm(pwm, hand.frame_seq))
        self.publishers[hand.side].put(HapticCommand(side=hand.side, stamp_ns=stamp_ns, source_seq=source_seq, pwm=pwm))

    def _all_off(self) -> None:
        if self._off_sent:
            return
        self._off_sent = True
        zeros = np.zeros(len(self.config.motors), np.uint8)
        for hand in self.hands.values():
            if hand.link is not None:
                hand.link.close(final_frame=encode_set_pwm(zeros, (hand.frame_seq + 1) & 0xFF))
            try:
                self.publishers[hand.side].put(HapticCommand(side=hand.side, stamp_ns=time.time_ns(), pwm=zeros))
            except Exception:  # the bus may already be going; the board is what matters
                pass

    def close(self) -> None:
        self._all_off()  # idempotent: links already closed send nothing

    def gauges(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for side, hand in self.hands.items():
            out[f"calibrating/{side}"] = float(hand.recorder is not None)
            out[f"calibrated/{side}"] = float(hand.processor.baseline is not None)
            out[f"threshold_counts/{side}"] = hand.processor.threshold_counts
            if hand.link is not None:
                out[per_side(side, Gauge.BOARD_CONNECTED)] = float(hand.link.connected)
                out[f"board_reconnects/{side}"] = float(max(0, hand.link.connects - 1))
                status = hand.link.status
                if status is not None:
                    out[per_side(side, Gauge.BOARD_FRAMES_BAD)] = float(status.frames_bad)
                    out[f"board_watchdog_trips/{side}"] = float(status.watchdog_trips)
                    out[f"board_hardware_watchdog_reset/{side}"] = float(status.hardware_watchdog_reset)
        return out


def cli(argv: list[str] | None = None) -> int:
    return main(HapticsDriver, argv)

