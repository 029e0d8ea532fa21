"""One PSYONIC Ability Hand on a serial port (our implementation of its protocol, pyserial).

Each :meth:`AbilityHand.exchange` sends one position command and waits (``reply_timeout_s``)
for the reply with positions, currents and the 30 FSR values. A port that fails (unplugged,
I/O error) is closed and reopened at most every ``reconnect_period_s``; meanwhile exchanges
return None and the driver reports the hand as not ok (the last known values stay).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import ability_protocol as proto
from .base import Reopener

log = logging.getLogger("bunny.robot-driver.ability-hand")


def _open_serial(port: str, baudrate: int) -> Any:
    import serial

    # pyserial checks this after writing: keep slack
    return serial.Serial(port, baudrate=baudrate, timeout=0, write_timeout=0.5)


class AbilityHand:
    def __init__(self, port: str, *, baudrate: int = 460800, address: int = proto.DEFAULT_ADDRESS,
                 reply_timeout_s: float = 0.02, reconnect_period_s: float = 0.5,
                 open_serial: Callable[[str, int], Any] = _open_serial) -> None:
        self.port = port
        self.baudrate = baudrate
        self.address = address
        self.reply_timeout_s = reply_timeout_s
        self._reopener = Reopener(f"hand on {port}", reconnect_period_s, log)
        self._open_serial = open_serial
        self._ser: Any = None
        self._deframer = proto.Unstuffer()
        self.last: proto.HandReply | None = None
        self.counts = {"replies": 0, "bad_frames": 0, "timeouts": 0, "io_errors": 0, "reconnects": 0,
                       "bad_commands": 0}

    @property
    def connected(self) -> bool:
        return self._ser is not None

    def connect(self) -> None:
        """Open the port (raises OSError/SerialException if it cannot)."""
        self._ser = self._open_serial(self.port, self.baudrate)
        self._deframer = proto.Unstuffer()

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # a dead port may fail to close: it is gone either way
                pass
            self._ser = None

    def exchange(self, q_active_rad: np.ndarray) -> proto.HandReply | None:
        """Send positions (6 active joints, wire order, rad); the reply, or None if none came."""
        try:
            payload = proto.encode_position_command(np.degrees(q_active_rad), self.address)
        except proto.AbilityProtocolError as exc:  # a non-finite target: nothing is sent, the loop goes on
            self.counts["bad_commands"] += 1
            log.error("hand on %s: refused a command: %s", self.port, exc)
            return None
        if self._ser is None and not self._try_reopen():
            return None
        try:
            self._ser.reset_input_buffer()  # stale bytes belong to replies we stopped waiting for
            self._ser.write(proto.stuff(payload))
            deadline = time.monotonic() + self.reply_timeout_s
            while time.monotonic() < deadline:
                chunk = self._ser.read(256)
                if not chunk:
                    time.sleep(0.0002)
                    continue
                for frame in self._deframer.feed(chunk):
                    try:
                        reply = proto.decode_reply(frame)
                    except proto.AbilityProtocolError:
                        self.counts["bad_frames"] += 1
                        continue
                    self.counts["replies"] += 1
                    self.last = reply
                    return reply
        except Exception as exc:  # SerialException/OSError, termios.error on a dead pty
            self.counts["io_errors"] += 1
            log.warning("hand on %s failed: %s; reconnecting", self.port, exc)
            self.close()
            self._reopener.failed()
            return None
        self.counts["timeouts"] += 1
        return None

    def _try_reopen(self) -> bool:
        return self._reopener.attempt(self.connect, self.counts)
