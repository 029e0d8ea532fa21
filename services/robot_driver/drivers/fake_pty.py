"""A fake serial device on a pseudo-terminal: the plumbing the fake hands and buses share.

The host opens ``path`` (a symlink to the current pty's slave, so it stays the same across a
simulated unplug/replug) like a real serial port; a pty takes any baud rate. A subclass speaks
its protocol in :meth:`_serve`, on a thread of its own, until :meth:`unplug`.
"""

from __future__ import annotations

import os
import threading
import tty
from pathlib import Path
from typing import Self


class FakePtyDevice:
    #: The serving thread's name.
    thread_name = "fake-pty-device"
    #: Non-blocking writes to the host: never stall on a host that stopped reading.
    nonblocking = False

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._master: int | None = None
        self._slave: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def start(self) -> Self:
        master, slave = os.openpty()
        tty.setraw(slave)
        if self.nonblocking:
            os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.path.with_suffix(".tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, args=(master,), name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def unplug(self) -> None:
        """Close the pty: the host's next read or write fails, as with a pulled USB cable."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def stop(self) -> None:
        self.unplug()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _serve(self, master: int) -> None:
        raise NotImplementedError
