"""Benchmarks over Zenoh on loopback: the planner service as its own process, a robot stand-in
in this one that stamps every joint state it publishes and every command it receives.

Latency is measured from a joint state being published to the first command answering it (its
``state_seq``) being received, on one clock (both ends are in this process): with
``loop.answer = "prepared"`` that command was prepared by the tick before and confirmed by the
state (:mod:`aapf_service.answers`); with ``"computed"``, a tick computed it after the state.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from aapf_service.bench.inprocess import percentiles
from aapf_service.kinematics import HOME
from aapf_service.processes import child_process, free_port
from aapf_service.protocol import (
    GoalRequest,
    Keys,
    decode_joint_command,
    decode_status,
    encode_goal,
    encode_joint_state,
)
from aapf_service.protocol import JointState as JointStateMessage
from aapf_service.session import ZenohOptions

FREE_GOAL = GoalRequest("free", (0.4, 0.2, 0.3), rpy=(np.pi, 0.0, 0.0))


def planner_command(port: int, overrides: list[str]) -> list[str]:
    """Arguments of the planner service listening on ``tcp/127.0.0.1:port``."""
    command = ["-m", "aapf_service", "--listen", f"tcp/127.0.0.1:{port}"]
    for item in overrides:
        command += ["--set", item]
    return command


def open_client(port: int) -> zenoh.Session:
    return ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)).open()


@dataclass
class StampingRobot:
    """Publishes joint states at ``rate`` (commanded positions become the state) and records
    when each state was published and when each command arrived."""

    session: zenoh.Session
    keys: Keys
    rate: float
    position: list[float] = field(default_factory=lambda: list(HOME))
    published: dict[int, float] = field(default_factory=dict)
    received: list[tuple[float, int]] = field(default_factory=list)
    lateness: list[float] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def start(self) -> StampingRobot:
        self._token = self.session.liveliness().declare_token(self.keys.alive_robot)
        self._publisher = self.session.declare_publisher(self.keys.joint_states, express=True)
        self._lock = threading.Lock()
        self._latest: list[float] | None = None
        self._subscriber = self.session.declare_subscriber(self.keys.joint_command, self._on)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        command = decode_joint_command(str(sample.key_expr), sample.payload.to_bytes())
        self.received.append((now, command.state_seq))
        with self._lock:
            self._latest = list(command.position)

    def _run(self) -> None:
        period = 1.0 / self.rate
        seq = 0
        deadline = time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                if self._latest is not None:
                    self.position = self._latest
            seq += 1
            state = JointStateMessage(time.monotonic(), seq, tuple(self.position), (0.0,) * 6)
            payload = encode_joint_state(state)
            self.published[seq] = time.perf_counter()
            self._publisher.put(payload)
            deadline += period
            wait = deadline - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:
                self.lateness.append(-wait)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._subscriber.undeclare()
        self._publisher.undeclare()
        self._token.undeclare()

    def latencies(self) -> list[float]:
        """State published -> first command computed from it received [s]."""
        first: dict[int, float] = {}
        for arrived, seq in self.received:
            first.setdefault(seq, arrived)
        return [first[s] - self.published[s] for s in first if s in self.published]


@dataclass
class StatusLog:
    statuses: list[dict[str, Any]] = field(default_factory=list)

    def on(self, sample: zenoh.Sample) -> None:
        self.statuses.append(decode_status(str(sample.key_expr), sample.payload.to_bytes()))


def _run_goal(
    port: int,
    rate: float,
    trigger: str,
    seconds: float,
    sources: int = 0,
    source_rate: float = 0,
    answer: str = "prepared",
    layout: str = "columns",
) -> dict[str, Any]:
    keys = Keys("ur5")
    overrides = [
        f"loop.rate={rate}",
        f"loop.trigger={trigger}",
        f"loop.answer={answer}",
        "loop.status_rate=20",
    ]
    name = trigger if trigger == "clock" else f"{trigger}_{answer}"
    log = Path("results/bench") / f"planner_{name}_{int(rate)}.log"
    sources_log = log.with_suffix(".sources.log")
    with contextlib.ExitStack() as stack:
        stack.enter_context(child_process(planner_command(port, overrides), log))
        session = open_client(port)
        stack.callback(session.close)
        status = StatusLog()
        subscriber = session.declare_subscriber(keys.status, status.on)
        stack.callback(subscriber.undeclare)
        robot = StampingRobot(session, keys, rate).start()
        stack.callback(robot.stop)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not any(
            s["state"] == "idle" for s in status.statuses
        ):
            time.sleep(0.05)
        session.put(keys.goal, encode_goal(FREE_GOAL))
        started = time.monotonic()
        if sources:  # in a process of their own: encoding them here would delay the robot's
            arguments = ["-m", "aapf_service.bench.sources", "--connect"]
            arguments += [f"tcp/127.0.0.1:{port}", "--sources", f"{sources}"]
            arguments += ["--rate", f"{source_rate:g}", "--layout", layout]
            stack.enter_context(child_process(arguments, sources_log))
        reached = None
        while time.monotonic() - started < seconds:
            if reached is None and any(
                s["state"] == "converged" and s.get("goal_id") == "free"
                for s in status.statuses[-5:]
            ):
                reached = time.monotonic() - started
            time.sleep(0.01)
    latencies = robot.latencies()
    statuses = status.statuses
    delivered = None  # what the sources said they managed (they print it when stopped)
    if sources and sources_log.exists():
        found = re.search(r"([0-9.]+) Hz a source", sources_log.read_text())
        delivered = float(found.group(1)) if found else None
    last = statuses[-1] if statuses else {}
    span = (statuses[-1]["stamp"] - statuses[0]["stamp"]) if len(statuses) > 1 else 0.0
    return {
        "rate_hz": rate,
        "trigger": trigger,
        "answer": answer if trigger == "state" else "computed",
        "latency": percentiles(latencies) if latencies else {},
        "latency_ms": [v * 1e3 for v in latencies],
        "status_rate_hz": (len(statuses) - 1) / span if span > 0 else 0.0,
        "overruns": last.get("overruns"),
        "compute_p99_ms": 1e3 * last.get("compute_p99", float("nan")),
        "reached_s": reached,
        "layout": layout if sources else None,
        "sources_delivered_hz": delivered,
        "robot_lateness_p99_ms": float(np.percentile(robot.lateness, 99)) * 1e3
        if robot.lateness
        else 0.0,
    }


def latency(seconds: float) -> dict[str, Any]:
    """End-to-end latency at 125 and 500 Hz, the loop on its own clock and on the robot's
    (each state answered by a prepared command, or by one computed after it)."""
    runs = []
    for rate in (125.0, 500.0):
        for trigger, answer in (
            ("clock", "computed"),
            ("state", "computed"),
            ("state", "prepared"),
        ):
            run = _run_goal(free_port(), rate, trigger, seconds, answer=answer)
            run.pop("latency_ms")
            runs.append(run)
    return {"name": "latency", "rows": runs}


def input_load(quick: bool) -> dict[str, Any]:
    """1, 5 and 20 perception sources of 512 spheres at 30 and 100 Hz while moving to a goal, in
    the compact layout; 5 and 20 at 100 Hz also as lists of maps."""
    rows = []
    cases = [(n, r, "columns") for n in (1, 5, 20) for r in (30.0, 100.0)]
    cases += [(5, 100.0, "maps"), (20, 100.0, "maps")]  # as a hand-written client may send
    for sources, source_rate, layout in [(5, 100.0, "columns")] if quick else cases:
        seconds = 8.0 if quick else 15.0
        run = _run_goal(free_port(), 500.0, "state", seconds, sources, source_rate, layout=layout)
        run.pop("latency_ms")
        rows.append({"sources": sources, "source_rate_hz": source_rate, **run})
    return {"name": "input_load", "rows": rows}


def soak(seconds: float) -> dict[str, Any]:
    """500 Hz for ``seconds``, a free-space goal and one perception source of 512 spheres at
    30 Hz: latency, overruns and the robot stand-in's own lateness."""
    run = _run_goal(free_port(), 500.0, "state", seconds, 1, 30.0)
    return {"name": "soak", **run}
