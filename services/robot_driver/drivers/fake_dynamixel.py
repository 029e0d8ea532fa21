"""A fake bus of Dynamixel X-series motors (XC330-M288-T) on a pseudo-terminal, Protocol 2.0 at the
byte level, so that the real ``dynamixel_sdk`` code path of :mod:`leap_hand` runs in tests and demos.

The host opens ``path`` (a symlink to the current pty's slave, so it stays the same across a
simulated unplug/replug) like a USB serial adapter; a pty takes any baud rate. The fake parses
instruction packets (header FF FF FD 00, id, length LE16, instruction, parameters, CRC-16 with
polynomial 0x8005, byte stuffing FF FF FD -> FF FF FD FD) and answers with status packets
(instruction 0x55, error byte, parameters), stuffed the same way. It implements PING, READ,
WRITE, SYNC_READ and SYNC_WRITE on a 147-byte control table per motor (addresses 0..146, the
X-series layout up to Present Temperature).

What it models of a real motor, because the driver depends on it:

- EEPROM (addresses < 64) is locked while torque is on: a WRITE gets error 0x07 (Access error)
  and a SYNC_WRITE (which has no status) is silently dropped (``rejected_writes`` counts both).
  Read-only addresses (model, firmware, the measured block from 120) reject writes the same way.
- Goal Current beyond Current Limit is refused with 0x06 (Data limit error).
- A torque-on motor in a position mode (3, 4, 5) moves first order towards its goal position
  (``tau_s``); its present velocity (0.229 rpm per LSB) and current (1 mA per LSB, within the goal
  current in mode 5) follow the motion. A torque-off motor stays where it is (``set_present_ticks``
  moves it by hand). At power-up the goal is the present position.
- :meth:`unplug` is a pulled USB cable: the motors keep their state. :meth:`power_cycle` is a
  motor power cut: the RAM area (torque, gains, goals) resets, the EEPROM (mode, limits) stays.
- ``absent_ids`` motors do not answer (a cut daisy chain, a wrong id). In a SYNC_READ the others
  still answer, in order (a real bus's later motors may fall silent too: the host sees a timeout
  either way).
- A packet whose CRC fails is counted (``bad_packets``) and, addressed to one of ours, answered
  with error 0x03 (CRC error).

Not modelled: return delay, baud rate and id changes (stored, not acted on), bulk and fast
instructions, REG_WRITE/ACTION, hardware errors, status return levels other than "answer all".
"""

from __future__ import annotations

import math
import os
import select
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path

from .fake_pty import FakePtyDevice

HEADER = b"\xff\xff\xfd\x00"
STATUS = 0x55
PING, READ, WRITE, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x82, 0x83
BROADCAST_ID = 0xFE
ERR_CRC, ERR_INSTRUCTION, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = 0x03, 0x02, 0x05, 0x06, 0x07

TABLE_BYTES = 147
MODEL_NUMBER = 1240  # XC330-M288-T (the e-manual's control table; 1200 is the XL330-M288-T)
FIRMWARE_VERSION = 52
EEPROM_END = 64  # addresses below are EEPROM: writable only with torque off
READ_ONLY = frozenset([*range(0, 7), 69, 70, *range(120, TABLE_BYTES)])
MAX_PACKET_BYTES = 1024
#: A partial packet older than this is dropped (a real motor's receive timeout), so a corrupt
#: length field cannot swallow the packets behind it.
PARTIAL_PACKET_TIMEOUT_S = 0.01

# addresses (X-series)
OPERATING_MODE, CURRENT_LIMIT, MAX_POSITION_LIMIT, MIN_POSITION_LIMIT = 11, 38, 48, 52
TORQUE_ENABLE, POSITION_D_GAIN, POSITION_I_GAIN, POSITION_P_GAIN = 64, 80, 82, 84
GOAL_CURRENT, GOAL_POSITION = 102, 116
PRESENT_CURRENT, PRESENT_VELOCITY, PRESENT_POSITION = 126, 128, 132
POSITION_MODES = (3, 4, 5)
CURRENT_BASED_POSITION = 5

#: Current drawn per tick of position error (mA), a plausible stiffness for a finger.
MA_PER_TICK_ERROR = 2.0
RPM_PER_VELOCITY_LSB = 0.229


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray) -> int:
    """Protocol 2.0's CRC-16 (polynomial 0x8005, not reflected, initial value 0)."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes | bytearray) -> bytes:
    """FF FF FD -> FF FF FD FD in an instruction/parameter field, so it never looks like a header."""
    out = bytearray()
    for i, b in enumerate(body):
        out.append(b)
        if b == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        b = body[i]
        out.append(b)
        if (b == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF
                and i + 1 < len(body) and body[i + 1] == 0xFD):
            i += 1  # the stuffed byte
        i += 1
    return bytes(out)


def encode_packet(dxl_id: int, body: bytes) -> bytes:
    """A whole packet (instruction or status) from its unstuffed instruction + parameters."""
    stuffed = stuff(body)
    head = HEADER + bytes([dxl_id]) + (len(stuffed) + 2).to_bytes(2, "little") + stuffed
    return head + crc16(head).to_bytes(2, "little")


def status_packet(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    return encode_packet(dxl_id, bytes([STATUS, error]) + params)


class _Motor:
    def __init__(self, dxl_id: int, ticks: int) -> None:
        self.id = dxl_id
        self.table = bytearray(TABLE_BYTES)
        self.pos_ticks = float(ticks)
        self.set(0, 2, MODEL_NUMBER)
        self.set(6, 1, FIRMWARE_VERSION)
        self.set(7, 1, dxl_id)
        self.set(8, 1, 6)  # 4 Mbps, as a LEAP hand's motors are set up
        self.set(9, 1, 0)  # return delay 0 us (ditto)
        self.set(OPERATING_MODE, 1, 3)
        self.set(13, 1, 2)  # protocol 2.0
        self.set(24, 4, 10)  # moving threshold
        self.set(31, 1, 70)  # temperature limit
        self.set(32, 2, 70)
        self.set(34, 2, 35)
        self.set(36, 2, 885)  # PWM limit
        self.set(CURRENT_LIMIT, 2, 2352)
        self.set(44, 4, 350)  # velocity limit
        self.set(MAX_POSITION_LIMIT, 4, 4095)
        self.set(MIN_POSITION_LIMIT, 4, 0)
        self.set(62, 1, 140)
        self.set(63, 1, 52)
        self.power_up()

    def power_up(self) -> None:
        """RAM to its power-on values; the EEPROM and the shaft's position stay."""
        self.table[EEPROM_END:] = bytes(TABLE_BYTES - EEPROM_END)
        self.set(68, 1, 2)  # status return level: answer everything
        self.set(76, 2, 1600)
        self.set(78, 2, 50)
        self.set(POSITION_D_GAIN, 2, 500)
        self.set(POSITION_I_GAIN, 2, 0)
        self.set(POSITION_P_GAIN, 2, 1100)
        self.set(GOAL_CURRENT, 2, self.get(CURRENT_LIMIT, 2))
        self.set(GOAL_POSITION, 4, round(self.pos_ticks), signed=True)
        self.set(144, 2, 50)  # 5.0 V
        self.set(146, 1, 30)  # 30 degC
        self.step(0.0, 1.0)

    def get(self, addr: int, size: int, *, signed: bool = False) -> int:
        return int.from_bytes(self.table[addr:addr + size], "little", signed=signed)

    def set(self, addr: int, size: int, value: int, *, signed: bool = False) -> None:
        self.table[addr:addr + size] = int(value).to_bytes(size, "little", signed=signed)

    def write(self, addr: int, data: bytes) -> int:
        """Write as the motor would; the error code (0: written)."""
        span = range(addr, addr + len(data))
        if not data or addr + len(data) > TABLE_BYTES:
            return ERR_DATA_LENGTH
        if any(a in READ_ONLY for a in span):
            return ERR_ACCESS
        if addr < EEPROM_END and self.table[TORQUE_ENABLE]:
            return ERR_ACCESS
        if addr <= GOAL_CURRENT and addr + len(data) >= GOAL_CURRENT + 2:
            goal = int.from_bytes(data[GOAL_CURRENT - addr:GOAL_CURRENT - addr + 2], "little", signed=True)
            if abs(goal) > self.get(CURRENT_LIMIT, 2):
                return ERR_DATA_LIMIT
        self.table[addr:addr + len(data)] = data
        return 0

    def step(self, dt_s: float, tau_s: float) -> None:
        moving = self.table[TORQUE_ENABLE] == 1 and self.table[OPERATING_MODE] in POSITION_MODES
        vel_ticks_s = current_ma = 0.0
        if moving:
            goal = self.get(GOAL_POSITION, 4, signed=True)
            if dt_s > 0:
                delta = (1.0 - math.exp(-dt_s / tau_s)) * (goal - self.pos_ticks)
                self.pos_ticks += delta
                vel_ticks_s = delta / dt_s
            limit = self.get(GOAL_CURRENT if self.table[OPERATING_MODE] == CURRENT_BASED_POSITION
                             else CURRENT_LIMIT, 2, signed=True)
            current_ma = max(-abs(limit), min(abs(limit), MA_PER_TICK_ERROR * (goal - self.pos_ticks)))
        self.set(PRESENT_POSITION, 4, round(self.pos_ticks), signed=True)
        self.set(PRESENT_VELOCITY, 4, round(vel_ticks_s * 60.0 / 4096 / RPM_PER_VELOCITY_LSB), signed=True)
        self.set(PRESENT_CURRENT, 2, round(current_ma), signed=True)


class FakeDynamixelBus(FakePtyDevice):
    thread_name = "fake-dynamixel"
    nonblocking = True

    def __init__(self, path: str | Path, ids: Iterable[int] = range(16), *, tau_s: float = 0.02,
                 absent_ids: Iterable[int] = (), initial_ticks: int = 2048) -> None:
        super().__init__(path)
        self.tau_s = tau_s
        self._motors = {i: _Motor(i, initial_ticks) for i in ids}
        #: Motors that do not answer (mutable: a motor may drop off mid-run).
        self.absent_ids: set[int] = set(absent_ids)
        self.packets = 0  # instruction packets received intact (any id)
        self.bad_packets = 0  # bad CRC, impossible length, truncated
        self.rejected_writes = 0  # writes a motor refused (EEPROM with torque on, read-only, limits)
        self.instructions: deque[int] = deque(maxlen=1000)  # the latest intact packets' instructions

    # -- plug / unplug (start, unplug, stop: FakePtyDevice)
    def power_cycle(self) -> None:
        """Cut and restore the motors' power: torque off, RAM defaults; the EEPROM stays."""
        with self._lock:
            for m in self._motors.values():
                m.power_up()

    # -- what tests look at
    def table(self, dxl_id: int) -> bytes:
        with self._lock:
            return bytes(self._motors[dxl_id].table)

    def value(self, dxl_id: int, addr: int, size: int, *, signed: bool = False) -> int:
        """One control table item (little endian)."""
        with self._lock:
            return self._motors[dxl_id].get(addr, size, signed=signed)

    def goal_ticks(self, dxl_id: int) -> int:
        return self.value(dxl_id, GOAL_POSITION, 4, signed=True)

    def present_ticks(self, dxl_id: int) -> int:
        return self.value(dxl_id, PRESENT_POSITION, 4, signed=True)

    def set_present_ticks(self, dxl_id: int, ticks: int) -> None:
        """Move a motor's shaft by hand (a torque-on motor then pulls back to its goal)."""
        with self._lock:
            m = self._motors[dxl_id]
            m.pos_ticks = float(ticks)
            m.step(0.0, self.tau_s)

    # -- the bus
    def _serve(self, master: int) -> None:
        buf = bytearray()
        last_t = time.monotonic()
        partial_since: float | None = None
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([master], [], [], 0.001)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            with self._lock:
                for m in self._motors.values():
                    m.step(now - last_t, self.tau_s)
            last_t = now
            if ready:
                try:
                    buf += os.read(master, 4096)
                except BlockingIOError:
                    pass
                except OSError:
                    return
                partial_since = None
            elif buf and partial_since is not None and now - partial_since > PARTIAL_PACKET_TIMEOUT_S:
                self.bad_packets += 1  # a packet that never completed
                del buf[:1]
                partial_since = None
            with self._lock:
                replies = self._feed(buf)
            if buf and partial_since is None:
                partial_since = now
            if replies:
                try:
                    os.write(master, replies)
                except BlockingIOError:
                    pass  # nobody listening: the answer is lost, as on a real bus
                except OSError:
                    return

    def _feed(self, buf: bytearray) -> bytes:
        """Take every whole packet off ``buf``; the status packets to send back."""
        out = bytearray()
        while True:
            start = buf.find(HEADER)
            if start < 0:
                keep = next(k for k in (3, 2, 1, 0) if k <= len(buf) and HEADER.startswith(buf[len(buf) - k:]))
                del buf[:len(buf) - keep]  # only what may begin a header
                return bytes(out)
            del buf[:start]
            if len(buf) < 7:
                return bytes(out)
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length + 7 > MAX_PACKET_BYTES:
                self.bad_packets += 1
                del buf[:1]
                continue
            if len(buf) < 7 + length:
                return bytes(out)
            packet = bytes(buf[:7 + length])
            if crc16(packet[:-2]) != int.from_bytes(packet[-2:], "little"):
                self.bad_packets += 1
                del buf[:1]  # resynchronise on the next header
                if packet[4] in self._motors and packet[4] not in self.absent_ids:
                    out += status_packet(packet[4], ERR_CRC)
                continue
            del buf[:7 + length]
            self.packets += 1
            body = unstuff(packet[7:-2])
            self.instructions.append(body[0])
            out += self._execute(packet[4], body[0], body[1:])

    def _present(self, dxl_id: int) -> _Motor | None:
        return self._motors.get(dxl_id) if dxl_id not in self.absent_ids else None

    def _execute(self, dxl_id: int, instruction: int, params: bytes) -> bytes:
        if instruction == SYNC_READ or instruction == SYNC_WRITE:
            if dxl_id != BROADCAST_ID or len(params) < 4:
                return b""
            addr = int.from_bytes(params[0:2], "little")
            size = int.from_bytes(params[2:4], "little")
            if instruction == SYNC_READ:
                out = bytearray()
                for i in params[4:]:
                    m = self._present(i)
                    if m is not None:
                        out += self._read(m, addr, size)
                return bytes(out)
            rows = params[4:]
            for k in range(0, len(rows) - size, size + 1):
                m = self._present(rows[k])
                if m is not None and m.write(addr, rows[k + 1:k + 1 + size]) != 0:
                    self.rejected_writes += 1
            return b""
        targets = list(self._motors) if dxl_id == BROADCAST_ID else [dxl_id]
        out = bytearray()
        for i in targets:
            m = self._present(i)
            if m is None:
                continue
            if instruction == PING:
                out += status_packet(i, 0, MODEL_NUMBER.to_bytes(2, "little") + bytes([FIRMWARE_VERSION]))
            elif instruction == READ and len(params) == 4 and dxl_id != BROADCAST_ID:
                out += self._read(m, int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little"))
            elif instruction == WRITE and len(params) >= 3:
                error = m.write(int.from_bytes(params[0:2], "little"), params[2:])
                self.rejected_writes += int(error != 0)
                if dxl_id != BROADCAST_ID:
                    out += status_packet(i, error)
            elif dxl_id != BROADCAST_ID:
                out += status_packet(i, ERR_INSTRUCTION)
        return bytes(out)

    @staticmethod
    def _read(m: _Motor, addr: int, size: int) -> bytes:
        if size == 0 or addr + size > TABLE_BYTES:
            return status_packet(m.id, ERR_ACCESS)
        return status_packet(m.id, 0, bytes(m.table[addr:addr + size]))
