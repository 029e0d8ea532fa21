"""Fixed-rate loops that measure themselves.

    loop = RateLoop(100.0)
    while loop.wait(stop):      # sleeps to the next tick; False once ``stop`` is set
        step()
    stats = loop.take_stats()   # LoopStats since the previous call

Deadlines are absolute (no drift). A tick whose work ran past the next deadline is an
*overrun*: the loop does not try to catch up with a burst, it skips to the next deadline ahead.

A loop that must also react at once to new input (apply a command as it arrives, not up to a
period later) passes an event that the input's subscriber sets::

    while loop.wait(stop, wake=arrived):
        if loop.woken: ...      # early, for new input; the tick schedule is unchanged
        else: ...               # a tick
"""

from __future__ import annotations

import threading
import time

import numpy as np

from bunny.messages import LoopStats


class RateLoop:
    def __init__(self, rate_hz: float, *, window: int = 4096) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.rate_hz = rate_hz
        self.period_ns = round(1e9 / rate_hz)
        self._window = window
        self._next_ns: int | None = None
        self._last_tick_ns: int | None = None
        self._periods_ns: list[int] = []
        self._ticks = 0
        self._overruns = 0
        self._lock = threading.Lock()
        self.woken = False  # the last wait returned early for ``wake``, not for a tick

    #: Longest single wait on a ``wake`` event, so that ``stop`` is still seen promptly [s].
    STOP_POLL_S = 0.05

    def wait(self, stop: threading.Event, wake: threading.Event | None = None) -> bool:
        """Sleep until the next tick, or until ``wake`` is set (then :attr:`woken` is True and
        the event is cleared). Returns False (at once) when ``stop`` is set."""
        now = time.monotonic_ns()
        if self._next_ns is None:
            self._next_ns = now
        else:
            if not self.woken:  # after an early wake the deadline stays (passed: tick at once)
                self._next_ns += self.period_ns
                if now > self._next_ns:  # the last tick's work overran this deadline
                    missed = (now - self._next_ns) // self.period_ns + 1
                    with self._lock:
                        self._overruns += 1
                    self._next_ns += missed * self.period_ns
            self.woken = False
            if wake is None:
                if stop.wait(max(0, self._next_ns - now) * 1e-9):
                    return False
            else:
                while (left_ns := self._next_ns - time.monotonic_ns()) > 0 and not stop.is_set():
                    if wake.wait(min(left_ns * 1e-9, self.STOP_POLL_S)):
                        wake.clear()
                        self.woken = True
                        return not stop.is_set()
        if stop.is_set():
            return False
        tick = time.monotonic_ns()
        with self._lock:
            if self._last_tick_ns is not None and len(self._periods_ns) < self._window:
                self._periods_ns.append(tick - self._last_tick_ns)
            self._last_tick_ns = tick
            self._ticks += 1
        return True

    def take_stats(self) -> LoopStats:
        """Timing since the previous call (then starts a new window)."""
        with self._lock:
            periods = np.asarray(self._periods_ns, dtype=np.float64) * 1e-6
            ticks, overruns = self._ticks, self._overruns
            self._periods_ns, self._ticks, self._overruns = [], 0, 0
        nominal_ms = self.period_ns * 1e-6
        if periods.size == 0:
            return LoopStats(rate_hz=self.rate_hz, ticks=ticks, overruns=overruns,
                             period_p50_ms=0.0, period_p99_ms=0.0, period_max_ms=0.0,
                             jitter_p99_ms=0.0)
        return LoopStats(
            rate_hz=self.rate_hz,
            ticks=ticks,
            overruns=overruns,
            period_p50_ms=float(np.percentile(periods, 50)),
            period_p99_ms=float(np.percentile(periods, 99)),
            period_max_ms=float(periods.max()),
            jitter_p99_ms=float(np.percentile(np.abs(periods - nominal_ms), 99)),
        )
