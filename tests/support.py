"""Test helpers: free ports, loopback Zenoh sessions, an echo robot, processes that are stopped."""

from __future__ import annotations

import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager as ContextManager
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from aapf_service.processes import child_process, free_port
from aapf_service.protocol import (
    JointCommand,
    JointState,
    Keys,
    decode_joint_command,
    encode_joint_state,
)
from aapf_service.session import ZenohOptions

__all__ = [
    "EchoRobot",
    "accepting",
    "endpoint",
    "free_port",
    "open_session",
    "process_alive",
    "running",
]

ROOT = Path(__file__).resolve().parent.parent


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def open_session(port: int, ns: str = "ur5") -> zenoh.Session:
    """A loopback client of the planner at ``port`` (multicast scouting off), as the tools are."""
    return ZenohOptions(connect=(endpoint(port),), mode="client", ns=ns).open()


def running(args: list[str], log_path: Path) -> ContextManager[subprocess.Popen[bytes]]:
    """Start ``python -m args...`` from the repository; always stopped on leaving."""
    return child_process(args, log_path, cwd=ROOT)


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, ended and not yet reaped, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@contextmanager
def accepting(
    host: str, ports: tuple[int, ...], answer: Callable[[socket.socket], None]
) -> Iterator[None]:
    """A server on ``host`` that accepts TCP connections on ``ports`` and calls ``answer``
    with each (it may send, read, close, or do nothing); every connection is held open until
    leaving, then closed with the listeners."""
    listeners, held = [], []
    for port in ports:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((host, port))
        listener.listen(8)
        listener.settimeout(0.05)
        listeners.append(listener)
    done = threading.Event()

    def serve() -> None:
        while not done.is_set():
            for listener in listeners:
                try:
                    connection = listener.accept()[0]
                except TimeoutError:
                    continue
                held.append(connection)
                answer(connection)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        for connection in held + listeners:
            connection.close()


@dataclass
class EchoRobot:
    """A minimal robot: commanded positions become the joint state, at ``rate`` Hz."""

    session: zenoh.Session
    keys: Keys
    position: list[float]
    rate: float = 125.0
    commands: list[tuple[float, JointCommand]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> EchoRobot:
        self._stop.clear()
        self._token = self.session.liveliness().declare_token(self.keys.alive_robot)
        self._subscriber = self.session.declare_subscriber(
            self.keys.joint_command, zenoh.handlers.FifoChannel(4096)
        )
        self._publisher = self.session.declare_publisher(self.keys.joint_states)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop publishing and leave (idempotent)."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=5)
        self._thread = None
        self._subscriber.undeclare()
        self._publisher.undeclare()
        self._token.undeclare()

    def _run(self) -> None:
        seq = 0
        velocity = [0.0] * 6
        period = 1.0 / self.rate
        deadline = time.monotonic()
        while not self._stop.is_set():
            while True:
                sample = self._subscriber.try_recv()
                if sample is None:
                    break
                command = decode_joint_command(str(sample.key_expr), sample.payload.to_bytes())
                self.commands.append((time.monotonic(), command))
                self.position = list(command.position)
                velocity = list(command.velocity)
            seq += 1
            state = JointState(time.monotonic(), seq, tuple(self.position), tuple(velocity))
            self._publisher.put(encode_joint_state(state))
            deadline += period
            time.sleep(max(0.0, deadline - time.monotonic()))
