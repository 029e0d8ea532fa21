"""One LEAP hand: 16 Dynamixel XC330-M288-T motors on one Protocol 2.0 bus (``dynamixel_sdk``).

Facts this module relies on (the LEAP hand's published conventions and the X-series e-manual):

- Joint i of the hand (wire order, the URDF's joints "0".."15") is motor ``ids[i]`` (default 0..15).
- Motor angle = URDF joint angle + pi: the URDF's zero is the motor's 180 degrees (tick 2048).
- Position ticks = motor_rad * 4096 / (2 pi); one turn is 0..4095. Goals are clipped to that range
  (in current-based position mode a motor would otherwise take multi-turn goals).
- Present Velocity: 0.229 rpm per LSB, signed 32 bit. Present Current: signed 16 bit, 1 mA per
  LSB on the XC330 (its e-manual: "1.0 [mA]"). The LEAP hand's own client scales currents by
  1.34 mA, a figure for other X-series motors; XM430s are 2.69 mA. We use 1.0 mA.
- Control table (X series): Operating Mode 11 (1 byte; 5 = current-based position control),
  Current Limit 38 (2), Torque Enable 64 (1), Position D/I/P Gain 80/82/84 (2 each), Goal Current
  102 (2), Goal Position 116 (4), Present Current 126 (2), Present Velocity 128 (4), Present
  Position 132 (4). Addresses below 64 are EEPROM: writable only while torque is off.
- Model number 1240 is the XC330-M288-T (the e-manual's control table).

One control tick is one SYNC_WRITE of the goal positions (no reply) and one SYNC_READ of
addresses 126..135 (current, velocity, position) that every motor answers in turn. Sync writes
carry no status, so :meth:`LeapHand.connect` reads the settings back and checks them.

Like :class:`~.ability_hand.AbilityHand`: a port that fails (unplugged, I/O error) is closed
and reopened at most every ``reconnect_period_s``; so is a bus that stops answering
(:data:`COMM_FAILURES_BEFORE_RESET` failed transactions in a row: the motors may have lost power,
which turns their torque off). Every reopen pings all motors and configures them again before a
position is sent; meanwhile :meth:`~LeapHand.send` and :meth:`~LeapHand.read` return False/None.

On Linux an FTDI adapter's latency timer (16 ms by default) bounds every round trip; set
``/sys/bus/usb-serial/devices/ttyUSB0/latency_timer`` to 1 for a fast control loop.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .base import DriverError, Reopener

if TYPE_CHECKING:
    from dynamixel_sdk import PortHandler, Protocol2PacketHandler

log = logging.getLogger("bunny.robot-driver.leap-hand")

# control table (X series)
ADDR_OPERATING_MODE = 11
ADDR_CURRENT_LIMIT = 38
ADDR_TORQUE_ENABLE = 64
ADDR_POSITION_D_GAIN = 80  # D, I, P: 80, 82, 84, one write of 6 bytes
ADDR_POSITION_I_GAIN = 82
ADDR_POSITION_P_GAIN = 84
ADDR_GOAL_CURRENT = 102
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
CURRENT_BASED_POSITION_MODE = 5

#: One sync read of present current (2), velocity (4) and position (4).
STATE_ADDR, STATE_BYTES = ADDR_PRESENT_CURRENT, 10
_STATE_DTYPE = np.dtype([("current", "<i2"), ("velocity", "<i4"), ("position", "<i4")])
#: The settings read back after configuring: Operating Mode (11) .. Goal Current (102..103).
_SETTINGS_ADDR, _SETTINGS_BYTES = ADDR_OPERATING_MODE, ADDR_GOAL_CURRENT + 2 - ADDR_OPERATING_MODE

TICKS_PER_TURN = 4096
MAX_TICK = TICKS_PER_TURN - 1
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_TURN
RAD_S_PER_VELOCITY_LSB = 0.229 * 2.0 * math.pi / 60.0  # 0.229 rpm
A_PER_CURRENT_LSB = 1.0e-3  # XC330: 1 mA
XC330_M288_MODEL_NUMBER = 1240
MAX_CURRENT_LIMIT_MA = 2352  # XC330-M288-T's Current Limit range
MAX_GAIN = 16383
#: Failed transactions in a row after which the bus is reopened and the motors set up again.
COMM_FAILURES_BEFORE_RESET = 3
PROTOCOL_VERSION = 2.0
_COMM_SUCCESS, _COMM_RX_TIMEOUT, _COMM_RX_CORRUPT = 0, -3001, -3002  # dynamixel_sdk.robotis_def


def ticks_from_q_rad(q_rad: np.ndarray) -> np.ndarray:
    """Goal ticks of URDF joint angles (finite): (q + pi) * 4096 / 2 pi, rounded, within 0..4095."""
    return np.clip(np.rint((np.asarray(q_rad, dtype=float) + math.pi) / RAD_PER_TICK), 0, MAX_TICK).astype(np.int64)


def q_rad_from_ticks(ticks: np.ndarray) -> np.ndarray:
    return np.asarray(ticks, dtype=float) * RAD_PER_TICK - math.pi


def _open_port(port: str, baudrate: int) -> tuple[PortHandler, Protocol2PacketHandler]:
    from dynamixel_sdk import PacketHandler, PortHandler

    handler = PortHandler(port)
    if not handler.openPort() or not handler.setBaudRate(baudrate):  # raise SerialException if it cannot open
        raise DriverError(f"LEAP hand: cannot open {port} at {baudrate} baud")
    return handler, PacketHandler(PROTOCOL_VERSION)


class DynamixelCommError(DriverError):
    """A bus transaction failed: no answer, a corrupt one, or the SDK could not send."""

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind  # the ``counts`` key it adds to


@dataclass(frozen=True)
class HandReading:
    """One sync read of every motor, in joint order (``ids``), URDF radians."""

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    current_a: np.ndarray


class LeapHand:
    """The hand's 16 motors as one joint vector: :meth:`send` goals, :meth:`read` the state.

    ``last`` is the latest reading, ``counts`` what happened on the bus (reads, writes, timeouts,
    bad_replies, io_errors, reconnects, bad_commands, clipped_commands)."""

    def __init__(self, port: str, *, ids: Sequence[int] = range(16), baudrate: int = 4_000_000,
                 current_limit_ma: float = 350.0, kp: int = 600, kd: int = 200, reconnect_period_s: float = 0.5,
                 open_port: Callable[[str, int], tuple[PortHandler, Protocol2PacketHandler]] | None = None) -> None:
        self.ids = tuple(int(i) for i in ids)
        if not self.ids or len(set(self.ids)) != len(self.ids) or not all(0 <= i <= 252 for i in self.ids):
            raise DriverError(f"LEAP hand on {port}: motor ids must be distinct, in 0..252: {list(self.ids)}")
        if not 0 < current_limit_ma <= MAX_CURRENT_LIMIT_MA:
            raise DriverError(f"LEAP hand on {port}: current limit {current_limit_ma} mA not in (0, "
                              f"{MAX_CURRENT_LIMIT_MA}]")
        if not (0 <= kp <= MAX_GAIN and 0 <= kd <= MAX_GAIN):
            raise DriverError(f"LEAP hand on {port}: gains kp={kp}, kd={kd} not in 0..{MAX_GAIN}")
        self.port = port
        self.baudrate = baudrate
        self.current_limit_ma = current_limit_ma
        self.kp = kp
        self.kd = kd
        self._reopener = Reopener(f"LEAP hand on {port}", reconnect_period_s, log)
        self._open_port = open_port if open_port is not None else _open_port
        self._port: Any = None
        self._packet: Any = None
        self._state_read: Any = None
        self._comm_failures = 0  # failed transactions in a row
        self.last: HandReading | None = None
        self.counts = {"reads": 0, "writes": 0, "timeouts": 0, "bad_replies": 0, "io_errors": 0, "reconnects": 0,
                       "bad_commands": 0, "clipped_commands": 0}

    @property
    def connected(self) -> bool:
        return self._port is not None

    # -- lifecycle
    def connect(self) -> None:
        """Open the port, find every motor, configure them (torque on), read where the hand is.

        Raises DriverError naming what is wrong (the port, the motors that do not answer)."""
        try:
            self._open_and_set_up()
        except DriverError:
            raise
        except Exception as exc:  # SerialException/OSError: no such port, no permission
            raise DriverError(f"LEAP hand on {self.port}: {exc}") from exc

    def close(self) -> None:
        """Torque off (a hand left behind is not left pulling), then close the port."""
        if self._port is not None:
            try:
                self._sync_write(ADDR_TORQUE_ENABLE, 1, [0] * len(self.ids))
            except Exception as exc:
                log.warning("LEAP hand on %s: could not turn torque off: %s", self.port, exc)
        self._close_port()

    # -- a control tick
    def send(self, q_rad: np.ndarray) -> bool:
        """Goal positions (URDF rad, joint order) to every motor in one sync write; True if written.

        A non-finite or misshaped target is refused (counted, logged): nothing is sent."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (len(self.ids),) or not np.isfinite(q).all():
            self.counts["bad_commands"] += 1
            log.error("LEAP hand on %s: refused a command (want %d finite angles): %s", self.port, len(self.ids), q)
            return False
        if self._port is None and not self._try_reopen():
            return False
        ticks = ticks_from_q_rad(q)
        if np.any(np.abs(q + math.pi - ticks * RAD_PER_TICK) > RAD_PER_TICK):
            self.counts["clipped_commands"] += 1
        try:
            self._sync_write(ADDR_GOAL_POSITION, 4, ticks)
        except Exception as exc:
            self._failed(exc)
            return False
        # (a sync write has no reply: only a read proves the motors are there, so only a read
        # clears the run of failures)
        self.counts["writes"] += 1
        return True

    def read(self) -> HandReading | None:
        """Every motor's position, velocity and current (one sync read); None if not all answered."""
        if self._port is None and not self._try_reopen():
            return None
        try:
            reading = self._read_state()
        except Exception as exc:
            self._failed(exc)
            return None
        self._comm_failures = 0
        self.counts["reads"] += 1
        self.last = reading
        return reading

    def stop(self) -> bool:
        """Hold where the hand is: its measured position (now, else the last known) becomes the goal."""
        reading = self.read() or self.last
        return reading is not None and self.send(reading.q_rad)

    # -- the bus
    def _open_and_set_up(self) -> None:
        self._close_port()
        self._port, self._packet = self._open_port(self.port, self.baudrate)
        try:
            self._find_motors()
            self._configure()
            self.last = self._read_state()
        except BaseException:
            self._close_port()
            raise
        self._comm_failures = 0

    def _find_motors(self) -> None:
        missing = []
        for i in self.ids:
            model, result, error = self._packet.ping(self._port, i)
            if result != _COMM_SUCCESS:
                missing.append(i)
            elif model != XC330_M288_MODEL_NUMBER:
                log.warning("LEAP hand on %s: motor %d is model %d, not an XC330-M288-T (%d): its current unit "
                            "may differ", self.port, i, model, XC330_M288_MODEL_NUMBER)
            if result == _COMM_SUCCESS and error:
                log.warning("LEAP hand on %s: motor %d reports error 0x%02x", self.port, i, error)
        if missing:
            raise DriverError(f"LEAP hand on {self.port}: motor id(s) {missing} do not answer (of {list(self.ids)}, "
                              f"at {self.baudrate} baud): check the motors' power, the cable, their ids and baud rate")

    def _configure(self) -> None:
        """Current-based position control with our gains and current limit, holding where it is."""
        n = len(self.ids)
        ma = round(self.current_limit_ma)
        self._sync_write(ADDR_TORQUE_ENABLE, 1, [0] * n)  # the EEPROM (mode, current limit) is locked while on
        self._sync_write(ADDR_OPERATING_MODE, 1, [CURRENT_BASED_POSITION_MODE] * n)
        self._sync_write(ADDR_CURRENT_LIMIT, 2, [ma] * n)
        # D, I (0: a held grasp must not wind up), P
        gains = self.kd | (0 << 16) | (self.kp << 32)
        self._sync_write(ADDR_POSITION_D_GAIN, 6, [gains] * n)
        self._sync_write(ADDR_GOAL_CURRENT, 2, [ma] * n)
        # The goal is where the motor is before torque comes on, so nothing jumps to a stale goal.
        here = self._read_raw()["position"]
        self._sync_write(ADDR_GOAL_POSITION, 4, np.clip(here, 0, MAX_TICK))
        self._sync_write(ADDR_TORQUE_ENABLE, 1, [1] * n)
        self._check_settings(ma)

    def _check_settings(self, ma: int) -> None:
        """Sync writes have no status: read the settings back, so a refused write is an error here."""
        data = self._sync_read(_SETTINGS_ADDR, _SETTINGS_BYTES)
        want = {"operating mode": (ADDR_OPERATING_MODE, 1, CURRENT_BASED_POSITION_MODE),
                "current limit": (ADDR_CURRENT_LIMIT, 2, ma), "P gain": (ADDR_POSITION_P_GAIN, 2, self.kp),
                "I gain": (ADDR_POSITION_I_GAIN, 2, 0), "D gain": (ADDR_POSITION_D_GAIN, 2, self.kd),
                "goal current": (ADDR_GOAL_CURRENT, 2, ma), "torque enable": (ADDR_TORQUE_ENABLE, 1, 1)}
        wrong = []
        for i, row in zip(self.ids, data, strict=True):
            for name, (addr, size, value) in want.items():
                got = int.from_bytes(row[addr - _SETTINGS_ADDR:addr - _SETTINGS_ADDR + size], "little")
                if got != value:
                    wrong.append(f"motor {i} {name} {got} (want {value})")
        if wrong:
            raise DriverError(f"LEAP hand on {self.port}: motors did not take their settings: {'; '.join(wrong)}")

    def _read_state(self) -> HandReading:
        raw = self._read_raw()
        return HandReading(q_rad_from_ticks(raw["position"]), raw["velocity"] * RAD_S_PER_VELOCITY_LSB,
                           raw["current"] * A_PER_CURRENT_LSB)

    def _read_raw(self) -> np.ndarray:
        """Present current, velocity, position of every motor (joint order), raw units."""
        if self._state_read is None:
            from dynamixel_sdk import GroupSyncRead

            self._state_read = GroupSyncRead(self._port, self._packet, STATE_ADDR, STATE_BYTES)
            for i in self.ids:
                self._state_read.addParam(i)
        rows = self._transact(self._state_read, STATE_BYTES)
        return np.frombuffer(b"".join(rows), dtype=_STATE_DTYPE)

    def _sync_read(self, addr: int, size: int) -> list[bytes]:
        from dynamixel_sdk import GroupSyncRead

        group = GroupSyncRead(self._port, self._packet, addr, size)
        for i in self.ids:
            group.addParam(i)
        return self._transact(group, size)

    def _transact(self, group: Any, size: int) -> list[bytes]:
        """One sync read packet out, every motor's status in; each motor's bytes, joint order."""
        result = group.txRxPacket()
        rows = [bytes(group.data_dict.get(i, b"")) for i in self.ids]
        # the SDK takes the replies in order and stops at the first one missing or corrupt
        silent = [i for i, row in zip(self.ids, rows, strict=True) if len(row) != size]
        if result != _COMM_SUCCESS:
            raise self._comm_error(result, f"sync read at {group.start_address}"
                                   + (f" (motor {silent[0]} did not answer)" if silent else ""))
        if silent:  # a success with a short reply: an error status without data
            raise DynamixelCommError(f"LEAP hand on {self.port}: short replies from motor(s) {silent}", "bad_replies")
        return rows

    def _sync_write(self, addr: int, size: int, values: Sequence[int] | np.ndarray) -> None:
        from dynamixel_sdk import GroupSyncWrite

        group = GroupSyncWrite(self._port, self._packet, addr, size)
        mask = (1 << (8 * size)) - 1
        for i, v in zip(self.ids, values, strict=True):
            group.addParam(i, list((int(v) & mask).to_bytes(size, "little")))
        result = group.txPacket()
        if result != _COMM_SUCCESS:
            raise self._comm_error(result, f"sync write at {addr}")

    def _comm_error(self, result: int, what: str) -> DynamixelCommError:
        kind = {_COMM_RX_TIMEOUT: "timeouts", _COMM_RX_CORRUPT: "bad_replies"}.get(result, "io_errors")
        return DynamixelCommError(f"LEAP hand on {self.port}: {what}: {self._packet.getTxRxResult(result)}", kind)

    def _failed(self, exc: BaseException) -> None:
        """Count a failed transaction; reopen the port after an I/O error or too many failures."""
        if isinstance(exc, DynamixelCommError):
            self.counts[exc.kind] += 1
            self._comm_failures += 1
            if self._comm_failures == 1:
                log.warning("%s", exc)
            if self._comm_failures < COMM_FAILURES_BEFORE_RESET:
                return
            log.warning("LEAP hand on %s: %d failed transactions in a row; reconnecting", self.port,
                        self._comm_failures)
        else:  # SerialException/OSError, termios.error on a dead pty
            self.counts["io_errors"] += 1
            log.warning("LEAP hand on %s failed: %s; reconnecting", self.port, exc)
        self._close_port()
        self._reopener.failed()

    def _try_reopen(self) -> bool:
        return self._reopener.attempt(self._open_and_set_up, self.counts, "reconnected (torque on again)")

    def _close_port(self) -> None:
        port, self._port, self._packet, self._state_read = self._port, None, None, None
        self._comm_failures = 0
        if port is not None:
            try:
                port.closePort()
            except Exception:  # a dead port may fail to close: it is gone either way
                pass
