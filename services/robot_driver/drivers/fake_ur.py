"""A fake Universal Robots controller on loopback that speaks the real protocols (tests, demos).

``ur-rtde`` (the UR backend's SDK) talks to a controller on three TCP ports of one address:

- **RTDE** (30004): binary packets (big-endian ``uint16 size, uint8 type``, payload). A client
  negotiates protocol version 2, asks the controller version, declares an output recipe (variables
  and a frequency; the controller answers their types) and input recipes (the registers it will
  write), starts, then gets data packages at the recipe's rate and sends input packages.
- **Secondary/real-time script port** (30003, also 30002): URScript text. ur-rtde uploads its
  control script there; the controller runs it.
- **Dashboard server** (29999): text lines (``is in remote control``, ``unlock protective stop``, ...).

The fake binds them on one loopback address (each test its own ``127.0.0.N``, as ports are fixed)
and emulates what the uploaded control script does with the registers: it signals ready on
``output_int_register_0`` (1), takes a command number from ``input_int_register_0``, its
arguments from ``input_double_register_*``, answers non-streaming commands with done (2) until the
client clears the command (0), and servos the joints towards the last ``servoJ`` target at 500 Hz.
A protective stop (:meth:`protective_stop`) stops the program and freezes the joints as the real
controller does; the dashboard's ``unlock protective stop`` clears it, after which the client must
upload its script again.
"""

from __future__ import annotations

import logging
import multiprocessing
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

log = logging.getLogger("bunny.fake-ur")

RTDE_PORT = 30004
SCRIPT_PORTS = (30002, 30003)
DASHBOARD_PORT = 29999

# RTDE packet types (ASCII letters on the wire)
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

# Control script register protocol
READY_FOR_CMD = 1
DONE_WITH_CMD = 2
#: Commands the client streams without waiting for done (servoJ, speedJ, servoL, speedL, servoC,
#: watchdog...): the script keeps signalling ready while it follows them.
STREAMING_CMDS = frozenset({9, 10, 11, 12, 13, 14, 23, 24, 51, 56, 57})
SERVOJ_CMD = 11
SERVO_STOP_CMD = 16
STOP_J_CMD = 33
TRIGGER_PROTECTIVE_STOP_CMD = 31
STOP_SCRIPT_CMD = 255

# Runtime states (RTDE runtime_state) and status bits
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
STATUS_POWER_ON = 1 << 0
STATUS_PROGRAM_RUNNING = 1 << 1
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_PROTECTIVE_STOPPED = 1 << 2

_FMT = {"BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
        "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I"}

#: RTDE output variables (UR's RTDE guide) and their types; registers are added below.
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D", "actual_current_window": "VECTOR6D", "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D", "target_TCP_speed": "VECTOR6D", "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D", "actual_execution_time": "DOUBLE", "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32", "safety_mode": "INT32", "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE", "actual_joint_voltage": "VECTOR6D", "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32", "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32", "safety_status_bits": "UINT32", "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE", "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32", "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE", "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32", "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32", "ft_raw_wrench": "VECTOR6D", "payload": "DOUBLE",
    "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D", "script_control_line": "UINT32",
    "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
    "actual_robot_energy_consumed": "DOUBLE", "actual_robot_braking_energy_dissipated": "DOUBLE",
}
INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE", "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8", "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8", "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE", "external_force_torque": "VECTOR6D",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
}
N_REGISTERS = 48
for _i in range(N_REGISTERS):
    for _kind, _t in (("int", "INT32"), ("double", "DOUBLE")):
        OUTPUT_TYPES[f"output_{_kind}_register_{_i}"] = _t
        OUTPUT_TYPES[f"input_{_kind}_register_{_i}"] = _t
        INPUT_TYPES[f"input_{_kind}_register_{_i}"] = _t
for _i in range(64, 128):
    OUTPUT_TYPES[f"output_bit_register_{_i}"] = "BOOL"
    OUTPUT_TYPES[f"input_bit_register_{_i}"] = "BOOL"
    INPUT_TYPES[f"input_bit_register_{_i}"] = "BOOL"


#: Values per variable of the vector types (the others: one).
_WIDTH = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}


def _struct(types: list[str]) -> struct.Struct:
    return struct.Struct(">" + "".join(_FMT[t] for t in types))


def _packet(kind: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), kind) + payload


@dataclass
class _Recipe:
    names: list[str]
    types: list[str]
    codec: struct.Struct = field(init=False)

    def __post_init__(self) -> None:
        self.codec = _struct(self.types)


class FakeURController:
    """One simulated UR arm (6 joints) answering ur-rtde on ``host``'s RTDE, script and dashboard ports."""

    def __init__(self, host: str = "127.0.0.2", *, q0_rad: np.ndarray | None = None,
                 version: tuple[int, int, int, int] = (5, 11, 0, 0), tau_s: float = 0.01,
                 remote_control: bool = True, unlock_delay_s: float = 5.0) -> None:
        self.host = host
        self.version = version
        self.tau_s = tau_s
        self.remote_control = remote_control
        self.unlock_delay_s = unlock_delay_s
        self._stopped_at = 0.0
        self.q_rad = np.zeros(6) if q0_rad is None else np.array(q0_rad, dtype=float)
        self.qd_rad_s = np.zeros(6)
        self.servo_target_rad: np.ndarray | None = None
        self.int_in = [0] * N_REGISTERS
        self.double_in = [0.0] * N_REGISTERS
        self.int_out = [0] * N_REGISTERS
        self.double_out = [0.0] * N_REGISTERS
        self.runtime_state = RUNTIME_STOPPED
        self.safety_mode = SAFETY_MODE_NORMAL
        self.protective_stopped = False
        self.scripts: list[str] = []
        self.dashboard_log: list[str] = []
        self.commands: list[int] = []  # non-streaming commands the script executed, in order
        self.servo_ticks = 0
        self.bad_packets = 0
        self.packets_in = 0
        self.on_servoj: Callable[[np.ndarray], None] | None = None
        self._executing = False
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers: list[socket.socket] = []
        self._conns: list[socket.socket] = []
        self._t0 = time.monotonic()

    # -- lifecycle
    def start(self) -> FakeURController:
        self._stop.clear()
        for port, handler in ((RTDE_PORT, self._serve_rtde), (DASHBOARD_PORT, self._serve_dashboard),
                              *((p, self._serve_script) for p in SCRIPT_PORTS)):
            srv = socket.create_server((self.host, port), reuse_port=False)
            srv.settimeout(0.1)
            self._servers.append(srv)
            self._spawn(self._accept, srv, handler)
        self._spawn(self._controller)
        return self

    def stop(self) -> None:
        self._stop.set()
        for s in self._servers + self._conns:
            try:
                s.close()
            except OSError:
                pass
        for t in self._threads:
            t.join(2.0)
        self._servers, self._conns, self._threads = [], [], []

    def __enter__(self) -> FakeURController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _spawn(self, target: Callable[..., None], *args: object) -> None:
        t = threading.Thread(target=target, args=args, daemon=True, name=f"fake-ur-{target.__name__}")
        t.start()
        self._threads.append(t)

    def _accept(self, srv: socket.socket, handler: Callable[[socket.socket], None]) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conns.append(conn)
            self._spawn(handler, conn)

    # -- what tests do to the robot
    def protective_stop(self) -> None:
        """As a collision detected by the controller: the program stops, the joints freeze."""
        with self._lock:
            self.protective_stopped = True
            self._stopped_at = time.monotonic()
            self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP
            self._end_program()

    @property
    def program_running(self) -> bool:
        return self.runtime_state == RUNTIME_PLAYING

    def _end_program(self) -> None:
        self.runtime_state = RUNTIME_STOPPED
        self.servo_target_rad = None
        self.qd_rad_s = np.zeros(6)
        self.int_out[0] = 0

    # -- the controller: joints and the control script's register protocol, at 500 Hz
    def _controller(self) -> None:
        dt = 0.002
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += dt
            with self._lock:
                if self.program_running:
                    self._script_step()
                if self.servo_target_rad is not None and not self.protective_stopped:
                    alpha = 1.0 - np.exp(-dt / self.tau_s)
                    step = alpha * (self.servo_target_rad - self.q_rad)
                    self.q_rad = self.q_rad + step
                    self.qd_rad_s = step / dt
                else:
                    self.qd_rad_s = np.zeros(6)
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _script_step(self) -> None:
        cmd = self.int_in[0]
        if cmd == 0:
            self._executing = False
            self.int_out[0] = READY_FOR_CMD
        elif cmd in STREAMING_CMDS:
            if cmd == SERVOJ_CMD:
                q = np.array(self.double_in[0:6])
                if np.all(np.isfinite(q)):
                    self.servo_target_rad = q
                    self.servo_ticks += 1
                    if self.on_servoj is not None:
                        self.on_servoj(q)
            self.int_out[0] = READY_FOR_CMD
        elif not self._executing:
            self._executing = True
            self.commands.append(cmd)
            if cmd == STOP_SCRIPT_CMD:
                self._end_program()
                return
            if cmd == TRIGGER_PROTECTIVE_STOP_CMD:
                self.protective_stop()
                return
            if cmd in (SERVO_STOP_CMD, STOP_J_CMD):  # stop where the joints are
                self.servo_target_rad = None
            self.int_out[0] = DONE_WITH_CMD

    def _run_script(self, text: str) -> None:
        with self._lock:
            self.scripts.append(text)
            if self.protective_stopped:
                log.info("fake UR %s: script refused while protective-stopped", self.host)
                return
            if "rtde_control" in text:
                self.int_in[0] = 0
                self._executing = False
                self.int_out[0] = READY_FOR_CMD
                self.runtime_state = RUNTIME_PLAYING

    # -- RTDE
    def _output_value(self, name: str) -> object:
        q = self.q_rad
        if name == "timestamp":
            return time.monotonic() - self._t0
        if name in ("actual_q", "target_q"):
            return tuple(q)
        if name in ("actual_qd", "target_qd"):
            return tuple(self.qd_rad_s)
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_mode":
            return ROBOT_MODE_RUNNING
        if name == "safety_mode" or name == "safety_status":
            return self.safety_mode
        if name == "robot_status_bits":
            return STATUS_POWER_ON | (STATUS_PROGRAM_RUNNING if self.program_running else 0)
        if name == "safety_status_bits":
            return SAFETY_BIT_PROTECTIVE_STOPPED if self.protective_stopped else SAFETY_BIT_NORMAL
        if name in ("speed_scaling", "target_speed_fraction"):
            return 1.0
        if name == "joint_mode":
            return (253,) * 6  # JOINT_RUNNING_MODE
        for prefix, regs in (("output_int_register_", self.int_out), ("output_double_register_", self.double_out),
                             ("input_int_register_", self.int_in), ("input_double_register_", self.double_in)):
            if name.startswith(prefix):
                return regs[int(name[len(prefix):])]
        t = OUTPUT_TYPES[name]
        n = _WIDTH.get(t, 1)
        zero: object = False if t == "BOOL" else 0
        return zero if n == 1 else (zero,) * n

    def _serve_rtde(self, conn: socket.socket) -> None:
        outputs: _Recipe | None = None
        inputs: dict[int, _Recipe] = {}
        freq_hz = 500.0
        sending = threading.Event()
        send_lock = threading.Lock()

        def send(kind: int, payload: bytes = b"") -> None:
            with send_lock:
                conn.sendall(_packet(kind, payload))

        def stream(recipe: _Recipe) -> None:
            next_t = time.monotonic()
            while not self._stop.is_set() and sending.is_set():
                next_t += 1.0 / freq_hz
                with self._lock:
                    values: list[object] = []
                    for n in recipe.names:
                        v = self._output_value(n)
                        values.extend(v if isinstance(v, tuple) else (v,))
                try:
                    send(DATA_PACKAGE, bytes([1]) + recipe.codec.pack(*values))
                except OSError:
                    return
                time.sleep(max(0.0, next_t - time.monotonic()))

        buf = b""
        try:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(65536)
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while len(buf) >= 3:
                    size, kind = struct.unpack_from(">HB", buf)
                    if size < 3:
                        self.bad_packets += 1
                        return
                    if len(buf) < size:
                        break
                    payload, buf = buf[3:size], buf[size:]
                    self.packets_in += 1
                    log.debug("fake UR %s: RTDE %s %r", self.host, chr(kind), payload[:200])
                    if kind == REQUEST_PROTOCOL_VERSION:
                        (version,) = struct.unpack(">H", payload)
                        send(kind, bytes([1 if version in (1, 2) else 0]))
                    elif kind == GET_URCONTROL_VERSION:
                        send(kind, struct.pack(">4I", *self.version))
                    elif kind == SETUP_OUTPUTS:
                        (freq_hz,) = struct.unpack_from(">d", payload)
                        freq_hz = min(freq_hz, 500.0) if freq_hz > 0 else 500.0
                        names = [n for n in payload[8:].decode().split(",") if n]
                        types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
                        if "NOT_FOUND" in types:
                            log.warning("fake UR %s: unknown outputs %s", self.host,
                                        [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"])
                            send(kind, bytes([0]) + ",".join(types).encode())
                        else:
                            outputs = _Recipe(names, types)
                            send(kind, bytes([1]) + ",".join(types).encode())
                    elif kind == SETUP_INPUTS:
                        names = [n for n in payload.decode().split(",") if n]
                        types = [INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
                        if "NOT_FOUND" in types:
                            send(kind, bytes([0]) + ",".join(types).encode())
                        else:
                            rid = len(inputs) + 1
                            inputs[rid] = _Recipe(names, types)
                            send(kind, bytes([rid]) + ",".join(types).encode())
                    elif kind == START:
                        send(kind, bytes([1 if outputs is not None else 0]))
                        if outputs is not None and not sending.is_set():
                            sending.set()
                            self._spawn(stream, outputs)
                    elif kind == PAUSE:
                        sending.clear()
                        send(kind, bytes([1]))
                    elif kind == DATA_PACKAGE:
                        rid = payload[0]
                        recipe = inputs.get(rid)
                        if recipe is None or len(payload) - 1 != recipe.codec.size:
                            self.bad_packets += 1
                            continue
                        self._set_inputs(recipe, recipe.codec.unpack(payload[1:]))
                    elif kind == TEXT_MESSAGE:
                        pass
                    else:
                        self.bad_packets += 1
        finally:
            sending.clear()
            try:
                conn.close()
            except OSError:
                pass

    def _set_inputs(self, recipe: _Recipe, values: tuple[object, ...]) -> None:
        with self._lock:
            i = 0
            for name, t in zip(recipe.names, recipe.types, strict=True):
                n = _WIDTH.get(t, 1)
                v = values[i] if n == 1 else values[i:i + n]
                i += n
                if name.startswith("input_int_register_"):
                    self.int_in[int(name[19:])] = int(v)  # type: ignore[call-overload]
                elif name.startswith("input_double_register_"):
                    self.double_in[int(name[22:])] = float(v)  # type: ignore[arg-type]

    # -- script port and dashboard
    def _serve_script(self, conn: socket.socket) -> None:
        text = b""
        conn.settimeout(0.05)
        while not self._stop.is_set():
            try:
                chunk = conn.recv(65536)
            except TimeoutError:
                if text:  # a whole script arrived (the client keeps the socket open)
                    self._run_script(text.decode(errors="replace"))
                    text = b""
                continue
            except OSError:
                break
            if not chunk:
                break
            text += chunk
        if text:
            self._run_script(text.decode(errors="replace"))

    def _serve_dashboard(self, conn: socket.socket) -> None:
        f = conn.makefile("rwb", buffering=0)
        try:
            f.write(b"Connected: Universal Robots Dashboard Server\n")
            while not self._stop.is_set():
                line = f.readline()
                if not line:
                    return
                request = line.decode().strip()
                self.dashboard_log.append(request)
                f.write((self._dashboard(request) + "\n").encode())
        except OSError:
            return

    def _dashboard(self, request: str) -> str:
        with self._lock:
            if request == "is in remote control":
                return "true" if self.remote_control else "false"
            if request == "PolyscopeVersion":
                return "URSoftware {}.{}.{}.{} (Dec 24 2026)".format(*self.version)
            if request == "get serial number":
                return "20235500001"
            if request == "get robot model":
                return "UR5"
            if request == "robotmode":
                return "Robotmode: RUNNING"
            if request == "safetystatus" or request == "safetymode":
                return ("Safetystatus: PROTECTIVE_STOP" if self.protective_stopped else "Safetystatus: NORMAL")
            if request == "unlock protective stop":
                if self.protective_stopped and time.monotonic() - self._stopped_at < self.unlock_delay_s:
                    # UR's own words: the controller refuses for 5 s after the stop
                    return ("Cannot unlock protective stop until 5s after occurrence. "
                            "Always inspect cause of protective stop before unlocking")
                self.protective_stopped = False
                self.safety_mode = SAFETY_MODE_NORMAL
                return "Protective stop releasing"
            if request == "close safety popup":
                return "closing safety popup"
            if request == "programState":
                return "PLAYING rtde_control" if self.program_running else "STOPPED <unnamed>"
            if request == "running":
                return f"Program running: {'true' if self.program_running else 'false'}"
            if request == "stop":
                self._end_program()
                return "Stopped"
            return f"could not understand: '{request}'"


class FakeURProcess:
    """A :class:`FakeURController` in a child process, driven from this one.

    ur-rtde's calls hold Python's GIL while they wait on their sockets, so a controller serving
    them from a thread of the same process would never get to answer.
    """

    def __init__(self, host: str = "127.0.0.2", **kwargs: object) -> None:
        self.host = host
        self._kwargs = kwargs
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None

    def start(self) -> FakeURProcess:
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, args=(child, self.host, self._kwargs), daemon=True,
                                 name=f"fake-ur-{self.host}")
        self._proc.start()
        self._conn = parent
        if not parent.poll(20.0) or parent.recv() != "ready":
            raise RuntimeError(f"fake UR on {self.host} did not start")
        return self

    def call(self, method: str, *args: object) -> Any:
        if self._conn is None:
            raise RuntimeError(f"fake UR on {self.host} is not started")
        self._conn.send((method, args))
        ok, value = self._conn.recv()
        if not ok:
            raise RuntimeError(value)
        return value

    def protective_stop(self) -> None:
        self.call("protective_stop")

    def snapshot(self) -> dict[str, Any]:
        """The controller's state: q_rad, servo_ticks, commands, scripts, dashboard_log, ..."""
        return dict(self.call("snapshot"))

    def stop(self) -> None:
        if self._conn is not None:
            try:
                self.call("quit")
            except (OSError, EOFError, RuntimeError):
                pass
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
            self._proc = None

    def __enter__(self) -> FakeURProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _child(conn: Connection, host: str, kwargs: dict[str, Any]) -> None:
    fake = FakeURController(host, **kwargs).start()
    conn.send("ready")
    try:
        while True:
            method, args = conn.recv()
            if method == "quit":
                conn.send((True, None))
                return
            try:
                if method == "snapshot":
                    with fake._lock:
                        value: Any = {
                            "q_rad": fake.q_rad.copy(), "servo_target_rad": fake.servo_target_rad,
                            "servo_ticks": fake.servo_ticks, "commands": list(fake.commands),
                            "scripts": len(fake.scripts), "dashboard_log": list(fake.dashboard_log),
                            "program_running": fake.program_running, "protective_stopped": fake.protective_stopped,
                            "bad_packets": fake.bad_packets}
                else:
                    value = getattr(fake, method)(*args)
                conn.send((True, value))
            except Exception as exc:  # report to the test, keep serving
                conn.send((False, f"{type(exc).__name__}: {exc}"))
    except (EOFError, OSError):
        return
    finally:
        fake.stop()
