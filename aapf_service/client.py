"""A small client of the planner service: send goals, cancel them, follow the status.

Used by the command-line tools, the demo and the tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import zenoh

from aapf_service.protocol import (
    GoalCancel,
    GoalRequest,
    Keys,
    ProtocolError,
    decode_map,
    decode_status,
    encode_cancel,
    encode_goal,
)


class PlannerClient:
    """Talks to the planner of one namespace over an open Zenoh session."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session = session
        self.keys = keys
        self._status = session.declare_subscriber(keys.status, zenoh.handlers.RingChannel(1))
        # Goals and cancels are rare and must arrive: never dropped where a link is congested
        # (Zenoh's default for a put is to drop), and ahead of the streams.
        self._goal = session.declare_publisher(
            keys.goal,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )
        self.last_status: dict[str, Any] | None = None

    def send_goal(self, goal: GoalRequest) -> None:
        self._goal.put(encode_goal(goal))

    def planner_alive(self, timeout: float = 2.0) -> bool:
        """Whether the planner's liveliness token is visible from here."""
        replies = self.session.liveliness().get(self.keys.alive_planner, timeout=timeout)
        return any(reply.ok is not None for reply in replies)

    def deliver_goal(
        self, goal: GoalRequest, timeout: float = 30.0, resend_after: float = 1.0
    ) -> dict[str, Any] | None:
        """Send ``goal`` until the planner's status shows it (or says it was rejected): a
        goal published while the planner's subscriptions are still on their way (it just
        started, or came back through a router) is not lost. The status that shows it, or
        ``None`` after ``timeout`` [s]."""
        marker = f"goal {goal.id} "
        return self._deliver(
            lambda: self.send_goal(goal),
            lambda s: s.get("goal_id") == goal.id or marker in str(s.get("last_rejection")),
            time.monotonic() + timeout,
            resend_after,
        )

    def _deliver(
        self,
        send: Callable[[], None],
        answered: Callable[[dict[str, Any]], bool],
        deadline: float,
        resend_after: float,
    ) -> dict[str, Any] | None:
        """``send`` once a planner is alive, again every ``resend_after`` [s] until a status
        ``answered`` it (returned), or ``None`` at ``deadline`` (monotonic clock [s])."""
        while time.monotonic() < deadline:
            if not self.planner_alive(timeout=min(2.0, max(0.1, deadline - time.monotonic()))):
                time.sleep(0.1)
                continue
            send()
            status = self.wait_for(
                answered, min(resend_after, max(0.0, deadline - time.monotonic()))
            )
            if status is not None:
                return status
        return None

    def cancel(self, goal_id: str) -> None:
        self._goal.put(encode_cancel(GoalCancel(goal_id)))

    def deliver_cancel(
        self, goal_id: str, timeout: float = 10.0, resend_after: float = 1.0
    ) -> tuple[bool, dict[str, Any]] | None:
        """Cancel goal ``goal_id`` (``*``: whatever goal is active) once a planner is alive;
        returns whether it cancelled it and the status that says so (its message), or says
        why not (its ``last_rejection``: no such goal active). Sent again when no answer came
        within ``resend_after`` [s] (a cancel lost before the planner's subscriber matched);
        ``None`` if no planner answered within ``timeout`` [s]."""
        cancelled = f"goal {goal_id} cancelled"
        refused = f"cancel of goal {goal_id}:"
        deadline = time.monotonic() + timeout
        # The planner's statuses repeat their message: what was already said before this
        # cancel does not answer it (a goal cancelled before, then this cancel refused). A
        # client just connected hears its first status after a moment.
        before = self.wait_for(lambda s: True, timeout)
        if before is None:
            return None
        said_before = cancelled in str(before.get("message", ""))
        rejected_before = int(before.get("rejected", 0))

        def outcome(status: dict[str, Any]) -> bool | None:
            """Cancelled, refused, or (``None``) not an answer to this cancel."""
            if not said_before and cancelled in str(status.get("message", "")):
                return True
            rejected = int(status.get("rejected", 0)) > rejected_before
            if rejected and refused in str(status.get("last_rejection", "")):
                return False
            return None

        status = self._deliver(
            lambda: self.cancel(goal_id),
            lambda s: outcome(s) is not None,
            deadline,
            resend_after,
        )
        return (bool(outcome(status)), status) if status is not None else None

    def poll_status(self) -> dict[str, Any] | None:
        """The newest status since the last call, or ``None``."""
        sample = self._status.try_recv()
        if sample is None:
            return None
        try:
            self.last_status = decode_status(str(sample.key_expr), sample.payload.to_bytes())
        except ProtocolError:
            return None
        return self.last_status

    def wait_for(
        self,
        predicate: Callable[[dict[str, Any]], bool],
        timeout: float,
        on_status: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any] | None:
        """Wait until a status satisfies ``predicate``; returns it, or ``None`` on timeout [s]."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status = self.poll_status()
            if status is not None:
                if on_status is not None:
                    on_status(status)
                if predicate(status):
                    return status
            time.sleep(0.005)
        return None

    def config(self, timeout: float = 2.0) -> dict[str, Any] | None:
        """The planner's active parameters, or ``None`` if it does not answer."""
        return planner_config(self.session, self.keys, timeout)


def planner_config(session: zenoh.Session, keys: Keys, timeout: float) -> dict[str, Any] | None:
    """The planner's active parameters (its ``{ns}/config`` queryable), or ``None`` if it does
    not answer within ``timeout`` [s]."""
    for reply in session.get(keys.config, timeout=timeout):
        if reply.ok is not None:
            return decode_map(keys.config, reply.ok.payload.to_bytes())
    return None


def status_line(status: dict[str, Any]) -> str:
    """One line for people: state, goal, errors, forces, clearance, timing."""
    return (
        f"{status['state']:<17} goal={status.get('goal_id') or '-':<10} "
        f"pos={status.get('position_error', float('nan')):7.4f} m "
        f"ori={status.get('orientation_error', float('nan')):6.3f} rad "
        f"Fatt={status.get('attractive_force', 0.0):5.2f} N "
        f"Frep={status.get('repulsive_force', 0.0):5.2f} N "
        f"clear={status.get('min_clearance', float('inf')):6.3f} m "
        f"p99={1000 * status.get('compute_p99', 0.0):5.2f} ms "
        f"overruns={status.get('overruns', 0)} rejected={status.get('rejected', 0)}"
        + (f"  {status['message']}" if status.get("message") else "")
    )
