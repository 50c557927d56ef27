"""The checks every robot side makes of a joint command before it moves the arm.

One rule set for the real robot's bridge (:mod:`robot_bridge.supervisor`) and the simulated
robot's node (:mod:`robot_bridge.node`), so a planner that the real robot would refuse is
refused by the sim in the tests too: each check returns why a command may not be followed, in
words, or ``""`` when it may.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError
from aapf_service.protocol import JointCommand

FloatArray = npt.NDArray[np.float64]
N_JOINTS = 6


def limits_problem(q: FloatArray, lower: FloatArray, upper: FloatArray) -> str:
    """Why joint positions ``q`` [rad] may not be commanded: a joint outside its limits
    ``[lower, upper]`` [rad] (``""``: all inside)."""
    outside = np.flatnonzero((q < lower) | (q > upper))
    if outside.size:
        j = int(outside[0])
        return f"joint {j} at {q[j]:.4f} rad is outside its limits [{lower[j]:.4f}, {upper[j]:.4f}]"
    return ""


def jump_problem(step: FloatArray, elapsed: float, max_velocity: FloatArray, margin: float) -> str:
    """Why a command ``step`` [rad] from the previous one, ``elapsed`` [s] after it, may not be
    followed: faster than ``max_velocity`` [rad/s] times ``margin`` on some joint (``""``:
    not)."""
    allowed = max_velocity * elapsed * margin
    moved = np.abs(step)
    over = np.flatnonzero(moved > allowed)
    if over.size:
        j = int(over[0])
        return (
            f"the command jumps joint {j} by {moved[j]:.4f} rad in {elapsed:.4f} s "
            f"(at most {allowed[j]:.4f} rad at {max_velocity[j]} rad/s)"
        )
    return ""


@dataclass(frozen=True, eq=False)
class FollowedCommand:
    """The newest command a robot side followed.

    Attributes:
        seq: Its ``JointCommand.seq``.
        target: Its joint positions [rad].
        stamp: Its ``JointCommand.stamp`` [s, the planner's clock].
    """

    seq: int
    target: FloatArray
    stamp: float


@dataclass(frozen=True)
class JumpRule:
    """No command steps faster than the speed limit allows.

    A command continues the previous one the robot side followed: its positions may differ from
    that one's by at most the time between their stamps (at least one robot period) at
    ``max_velocity``, times ``margin``. A command the planner sent after resynchronising with
    the measured robot (``JointCommand.resync``: it re-seeded from the measured state, so it
    does not continue the previous command) is measured from the measured positions instead,
    over one planner period (at least one robot period).

    Attributes:
        max_velocity: Joint speed limit a command stream may ask for [rad/s].
        margin: Slack on that limit for clock jitter between commands (a factor >= 1).
        robot_period: The robot side's cycle [s] (0.008 CB3, 0.002 e-series).
    """

    max_velocity: tuple[float, ...] = (1.0,) * N_JOINTS
    margin: float = 1.5
    robot_period: float = 0.008

    def __post_init__(self) -> None:
        if len(self.max_velocity) != N_JOINTS or not all(
            math.isfinite(v) and v > 0.0 for v in self.max_velocity
        ):
            raise ConfigError("max_velocity", self.max_velocity, f"{N_JOINTS} values > 0 rad/s")
        if not (math.isfinite(self.margin) and self.margin >= 1.0):
            raise ConfigError("jump_margin", self.margin, "a factor >= 1")
        if not (math.isfinite(self.robot_period) and self.robot_period > 0.0):
            raise ConfigError("period", self.robot_period, "> 0 s")

    @cached_property
    def _limit(self) -> FloatArray:
        return np.asarray(self.max_velocity, dtype=np.float64)

    def problem(
        self,
        command: JointCommand,
        target: FloatArray,
        previous: FollowedCommand | None,
        measured: FloatArray,
    ) -> str:
        """Why ``command`` (to ``target`` [rad]) steps too far from ``previous`` (the last
        command followed, ``None``: none since servoing began), or, marked ``resync``, from
        the ``measured`` positions [rad] (``""``: it does not). The previous command itself
        (the same ``seq`` again) never jumps."""
        limit = self._limit
        if previous is not None and command.seq == previous.seq:
            return ""
        if command.resync:
            period = command.period if command.period is not None else self.robot_period
            elapsed = max(period, self.robot_period)
            return jump_problem(target - measured, elapsed, limit, self.margin)
        if previous is None:
            return ""
        elapsed = max(command.stamp - previous.stamp, self.robot_period)
        return jump_problem(target - previous.target, elapsed, limit, self.margin)


def add_speed_limit_argument(parser: argparse.ArgumentParser, faster: str) -> None:
    """``--max-velocity`` on a robot side's command line (read it with :func:`speed_limits`);
    ``faster``: what that side does with a command stepping faster."""
    parser.add_argument(
        "--max-velocity",
        type=float,
        nargs="+",
        default=[1.0],
        metavar="V",
        help="joint speed limit of the command stream, one value or six [rad/s]: a command "
        f"stepping faster {faster}; at least the planner's limits.max_velocity",
    )


def speed_limits(values: list[float] | tuple[float, ...]) -> tuple[float, ...]:
    """The joint speed limits [rad/s] from a command line's ``--max-velocity``: one value for
    every joint, or one per joint."""
    if len(values) not in (1, N_JOINTS) or not all(math.isfinite(v) and v > 0 for v in values):
        raise ConfigError("max-velocity", tuple(values), f"1 or {N_JOINTS} values > 0 [rad/s]")
    return tuple(values) * N_JOINTS if len(values) == 1 else tuple(values)
