"""Kill the emulated controller under a running bridge at random moments, many times: a stress
check of the bridge's recovery, not a test (minutes; run by hand, ``docs/robot-bridge.md``).

Each death: the emulator and a bridge (``aapf-bridge``, its keeper included) on a loopback
address of their own; once the bridge is ``ready`` (its log says the robot runs), the emulator
is SIGKILLed 0-0.3 s later; the bridge must notice within 8 s (its log says the connection is
lost, also after a crash inside ur_rtde and the keeper's restart); the emulator comes back on
the same address and the bridge must reconnect within 30 s. Everything is stopped after each
death, also on failure. Prints one line a death and a summary; exit status 1 if any death went
unnoticed, was not recovered from, or ended the bridge.

    .venv/bin/python tests/controller_deaths.py --deaths 40 [--major 5] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STOP_TIMEOUT = 10.0


def start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("ab") as out:
        return subprocess.Popen(
            [sys.executable, *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            start_new_session=True,
        )


def stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGINT)
        try:
            process.wait(STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def wait_for(log: Path, text: str, timeout: float, after: int = 0) -> bool:
    """Whether ``text`` appears in ``log`` past its first ``after`` characters in time."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.exists() and text in log.read_text(errors="replace")[after:]:
            return True
        time.sleep(0.01)
    return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def one_death(k: int, major: int, out: Path, rng: random.Random) -> str:
    """One death and recovery; ``""`` if all went well, else what did not."""
    host = f"127.0.1.{k % 250 + 2}"
    emulator_log, bridge_log = out / f"emulator-{k}.log", out / f"bridge-{k}.log"
    emulator_args = [str(ROOT / "tests" / "ur_emulator.py"), "--host", host]
    emulator_args += ["--major", str(major)]
    rate = "125" if major == 3 else "500"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge_args = ["-m", "robot_bridge", "--robot-ip", host, "--listen", endpoint]
    bridge_args += ["--rate", rate]
    emulator = start(emulator_args, emulator_log)
    bridge = None
    again = None
    try:
        if not wait_for(emulator_log, "listening", 20.0):
            return "the emulator did not start"
        bridge = start(bridge_args, bridge_log)
        if not wait_for(bridge_log, "robot mode running", 30.0):
            return "the bridge never got ready"
        time.sleep(rng.uniform(0.0, 0.3))
        os.killpg(emulator.pid, signal.SIGKILL)
        emulator.wait()
        if not wait_for(bridge_log, "lost the RTDE connection", 8.0):
            return "the death went unnoticed for 8 s"
        seen = len(bridge_log.read_text(errors="replace"))
        again = start(emulator_args, emulator_log)
        if not wait_for(bridge_log, "reconnected to", 30.0, after=seen):
            return "no reconnection within 30 s of the controller's return"
        if bridge.poll() is not None:
            return f"the bridge exited ({bridge.returncode})"
        return ""
    finally:
        for process in (bridge, emulator, again):
            if process is not None:
                stop(process)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--deaths", type=int, default=40)
    parser.add_argument("--major", type=int, choices=(3, 5), default=3)
    parser.add_argument("--out", type=Path, default=Path("results/controller_deaths"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    failures, crashes = 0, 0
    for k in range(args.deaths):
        problem = one_death(k, args.major, args.out, rng)
        crashed = "died of" in (args.out / f"bridge-{k}.log").read_text(errors="replace")
        crashes += crashed
        failures += bool(problem)
        print(f"{k}: {problem or 'recovered'}{' (after a crash, restarted)' if crashed else ''}")
    print(f"{args.deaths} deaths: {failures} failed, {crashes} with a crash the keeper restarted")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
