"""Every entry point says what went wrong in one line and exits 2: no tracebacks for a bad
parameter or a Zenoh session that cannot be opened; a process stopped by SIGTERM stops the
processes it started."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from support import endpoint, process_alive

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


PARENT = """
import sys, time
from pathlib import Path
from aapf_service.processes import child_process, unwind_on_sigterm
unwind_on_sigterm()
with child_process(["-c", "import time; time.sleep(60)"], Path(sys.argv[1])) as child:
    print(child.pid, flush=True)
    time.sleep(60)
"""


def test_sigterm_stops_the_children_a_process_started(tmp_path):
    """A process that started children (the demo, the scenario runs) and is sent SIGTERM ends
    with status 143 and stops them; with the default action its children, each in a session
    of its own, would go on running."""
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(tmp_path / "child.log")],
        stdout=subprocess.PIPE,
        text=True,
    )
    child_pid = None
    try:
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())
        os.kill(child_pid, 0)  # running
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=20) == 143
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and process_alive(child_pid):
            time.sleep(0.05)
        assert not process_alive(child_pid)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if child_pid is not None and process_alive(child_pid):
            os.kill(child_pid, signal.SIGKILL)


FIXTURE_TEST = """
import sys, time
from pathlib import Path
import pytest
from aapf_service.processes import child_process

@pytest.fixture()
def sleeper(tmp_path):
    with child_process(["-c", "import time; time.sleep(60)"], tmp_path / "child.log") as child:
        yield child

def test_waits(sleeper):
    print(sleeper.pid, file=sys.__stdout__, flush=True)
    time.sleep(60)
"""


def test_sigterm_to_pytest_tears_down_the_fixtures_processes(tmp_path):
    """The test suite's own run: SIGTERM to pytest (a CI runner's cancel, ``timeout``) tears the
    fixtures down, so the processes they started are stopped (this directory's conftest)."""
    (tmp_path / "test_fixture_child.py").write_text(FIXTURE_TEST)
    tests_dir = Path(__file__).parent
    run = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-s",
            "-p",
            "no:cacheprovider",
            "-p",
            "conftest",
            str(tmp_path / "test_fixture_child.py"),
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(tests_dir), *sys.path])},
    )
    child_pid = None
    try:
        assert run.stdout is not None
        child_pid = int(run.stdout.readline())
        os.kill(child_pid, 0)
        run.send_signal(signal.SIGTERM)
        run.wait(timeout=30)
        assert not process_alive(child_pid)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        if child_pid is not None and process_alive(child_pid):
            os.kill(child_pid, signal.SIGKILL)
