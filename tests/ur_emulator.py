"""A UR controller emulator for the bridge's tests: the RTDE protocol on port 30004.

It speaks RTDE (protocol version 2) as Universal Robots documents it: the protocol-version
request (``V``), the controller version (``v``), the output recipe setup (``O``: frequency and
variable names, answered with a recipe id and the variables' types, ``NOT_FOUND`` for one it
does not serve), start (``S``), pause (``P``) and the data packages (``U``) it then sends at
the recipe's frequency; the input recipe setup (``I``) and the client's data packages (``U``)
that write input registers.

It also plays the controller's side of ur_rtde's control interface (checked against ur_rtde
1.6.5): the dashboard server (port 29999: version, ``running``, ``stop``, remote control, an
e-series' serial number), the script port
(30003 and 30002: the uploaded control script "runs" once it has arrived) and the part of that
script that reads its command from ``input_int_register_0`` and its arguments from the input
double registers, answering on ``output_int_register_0`` (1: ready for a command, 2: done with
it). Of the script's commands it carries out servoJ (11: the arm moves to the target at up to
``MAX_SPEED``), servoStop (16: it decelerates to rest at ``STOP_DECELERATION``), setWatchdog
(35: from then on an input update must arrive at that minimum frequency, or the script stops
and the arm decelerates, as the controller's RTDE watchdog does), the watchdog kick (38) and
stopScript (255); every other command is answered as done and logged as not emulated. What the
script did is printed (``servoJ started``, ``servoStop``, ``watchdog expired``, ...), for tests.

Run as its own process (ur_rtde's calls keep the interpreter lock while they wait on the
network, so an emulator thread next to the client would never get to answer)::

    python tests/ur_emulator.py --host 127.0.0.7 --major 3

The port is fixed by ur_rtde, so each test takes its own loopback address (127.0.0.x).
"""

from __future__ import annotations

import argparse
import gc
import math
import signal
import socket
import struct
import threading
import time

START = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)
RTDE_PORT = 30004
PROTOCOL_VERSION = 2

DASHBOARD_PORT = 29999
SCRIPT_PORTS = (30002, 30003)
MAX_SPEED = 3.14
"""How fast the emulated arm follows a servoJ target, every joint [rad/s] (the UR5's limit)."""
STOP_DECELERATION = 4.0
"""How the emulated arm decelerates on servoStop or a stopped script, every joint [rad/s^2]."""
READY, DONE = 1, 2
"""``output_int_register_0`` of ur_rtde's control script: ready for a command, done with it."""
SERVOJ, SERVO_STOP, SET_WATCHDOG, KICK_WATCHDOG, STOP_SCRIPT = 11, 16, 35, 38, 255
REALTIME = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
"""Commands the control script processes at once and answers with ready (never done)."""
SAFETY_STATUS_PROTECTIVE_STOP = 1 << 2
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
SAFETY_STATUS_NORMAL = 1  # bit 0: normal mode
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2

TYPES = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D",
    "target_qd": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status_bits": "UINT32",
    "robot_status_bits": "UINT32",
    "runtime_state": "UINT32",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
}
FORMATS = {
    "DOUBLE": "d",
    "VECTOR6D": "6d",
    "INT32": "i",
    "VECTOR6INT32": "6i",
    "UINT32": "I",
    "BOOL": "?",
}


def type_of(name: str) -> str:
    """The RTDE type of an output or input variable, ``NOT_FOUND`` for one not served."""
    if name in TYPES:
        return TYPES[name]
    for prefix, kind in (
        ("output_int_register_", "INT32"),
        ("input_int_register_", "INT32"),
        ("output_double_register_", "DOUBLE"),
        ("input_double_register_", "DOUBLE"),
        ("output_bit_register_", "BOOL"),
        ("input_bit_register_", "BOOL"),
    ):
        if name.startswith(prefix) and name[len(prefix) :].isdigit():
            return kind
    return "NOT_FOUND"


class Controller:
    """The emulated arm and the control script's part, shared by every connection."""

    def __init__(
        self, start: tuple[float, ...], major: int, protective_stop: tuple[float, float] | None
    ) -> None:
        self.lock = threading.Lock()
        self.q = list(start)
        self.qd = [0.0] * 6
        self.major = major
        self.period = 0.002 if major > 3 else 0.008
        self.started = time.monotonic()
        self.protective_stop = protective_stop
        self.after_servo = False
        self.first_servo: float | None = None
        self.after_connect = False
        self.first_connection: float | None = None
        self.inputs: dict[str, float] = {}
        self.output_int = [0] * 48
        self.program_running = False
        self.servo_target: list[float] | None = None
        self.executing = False
        self.watchdog_period: float | None = None
        self.last_input = time.monotonic()
        self.servoj_count = 0
        self._moving = False

    def safety_mode(self) -> int:
        """Protective stop within the ``--protective-stop`` window (seconds after the start,
        after the first servoJ that moves the arm with ``--after-servo``, after the first RTDE
        client connected with ``--after-connect``), else normal."""
        if self.protective_stop is not None:
            origin = (
                self.first_servo
                if self.after_servo
                else self.first_connection
                if self.after_connect
                else self.started
            )
            since = time.monotonic() - origin if origin is not None else -math.inf
            if self.protective_stop[0] <= since < self.protective_stop[1]:
                return SAFETY_MODE_PROTECTIVE_STOP
        return SAFETY_MODE_NORMAL

    def value(self, name: str) -> object:
        with self.lock:
            if name in TYPES:
                return self._variable(name)
            if name.startswith("output_int_register_"):
                return self.output_int[int(name.rsplit("_", 1)[1])]
            if name.startswith("output_double_register_"):
                return 0.0
            if name.startswith("output_bit_register_"):
                return False
            return self.inputs.get(name, 0)

    def _variable(self, name: str) -> object:
        stopped = self.safety_mode() == SAFETY_MODE_PROTECTIVE_STOP
        values: dict[str, object] = {
            "timestamp": time.monotonic() - self.started,
            "target_q": list(self.q),
            "target_qd": list(self.qd),
            "actual_q": list(self.q),
            "actual_qd": list(self.qd),
            "robot_mode": ROBOT_MODE_RUNNING,
            "joint_mode": [253] * 6,  # JOINT_RUNNING_MODE
            "safety_mode": self.safety_mode(),
            "safety_status_bits": SAFETY_STATUS_NORMAL
            | (SAFETY_STATUS_PROTECTIVE_STOP if stopped else 0),
            "robot_status_bits": 0b01 | (0b10 if self.program_running else 0),  # power, program
            "runtime_state": RUNTIME_PLAYING if self.program_running else RUNTIME_STOPPED,
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
        }
        return values[name]

    # The control script's part ------------------------------------------------------------

    def script_loaded(self) -> None:
        with self.lock:
            self.program_running, self.executing = True, False
            self.servo_target, self.watchdog_period = None, None
            self.output_int[0] = READY
            self.last_input = time.monotonic()
        print("control script running", flush=True)

    def stop_script(self, why: str) -> None:
        with self.lock:
            self.program_running, self.servo_target, self.watchdog_period = False, None, None
            self.output_int[0] = 0
        print(f"control script stopped: {why}", flush=True)

    def write_inputs(self, values: dict[str, float]) -> None:
        """A data package from the client: registers written, the script reacts."""
        with self.lock:
            self.inputs.update(values)
            if "input_int_register_0" in values:
                self.last_input = time.monotonic()
            if not self.program_running:
                return
            cmd = int(self.inputs.get("input_int_register_0", 0))
            if cmd in REALTIME:
                self._realtime(cmd)
                self.output_int[0] = READY
            elif cmd == 0:
                self.executing = False
                self.output_int[0] = READY
            elif not self.executing:
                self.executing = True
                message = self._command(cmd)
                self.output_int[0] = DONE if cmd != STOP_SCRIPT else 0
                if message:
                    print(message, flush=True)

    def _realtime(self, cmd: int) -> None:
        if cmd == SERVOJ:
            target = [float(self.inputs.get(f"input_double_register_{k}", 0.0)) for k in range(6)]
            if self.servo_target is None:
                print("servoJ started", flush=True)
            moves = max(abs(a - b) for a, b in zip(target, self.q, strict=True)) > 1e-3
            if self.first_servo is None and moves:
                self.first_servo = time.monotonic()
                print("servoJ moves the arm", flush=True)
            self.servo_target = target
            self.servoj_count += 1
        elif cmd != KICK_WATCHDOG:
            print(f"realtime command {cmd} not emulated", flush=True)

    def _command(self, cmd: int) -> str:
        if cmd == SERVO_STOP:
            self.servo_target = None
            return "servoStop"
        if cmd == SET_WATCHDOG:
            frequency = float(self.inputs.get("input_double_register_0", 10.0))
            self.watchdog_period = 1.0 / frequency
            return f"watchdog set: {frequency:g} Hz"
        if cmd == STOP_SCRIPT:
            self.program_running, self.servo_target, self.watchdog_period = False, None, None
            return "control script stopped: stopScript"
        return f"command {cmd} not emulated (answered as done)"

    def move(self) -> None:
        """One controller period of the arm: toward the servo target, or decelerating."""
        with self.lock:
            now = time.monotonic()
            if self.watchdog_period is not None and now - self.last_input > self.watchdog_period:
                self.program_running, self.servo_target, self.watchdog_period = False, None, None
                self.output_int[0] = 0
                print("watchdog expired: control script stopped", flush=True)
            if self.safety_mode() == SAFETY_MODE_PROTECTIVE_STOP and self.program_running:
                # the controller stops the arm and the program; it must be started again
                self.program_running, self.servo_target, self.watchdog_period = False, None, None
                self.output_int[0] = 0
                print("protective stop: control script stopped", flush=True)
            dt = self.period
            for k in range(6):
                if self.servo_target is not None:
                    step = self.servo_target[k] - self.q[k]
                    step = max(-MAX_SPEED * dt, min(MAX_SPEED * dt, step))
                    self.q[k] += step
                    self.qd[k] = step / dt
                else:
                    speed = abs(self.qd[k])
                    slower = max(0.0, speed - STOP_DECELERATION * dt)
                    self.qd[k] = math.copysign(slower, self.qd[k]) if slower else 0.0
                    self.q[k] += self.qd[k] * dt
            moving = self.servo_target is not None or any(self.qd)
            if self._moving and not moving:
                print(f"arm at rest at {[round(v, 4) for v in self.q]}", flush=True)
            self._moving = moving


def _send(connection: socket.socket, kind: bytes, payload: bytes) -> None:
    connection.sendall(struct.pack(">HB", len(payload) + 3, kind[0]) + payload)


def _receive(connection: socket.socket) -> tuple[bytes, bytes] | None:
    header = _exactly(connection, 3)
    if header is None:
        return None
    size, kind = struct.unpack(">HB", header)
    payload = _exactly(connection, size - 3)
    return (bytes([kind]), payload) if payload is not None else None


def _exactly(connection: socket.socket, count: int) -> bytes | None:
    data = b""
    while len(data) < count:
        chunk = connection.recv(count - len(data))
        if not chunk:
            return None
        data += chunk
    return data


class Session:
    """One RTDE client connection."""

    def __init__(self, connection: socket.socket, controller: Controller) -> None:
        self.connection = connection
        self.controller = controller
        self.outputs: list[str] = []
        self.recipes: list[list[str]] = []
        self.frequency = 125.0
        self.running = threading.Event()
        self.closed = threading.Event()
        self._writing = threading.Lock()

    def _send(self, kind: bytes, payload: bytes) -> None:
        """One message; the replies and the data stream come from two threads."""
        with self._writing:
            _send(self.connection, kind, payload)

    def serve(self) -> None:
        sender = threading.Thread(target=self._stream, daemon=True)
        sender.start()
        try:
            while (message := _receive(self.connection)) is not None:
                self._handle(*message)
        except OSError:
            pass
        finally:
            self.closed.set()
            self.connection.close()

    def _handle(self, kind: bytes, payload: bytes) -> None:
        if kind == b"V":
            (version,) = struct.unpack(">H", payload)
            self._send(b"V", struct.pack(">B", version == PROTOCOL_VERSION))
        elif kind == b"v":
            self._send(b"v", struct.pack(">IIII", self.controller.major, 15, 0, 0))
        elif kind == b"O":
            (self.frequency,) = struct.unpack(">d", payload[:8])
            # ur_rtde ends the list with a comma
            self.outputs = [name for name in payload[8:].decode().split(",") if name]
            types = [type_of(name) for name in self.outputs]
            self._send(b"O", bytes([1]) + ",".join(types).encode())
        elif kind == b"I":
            names = [name for name in payload.decode().split(",") if name]
            print(f"input recipe asked for: {','.join(names)}", flush=True)
            types = [type_of(name) for name in names]
            if "NOT_FOUND" in types:
                self._send(b"I", bytes([0]) + ",".join(types).encode())
                return
            self.recipes.append(names)
            self._send(b"I", bytes([len(self.recipes)]) + ",".join(types).encode())
        elif kind == b"U":
            recipe = payload[0]
            if not 1 <= recipe <= len(self.recipes):
                print(f"data package for unknown input recipe {recipe}", flush=True)
                return
            names = self.recipes[recipe - 1]
            fmt = ">" + "".join(FORMATS[type_of(name)] for name in names)
            values = struct.unpack(fmt, payload[1 : 1 + struct.calcsize(fmt)])
            self.controller.write_inputs(dict(zip(names, values, strict=True)))
        elif kind == b"S":
            # the reply first: a data package before it would be read as the reply
            self._send(b"S", b"\x01")
            self.running.set()
        elif kind == b"P":
            self.running.clear()
            self._send(b"P", b"\x01")

    def _stream(self) -> None:
        next_time = time.monotonic()
        while not self.closed.is_set():
            if not self.running.wait(0.05):
                continue
            fmt, values = ">B", [1]
            for name in self.outputs:
                fmt += FORMATS[type_of(name)]
                value = self.controller.value(name)
                values.extend(value if isinstance(value, list) else [value])
            try:
                self._send(b"U", struct.pack(fmt, *values))
            except OSError:
                return
            next_time += 1.0 / self.frequency
            time.sleep(max(0.0, next_time - time.monotonic()))


def serve_dashboard(connection: socket.socket, controller: Controller) -> None:
    """The dashboard server's few answers ur_rtde asks for; anything else is not understood."""
    version = "5.11.1.108318" if controller.major > 3 else "3.15.7.106331"
    reader = connection.makefile("r", encoding="utf-8", newline="\n")
    try:
        connection.sendall(b"Connected: Universal Robots Dashboard Server\n")
        for line in reader:
            query = line.strip()
            with controller.lock:
                running = controller.program_running
            # UR documents "PolyscopeVersion" (ur_rtde's dashboard client sends that spelling)
            if query.lower() == "polyscopeversion":
                answer = f"URSoftware {version} (Dec 06 2021)"
            elif query == "running":
                answer = f"Program running: {'true' if running else 'false'}"
            elif query == "is in remote control":
                answer = "true"
            elif query == "get serial number" and controller.major > 3:
                # PolyScope 5.6+ answers digits only (ur_rtde 1.6's control interface asks an
                # e-series for it, and refuses one whose answer is not a number)
                answer = "20215500001"
            elif query == "stop":
                controller.stop_script("dashboard stop")
                answer = "Stopped"
            elif query == "robotmode":
                answer = "Robotmode: RUNNING"
            elif query == "safetystatus":
                answer = "Safetystatus: NORMAL"
            else:
                answer = f"could not understand: '{query}'"
            connection.sendall(answer.encode() + b"\n")
    except OSError:
        pass
    finally:
        connection.close()


def serve_script(connection: socket.socket, controller: Controller) -> None:
    """The script port: a program that has arrived (nothing more for 0.1 s) starts running."""
    connection.settimeout(0.1)
    script = b""
    try:
        while True:
            try:
                chunk = connection.recv(65536)
            except TimeoutError:
                if script:
                    print(f"control script received ({len(script)} bytes)", flush=True)
                    controller.script_loaded()
                    script = b""
                continue
            if not chunk:
                break
            script += chunk
    except OSError:
        pass
    finally:
        connection.close()


def accept_forever(
    server: socket.socket, stop: threading.Event, handler, controller: Controller
) -> None:
    while not stop.is_set():
        try:
            connection, _ = server.accept()
        except TimeoutError:
            continue
        except OSError:
            return
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=handler, args=(connection, controller), daemon=True).start()


def move_forever(controller: Controller, stop: threading.Event) -> None:
    next_time = time.monotonic()
    while not stop.is_set():
        controller.move()
        next_time += controller.period
        time.sleep(max(0.0, next_time - time.monotonic()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.7")
    parser.add_argument("--major", type=int, default=3, help="controller major version")
    parser.add_argument(
        "--protective-stop",
        type=float,
        nargs=2,
        metavar=("FROM", "UNTIL"),
        help="report a protective stop from FROM until UNTIL seconds after the start",
    )
    parser.add_argument(
        "--after-servo",
        action="store_true",
        help="count the --protective-stop window from the first servoJ that moves the arm",
    )
    parser.add_argument(
        "--after-connect",
        action="store_true",
        help="count the --protective-stop window from the first RTDE client's connection",
    )
    args = parser.parse_args()
    window = tuple(args.protective_stop) if args.protective_stop else None
    controller = Controller(START, args.major, window)  # type: ignore[arg-type]
    controller.after_servo = args.after_servo
    controller.after_connect = args.after_connect
    server = socket.create_server((args.host, RTDE_PORT), reuse_port=False)
    server.settimeout(0.2)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    servers = []
    for port, handler in (
        (DASHBOARD_PORT, serve_dashboard),
        *((port, serve_script) for port in SCRIPT_PORTS),
    ):
        other = socket.create_server((args.host, port), reuse_port=False)
        other.settimeout(0.2)
        servers.append(other)
        threading.Thread(
            target=accept_forever, args=(other, stop, handler, controller), daemon=True
        ).start()
    threading.Thread(target=move_forever, args=(controller, stop), daemon=True).start()
    # a controller is real-time: no pause of the collector over the start-up heap mid-cycle
    # (aapf_service/heap.py says why)
    gc.collect()
    gc.freeze()
    print(f"emulator listening on {args.host}:{RTDE_PORT}", flush=True)
    while not stop.is_set():
        try:
            connection, _ = server.accept()
        except TimeoutError:
            continue
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with controller.lock:
            if controller.first_connection is None:
                controller.first_connection = time.monotonic()
        print("RTDE client connected", flush=True)
        threading.Thread(target=Session(connection, controller).serve, daemon=True).start()
    server.close()
    for other in servers:
        other.close()


if __name__ == "__main__":
    main()
