"""One Universal Robots arm (UR5e and its e-Series kin) through ``ur-rtde``: servoJ at 500 Hz.

ur-rtde uploads its control script and streams ``servoJ`` targets over RTDE; the controller
interpolates between them. The robot-driver's control loop runs at its own rate (200 Hz by
default), so a thread of this class sends servoJ every 2 ms towards the last safe target, each
step capped at ``v_max / 500 Hz`` and the target clipped to the joint range: the limits hold
here too, beyond the safety layer, and a stalled driver loop leaves the arm holding its target.

A **protective stop** (the controller's own: a collision, a limit of its safety configuration)
stops the program. The thread sees it in RTDE's safety status, stops sending, and the arm reports
it (``protective_stops``, ``protective_stopped``). :meth:`release` (the operator's release after
an e-stop) unlocks it through the dashboard server (UR refuses for 5 s after the stop: a clear
error says so), uploads the control script again and servos on from where the joints are.
:meth:`stop` (the service's e-stop) triggers a protective stop itself, so the UR's safety system
holds the arm, and a release works the same way for both.

ur-rtde's calls hold Python's GIL while they wait on the network, so calls stay short: no
``waitPeriod`` (the thread sleeps in Python) and no blocking moves.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..safety import JointLimits
from .base import DriverError

log = logging.getLogger("bunny.robot-driver.ur")

SERVO_HZ = 500.0
SERVO_LOOKAHEAD_S = 0.1  # ur-rtde's range [0.03, 0.2]: smoothing against latency
SERVO_GAIN = 300  # ur-rtde's range [100, 2000]
SERVO_STOP_DECEL_RAD_S2 = 10.0
PROGRAM_START_TIMEOUT_S = 3.0
PROTECTIVE_STOPPED_AT_START = ("UR at {host} is protective-stopped: inspect the cause, unlock it on the teach "
                               "pendant, then start the driver again")


@dataclass(frozen=True)
class URInterfaces:
    """ur-rtde's three clients of one controller."""

    control: Any  # rtde_control.RTDEControlInterface
    receive: Any  # rtde_receive.RTDEReceiveInterface
    dashboard: Any  # dashboard_client.DashboardClient


def _sdk_interfaces(host: str) -> URInterfaces:
    try:
        import dashboard_client
        import rtde_control
        import rtde_receive
    except ImportError as exc:
        raise DriverError("the UR backend needs ur-rtde: pip install 'bunny-teleop[ur]' (wheels for Linux x86_64 "
                          f"and Windows, Python 3.11-3.12; elsewhere it builds from source with Boost): {exc}") from exc

    try:
        receive = rtde_receive.RTDEReceiveInterface(host, SERVO_HZ)
        if receive.isProtectiveStopped():  # the control script would not start: say why
            receive.disconnect()
            raise DriverError(PROTECTIVE_STOPPED_AT_START.format(host=host))
        control = rtde_control.RTDEControlInterface(host, SERVO_HZ)
        dashboard = dashboard_client.DashboardClient(host)
        dashboard.connect()
    except RuntimeError as exc:
        raise DriverError(f"UR at {host}: {exc}") from exc
    return URInterfaces(control, receive, dashboard)


class URArm:
    def __init__(self, host: str, limits: JointLimits, *,
                 make_interfaces: Callable[[str], URInterfaces] = _sdk_interfaces,
                 servo_hz: float = SERVO_HZ) -> None:
        self.host = host
        self.limits = limits
        self.servo_hz = servo_hz
        self._make = make_interfaces
        self.ur: URInterfaces | None = None
        self._target: np.ndarray | None = None  # the last safe target (the thread servos towards it)
        self._sent: np.ndarray | None = None  # the last servoJ target
        self._lock = threading.Lock()
        self._run = threading.Event()
        self._held = False  # after stop() or a protective stop: nothing is sent until release()
        self._thread: threading.Thread | None = None
        self.protective_stopped = False
        self.protective_stops = 0
        self.servo_commands = 0
        self.errors = 0
        self.clamped = 0

    # -- lifecycle
    def connect(self) -> None:
        self.ur = self._make(self.host)
        if self.ur.receive.isProtectiveStopped():
            raise DriverError(PROTECTIVE_STOPPED_AT_START.format(host=self.host))
        q = self._measured_q()
        with self._lock:
            self._target, self._sent, self._held = q, q, False
        self._run.set()
        self._thread = threading.Thread(target=self._servo_loop, name=f"ur-servo-{self.host}", daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        self._run.clear()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        if self.ur is not None:
            for call in (lambda: self.ur.control.servoStop(SERVO_STOP_DECEL_RAD_S2), self.ur.control.stopScript,
                         self.ur.control.disconnect, self.ur.receive.disconnect, self.ur.dashboard.disconnect):
                try:
                    call()
                except RuntimeError as exc:  # a controller already gone: nothing left to stop
                    log.debug("UR at %s: %s", self.host, exc)
            self.ur = None

    # -- the driver's calls
    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_rad, dq_rad_s, effort_nm), 6 each (effort: the controller's target joint moments)."""
        r = self._connected().receive
        return self._measured_q(), np.array(r.getActualQd(), dtype=float), np.array(r.getTargetMoment(), dtype=float)

    def send(self, q_rad: np.ndarray) -> None:
        """The new target: clipped to the joint range; the servo thread moves towards it at the speed caps."""
        if not np.all(np.isfinite(q_rad)):  # never reaches the arm (np.clip keeps NaN)
            self.errors += 1
            log.error("UR at %s: refused a non-finite target %s", self.host, q_rad)
            return
        q = np.clip(np.asarray(q_rad, dtype=float), self.limits.lower_rad, self.limits.upper_rad)
        if not np.array_equal(q, np.asarray(q_rad)):
            self.clamped += 1
        with self._lock:
            self._target = q

    def stop(self) -> None:
        """E-stop: nothing more is sent, and a protective stop makes the controller hold the arm."""
        with self._lock:
            self._held = True
        if self.ur is not None:
            try:
                self.ur.control.triggerProtectiveStop()
            except RuntimeError as exc:
                self.errors += 1
                log.error("UR at %s: protective stop failed (%s); stopping the servo", self.host, exc)
                self.ur.control.servoStop(SERVO_STOP_DECEL_RAD_S2)

    def release(self) -> None:
        """Unlock a protective stop, start the control script again, and servo on from the measured joints."""
        ur = self._connected()
        if ur.receive.isProtectiveStopped():
            try:
                ur.dashboard.unlockProtectiveStop()
            except RuntimeError as exc:
                raise DriverError(f"UR at {self.host}: {exc}") from exc
            ur.dashboard.closeSafetyPopup()
            if not self._wait(lambda: not ur.receive.isProtectiveStopped()):
                raise DriverError(f"UR at {self.host}: still protective-stopped after unlocking")
        if not ur.control.isProgramRunning():
            ur.control.reuploadScript()
            if not self._wait(ur.control.isProgramRunning):
                raise DriverError(f"UR at {self.host}: the control script did not start again")
        q = self._measured_q()
        with self._lock:
            self._target, self._sent, self._held = q, q, False
        self.protective_stopped = False

    # -- inside
    def _connected(self) -> URInterfaces:
        if self.ur is None:
            raise DriverError(f"UR at {self.host}: not connected")
        return self.ur

    def _measured_q(self) -> np.ndarray:
        q = np.array(self._connected().receive.getActualQ(), dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            self.errors += 1
            raise DriverError(f"UR at {self.host}: measured joints not usable ({q})")
        return q

    @staticmethod
    def _wait(done: Callable[[], bool], timeout_s: float = PROGRAM_START_TIMEOUT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if done():
                return True
            time.sleep(0.01)
        return False

    def _servo_loop(self) -> None:
        dt = 1.0 / self.servo_hz
        step_max = self.limits.v_max_rad_s * dt * 1.0001
        next_t = time.monotonic()
        while self._run.is_set():
            next_t += dt
            self._servo_once(dt, step_max)
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:  # late (a stalled process): do not burst to catch up
                next_t = time.monotonic()

    def _servo_once(self, dt: float, step_max: np.ndarray) -> None:
        ur = self.ur
        if ur is None:
            return
        if ur.receive.isProtectiveStopped():
            if not self.protective_stopped:
                self.protective_stopped = True
                self.protective_stops += 1
                log.error("UR at %s: protective stop; holding until released", self.host)
            with self._lock:
                self._held = True
            return
        with self._lock:
            if self._held or self._target is None or self._sent is None:
                return
            q = self._sent + np.clip(self._target - self._sent, -step_max, step_max)
        try:
            ok = ur.control.servoJ([float(x) for x in q], 0.0, 0.0, dt, SERVO_LOOKAHEAD_S, SERVO_GAIN)
        except RuntimeError as exc:
            ok = False
            log.warning("UR at %s: servoJ failed: %s", self.host, exc)
        if not ok:
            self.errors += 1
            return
        self.servo_commands += 1
        with self._lock:
            self._sent = q
