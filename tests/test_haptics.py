"""haptics-driver: Algorithm 1, the filter, the motor map, zero-drift calibration, the serial
protocol and link, and the service on a real router (no firmware here: see
test_haptics_emulation.py for the board in simavr)."""

from __future__ import annotations

import math
import os
import pty
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from bunny import keys
from bunny.messages import CalibrateRequest, HapticCommand, JointState, TactileFrame
from bunny.robots import HAND_JOINT_NAMES
from bunny.robots.robotfile import load_robot
from bunny.service import DEFAULT_ROBOT, ConfigError, ServiceThread, load_config
from bunny_services.haptics_driver.calibration import (
    Baseline,
    CalibrationError,
    CalibrationRecorder,
    FingerGroup,
)
from bunny_services.haptics_driver.config import HapticsDriverConfig
from bunny_services.haptics_driver.layout import hand_layout
from bunny_services.haptics_driver.processing import (
    HapticProcessor,
    LowPass,
    MotorMap,
    ProcessingParams,
    algorithm1_pwm,
)
from bunny_services.haptics_driver.protocol import (
    TYPE_SET_PWM,
    BoardStatus,
    FrameDecoder,
    GloveProtocolError,
    crc8,
    encode_set_pwm,
    encode_status,
)
from bunny_services.haptics_driver.serial_link import SerialLink
from bunny_services.haptics_driver.service import HapticsDriver
from bunny_services.tools.testing import InProcessRouter, ServiceProcess, wait_for

FULL_SCALE = 255
J = {name: i for i, name in enumerate(HAND_JOINT_NAMES)}
MOTORS = ("thumb", "index", "middle", "ring", "pinky")
FINGER_OF_SENSOR = ["index"] * 6 + ["middle"] * 6 + ["ring"] * 6 + ["pinky"] * 6 + ["thumb"] * 6


# ----------------------------------------------------------------------------- a synthetic hand
class SyntheticHand:
    """FSR counts whose no-contact baseline drifts with the finger's joints (up to ~300 counts
    over the range, far above the activation threshold), plus noise and optional contacts."""

    def __init__(self, seed: int = 0, noise_counts: float = 3.0) -> None:
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.noise = noise_counts
        self.offset = rng.uniform(200, 600, 30)
        self.gain = rng.uniform(80, 180, 30) * rng.choice([-1, 1], 30)
        self.phase = rng.uniform(0, math.pi, 30)

    def baseline(self, q: np.ndarray) -> np.ndarray:
        out = np.empty(30)
        for s in range(30):
            f = FINGER_OF_SENSOR[s]
            if f == "thumb":
                x = 0.6 * q[J["thumb_q2"]] - 0.4 * q[J["thumb_q1"]]
                out[s] = self.offset[s] + self.gain[s] * math.sin(x + self.phase[s]) + 40 * q[J["thumb_q1"]] ** 2
            else:
                x = q[J[f"{f}_q1"]]
                out[s] = self.offset[s] + self.gain[s] * math.sin(1.3 * x + self.phase[s]) + 30 * x * x
        return out

    def counts(self, q: np.ndarray, contact: dict[int, float] | None = None) -> np.ndarray:
        v = self.baseline(q) + self.rng.normal(0, self.noise, 30)
        for sensor, force in (contact or {}).items():
            v[sensor] += force
        return np.clip(np.round(v), 0, 4095).astype(np.uint16)

    @staticmethod
    def pose(t_s: float, speed: float = 1.0) -> np.ndarray:
        """A calibration sweep: fingers opening and closing at their own pace (about one cycle in
        3 s), the thumb's rotator and flexor sweeping its 2-D range together."""
        q = np.zeros(len(HAND_JOINT_NAMES))
        for k, f in enumerate(("index", "middle", "ring", "pinky")):
            q[J[f"{f}_q1"]] = 0.87 + 0.85 * math.sin(speed * (2.1 + 0.37 * k) * t_s + k)
            q[J[f"{f}_q2"]] = 1.05 * q[J[f"{f}_q1"]] + 0.1
        q[J["thumb_q1"]] = -0.87 + 0.85 * math.sin(speed * 2.3 * t_s)
        q[J["thumb_q2"]] = 0.87 + 0.85 * math.sin(speed * 3.7 * t_s + 0.5)
        return q


def default_groups() -> tuple[FingerGroup, ...]:
    return hand_layout(HapticsDriverConfig(), load_robot(DEFAULT_ROBOT), "right").groups


def default_motor_map() -> MotorMap:
    return hand_layout(HapticsDriverConfig(), load_robot(DEFAULT_ROBOT), "right").motors


def calibrate(hand: SyntheticHand, seconds: float = 6.0, rate_hz: float = 100.0) -> Baseline:
    rec = CalibrationRecorder(default_groups(), len(HAND_JOINT_NAMES))
    for i in range(int(seconds * rate_hz)):
        q = SyntheticHand.pose(i / rate_hz)
        rec.add(q, hand.counts(q))
    return rec.fit()


# ----------------------------------------------------------------------------- Algorithm 1
@pytest.mark.parametrize("v, T, full_scale, expected", [
    # (v - T) * 255 / (max - T) by hand: T = 50, max = 300 -> [-51, 0, 51, 153, 255]
    ([0, 50, 100, 200, 300], 50, 0, [0, 0, 51, 153, 255]),
    # floor, not round: 5*255/28 = 45.54, 15*255/28 = 136.6
    ([10.0, 20.0, 33.0], 5, 0, [45, 136, 255]),
    # full scale above the frame's max: 100 counts of 1000 above T = 0 -> 25.5 -> 25
    ([100.0, 0.0], 0, 1000, [25, 0]),
    # the frame's max above full scale wins: the paper's relative scaling
    ([2000.0, 1000.0], 0, 1000, [255, 127]),
    # all below (or at) the threshold
    ([10, 20, 30], 30, 0, [0, 0, 0]),
    # max equal to T: no division by zero, nothing driven
    ([40, 40], 40, 0, [0, 0]),
    # max below T
    ([10, 5], 40, 20, [0, 0]),
    # negative signals (below baseline) clip to 0
    ([-500, 100], 0, 0, [0, 255]),
    # NaN and inf drive nothing and take no part in max
    ([float("nan"), 100, 50], 0, 0, [0, 255, 127]),
    ([float("inf"), 100], 0, 0, [0, 255]),
    ([float("nan"), float("nan")], 0, 0, [0, 0]),
])
def test_algorithm1_matches_hand_computed_values(v, T, full_scale, expected) -> None:  # type: ignore[no-untyped-def]
    out = algorithm1_pwm(np.array(v, dtype=float), T, full_scale)
    assert out.dtype == np.uint8
    assert out.tolist() == expected


def test_algorithm1_output_is_monotonic_and_bounded() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        v = np.sort(rng.uniform(-100, 3000, 5))
        out = algorithm1_pwm(v, rng.uniform(0, 200), rng.uniform(0, 2000)).astype(int)
        assert np.all(np.diff(out) >= 0) and out.min() >= 0 and out.max() <= 255


def test_a_nan_threshold_drives_nothing() -> None:
    assert algorithm1_pwm(np.array([100.0]), float("nan")).tolist() == [0]


# ----------------------------------------------------------------------------- filter and map
def test_lowpass_has_its_cutoff_and_restarts_after_a_gap() -> None:
    lp = LowPass(cutoff_hz=10.0)
    dt_ns = 10_000_000  # 100 Hz
    assert lp(np.array([0.0]), 0)[0] == 0.0
    y = lp(np.array([1.0]), dt_ns)[0]
    assert y == pytest.approx(1 - math.exp(-2 * math.pi * 10 * 0.01))
    for i in range(2, 30):
        y = lp(np.array([1.0]), i * dt_ns)[0]
    assert y > 0.99  # a step settles within ~5 time constants (16 ms each)
    assert lp(np.array([7.0]), 30 * dt_ns + 2_000_000_000)[0] == 7.0  # a 2 s gap: no smoothing across it


def test_lowpass_attenuates_noise_above_its_cutoff() -> None:
    lp = LowPass(cutoff_hz=5.0)
    out = [lp(np.array([(-1.0) ** i * 100]), i * 10_000_000)[0] for i in range(200)]
    assert np.std(out[50:]) < 20  # 50 Hz alternation, 5 Hz cutoff


def test_motor_map_reduces_each_fingers_sensors() -> None:
    m = default_motor_map()
    v = np.zeros(30)
    v[3], v[27], v[28] = 9.0, 4.0, 6.0
    assert m(v).tolist() == [6.0, 9.0, 0.0, 0.0, 0.0]  # thumb, index, middle, ring, pinky
    mean = MotorMap(m.names, m.sensors, reduce="mean")
    assert mean(v)[1] == pytest.approx(1.5)
    with pytest.raises(ValueError, match="subset"):
        MotorMap(("x",), ((30,),))
    four = MotorMap(MOTORS, ((0,), (1,), (2,), (3,), ()), n_sensors=4)  # a four-fingered hand
    assert four(np.array([1.0, 2.0, 3.0, 4.0])).tolist() == [1.0, 2.0, 3.0, 4.0, -np.inf]  # pinky: off


def test_the_project_hands_glove_mapping_is_each_fingers_six_fsrs_and_its_joints() -> None:
    """Derived from the robot file (each fingertip's finger: the sensors and actuated joints below
    its first joint), the Ability hand's mapping is the paper's: six FSRs per finger to its motor."""
    layout = hand_layout(HapticsDriverConfig(), load_robot(DEFAULT_ROBOT), "left")
    assert layout.motors.names == MOTORS and (layout.n_sensors, layout.n_joints) == (30, 10)
    assert [set(s) for s in layout.motors.sensors] == [
        {i for i, f in enumerate(FINGER_OF_SENSOR) if f == m} for m in MOTORS]
    joints = {g.name: [HAND_JOINT_NAMES[j] for j in g.joints] for g in layout.groups}
    assert joints == {"thumb": ["thumb_q1", "thumb_q2"], "index": ["index_q1"], "middle": ["middle_q1"],
                      "ring": ["ring_q1"], "pinky": ["pinky_q1"]}


def test_a_hand_without_sensors_feels_at_its_fingertips_and_leaves_a_missing_fingers_motor_off(
        tmp_path: Path) -> None:
    """The LEAP hand (four fingers, no touch sensors): the simulation senses at its fingertips, one
    per glove motor, and the pinky motor has no finger; a robot file may name its own mapping, and a
    mapping that names what the hand lacks is an error with the file's line."""
    import yaml
    from robot_files import xarm7_leap

    from bunny.robots.robotfile import RobotFileError

    path = xarm7_leap(tmp_path)
    layout = hand_layout(HapticsDriverConfig(), load_robot(path), "right")
    assert layout.n_sensors == 4 and layout.unfed == ("pinky",)
    assert layout.motors.sensors == ((0,), (1,), (2,), (3,), ())
    assert [len(g.joints) for g in layout.groups] == [4, 4, 4, 4]  # each LEAP finger's four joints
    data = yaml.safe_load(path.read_text())
    data["hands"]["right"]["haptics"] = [{"finger": "pinky", "sensors": ["ring_tip_head"], "joints": ["8", "9"]}]
    path.write_text(yaml.safe_dump(data))
    layout = hand_layout(HapticsDriverConfig(), load_robot(path), "right")
    assert layout.motors.sensors == ((), (), (), (), (3,)) and layout.groups[0].joints == (8, 9)
    data["hands"]["right"]["haptics"][0]["sensors"] = ["pinky_tip"]
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(RobotFileError, match=r"xarm7_leap.yaml:\d+: hands.right.haptics\[0\].sensors\[0\]: "
                                             r"'pinky_tip' is not a touch sensor"):
        load_robot(path)


# ----------------------------------------------------------------------------- calibration
def test_after_calibration_a_drifting_hand_without_contact_stays_within_2_percent() -> None:
    hand = SyntheticHand(seed=3)
    proc = HapticProcessor(ProcessingParams(), default_motor_map(), calibrate(hand))
    worst = 0
    for i in range(1000):  # another 10 s of motion, at other poses than recorded
        t = 100.0 + i * 0.01
        q = SyntheticHand.pose(t, speed=0.8)
        worst = max(worst, int(proc.step(hand.counts(q), q, int(t * 1e9)).max()))
    assert worst <= 0.02 * FULL_SCALE


def test_without_calibration_the_drift_alone_would_drive_the_motors() -> None:
    # The same hand with the baseline of one pose only: the test above is not vacuous.
    hand = SyntheticHand(seed=3)
    rec = CalibrationRecorder(default_groups(), len(HAND_JOINT_NAMES))
    q0 = SyntheticHand.pose(0.0)
    for _ in range(100):
        rec.add(q0, hand.counts(q0))
    proc = HapticProcessor(ProcessingParams(), default_motor_map(), rec.fit())
    worst = 0
    for i in range(500):
        q = SyntheticHand.pose(100 + i * 0.01)
        worst = max(worst, int(proc.step(hand.counts(q), q, int((100 + i * 0.01) * 1e9)).max()))
    assert worst > 0.1 * FULL_SCALE


@pytest.mark.parametrize("sensor, motor", [(5, "index"), (8, "middle"), (14, "ring"), (23, "pinky"), (26, "thumb")])
def test_a_contact_is_detected_and_drives_only_its_fingers_motor(sensor: int, motor: str) -> None:
    hand = SyntheticHand(seed=4)
    proc = HapticProcessor(ProcessingParams(), default_motor_map(), calibrate(hand))
    for i in range(60):
        t = 50 + i * 0.01
        q = SyntheticHand.pose(t, speed=0.5)
        pwm = proc.step(hand.counts(q, {sensor: 600.0}), q, int(t * 1e9))
    expected = math.floor((600 - proc.threshold_counts) * 255 / (1000 - proc.threshold_counts))
    i = MOTORS.index(motor)
    assert abs(int(pwm[i]) - expected) <= 8  # noise and interpolation error of a few counts
    assert all(int(p) <= 0.02 * FULL_SCALE for k, p in enumerate(pwm) if k != i)


def test_calibration_noise_sets_the_threshold() -> None:
    loud = SyntheticHand(seed=5, noise_counts=20.0)
    proc = HapticProcessor(ProcessingParams(threshold_counts=30, threshold_noise_k=4), default_motor_map(),
                           calibrate(loud))
    assert proc.threshold_counts > 60  # ~4 x 20 counts, not the 30-count floor


def test_calibration_persists_and_reloads_to_the_same_baseline(tmp_path: Path) -> None:
    hand = SyntheticHand(seed=6)
    baseline = calibrate(hand)
    baseline.meta["side"] = "left"
    baseline.save(tmp_path / "cal" / "left.json")
    loaded = Baseline.load(tmp_path / "cal" / "left.json")
    for i in range(50):
        q = SyntheticHand.pose(7.3 * i)
        np.testing.assert_allclose(loaded(q), baseline(q))
    np.testing.assert_allclose(loaded.noise_counts, baseline.noise_counts)
    assert loaded.meta == {"side": "left"} and loaded.n_samples == baseline.n_samples


def test_a_damaged_calibration_file_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "bad.json").write_text('{"version": 1, "groups": "nope"}')
    with pytest.raises(CalibrationError, match=r"bad\.json"):
        Baseline.load(tmp_path / "bad.json")


def test_calibration_refuses_too_few_samples_and_nan() -> None:
    rec = CalibrationRecorder(default_groups(), len(HAND_JOINT_NAMES))
    with pytest.raises(CalibrationError, match="NaN"):
        rec.add(np.full(10, np.nan), np.zeros(30))
    rec.add(np.zeros(10), np.zeros(30))
    with pytest.raises(CalibrationError, match="1 no-contact samples"):
        rec.fit(min_samples=20)


def test_the_baseline_holds_its_edge_values_beyond_the_calibrated_range() -> None:
    hand = SyntheticHand(seed=7)
    baseline = calibrate(hand)
    lo, _ = baseline.range_rad("index")
    q = SyntheticHand.pose(0.0)
    q[J["index_q1"]] = lo[0] - 0.5
    at_edge = q.copy()
    at_edge[J["index_q1"]] = lo[0] - 0.01
    np.testing.assert_allclose(baseline(q)[:6], baseline(at_edge)[:6])


def test_processor_outputs_zeros_until_calibrated() -> None:
    proc = HapticProcessor(ProcessingParams(), default_motor_map())
    assert proc.step(np.full(30, 4000, np.uint16), np.zeros(10), 0).tolist() == [0] * 5


# ----------------------------------------------------------------------------- protocol
def test_crc8_is_crc8_smbus() -> None:
    assert crc8(b"123456789") == 0xF4  # the catalogued check value of CRC-8/SMBUS
    assert crc8(b"") == 0


def test_set_pwm_frame_layout() -> None:
    frame = encode_set_pwm(np.array([10, 0, 255, 128, 1], np.uint8), seq=7)
    assert frame[:6] == bytes([0xA5, 0x5A, 1, TYPE_SET_PWM, 5, 7])
    assert frame[6:11] == bytes([10, 0, 255, 128, 1])
    assert frame[11] == crc8(frame[2:11]) and len(frame) == 12


@pytest.mark.parametrize("pwm", [[256], [-1], [1.5], [], list(range(17))])
def test_bad_duties_are_refused(pwm: list[float]) -> None:
    with pytest.raises(GloveProtocolError):
        encode_set_pwm(np.array(pwm), seq=0)


def test_decoder_finds_frames_in_garbage_and_rejects_corruption() -> None:
    good = encode_set_pwm([1, 2, 3, 4, 5], seq=1)
    corrupt = bytearray(encode_set_pwm([9, 9, 9, 9, 9], seq=2))
    corrupt[7] ^= 0x01
    status = BoardStatus(seq=3, motors=5, watchdog_fed=True, frames_ok=300, frames_bad=2, watchdog_trips=1)
    stream = b"\x00\xa5\xff" + good + bytes(corrupt) + b"\xa5" + encode_status(status) + good[:5]
    dec = FrameDecoder()
    frames = []
    for i in range(0, len(stream), 3):  # any chunking
        frames += dec.feed(stream[i:i + 3])
    assert [f.seq for f in frames] == [1, 3]
    assert BoardStatus.from_frame(frames[1]) == status
    assert dec.bad == 1
    assert dec.feed(good[5:]) and dec.bad == 1  # the partial frame completes


# ----------------------------------------------------------------------------- serial link
class PtyPort:
    """A pseudo-terminal standing in for the board's USB serial port, that can be unplugged."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        if self.link.is_symlink():
            self.link.unlink()
        self.link.symlink_to(os.ttyname(self.slave))

    def unplug(self) -> None:
        self.link.unlink()
        os.close(self.master)
        os.close(self.slave)

    def read(self, at_least: int = 1, timeout_s: float = 2.0) -> bytes:
        """What the host wrote (the kernel moves pty data asynchronously: poll until it is there)."""
        data, deadline = b"", time.monotonic() + timeout_s
        while len(data) < at_least and time.monotonic() < deadline:
            try:
                data += os.read(self.master, 4096)
            except BlockingIOError:
                time.sleep(0.005)
        return data


def test_serial_link_writes_frames_reads_status_and_survives_unplugging(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "ttyGLOVE")
    link = SerialLink(str(port.link), reconnect_s=0.05)
    frame = encode_set_pwm([1, 2, 3, 4, 5], seq=1)
    assert link.send(frame) and link.connected
    os.write(port.master, encode_status(BoardStatus(0, 5, True, 1, 0, 0)))
    time.sleep(0.05)
    assert link.send(frame)
    assert port.read(at_least=2 * len(frame)) == frame * 2
    assert link.status is not None and link.status.frames_ok == 1

    port.unplug()
    deadline = time.monotonic() + 2
    while link.connected and time.monotonic() < deadline:
        link.send(frame)  # a write to a vanished pty fails: the link notices
        time.sleep(0.01)
    assert not link.connected and link.disconnects == 1
    assert not link.send(frame)  # no port: dropped, no exception
    port.plug()
    deadline = time.monotonic() + 2
    while not link.send(frame):
        assert time.monotonic() < deadline, "did not reconnect"
        time.sleep(0.01)
    assert link.connects == 2
    port.read(at_least=1 << 20, timeout_s=0.1)  # drain the frames sent while reconnecting
    link.close(final_frame=encode_set_pwm([0] * 5, seq=2))
    assert port.read(at_least=12).endswith(encode_set_pwm([0] * 5, seq=2))


def test_serial_link_to_a_port_that_never_existed_keeps_retrying_quietly(tmp_path: Path) -> None:
    link = SerialLink(str(tmp_path / "nothing"), reconnect_s=0.01)
    for _ in range(5):
        assert not link.send(b"x")
        time.sleep(0.012)
    assert link.open_failures >= 3 and not link.connected


# ----------------------------------------------------------------------------- the service
class RobotStub:
    """Publishes what robot-driver would: JointState and TactileFrame at 100 Hz, from SyntheticHand."""

    def __init__(self, router: InProcessRouter, side: str = "right", seed: int = 11) -> None:
        self.bus = router.client("robot-stub")
        self.side = side
        self.hand = SyntheticHand(seed=seed)
        self.contact: dict[int, float] = {}
        self.running = True
        self.paused = False
        self._joints = self.bus.publisher(keys.JOINT_STATE(side=side))
        self._tactile = self.bus.publisher(keys.TACTILE(side=side))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq, t0 = 0, time.monotonic()
        z7 = np.zeros(7)
        while self.running:
            if not self.paused:
                t = time.monotonic() - t0
                q = SyntheticHand.pose(t)
                now = time.time_ns()
                self._joints.put(JointState(side=self.side, stamp_ns=now, seq=seq, arm_q_rad=z7, arm_dq_rad_s=z7,
                                            arm_effort_nm=z7, hand_q_rad=q, hand_dq_rad_s=np.zeros(10),
                                            hand_effort=np.zeros(10)))
                self._tactile.put(TactileFrame(side=self.side, stamp_ns=now, seq=seq,
                                               fsr_counts=self.hand.counts(q, self.contact)))
                seq += 1
            time.sleep(0.01)

    def stop(self) -> None:
        self.running = False
        self._thread.join(2)


def driver_config(router: InProcessRouter, tmp_path: Path, **over: object) -> HapticsDriverConfig:
    base = {"bus": router.client_config().model_dump(), "instance": "t", "sides": ["right"],
            "calibration": {"directory": str(tmp_path / "cal"), "duration_s": 3.0, "min_samples": 50},
            "stats_period_s": 0.2}
    base.update(over)
    return HapticsDriverConfig.model_validate(base)


def collect(bus, side: str = "right") -> list[HapticCommand]:  # type: ignore[no-untyped-def]
    got: list[HapticCommand] = []
    bus.subscribe(keys.HAPTIC_COMMAND(side=side), lambda r: got.append(r.msg))
    return got


def test_service_calibrates_at_start_then_maps_a_contact_to_its_motor(router: InProcessRouter, tmp_path: Path) -> None:
    watcher = router.client("watcher")
    got = collect(watcher)
    robot = RobotStub(router)
    try:
        with ServiceThread(HapticsDriver, driver_config(router, tmp_path)) as svc:
            hand = svc.service.hands["right"]
            wait_for(lambda: svc.service.counters.get("calibration/done/right") == 1, 8, "calibration")
            assert hand.processor.baseline is not None and (tmp_path / "cal" / "right.json").exists()
            n = len(got)
            time.sleep(0.5)
            idle = [c.pwm.max() for c in got[n:]]
            assert len(idle) >= 30 and max(idle) <= 0.02 * FULL_SCALE, idle  # no contact: nothing
            robot.contact = {10: 700.0}  # middle fingertip
            wait_for(lambda: got and got[-1].pwm[2] > 100, 3, "middle motor")
            last = got[-1]
            assert last.pwm[[0, 1, 3, 4]].max() <= 0.02 * FULL_SCALE and last.source_seq >= 0, last
    finally:
        robot.stop()
    assert got[-1].pwm.tolist() == [0] * 5  # zeros on shutdown


def test_service_turns_motors_off_when_tactile_input_goes_stale(router: InProcessRouter, tmp_path: Path) -> None:
    watcher = router.client("watcher")
    got = collect(watcher)
    robot = RobotStub(router)
    try:
        with ServiceThread(HapticsDriver, driver_config(router, tmp_path)) as svc:
            wait_for(lambda: svc.service.hands["right"].processor.baseline is not None, 8, "calibration")
            robot.contact = {3: 900.0}
            wait_for(lambda: got and got[-1].pwm[1] > 100, 3, "index motor")
            robot.paused = True
            t0 = time.monotonic()
            wait_for(lambda: got[-1].pwm.max() == 0, 2, "motors off")
            assert time.monotonic() - t0 < 0.5  # stale_after_s = 0.1, plus bus latency
            assert svc.service.counters.get("stale/tactile/right") == 1
    finally:
        robot.stop()


def test_calibrate_request_redoes_calibration_and_rejects_unknown_sides(
        router: InProcessRouter, tmp_path: Path) -> None:
    robot = RobotStub(router)
    client = router.client("operator")
    try:
        with ServiceThread(HapticsDriver, driver_config(router, tmp_path, calibration={
                "directory": str(tmp_path / "cal"), "duration_s": 0.5, "min_samples": 20})) as svc:
            hand = svc.service.hands["right"]
            wait_for(lambda: hand.processor.baseline is not None, 10, "first calibration")
            first = hand.processor.baseline
            reply = client.request(keys.CALIBRATE_RPC, CalibrateRequest(side="right"))
            assert reply.ok and "right" in reply.detail
            assert svc.service.gauges()["calibrating/right"] == 1.0
            wait_for(lambda: hand.processor.baseline is not first, 10, "second calibration")
            reply = client.request(keys.CALIBRATE_RPC, CalibrateRequest(side="left"))
            assert not reply.ok and "left" in reply.detail
            assert svc.service.counters.get("calibration/done/right") == 2
    finally:
        robot.stop()


def test_service_can_start_from_the_saved_calibration(router: InProcessRouter, tmp_path: Path) -> None:
    baseline = calibrate(SyntheticHand(seed=11))
    baseline.save(tmp_path / "cal" / "right.json")
    cfg = driver_config(router, tmp_path, calibration={"directory": str(tmp_path / "cal"), "on_start": "load"})
    with ServiceThread(HapticsDriver, cfg) as svc:
        hand = svc.service.hands["right"]
        assert hand.recorder is None and hand.processor.baseline is not None


def test_config_rejects_a_rate_below_100_hz_and_bad_sensor_indices() -> None:
    with pytest.raises(ConfigError, match="greater than or equal to 100"):
        load_config(HapticsDriverConfig, environ={}, overrides=["rate_hz=50"])
    bad = load_config(HapticsDriverConfig, environ={}, overrides=["motors=[{name: x, sensors: [30]}]"])
    with pytest.raises(ConfigError, match=r"0\.\.29"):  # checked against the robot's hand at start
        hand_layout(bad, load_robot(DEFAULT_ROBOT), "right")
    bad = load_config(HapticsDriverConfig, environ={}, overrides=[
        "calibration.groups=[{name: g, joints: [index_q7], sensors: [0]}]"])
    with pytest.raises(ConfigError, match="unknown joints"):
        hand_layout(bad, load_robot(DEFAULT_ROBOT), "right")


def test_service_subprocess_publishes_commands_and_exits_cleanly_on_sigterm(
        router: InProcessRouter, tmp_path: Path) -> None:
    watcher = router.client("watcher")
    got = collect(watcher, "left")
    args = ["haptics-driver", "--connect", router.endpoint, "--set", "sides=[left]",
            "--set", f"calibration.directory={tmp_path}"]
    with ServiceProcess(args) as proc:
        wait_for(lambda: len(got) >= 10, 15, "haptic commands")
        assert all(c.pwm.tolist() == [0] * 5 for c in got)  # no robot: calibrating, nothing driven
        code, seconds = proc.terminate()
    assert code == 0 and seconds < 2.0
