"""The bridge asks the controller's RTDE server for its protocol version on a socket of its own
before ur_rtde's interfaces (which wait without a bound): each way that can go, in words."""

from __future__ import annotations

import socket
import struct
import time

import pytest
from support import accepting

from aapf_service.errors import RobotError
from robot_bridge.ur_rtde import RTDE_PORT, probe

pytestmark = pytest.mark.integration  # sockets with real timeouts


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
    with accepting("127.0.0.241", (RTDE_PORT,), as_rtde):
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
    with accepting("127.0.0.242", (RTDE_PORT,), answer):
        started = time.monotonic()
        with pytest.raises(RobotError, match=said):
            probe("127.0.0.242", 0.3)
        assert time.monotonic() - started < 2.0


def test_nothing_listening_is_an_error_at_once():
    started = time.monotonic()
    with pytest.raises(RobotError, match="no RTDE connection on port 30004"):
        probe("127.0.0.243", 2.0)
    assert time.monotonic() - started < 1.0
