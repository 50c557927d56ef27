"""A UR controller emulator for the bridge's tests: the RTDE protocol on port 30004.

It speaks RTDE (protocol version 2) as Universal Robots documents it: the protocol-version
request (``V``), the controller version (``v``), the output recipe setup (``O``: frequency and
variable names, answered with a recipe id and the variables' types, ``NOT_FOUND`` for one it
does not serve), start (``S``), pause (``P``) and the data packages (``U``) it then sends at
the recipe's frequency. The arm stands still at ``--start`` (the control path, with the
script port and the register protocol of ur_rtde's control script, is not emulated yet).

Run as its own process (ur_rtde's calls keep the interpreter lock while they wait on the
network, so an emulator thread next to the client would never get to answer)::

    python tests/ur_emulator.py --host 127.0.0.7 --major 3

The port is fixed by ur_rtde, so each test takes its own loopback address (127.0.0.x).
"""

from __future__ import annotations

import argparse
import signal
import socket
import struct
import threading
import time

START = (0.0, -1.5707, 0.0, -1.5707, 1.5707, 0.0)
RTDE_PORT = 30004
PROTOCOL_VERSION = 2

ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
SAFETY_STATUS_NORMAL = 1  # bit 0: normal mode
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
FORMATS = {"DOUBLE": "d", "VECTOR6D": "6d", "INT32": "i", "VECTOR6INT32": "6i", "UINT32": "I"}


class Controller:
    """The emulated arm's state, read by every connection."""

    def __init__(
        self, start: tuple[float, ...], major: int, protective_stop: tuple[float, float] | None
    ) -> None:
        self.q = list(start)
        self.major = major
        self.started = time.monotonic()
        self.protective_stop = protective_stop

    def safety_mode(self) -> int:
        """Protective stop within the ``--protective-stop`` window, else normal."""
        if self.protective_stop is not None:
            since = time.monotonic() - self.started
            if self.protective_stop[0] <= since < self.protective_stop[1]:
                return SAFETY_MODE_PROTECTIVE_STOP
        return SAFETY_MODE_NORMAL

    def value(self, name: str) -> object:
        values: dict[str, object] = {
            "timestamp": time.monotonic() - self.started,
            "target_q": self.q,
            "target_qd": [0.0] * 6,
            "actual_q": self.q,
            "actual_qd": [0.0] * 6,
            "robot_mode": ROBOT_MODE_RUNNING,
            "joint_mode": [253] * 6,  # JOINT_RUNNING_MODE
            "safety_mode": self.safety_mode(),
            "safety_status_bits": SAFETY_STATUS_NORMAL,
            "robot_status_bits": 0b11,  # power on, program running
            "runtime_state": RUNTIME_PLAYING,
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
        }
        return values[name]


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
        self.frequency = 125.0
        self.running = threading.Event()
        self.closed = threading.Event()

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
            _send(self.connection, b"V", struct.pack(">B", version == PROTOCOL_VERSION))
        elif kind == b"v":
            _send(self.connection, b"v", struct.pack(">IIII", self.controller.major, 15, 0, 0))
        elif kind == b"O":
            (self.frequency,) = struct.unpack(">d", payload[:8])
            # ur_rtde ends the list with a comma
            self.outputs = [name for name in payload[8:].decode().split(",") if name]
            types = [TYPES.get(name, "NOT_FOUND") for name in self.outputs]
            _send(self.connection, b"O", bytes([1]) + ",".join(types).encode())
        elif kind == b"I":
            names = [name for name in payload.decode().split(",") if name]
            print(f"input recipe asked for: {','.join(names)}", flush=True)
            _send(self.connection, b"I", bytes([0]) + ",".join(["IN_USE"] * len(names)).encode())
        elif kind == b"S":
            self.running.set()
            _send(self.connection, b"S", b"\x01")
        elif kind == b"P":
            self.running.clear()
            _send(self.connection, b"P", b"\x01")

    def _stream(self) -> None:
        next_time = time.monotonic()
        while not self.closed.is_set():
            if not self.running.wait(0.05):
                continue
            fmt, values = ">B", [1]
            for name in self.outputs:
                kind = TYPES[name]
                fmt += FORMATS[kind]
                value = self.controller.value(name)
                values.extend(value if isinstance(value, list) else [value])
            try:
                _send(self.connection, b"U", struct.pack(fmt, *values))
            except OSError:
                return
            next_time += 1.0 / self.frequency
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
    args = parser.parse_args()
    window = tuple(args.protective_stop) if args.protective_stop else None
    controller = Controller(START, args.major, window)  # type: ignore[arg-type]
    server = socket.create_server((args.host, RTDE_PORT), reuse_port=False)
    server.settimeout(0.2)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f"emulator listening on {args.host}:{RTDE_PORT}", flush=True)
    while not stop.is_set():
        try:
            connection, _ = server.accept()
        except TimeoutError:
            continue
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        print("RTDE client connected", flush=True)
        threading.Thread(target=Session(connection, controller).serve, daemon=True).start()
    server.close()


if __name__ == "__main__":
    main()
