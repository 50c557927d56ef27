"""The planner service: the loop wired to Zenoh.

The loop ticks when a joint state arrives (``loop.trigger = "state"``, the default) or on its
own clock (``"clock"``). A state is answered at once with the command the previous tick prepared
when the state confirms it (``loop.answer = "prepared"``, the default; :mod:`aapf_service.answers`),
else with the one its tick computes. Inputs are latest values: the joint state is a one-slot mailbox
(:class:`~aapf_service.inbox.LatestSample`); obstacle sets are kept per source, newest only,
and decoded and packed on a worker thread (:class:`~aapf_service.inbox.ObstacleInbox`), so a
busy perception source costs a tick at most one set; goals go through a bounded FIFO channel
(each carries its own meaning and must not be lost). Zenoh callbacks only store bytes; the
config queryable replies with a payload encoded once at start-up. The tick never raises (a
failure in it is a ``fault`` and a smooth stop); a failure around it (encoding, publishing) is
logged and the loop goes on; the smooth stop at shutdown always runs. The whole-arm goal
configuration is solved in a worker process (:class:`~aapf_service.goal_solver.ProcessGoalSolver`),
never inside a tick.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from aapf_service.answers import Answers
from aapf_service.blas import single_blas_thread
from aapf_service.clearance import ClearanceResult
from aapf_service.config import ServiceConfig
from aapf_service.errors import AapfError
from aapf_service.goal_solver import ProcessGoalSolver
from aapf_service.heap import freeze_startup_heap
from aapf_service.inbox import DecodedSet, LatestSample, ObstacleInbox
from aapf_service.loop import PlannerLoop, StatusSnapshot, TickInputs
from aapf_service.processes import Stoppable
from aapf_service.protocol import (
    JointCommand,
    ProtocolError,
    Status,
    decode_goal,
    decode_joint_state,
    encode_joint_command,
    encode_map,
    encode_status,
)
from aapf_service.rate import Rate, TickStatistics

log = logging.getLogger("aapf_service")

MAX_QUEUED_MESSAGES = 256
"""Bound of the goal queue; older messages beyond it are dropped by Zenoh."""
DECIMATION = 0.75
"""State-triggered loop: a state arriving sooner than this many periods after the last tick
waits for the next one (a 500 Hz robot drives a 125 Hz loop at 125 Hz)."""
SHUTDOWN_STOP_TIME = 3.0
"""Longest smooth stop on shutdown [s]."""


class PlannerService:
    """Runs :class:`~aapf_service.loop.PlannerLoop` at a fixed rate on a Zenoh session."""

    def __init__(
        self,
        config: ServiceConfig,
        session: zenoh.Session,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.keys = config.zenoh.keys
        self.loop = PlannerLoop(
            config, goal_solver=ProcessGoalSolver(config.model, config.clearance, config.paths)
        )
        self._clock = clock
        self._session = session
        keys = self.keys
        self._state_mailbox = LatestSample()
        self._states = session.declare_subscriber(
            keys.joint_states,
            lambda sample: self._state_mailbox.put(str(sample.key_expr), sample.payload.to_bytes()),
        )
        self._inbox = ObstacleInbox(keys.source_of, config.fields.repulsive_gain, clock)
        self._obstacles = session.declare_subscriber(
            keys.obstacles_all,
            lambda sample: self._inbox.put(str(sample.key_expr), sample.payload.to_bytes()),
        )
        self._goals = session.declare_subscriber(
            keys.goal, zenoh.handlers.RingChannel(MAX_QUEUED_MESSAGES)
        )
        self._commands = session.declare_publisher(
            keys.joint_command,
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        # never waits on a subscriber (docs/protocol.md, delivery): each status is a snapshot
        self._status = session.declare_publisher(
            keys.status, express=True, congestion_control=zenoh.CongestionControl.DROP
        )
        config_payload = encode_map(config.as_dict())
        config_key = keys.config
        self._queryable = session.declare_queryable(
            config_key, lambda query: query.reply(config_key, config_payload)
        )
        self._token = session.liveliness().declare_token(keys.alive_planner)
        self.timing: TickStatistics | None = None
        self._next_status = -math.inf
        self._answers = Answers(self.loop, config.loop.prepares)

    # -- inputs -----------------------------------------------------------------------------------
    def _read_inputs(self) -> TickInputs:
        """Everything that arrived since the last tick, decoded; failures become rejections."""
        rejections: list[AapfError] = []
        joint_state = None
        state = self._state_mailbox.take()
        if state is not None:
            try:
                joint_state = decode_joint_state(*state)
            except ProtocolError as error:
                rejections.append(error)
        obstacles = []
        for entry in self._inbox.take():
            if isinstance(entry, DecodedSet):
                obstacles.append(entry)
            else:
                rejections.append(entry.error)
        goals = []
        for _ in range(MAX_QUEUED_MESSAGES):
            sample = self._goals.try_recv()
            if sample is None:
                break
            try:
                goals.append(decode_goal(str(sample.key_expr), sample.payload.to_bytes()))
            except ProtocolError as error:
                rejections.append(error)
        return TickInputs(joint_state, tuple(obstacles), tuple(goals), tuple(rejections))

    # -- outputs ----------------------------------------------------------------------------------
    def _status_message(self, now: float, status: StatusSnapshot) -> Status:
        evaluation = status.evaluation
        timing = self.timing.summary() if self.timing is not None else None
        nan = math.nan
        return Status(
            stamp=now,
            state=status.state.value,
            goal_id=status.goal_id,
            position_error=evaluation.position_error if evaluation else nan,
            orientation_error=evaluation.orientation_error if evaluation else nan,
            attractive_force=float(np.linalg.norm(evaluation.attractive_force))
            if evaluation
            else 0.0,
            repulsive_force=evaluation.repulsive_force_norm if evaluation else 0.0,
            min_clearance=evaluation.min_clearance if evaluation else math.inf,
            period=self.config.loop.period,
            compute_p50=timing.compute_p50 if timing else 0.0,
            compute_p99=timing.compute_p99 if timing else 0.0,
            compute_max=timing.compute_max if timing else 0.0,
            slack_min=timing.slack_min if timing else self.config.loop.period,
            overruns=timing.overruns if timing else 0,
            rejected=status.rejected,
            message=status.message,
            shield_interventions=status.shield_interventions,
            **_clearance_fields(status.clearance),
            extra={
                "obstacle_sources": list(status.obstacle_sources),
                "obstacles": status.obstacles,
                "near_obstacles": status.near_obstacles,
                "trigger": self.config.loop.trigger,
                "answer": "prepared" if self._answers.prepares else "computed",
                "prepared_answers": self._answers.released,
                "computed_answers": self._answers.computed,
                "last_rejection": status.last_rejection,
                "escape": status.escape,
                "target": list(status.target) if status.target is not None else None,
                "phase": status.phase,
                **_floor_fields(status.clearance),
            },
        )

    # -- running ----------------------------------------------------------------------------------
    def run(self, stop: Stoppable, max_ticks: int | None = None) -> None:
        """Tick until ``stop`` is set (or ``max_ticks``), then stop the arm smoothly."""
        loop = self.config.loop
        log.info(
            "planner running at %.1f Hz (%s-triggered) on namespace %s",
            loop.rate,
            loop.trigger,
            self.keys.ns,
        )
        single_blas_thread()
        freeze_startup_heap()
        try:
            if loop.trigger == "state":
                self._run_on_states(stop, max_ticks)
            else:
                self._run_on_clock(stop, max_ticks)
        finally:
            self.shutdown()

    def _run_on_clock(self, stop: Stoppable, max_ticks: int | None) -> None:
        rate = Rate(self.config.loop.period, self._clock)
        self.timing = rate.stats
        ticks = 0
        while not stop.is_set() and (max_ticks is None or ticks < max_ticks):
            self._cycle(self._clock())
            ticks += 1
            rate.sleep()

    def _run_on_states(self, stop: Stoppable, max_ticks: int | None) -> None:
        """Tick when a joint state arrives; after a period without one, tick anyway."""
        period = self.config.loop.period
        self.timing = TickStatistics(period)
        ticks = 0
        last = -math.inf
        while not stop.is_set() and (max_ticks is None or ticks < max_ticks):
            arrived = self._state_mailbox.wait(period)
            now = self._clock()
            if arrived and now - last < DECIMATION * period:
                # States come faster than the loop's rate: the newest waits for the next tick.
                time.sleep(max(0.0, last + DECIMATION * period - now))
                continue
            last = now
            self._cycle(now)
            compute = self._clock() - now
            self.timing.record(compute, period - compute)
            ticks += 1

    def _cycle(self, now: float) -> None:
        """Decode, tick, encode, publish. Only the tick decides; nothing here may end the loop.
        The command answering the state goes out as soon as it is known (``Answers``)."""
        try:
            output = self._answers.cycle(self._read_inputs(), now, self._send)
            if output.state_changed or now >= self._next_status:
                self._status.put(encode_status(self._status_message(now, output.status)))
                self._next_status = now + 1.0 / self.config.loop.status_rate
        except Exception:  # the tick itself never raises; this is the wiring around it
            log.exception("planner cycle failed outside the tick; continuing")

    def _send(self, command: JointCommand) -> None:
        self._commands.put(encode_joint_command(command))
        if self._answers.prepares:
            # A tick follows at once. Zenoh's put wakes its transmitting thread, which Linux
            # tends to queue on this thread's core behind the tick: yield the core to it.
            # Measured at 500 Hz with one 512-sphere source at 30 Hz (15 s runs,
            # docs/performance.md): the answer's latency p50 0.78 ms with the tick right after
            # the put, 0.21-0.24 ms with this; a 0.1 ms sleep instead hands the interpreter to
            # the obstacle decoder for its whole switch interval (209 and 217 overruns, against
            # 65 and 41 with the yield).
            os.sched_yield()

    def shutdown(self) -> None:
        """Bring the commanded motion to a smooth stop, say so, and leave the network."""
        loop = self.loop
        rate = Rate(self.config.loop.period, self._clock)
        deadline = self._clock() + SHUTDOWN_STOP_TIME
        prepared = self._answers.take_prepared()
        if prepared is not None:  # sent first: the stop goes on from it
            self._send(prepared)
            rate.sleep()
        while self._clock() < deadline:
            command = loop.stop_tick(self._clock())
            if command is None:
                break
            self._commands.put(encode_joint_command(command))
            if (
                max(map(abs, command.velocity)) < 1e-9
                and max(map(abs, command.acceleration)) < 1e-9
            ):
                break
            rate.sleep()
        self._token.undeclare()
        self._inbox.close()
        loop.goal_solver.close()
        log.info("planner stopped")


def _clearance_fields(result: ClearanceResult | None) -> dict[str, Any]:
    """The status fields of the clearance layer's result (none when it did not run)."""
    if result is None:
        return {}
    c = result.clearance
    return {
        "closest_pair": " / ".join(c.closest_obstacle) if c.closest_obstacle else "",
        "self_clearance": c.min_self,
        "closest_self_pair": " / ".join(c.closest_self) if c.closest_self else "",
        "constraints": result.constraints,
        "binding": result.binding,
    }


def _floor_fields(result: ClearanceResult | None) -> dict[str, Any]:
    """The status's floor entries (none without a floor, or when the layer did not run)."""
    if result is None or result.clearance.closest_floor is None:
        return {}
    c = result.clearance
    return {"floor_clearance": c.min_floor, "closest_floor_body": c.closest_floor}
