"""``aapf-goal``, ``aapf-cancel``, ``aapf-status``: small clients of the planner service.

Each connects to the planner (by default ``tcp/127.0.0.1:7447``, multicast scouting off) with
the project's common Zenoh options.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import uuid
from dataclasses import dataclass

from aapf_service.client import PlannerClient, status_line
from aapf_service.console import LiveLine
from aapf_service.processes import exit_status
from aapf_service.protocol import GoalRequest
from aapf_service.session import (
    ZenohOptions,
    add_zenoh_arguments,
    client_options,
    zenoh_options_from_args,
)

TERMINAL = ("converged", "stalled", "fault")


@dataclass(frozen=True)
class GoalConfig:
    """What ``aapf-goal`` sends.

    Attributes:
        zenoh: How to reach the planner.
        goal: The goal message.
        wait: Follow the status until the goal ends (converged, stalled, fault) [s], 0: don't.
    """

    zenoh: ZenohOptions
    goal: GoalRequest
    wait: float


def send_goal(config: GoalConfig) -> int:
    """Send a goal; with ``wait``, show a live status line until it ends."""
    with client_options(config.zenoh).open() as session:
        client = PlannerClient(session, config.zenoh.keys)
        taken = client.deliver_goal(config.goal, timeout=max(config.wait, 10.0))
        if taken is None:
            print(f"goal {config.goal.id}: no planner took it", file=sys.stderr)
            return 2
        print(f"sent goal {config.goal.id}", flush=True)
        if config.wait <= 0:
            return 0
        marker = f"goal {config.goal.id} "

        def ended(status: dict[str, object]) -> bool:
            rejected = marker in str(status.get("last_rejection", ""))
            done = status.get("goal_id") == config.goal.id and status["state"] in TERMINAL
            return rejected or done

        live = LiveLine()
        status = client.wait_for(
            ended, config.wait, on_status=lambda s: live.show(status_line(s), str(s["state"]))
        )
        live.close()
        if status is None:
            print(f"goal {config.goal.id}: no end within {config.wait} s", file=sys.stderr)
            return 2
        if marker in str(status.get("last_rejection", "")):
            print(f"rejected: {status['last_rejection']}", file=sys.stderr)
            return 1
        if status["state"] != "converged":
            print(f"{status['state']}: {status.get('message', '')}", file=sys.stderr)
            return 1
        return 0


def cancel(zenoh: ZenohOptions, goal_id: str, timeout: float = 10.0) -> int:
    """Cancel a goal (``*``: whatever goal is active) and say what the planner answered:
    exit 0 cancelled, 1 refused (no such goal active), 2 no planner answered."""
    with client_options(zenoh).open() as session:
        client = PlannerClient(session, zenoh.keys)
        answer = client.deliver_cancel(goal_id, timeout=timeout)
        if answer is None:
            print(
                f"cancel of goal {goal_id}: no planner answered in {timeout:g} s", file=sys.stderr
            )
            return 2
        cancelled, status = answer
        if cancelled:
            print(f"goal {goal_id} cancelled (planner {status['state']})")
            return 0
        print(f"refused: {status.get('last_rejection', '')}", file=sys.stderr)
        return 1


def watch(zenoh: ZenohOptions, once: bool, show_config: bool) -> int:
    """Show the planner's status on one live line (or once), or its parameters."""
    with client_options(zenoh).open() as session:
        client = PlannerClient(session, zenoh.keys)
        if show_config:
            parameters = client.config(timeout=5.0)
            if parameters is None:
                print("no planner answered", file=sys.stderr)
                return 2
            print(json.dumps(parameters, indent=2, default=str))
            return 0
        live = LiveLine()
        try:
            while True:
                status = client.wait_for(lambda s: True, 5.0)
                if status is None:
                    if once:
                        print("no status from the planner", file=sys.stderr)
                        return 2
                    live.show("no status from the planner", "silent")
                    continue
                if once:
                    print(status_line(status))
                    return 0
                live.show(status_line(status), str(status["state"]))
        except KeyboardInterrupt:
            return 0
        finally:
            live.close()


def _zenoh(args: argparse.Namespace) -> ZenohOptions:
    return zenoh_options_from_args(args)


def goal_cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-goal", description="send a goal to the planner")
    parser.add_argument("x", type=float, help="grasp point x [m], base_link")
    parser.add_argument("y", type=float, help="[m]")
    parser.add_argument("z", type=float, help="[m]")
    orientation = parser.add_mutually_exclusive_group()
    orientation.add_argument("--quaternion", nargs=4, type=float, metavar=("X", "Y", "Z", "W"))
    orientation.add_argument("--rpy", nargs=3, type=float, metavar=("R", "P", "Y"), help="[rad]")
    parser.add_argument("--no-orientation-control", action="store_true")
    parser.add_argument(
        "--method", choices=("aapf", "apf"), default=None, help="default: the planner's own"
    )
    parser.add_argument("--id", default="", help="goal id (default: random)")
    parser.add_argument("--position-tolerance", type=float, help="[m]")
    parser.add_argument("--orientation-tolerance", type=float, help="[rad]")
    parser.add_argument("--wait", type=float, default=120.0, help="follow it for up to S s (0: no)")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    values = [args.x, args.y, args.z, *(args.quaternion or []), *(args.rpy or [])]
    if not all(math.isfinite(v) for v in values):
        parser.error("coordinates and angles must be finite")
    has_orientation = args.quaternion is not None or args.rpy is not None
    goal = GoalRequest(
        id=args.id or uuid.uuid4().hex[:8],
        position=(args.x, args.y, args.z),
        quaternion=tuple(args.quaternion) if args.quaternion else None,
        rpy=tuple(args.rpy) if args.rpy else None,
        orientation_control=has_orientation and not args.no_orientation_control,
        method=args.method,
        position_tolerance=args.position_tolerance,
        orientation_tolerance=args.orientation_tolerance,
    )
    return exit_status("aapf-goal", lambda: send_goal(GoalConfig(_zenoh(args), goal, args.wait)))


def cancel_cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-cancel", description="cancel the planner's goal")
    parser.add_argument("id", nargs="?", default="*", help="goal id (default: the active one)")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    return exit_status("aapf-cancel", lambda: cancel(_zenoh(args), args.id))


def status_cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="aapf-status", description="watch the planner")
    parser.add_argument("--once", action="store_true", help="print one status line and exit")
    parser.add_argument("--config", action="store_true", help="print the active parameters")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    return exit_status("aapf-status", lambda: watch(_zenoh(args), args.once, args.config))


def cli(argv: list[str] | None = None) -> int:
    """``python -m aapf_service.tools goal|cancel|status ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"goal": goal_cli, "cancel": cancel_cli, "status": status_cli}
    if not argv or argv[0] not in commands:
        print("usage: python -m aapf_service.tools {goal,cancel,status} ...", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(cli())
