"""A fake Ability Hand on a pseudo-terminal that speaks the byte-level protocol (tests, demos).

The host opens ``path`` (a symlink to the current pty's slave, so it stays the same across a
simulated unplug/replug) like a real serial port. The fake deframes, checks and decodes every
position command, moves its joints towards the target (first order, ``tau_s``), and answers
with positions, currents and FSR values (``fsr_counts``, settable) in the reply format of
:mod:`ability_protocol`. It counts good and bad frames so tests can see what reached it.
"""

from __future__ import annotations

import os
import select
import time
from pathlib import Path

import numpy as np

from . import ability_protocol as proto
from .fake_pty import FakePtyDevice


class FakeAbilityHand(FakePtyDevice):
    thread_name = "fake-ability-hand"

    def __init__(self, path: str | Path, *, tau_s: float = 0.02) -> None:
        super().__init__(path)
        self.tau_s = tau_s
        self.q_deg = np.zeros(6)
        self.target_deg = np.zeros(6)
        self.fsr_counts = np.zeros(30, dtype=np.uint16)
        self.commands = 0
        self.bad_frames = 0
        self.last_command_deg: np.ndarray | None = None

    # -- the device
    def _serve(self, master: int) -> None:
        deframer = proto.Unstuffer()
        last_t = time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select([master], [], [], 0.01)
            now = time.monotonic()
            with self._lock:  # joints move towards the target between commands
                alpha = 1.0 - np.exp(-(now - last_t) / self.tau_s)
                self.q_deg += alpha * (self.target_deg - self.q_deg)
            last_t = now
            if not ready:
                continue
            try:
                data = os.read(master, 1024)
            except OSError:
                return
            for frame in deframer.feed(data):
                try:
                    _, variant, q_deg = proto.decode_position_command(frame)
                except proto.AbilityProtocolError:
                    self.bad_frames += 1
                    continue
                with self._lock:
                    self.commands += 1
                    self.last_command_deg = q_deg
                    self.target_deg = q_deg
                    reply = proto.HandReply(self.q_deg.copy(), 0.1 * (q_deg - self.q_deg), self.fsr_counts.copy(), 0)
                try:
                    os.write(master, proto.stuff(proto.encode_reply(reply, variant)))
                except OSError:
                    return
