"""The planner service: the fixed-rate loop wired to Zenoh.

Inputs are read as latest values at the start of each tick: joint states through a
``RingChannel(1)`` (only the newest matters), goals and obstacle sets through bounded FIFO
channels drained every tick (each carries its own meaning and must not be lost). Zenoh callbacks
do nothing but queue; the config queryable replies with a payload encoded once at start-up.
Decoding, kinematics and publishing happen in the loop.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from aapf_service.config import ServiceConfig
from aapf_service.loop import PlannerLoop, TickOutput
from aapf_service.processes import Stoppable
from aapf_service.protocol import (
    ProtocolError,
    Status,
    decode_goal,
    decode_joint_state,
    decode_obstacles,
    encode_joint_command,
    encode_map,
    encode_status,
)
from aapf_service.rate import Rate

log = logging.getLogger("aapf_service")

MAX_QUEUED_MESSAGES = 256
"""Bound of the goal and obstacle queues; older messages beyond it are dropped by Zenoh."""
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
        self.loop = PlannerLoop(config)
        self._clock = clock
        self._session = session
        keys = self.keys
        self._states = session.declare_subscriber(keys.joint_states, zenoh.handlers.RingChannel(1))
        self._obstacles = session.declare_subscriber(
            keys.obstacles_all, zenoh.handlers.RingChannel(MAX_QUEUED_MESSAGES)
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
        self._status = session.declare_publisher(keys.status, express=True)
        config_payload = encode_map(config.as_dict())
        config_key = keys.config
        self._queryable = session.declare_queryable(
            config_key, lambda query: query.reply(config_key, config_payload)
        )
        self._token = session.liveliness().declare_token(keys.alive_planner)
        self.rate: Rate | None = None

    # -- inputs -----------------------------------------------------------------------------------
    def _read_inputs(self, now: float) -> None:
        loop = self.loop
        keys = self.keys

        def on_state(key: str, payload: bytes) -> None:
            loop.on_joint_state(decode_joint_state(key, payload), now)

        def on_obstacles(key: str, payload: bytes) -> None:
            loop.on_obstacles(keys.source_of(key), decode_obstacles(key, payload), now)

        def on_goal(key: str, payload: bytes) -> None:
            loop.on_goal(decode_goal(key, payload), now)

        self._drain(self._states, on_state, 1, now)  # a RingChannel(1): the newest state
        self._drain(self._obstacles, on_obstacles, MAX_QUEUED_MESSAGES, now)
        self._drain(self._goals, on_goal, MAX_QUEUED_MESSAGES, now)

    def _drain(
        self,
        subscriber: zenoh.Subscriber[zenoh.Handler[zenoh.Sample]],
        handle: Callable[[str, bytes], None],
        limit: int,
        now: float,
    ) -> None:
        """Hand up to ``limit`` queued samples to ``handle``; reject the malformed ones."""
        for _ in range(limit):
            sample = subscriber.try_recv()
            if sample is None:
                return
            try:
                handle(str(sample.key_expr), sample.payload.to_bytes())
            except ProtocolError as error:
                self.loop.reject(error, now)

    # -- outputs ----------------------------------------------------------------------------------
    def _status_message(self, now: float, output: TickOutput) -> Status:
        loop = self.loop
        evaluation = loop.last_evaluation if loop.goal is not None else None
        timing = self.rate.summary() if self.rate is not None else None
        nan = math.nan
        return Status(
            stamp=now,
            state=output.state,
            goal_id=loop.goal.id if loop.goal is not None else loop.last_goal_id,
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
            rejected=loop.rejected,
            message=output.message,
            **self._clearance_fields(output),
            extra={
                "obstacle_sources": list(loop.obstacles.sources),
                "obstacles": len(loop.obstacles.arrays),
                "last_rejection": loop.last_rejection,
            },
        )

    def _clearance_fields(self, output: TickOutput) -> dict[str, Any]:
        result = output.clearance
        fields: dict[str, Any] = {"shield_interventions": self.loop.shield.interventions}
        if result is None:
            return fields
        c = result.clearance
        fields.update(
            closest_pair=" / ".join(c.closest_obstacle) if c.closest_obstacle else "",
            self_clearance=c.min_self,
            closest_self_pair=" / ".join(c.closest_self) if c.closest_self else "",
            constraints=result.constraints,
            binding=result.binding,
        )
        return fields

    # -- running ----------------------------------------------------------------------------------
    def run(self, stop: Stoppable, max_ticks: int | None = None) -> None:
        """Tick until ``stop`` is set (or ``max_ticks``), then stop the arm smoothly."""
        period = self.config.loop.period
        status_period = 1.0 / self.config.loop.status_rate
        self.rate = Rate(period, self._clock)
        next_status = -math.inf
        ticks = 0
        log.info("planner running at %.1f Hz on namespace %s", self.config.loop.rate, self.keys.ns)
        while not stop.is_set() and (max_ticks is None or ticks < max_ticks):
            now = self._clock()
            self._read_inputs(now)
            output = self.loop.tick(now)
            if output.command is not None:
                self._commands.put(encode_joint_command(output.command))
            if output.state_changed or now >= next_status:
                self._status.put(encode_status(self._status_message(now, output)))
                next_status = now + status_period
            ticks += 1
            self.rate.sleep()
        self.shutdown()

    def shutdown(self) -> None:
        """Bring the commanded motion to a smooth stop, say so, and leave the network."""
        loop = self.loop
        rate = Rate(self.config.loop.period, self._clock)
        deadline = self._clock() + SHUTDOWN_STOP_TIME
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
        log.info("planner stopped")
