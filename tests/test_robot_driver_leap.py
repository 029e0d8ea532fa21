"""The LEAP hand backend against a fake Dynamixel bus on a pty, through the real dynamixel_sdk:
what reaches each motor's control table, what comes back, and how the hand survives an unplug."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from bunny_services.robot_driver.drivers import fake_dynamixel as fk
from bunny_services.robot_driver.drivers.base import DriverError
from bunny_services.robot_driver.drivers.fake_dynamixel import FakeDynamixelBus
from bunny_services.robot_driver.drivers.leap_hand import COMM_FAILURES_BEFORE_RESET, HandReading, LeapHand

IDS = range(16)
TICK_RAD = 2 * math.pi / 4096
POSE_RAD = np.linspace(-0.6, 1.2, 16)  # within one turn around the URDF zero


def expected_ticks(q_rad: np.ndarray) -> np.ndarray:
    """The LEAP convention, independently of the driver: motor = URDF + pi, 4096 ticks a turn."""
    return np.clip(np.rint((q_rad + np.pi) * 4096 / (2 * np.pi)), 0, 4095).astype(int)


def wait_for(predicate: Callable[[], bool], timeout_s: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def read_until(hand: LeapHand, predicate: Callable[[HandReading], bool], timeout_s: float = 1.0) -> HandReading:
    reading = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        reading = hand.read()
        if reading is not None and predicate(reading):
            return reading
        time.sleep(0.002)
    raise AssertionError(f"no such reading within {timeout_s} s; last {reading}, counts {hand.counts}")


@pytest.fixture
def path(tmp_path: Path) -> Path:
    return tmp_path / "ttyLEAP"


@pytest.fixture
def bus(path: Path) -> Iterator[FakeDynamixelBus]:
    with FakeDynamixelBus(path, IDS) as fake:
        yield fake


@pytest.fixture
def hand(bus: FakeDynamixelBus, path: Path) -> Iterator[LeapHand]:
    h = LeapHand(str(path), reconnect_period_s=0.05)
    h.connect()
    yield h
    h.close()


def sdk_port(path: Path) -> tuple[Any, Any]:
    port = PortHandler(str(path))
    assert port.openPort() and port.setBaudRate(4_000_000)
    return port, PacketHandler(2.0)


# ---------------------------------------------------------------------------- connect
def test_connect_sets_current_based_position_mode_gains_and_current_limit_and_enables_torque(
        bus: FakeDynamixelBus, path: Path) -> None:
    hand = LeapHand(str(path), current_limit_ma=300, kp=700, kd=150)
    hand.connect()
    for i in IDS:
        assert bus.value(i, 11, 1) == 5  # current-based position control
        assert bus.value(i, 38, 2) == 300 and bus.value(i, 102, 2) == 300  # current limit, goal current (mA)
        assert (bus.value(i, 84, 2), bus.value(i, 82, 2), bus.value(i, 80, 2)) == (700, 0, 150)  # P, I, D
        assert bus.value(i, 64, 1) == 1  # torque on
    assert hand.connected and hand.last is not None
    hand.close()  # a sync write has no reply: the fake applies it a moment later
    assert wait_for(lambda: all(bus.value(i, 64, 1) == 0 for i in IDS))  # close lets go


def test_connect_holds_the_hand_where_it_is_and_reads_it(bus: FakeDynamixelBus, path: Path) -> None:
    here = [2048 + 37 * i - 300 for i in IDS]
    for i in IDS:
        bus.set_present_ticks(i, here[i])
    hand = LeapHand(str(path))
    hand.connect()
    assert [bus.goal_ticks(i) for i in IDS] == here  # nothing jumps when torque comes on
    assert hand.last is not None
    assert np.allclose(hand.last.q_rad, np.array(here) * TICK_RAD - np.pi)
    hand.close()


def test_a_missing_motor_at_connect_is_a_clear_error_naming_it_and_the_port(path: Path) -> None:
    with FakeDynamixelBus(path, IDS, absent_ids={3, 11}):
        hand = LeapHand(str(path))
        with pytest.raises(DriverError, match=r"motor id\(s\) \[3, 11\] do not answer") as info:
            hand.connect()
        assert str(path) in str(info.value) and not hand.connected


def test_a_port_that_does_not_exist_is_a_driver_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(DriverError, match="nowhere"):
        LeapHand(str(tmp_path / "nowhere")).connect()


# ---------------------------------------------------------------------------- a control tick
def test_a_sent_pose_reaches_every_motor_as_goal_ticks_and_the_read_back_converges_to_it(
        bus: FakeDynamixelBus, hand: LeapHand) -> None:
    assert hand.send(POSE_RAD)
    assert wait_for(lambda: [bus.goal_ticks(i) for i in IDS] == list(expected_ticks(POSE_RAD)))
    reading = read_until(hand, lambda r: bool(np.abs(r.q_rad - POSE_RAD).max() <= TICK_RAD))
    assert reading.q_rad.shape == reading.dq_rad_s.shape == reading.current_a.shape == (16,)
    assert hand.last is reading and hand.counts["writes"] == 1


def test_ids_map_joints_to_motors_in_order(path: Path) -> None:
    ids = [15 - i for i in IDS]  # joint 0 on motor 15, ...
    with FakeDynamixelBus(path, IDS) as bus:
        hand = LeapHand(str(path), ids=ids)
        hand.connect()
        hand.send(POSE_RAD)
        assert wait_for(lambda: [bus.goal_ticks(m) for m in ids] == list(expected_ticks(POSE_RAD)))
        hand.close()


def test_while_moving_velocity_and_current_point_at_the_goal(path: Path) -> None:
    with FakeDynamixelBus(path, IDS, tau_s=0.3) as bus:
        hand = LeapHand(str(path), current_limit_ma=350)
        hand.connect()
        target = np.where(np.arange(16) % 2 == 0, 0.8, -0.8)
        hand.send(target)
        reading = read_until(hand, lambda r: bool(np.all(np.abs(r.dq_rad_s) > 0.05)), timeout_s=0.5)
        assert np.all(np.sign(reading.dq_rad_s) == np.sign(target))  # rad/s from 0.229 rpm units, signed
        assert np.all(np.sign(reading.current_a) == np.sign(target))  # A from mA, signed
        assert np.all(np.abs(reading.current_a) <= 0.350 + 1e-9)  # within the goal current
        assert bus.value(0, 128, 4, signed=True) > 0 > bus.value(1, 128, 4, signed=True)
        hand.close()


def test_a_non_finite_target_sends_nothing_and_is_counted(bus: FakeDynamixelBus, hand: LeapHand) -> None:
    hand.send(POSE_RAD)
    assert wait_for(lambda: bus.goal_ticks(15) == expected_ticks(POSE_RAD)[15])
    before, goals = bus.packets, [bus.goal_ticks(i) for i in IDS]
    bad = POSE_RAD.copy()
    bad[4] = np.nan
    assert hand.send(bad) is False and hand.send(np.full(16, np.inf)) is False
    assert hand.send(np.zeros(15)) is False  # the wrong number of joints, too
    time.sleep(0.02)
    assert bus.packets == before and [bus.goal_ticks(i) for i in IDS] == goals
    assert hand.counts["bad_commands"] == 3 and hand.connected  # the loop goes on


def test_targets_beyond_one_turn_are_clipped_to_ticks_0_to_4095(bus: FakeDynamixelBus, hand: LeapHand) -> None:
    q = POSE_RAD.copy()
    q[0], q[1], q[2], q[3] = -4.0, 4.0, -np.pi - 0.1, np.pi + 0.1
    assert hand.send(q)
    assert wait_for(lambda: [bus.goal_ticks(i) for i in range(4)] == [0, 4095, 0, 4095])
    assert [bus.goal_ticks(i) for i in range(4, 16)] == list(expected_ticks(POSE_RAD)[4:])
    assert hand.counts["clipped_commands"] == 1


def test_one_read_is_one_sync_read_packet_and_one_send_one_sync_write(bus: FakeDynamixelBus, hand: LeapHand) -> None:
    before = bus.packets
    for k in range(5):
        assert hand.read() is not None
        assert bus.packets == before + k + 1 and bus.instructions[-1] == fk.SYNC_READ
    before = bus.packets
    assert hand.send(POSE_RAD)
    assert wait_for(lambda: bus.packets == before + 1)
    time.sleep(0.01)
    assert bus.packets == before + 1 and bus.instructions[-1] == fk.SYNC_WRITE


def test_stop_holds_where_the_hand_is(path: Path) -> None:
    with FakeDynamixelBus(path, IDS, tau_s=0.5) as bus:
        hand = LeapHand(str(path))
        hand.connect()
        hand.send(np.full(16, 1.0))
        read_until(hand, lambda r: bool(np.all(r.q_rad > 0.1)), timeout_s=1.0)
        assert hand.stop()
        held = hand.last
        assert held is not None
        assert wait_for(lambda: [bus.goal_ticks(i) for i in IDS] == list(expected_ticks(held.q_rad)))
        assert np.all(expected_ticks(held.q_rad) < expected_ticks(np.full(16, 1.0)))  # not the far target
        hand.close()


# ---------------------------------------------------------------------------- failures
def test_an_unplug_is_counted_and_after_replug_the_hand_reconnects_re_enables_torque_and_follows(
        bus: FakeDynamixelBus, hand: LeapHand) -> None:
    assert hand.send(POSE_RAD) and hand.read() is not None
    bus.unplug()
    assert hand.read() is None and hand.counts["io_errors"] >= 1 and not hand.connected
    assert hand.send(POSE_RAD) is False and hand.read() is None  # nothing while unplugged
    bus.power_cycle()  # the motors lost power too: torque off, RAM defaults
    assert all(bus.value(i, 64, 1) == 0 for i in IDS)
    bus.start()  # plugged back in: a new pty behind the same path
    read_until(hand, lambda r: True, timeout_s=1.0)
    assert hand.counts["reconnects"] == 1 and hand.connected
    assert all(bus.value(i, 64, 1) == 1 and bus.value(i, 11, 1) == 5 and bus.value(i, 84, 2) == 600 for i in IDS)
    target = -POSE_RAD
    assert hand.send(target)
    read_until(hand, lambda r: bool(np.abs(r.q_rad - target).max() <= TICK_RAD))


def test_a_motor_that_falls_silent_is_counted_and_the_bus_is_set_up_again_when_it_answers(
        bus: FakeDynamixelBus, hand: LeapHand) -> None:
    bus.absent_ids.add(7)
    for _ in range(COMM_FAILURES_BEFORE_RESET):  # a control loop: send, read
        assert hand.send(POSE_RAD)  # a sync write has no reply: it cannot tell
        assert hand.read() is None
    assert hand.counts["timeouts"] == COMM_FAILURES_BEFORE_RESET and not hand.connected
    time.sleep(0.06)
    assert hand.read() is None and hand.counts["reconnects"] == 0  # it does not answer a ping either
    bus.absent_ids.clear()
    bus.power_cycle()
    read_until(hand, lambda r: True, timeout_s=1.0)
    assert hand.counts["reconnects"] == 1 and all(bus.value(i, 64, 1) == 1 for i in IDS)


# ---------------------------------------------------------------------------- the fake itself
def test_the_fake_refuses_eeprom_writes_while_torque_is_on_as_x_series_motors_do(
        bus: FakeDynamixelBus, path: Path) -> None:
    port, ph = sdk_port(path)
    assert ph.ping(port, 3) == (fk.MODEL_NUMBER, COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 3, 64, 1) == (COMM_SUCCESS, 0)  # torque on
    assert ph.write1ByteTxRx(port, 3, 11, 3) == (COMM_SUCCESS, fk.ERR_ACCESS)  # operating mode: EEPROM
    assert ph.write2ByteTxRx(port, 3, 38, 100) == (COMM_SUCCESS, fk.ERR_ACCESS)  # current limit: EEPROM
    assert bus.value(3, 11, 1) == 3 and bus.value(3, 38, 2) == 2352 and bus.rejected_writes == 2
    assert ph.write1ByteTxRx(port, 3, 64, 0) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 3, 11, 5) == (COMM_SUCCESS, 0)  # torque off: allowed
    assert bus.value(3, 11, 1) == 5
    port.closePort()


def test_stuffed_bytes_survive_both_directions_and_a_bad_crc_is_counted(bus: FakeDynamixelBus, path: Path) -> None:
    port, ph = sdk_port(path)
    value = 0x00FDFFFF  # FF FF FD 00 on the wire: stuffed by the SDK, unstuffed by the fake
    assert ph.write4ByteTxRx(port, 5, 104, value) == (COMM_SUCCESS, 0)
    assert bus.table(5)[104:108] == b"\xff\xff\xfd\x00"
    assert ph.read4ByteTxRx(port, 5, 104) == (value, COMM_SUCCESS, 0)  # stuffed by the fake, unstuffed by the SDK
    packet = bytearray(fk.encode_packet(5, bytes([fk.PING])))
    packet[-1] ^= 0x01
    port.writePort(packet)
    assert wait_for(lambda: bus.bad_packets == 1)
    time.sleep(0.01)  # its CRC-error status arrives, and the next transaction clears it
    assert ph.ping(port, 5)[1] == COMM_SUCCESS  # the bus resynchronises
    data = bytes(range(256)) + b"\xff\xff\xfd\x00"
    assert fk.crc16(data) == ph.updateCRC(0, data, len(data))
    port.closePort()
