"""robot-driver hardware backends without hardware: the Ability Hand backend against a fake
hand on a pseudo-terminal that speaks the byte-level protocol (the real serial code runs), and
the xArm backend at the SDK's API boundary (its TCP protocol is proprietary) with a fake
``XArmAPI`` whose method signatures are checked against the installed SDK."""

from __future__ import annotations

import inspect
import os
import time

import numpy as np
import pytest

from bunny_services.robot_driver.config import RobotDriverConfig
from bunny_services.robot_driver.drivers import ability_protocol as proto
from bunny_services.robot_driver.drivers.ability_hand import AbilityHand
from bunny_services.robot_driver.drivers.base import DriverError, SideTargets, backend_names
from bunny_services.robot_driver.drivers.fake_ability_hand import FakeAbilityHand
from bunny_services.robot_driver.drivers.hardware import HardwareDriver, model_limits
from bunny_services.robot_driver.drivers.xarm import XArm


# ---------------------------------------------------------------------------- fake xArm SDK
class FakeXArmAPI:
    """The subset of xarm.wrapper.XArmAPI the backend uses, with the SDK's signatures."""

    def __init__(self, port=None, is_radian=False, do_not_open=False, **kwargs):  # type: ignore[no-untyped-def]
        self.ip, self.is_radian = port, is_radian
        self.mode, self.state, self.enabled = 0, 4, False
        self.q = np.array([0.0, -0.5, 0.0, 0.8, 0.0, 1.2, 0.0])
        self.sent: list[np.ndarray] = []
        self.calls: list[str] = []
        self._connected = not do_not_open

    @property
    def connected(self):  # type: ignore[no-untyped-def]
        return self._connected

    def clean_error(self):  # type: ignore[no-untyped-def]
        self.calls.append("clean_error")
        return 0

    def clean_warn(self):  # type: ignore[no-untyped-def]
        return 0

    def motion_enable(self, enable=True, servo_id=None):  # type: ignore[no-untyped-def]
        self.enabled = enable
        return 0

    def set_mode(self, mode=0, detection_param=0):  # type: ignore[no-untyped-def]
        self.mode = mode
        return 0

    def set_state(self, state=0):  # type: ignore[no-untyped-def]
        self.state = state
        return 0

    def set_servo_angle_j(self, angles, speed=None, mvacc=None, mvtime=None, is_radian=None, **kwargs):  # type: ignore[no-untyped-def]
        if not (self.enabled and self.mode == 1 and self.state == 0 and is_radian):
            return 9  # the SDK's "not ready" kind of code
        self.sent.append(np.array(angles))
        self.q = np.array(angles)
        return 0

    def get_joint_states(self, is_radian=None, num=3):  # type: ignore[no-untyped-def]
        return 0, [list(self.q), [0.0] * 7, [0.1] * 7]

    def emergency_stop(self):  # type: ignore[no-untyped-def]
        self.calls.append("emergency_stop")
        self.state = 4

    def disconnect(self):  # type: ignore[no-untyped-def]
        self._connected = False


@pytest.mark.parametrize("name", ["__init__", "clean_error", "clean_warn", "motion_enable", "set_mode",
                                  "set_state", "set_servo_angle_j", "get_joint_states", "emergency_stop",
                                  "disconnect"])
def test_the_fake_xarm_api_has_the_installed_sdks_signatures(name: str) -> None:
    sdk = pytest.importorskip("xarm.wrapper")
    real = inspect.signature(getattr(sdk.XArmAPI, name))
    fake = inspect.signature(getattr(FakeXArmAPI, name))
    assert list(real.parameters) == list(fake.parameters)
    assert isinstance(inspect.getattr_static(sdk.XArmAPI, "connected"), property)


def test_xarm_backend_enters_servo_mode_and_enforces_limits_and_speed_itself() -> None:
    lim = model_limits(RobotDriverConfig()).arm
    api = FakeXArmAPI("10.0.0.1", is_radian=True)
    arm = XArm("10.0.0.1", lim, 0.005, make_api=lambda ip: api)
    arm.connect()
    assert (api.mode, api.state, api.enabled) == (1, 0, True)
    start = api.q.copy()
    arm.send(start + 1.0)  # far beyond one tick at the cap
    assert np.allclose(api.sent[-1] - start, lim.v_max_rad_s * 0.005, atol=1e-6)
    arm.send(np.full(7, 100.0))
    assert np.all(api.sent[-1] <= lim.upper_rad) and arm.clamped == 2
    arm.stop()
    assert "emergency_stop" in api.calls
    assert arm.send(start) is None and arm.errors == 1  # refused by the stopped arm, counted
    arm.release()
    arm.send(api.q)
    assert arm.errors == 1
    arm.disconnect()


def test_the_xarm_backend_never_sends_a_non_finite_angle_and_never_releases_from_a_nan_reading() -> None:
    lim = model_limits(RobotDriverConfig()).arm
    api = FakeXArmAPI("10.0.0.1", is_radian=True)
    arm = XArm("10.0.0.1", lim, 0.005, make_api=lambda ip: api)
    arm.connect()
    arm.send(api.q)
    n = len(api.sent)
    arm.send(np.full(7, np.nan))  # np.clip keeps NaN: it reached set_servo_angle_j before
    assert len(api.sent) == n and arm.errors == 1
    arm.stop()
    api.q = np.full(7, np.nan)  # the arm reports garbage
    with pytest.raises(DriverError, match="not finite"):
        arm.release()
    assert all(np.all(np.isfinite(q)) for q in api.sent)


def test_a_non_finite_hand_target_is_counted_not_fatal() -> None:
    """A AbilityProtocolError raised before the exchange's try killed the control loop."""
    sent: list[bytes] = []

    class Port:
        def reset_input_buffer(self) -> None:
            pass

        def write(self, data: bytes) -> int:
            sent.append(data)
            return len(data)

        def read(self, n: int) -> bytes:
            return b""

        def close(self) -> None:
            pass

    hand = AbilityHand("p", open_serial=lambda port, baud: Port(), reply_timeout_s=0.01)
    hand.connect()
    assert hand.exchange(np.array([0.1, 0.1, np.nan, 0.1, 0.1, -0.1])) is None
    assert hand.counts["bad_commands"] == 1 and not sent


def test_an_unreachable_xarm_is_a_clear_driver_error() -> None:
    lim = model_limits(RobotDriverConfig()).arm
    arm = XArm("10.9.9.9", lim, 0.005, make_api=lambda ip: FakeXArmAPI(ip, do_not_open=True))
    with pytest.raises(DriverError, match=r"10\.9\.9\.9"):
        arm.connect()


# ---------------------------------------------------------------------------- the hand on a pty
def test_the_hand_backend_talks_to_a_fake_hand_over_a_pseudo_terminal(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with FakeAbilityHand(tmp_path / "hand") as fake:
        fake.fsr_counts = np.array([(i * 137) % 4096 for i in range(30)], dtype=np.uint16)
        hand = AbilityHand(str(tmp_path / "hand"), reply_timeout_s=0.2)
        hand.connect()
        target = np.radians([30.0, 40.0, 50.0, 60.0, 20.0, -70.0])
        reply = None
        for _ in range(30):
            reply = hand.exchange(target)
            time.sleep(0.005)
        assert reply is not None and hand.counts["replies"] == 30
        assert np.allclose(fake.last_command_deg, np.degrees(target), atol=0.01)  # scaling survived the wire
        assert np.allclose(reply.q_deg, np.degrees(target), atol=0.5)  # the fake moved there
        assert np.array_equal(reply.fsr_counts, fake.fsr_counts)  # 12-bit packing survived
        hand.close()


def test_stuffed_bytes_and_corrupt_frames_on_the_real_serial_path(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with FakeAbilityHand(tmp_path / "hand") as fake:
        # 0x7E and 0x7D inside the payload: 126 counts = 0x007E, and FSR values with those bytes
        fake.fsr_counts = np.array([0x7E, 0x7D, 0xD7E, 0x7DE] * 7 + [0x7E7, 0x7D7], dtype=np.uint16)
        hand = AbilityHand(str(tmp_path / "hand"), reply_timeout_s=0.2)
        hand.connect()
        q = np.radians(np.array([126, 125, 0, 0, 0, 0]) * 150 / 32767)  # int16 0x007E / 0x007D on the wire
        reply = hand.exchange(q)
        assert reply is not None and np.array_equal(reply.fsr_counts, fake.fsr_counts)
        assert np.array_equal(np.round(fake.last_command_deg * 32767 / 150), [126, 125, 0, 0, 0, 0])
        # a frame with a bad checksum is dropped by the fake; the good one after it is answered
        bad = bytearray(proto.encode_position_command(np.zeros(6)))
        bad[-1] ^= 0x01
        hand._ser.write(proto.stuff(bytes(bad)))
        assert hand.exchange(np.zeros(6)) is not None
        deadline = time.monotonic() + 2
        while fake.bad_frames == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fake.bad_frames == 1
        hand.close()


def test_a_garbled_reply_is_counted_and_skipped_not_fatal() -> None:
    r, w = os.pipe()

    class Loopback:  # the host's own port: what it reads is what we put there
        def __init__(self) -> None:
            self.rx = bytearray()

        def reset_input_buffer(self) -> None:
            pass

        def write(self, data: bytes) -> int:
            good = proto.encode_reply(proto.HandReply(np.zeros(6), np.zeros(6), np.zeros(30, np.uint16), 0))
            self.rx += proto.stuff(good[:-1] + bytes([good[-1] ^ 0xFF])) + proto.stuff(good)
            return len(data)

        def read(self, n: int) -> bytes:
            out, self.rx = bytes(self.rx[:n]), self.rx[n:]
            return out

        def close(self) -> None:
            pass

    os.close(r)
    os.close(w)
    hand = AbilityHand("loop", open_serial=lambda port, baud: Loopback())
    hand.connect()
    assert hand.exchange(np.zeros(6)) is not None
    assert hand.counts["bad_frames"] == 1 and hand.counts["replies"] == 1


def test_the_hand_backend_survives_an_unplug_and_reconnects(tmp_path) -> None:  # type: ignore[no-untyped-def]
    fake = FakeAbilityHand(tmp_path / "hand").start()
    try:
        hand = AbilityHand(str(tmp_path / "hand"), reply_timeout_s=0.1, reconnect_period_s=0.05)
        hand.connect()
        assert hand.exchange(np.zeros(6)) is not None
        fake.unplug()
        results = [hand.exchange(np.zeros(6)) for _ in range(3)]
        assert results == [None, None, None] and not hand.connected and hand.counts["io_errors"] >= 1
        fake.start()  # plugged back in (a new pty behind the same path)
        deadline = time.monotonic() + 3
        reply = None
        while reply is None and time.monotonic() < deadline:
            reply = hand.exchange(np.radians([10.0, 0, 0, 0, 0, 0]))
            time.sleep(0.01)
        assert reply is not None and hand.counts["reconnects"] >= 1
        hand.close()
    finally:
        fake.stop()


# ---------------------------------------------------------------------------- both together
def test_hardware_driver_streams_arm_and_hand_and_reports_touch(tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert {"mujoco", "hardware"} <= set(backend_names())
    fakes = {s: FakeAbilityHand(tmp_path / f"hand_{s}").start() for s in ("left", "right")}
    apis: dict[str, FakeXArmAPI] = {}

    def make_api(ip: str) -> FakeXArmAPI:
        apis[ip] = FakeXArmAPI(ip, is_radian=True)
        return apis[ip]

    try:
        cfg = RobotDriverConfig(backend="hardware",
                                hand={"port": {s: str(tmp_path / f"hand_{s}") for s in ("left", "right")},
                                      "reply_timeout_s": 0.2})
        drv = HardwareDriver(cfg, make_xarm_api=make_api)
        drv.connect()
        fakes["right"].fsr_counts[[3, 29]] = [1200, 4095]
        state = drv.read_state()
        q0 = state["right"].arm_q_rad
        for _ in range(5):
            drv.apply({s: SideTargets(q0, np.radians([20.0, 0, 0, 0, 0, -10.0])) for s in ("left", "right")})
        state = drv.read_state()
        assert state["right"].fsr_counts is not None and state["right"].fsr_counts[29] == 4095
        assert state["right"].hand_q_rad.shape == (10,) and state["right"].hand_ok
        assert len(apis[cfg.xarm.ip["left"]].sent) == 5
        assert drv.read_state()["right"].fsr_counts is None  # no new reading since the last read
        drv.stop()
        assert all("emergency_stop" in a.calls for a in apis.values())
        drv.disconnect()
    finally:
        for f in fakes.values():
            f.stop()


# ---------------------------------------------------------------------------- a robot file's devices
def test_the_hardware_backend_drives_the_devices_a_robot_file_names_an_xarm_with_leap_hands(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from robot_files import xarm7_leap

    from bunny_services.robot_driver.drivers.fake_dynamixel import FakeDynamixelBus

    robot = xarm7_leap(tmp_path)  # arm.hardware: xarm, hands.*.hardware: leap-dynamixel
    buses = {s: FakeDynamixelBus(tmp_path / f"leap_{s}", range(16)).start() for s in ("left", "right")}
    apis: dict[str, FakeXArmAPI] = {}

    def make_api(ip: str) -> FakeXArmAPI:
        apis[ip] = FakeXArmAPI(ip, is_radian=True)
        return apis[ip]

    try:
        cfg = RobotDriverConfig(backend="hardware", robot=str(robot),
                                leap={"port": {s: str(tmp_path / f"leap_{s}") for s in ("left", "right")}})
        drv = HardwareDriver(cfg, make_xarm_api=make_api)
        drv.connect()
        q_hand = np.linspace(0.0, 0.6, 16)
        q_arm = drv.read_state()["right"].arm_q_rad
        for _ in range(50):
            drv.apply({s: SideTargets(q_arm, q_hand) for s in ("left", "right")})
            time.sleep(0.005)
        ticks = np.rint((q_hand + np.pi) * 4096 / (2 * np.pi))
        np.testing.assert_array_equal([buses["right"].goal_ticks(i) for i in range(16)], ticks)
        state = drv.read_state()["right"]
        assert state.hand_ok and state.fsr_counts is None  # the LEAP hand has no touch sensors
        assert state.hand_q_rad.shape == (16,)
        np.testing.assert_allclose(state.hand_active_q_rad, q_hand, atol=0.01)
        assert len(apis[cfg.xarm.ip["left"]].sent) == 50
        drv.stop()  # the arms e-stop, the hands hold where they are
        assert all("emergency_stop" in a.calls for a in apis.values())
        held = [buses["left"].present_ticks(i) for i in range(16)]
        assert abs(np.array([buses["left"].goal_ticks(i) for i in range(16)]) - held).max() <= 2
        drv.disconnect()
        deadline = time.monotonic() + 1.0  # torque off at the end (a sync write: the fake applies it a moment later)
        while any(buses["right"].table(i)[64] != 0 for i in range(16)) and time.monotonic() < deadline:
            time.sleep(0.005)
        assert all(buses["right"].table(i)[64] == 0 for i in range(16))
    finally:
        for b in buses.values():
            b.stop()


def test_a_robot_file_must_name_hardware_its_backend_can_drive(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import yaml
    from robot_files import xarm7_leap

    spec = yaml.safe_load(xarm7_leap(tmp_path).read_text())
    for hand in spec["hands"].values():
        del hand["hardware"]
    (tmp_path / "no_hands.yaml").write_text(yaml.safe_dump(spec | {"name": "no-hands"}))
    with pytest.raises(DriverError, match=r"no hardware backend for its left hand: set hands.left.hardware"):
        HardwareDriver(RobotDriverConfig(backend="hardware", robot=str(tmp_path / "no_hands.yaml")))
    spec["arm"]["hardware"] = "ur-rtde"
    (tmp_path / "ur_xarm.yaml").write_text(yaml.safe_dump(spec | {"name": "ur-xarm"}))
    with pytest.raises(DriverError, match="has 7 joints; its hardware ur-rtde drives 6-joint arms"):
        HardwareDriver(RobotDriverConfig(backend="hardware", robot=str(tmp_path / "ur_xarm.yaml")))
