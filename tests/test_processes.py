"""Every entry point says what went wrong in one line and exits 2: no tracebacks for a bad
parameter or a Zenoh session that cannot be opened."""

from __future__ import annotations

import socket

from support import endpoint

from aapf_service.errors import ConfigError
from aapf_service.processes import exit_status


def test_a_projects_error_is_one_line_and_status_2(capsys):
    def broken() -> int:
        raise ConfigError("loop.rate", -1, "a rate > 0 Hz")

    assert exit_status("aapf-x", lambda: 7) == 7
    assert exit_status("aapf-x", broken) == 2
    assert capsys.readouterr().err == "aapf-x: invalid loop.rate = -1: expected a rate > 0 Hz\n"


def test_a_session_that_cannot_listen_is_said_in_words_not_a_traceback(capsys):
    from aapf_service.router import cli

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert cli(["--listen", endpoint(port), "--mode", "router"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("aapf-router: Zenoh error: ")
    assert "--listen port is taken" in err
    assert "Traceback" not in err
