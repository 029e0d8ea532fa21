"""One serial port to one glove board, over pyserial, that survives unplugging.

:meth:`SerialLink.send` never blocks for long and never raises: a missing port is retried every
``reconnect_s``; a write error (the port vanished) closes it and the next send retries. Bytes
from the board are decoded into :class:`~.protocol.BoardStatus`. No bus, no threads.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import serial

from bunny_services.haptics_driver.protocol import TYPE_STATUS, BoardStatus, FrameDecoder

log = logging.getLogger("bunny.haptics-driver.serial")


def _open_port(port: str, baud: int, write_timeout_s: float) -> Any:
    # exclusive: two drivers never fight over one board; timeout=0: reads never wait.
    return serial.serial_for_url(port, baudrate=baud, timeout=0, write_timeout=write_timeout_s, exclusive=True)


class SerialLink:
    def __init__(self, port: str, baud: int = 115200, *, reconnect_s: float = 0.5,
                 write_timeout_s: float = 0.02, opener: Callable[[str, int, float], Any] = _open_port) -> None:
        self.port = port
        self.baud = baud
        self.reconnect_s = reconnect_s
        self.write_timeout_s = write_timeout_s
        self._opener = opener
        self._serial: Any = None
        self._next_attempt_s = 0.0
        self._decoder = FrameDecoder()
        self.status: BoardStatus | None = None
        self.connects = 0
        self.disconnects = 0
        self.open_failures = 0
        self.frames_sent = 0

    @property
    def connected(self) -> bool:
        return self._serial is not None

    @property
    def bad_frames_received(self) -> int:
        return self._decoder.bad

    def _ensure_open(self) -> bool:
        if self._serial is not None:
            return True
        now = time.monotonic()
        if now < self._next_attempt_s:
            return False
        self._next_attempt_s = now + self.reconnect_s
        try:
            self._serial = self._opener(self.port, self.baud, self.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            self.open_failures += 1
            if self.open_failures == 1 or self.open_failures % 20 == 0:
                log.warning("cannot open %s (%s); retrying every %.1f s", self.port, exc, self.reconnect_s)
            return False
        self.connects += 1
        self.open_failures = 0
        self._decoder = FrameDecoder()
        log.info("serial port %s open at %d baud", self.port, self.baud)
        return True

    def _drop(self, why: str) -> None:
        log.warning("serial port %s lost: %s", self.port, why)
        self.disconnects += 1
        try:
            self._serial.close()
        except Exception:  # already gone with the device
            pass
        self._serial = None
        self._next_attempt_s = time.monotonic() + self.reconnect_s

    def send(self, frame: bytes) -> bool:
        """Write one frame (reconnecting first if needed). True if it reached the port."""
        if not self._ensure_open():
            return False
        try:
            self._serial.write(frame)
            self.frames_sent += 1
            self._poll_input()
        except (serial.SerialException, OSError) as exc:
            self._drop(str(exc))
            return False
        return True

    def _poll_input(self) -> None:
        waiting = self._serial.in_waiting
        if waiting:
            for frame in self._decoder.feed(self._serial.read(waiting)):
                if frame.type == TYPE_STATUS:
                    try:
                        self.status = BoardStatus.from_frame(frame)
                    except ValueError:
                        self._decoder.bad += 1

    def close(self, final_frame: bytes | None = None) -> None:
        """Send ``final_frame`` (all motors off) if the port is there, then close it."""
        if self._serial is None:
            return
        try:
            if final_frame is not None:
                self._serial.write(final_frame)  # no flush(): a dead port must not hold shutdown
        except (serial.SerialException, OSError) as exc:
            log.warning("serial port %s: cannot send the final frame: %s", self.port, exc)
        try:
            self._serial.close()
        finally:
            self._serial = None
