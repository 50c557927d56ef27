"""The bridge asks the controller's RTDE server for its protocol version on a socket of its own
before ur_rtde's interfaces (which wait without a bound): each way that can go, in words."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest

from aapf_service.errors import RobotError
from robot_bridge.ur_rtde import RTDE_PORT, probe

pytestmark = pytest.mark.integration  # sockets with real timeouts

Answer = Callable[[socket.socket], None]


@contextmanager
def rtde_server(host: str, answer: Answer) -> Iterator[None]:
    """A server on ``host``'s RTDE port that calls ``answer`` with each connection."""
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind((host, RTDE_PORT))
    listener.listen(4)
    listener.settimeout(0.05)
    done = threading.Event()
    held: list[socket.socket] = []

    def serve() -> None:
        while not done.is_set():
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
        for connection in [*held, listener]:
            connection.close()


def as_rtde(connection: socket.socket) -> None:
    request = connection.recv(5)
    assert struct.unpack(">HBH", request) == (5, ord("V"), 2)
    connection.sendall(struct.pack(">HBB", 4, ord("V"), 1))


def silent(_connection: socket.socket) -> None:
    pass


def closes(connection: socket.socket) -> None:
    connection.recv(5)  # (before the request, the client's send may meet a reset instead)
    connection.close()


def not_rtde(connection: socket.socket) -> None:
    connection.recv(5)
    connection.sendall(b"HTTP/1.1 400\r\n")


def test_an_rtde_server_that_answers_passes():
    with rtde_server("127.0.0.241", as_rtde):
        probe("127.0.0.241", 2.0)


@pytest.mark.parametrize(
    ("answer", "said"),
    [
        (silent, "no answer on port 30004 within 0.3 s"),
        (closes, "closed at once"),
        (not_rtde, "not as RTDE"),
    ],
    ids=["silent", "closes", "not-rtde"],
)
def test_a_server_that_does_not_answer_as_rtde_is_an_error_in_words(answer, said):
    with rtde_server("127.0.0.242", answer):
        started = time.monotonic()
        with pytest.raises(RobotError, match=said):
            probe("127.0.0.242", 0.3)
        assert time.monotonic() - started < 2.0


def test_nothing_listening_is_an_error_at_once():
    started = time.monotonic()
    with pytest.raises(RobotError, match="no RTDE connection on port 30004"):
        probe("127.0.0.243", 2.0)
    assert time.monotonic() - started < 1.0
