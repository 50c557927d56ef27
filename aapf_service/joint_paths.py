"""Collision-free joint-space paths among the obstacles, from a sampling planner (OMPL's
RRT-Connect): the escape's way from where a retrace ended to the goal's branch.

The escape used to go there along the straight joint-space segment, which crosses whatever lies
between two folds of the arm (in the scenario benchmark, the upper arm held over a table's
spheres 68 cm from the goal). RRT-Connect searches the joint space with the same collision
model as the goal solver (every sphere pair, the arm itself, the floor), each configuration
held ``margin`` further from the obstacles and the floor than their safety distances so that
the clearance layer's dampers do not hold the arm on the way, each motion checked every
``resolution``; the path is then shortened by OMPL's simplifier with the same checks.

It runs where the goal solver runs (its worker process in the service, at once offline: see
:mod:`aapf_service.goal_solver`), never inside a tick, and its budget is counted in
configuration checks as well as in seconds, so that offline runs do not depend on the machine's
speed. The path is a guide, not a certificate: the loop follows it through the clearance layer
and the shield like any other motion, so an obstacle that moved onto it meanwhile holds the arm
there, it does not meet it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.clearance import ArmClearance
from aapf_service.errors import ConfigError
from aapf_service.kinematics import RobotModel
from aapf_service.obstacles import ObstacleArrays

FloatArray = npt.NDArray[np.float64]

_SEEDED: list[int] = []
"""The seed OMPL's generators were given in this process (its seed is process-wide and can be
set once): the same requests in the same order get the same paths."""


@dataclass(frozen=True)
class PathParams:
    """The sampling planner of the escape.

    Attributes:
        enabled: Plan the escape's joint path (False: the straight segment, as before).
        max_checks: Most configuration checks one search and its shortening may take (about
            1 ms each here): the budget that makes offline runs repeatable.
        max_seconds: Wall-time limit of the search and its shortening [s] (a loaded host).
        step: RRT-Connect's range: the longest extension of a tree [rad] (OMPL's default, the
            space's extent, fails nearly every extension in a slot).
        resolution: Motions are checked at points at most this far apart [rad] (Euclidean in
            joint space, so every joint moves less).
        margin: Configurations on the path keep this much more than the safety distance from
            every obstacle and from the floor [m] (0: just the safety distance).
        seed: OMPL's random seed, set by the process's first planner (its generators are
            process-wide): the same requests in the same order, the same paths.
    """

    enabled: bool = True
    max_checks: int = 20000
    max_seconds: float = 20.0
    step: float = 0.3
    resolution: float = 0.03
    margin: float = 0.02
    seed: int = 1

    def __post_init__(self) -> None:
        for name, unit in (("max_seconds", "s"), ("step", "rad"), ("resolution", "rad")):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"paths.{name}", value, f"a finite value > 0 {unit}")
        if not (math.isfinite(self.margin) and 0.0 <= self.margin <= 0.2):
            raise ConfigError("paths.margin", self.margin, "a distance in [0, 0.2] m")
        if not (isinstance(self.max_checks, int) and self.max_checks >= 10):
            raise ConfigError("paths.max_checks", self.max_checks, "an integer >= 10")
        if not (isinstance(self.seed, int) and self.seed > 0):
            raise ConfigError("paths.seed", self.seed, "an integer > 0")


@dataclass(frozen=True, eq=False)
class PathRequest:
    """A joint-space path wanted.

    Attributes:
        ticket: Names the request; the result carries it back (a newer request supersedes).
        start: Where the path begins [rad].
        goal: Where it ends [rad].
        obstacles: What it must keep clear of (a snapshot; never modified).
    """

    ticket: int
    start: FloatArray
    goal: FloatArray
    obstacles: ObstacleArrays


@dataclass(frozen=True, eq=False)
class PathResult:
    """What a search found.

    Attributes:
        ticket: The request's.
        path: The waypoints from the start to the goal, shape (K, 6) [rad], or ``None``.
        note: Why there is none (``""`` when found).
        seconds: Wall time of the search and its shortening [s].
        checks: Configurations checked.
    """

    ticket: int
    path: FloatArray | None
    note: str
    seconds: float
    checks: int = 0


class JointPathPlanner:
    """RRT-Connect in the arm's joint space, on the collision model of ``pairs``."""

    def __init__(self, robot: RobotModel, pairs: ArmClearance, params: PathParams) -> None:
        from ompl import util as ou  # imported where paths are planned, not by every process

        ou.setLogLevel(ou.LOG_WARN)
        if not _SEEDED:  # once a process: OMPL takes a seed only before its first generator
            ou.RNG.setSeed(params.seed)
            _SEEDED.append(params.seed)
        self.robot, self.pairs, self.params = robot, pairs, params
        # The joints' limits, within one turn either way of zero (the UR's are two turns).
        self.lower = np.maximum(robot.lower_limits, -2.0 * math.pi)
        self.upper = np.minimum(robot.upper_limits, 2.0 * math.pi)

    def clearance(self, q: FloatArray, obstacles: ObstacleArrays) -> float:
        """How far ``q`` [rad] keeps the obstacles and the floor beyond their safety distances
        [m], the nearer of the two: -inf outside the limits or where any pair (the arm's own
        included) is inside its safety distance. (The floor counts as the obstacles do since
        session 23: a path along the floor's safety distance would have the clearance layer's
        dampers hold the arm that follows it.)"""
        if np.any(q < self.lower) or np.any(q > self.upper):
            return -math.inf
        distances = self.pairs.measure(self.robot.configuration(q), obstacles)
        if not self.pairs.clear(distances):
            return -math.inf
        p = self.pairs.params
        return float(
            min(
                distances.min_obstacle - p.safety_distance,
                distances.min_floor - p.floor_safety_distance,
            )
        )

    def plan(self, request: PathRequest) -> PathResult:
        """A path from ``request.start`` to ``request.goal`` whose every point keeps every
        clearance and the margin from the obstacles, or as much of it as the ends have
        (checked every ``resolution``), or ``None`` and why."""
        from ompl import base as ob
        from ompl import geometric as og

        started = time.perf_counter()
        p = self.params
        start = np.asarray(request.start, dtype=np.float64)
        goal = np.asarray(request.goal, dtype=np.float64)
        obstacles = request.obstacles
        checks = [0]

        def done(note: str, path: FloatArray | None = None) -> PathResult:
            seconds = time.perf_counter() - started
            return PathResult(request.ticket, path, note, seconds, checks[0])

        ends = []
        for q, which in ((start, "start"), (goal, "end")):
            checks[0] += 1
            ends.append(self.clearance(q, obstacles))
            if ends[-1] < 0.0:
                return done(f"the path's {which} does not keep its clearances")
        # The margin, or as much of it as the ends have: a stalled arm is often held at its
        # safety distance, and a goal in a slot has less than the margin.
        margin = min(p.margin, *ends)

        def check(q: FloatArray) -> bool:
            checks[0] += 1
            return self.clearance(q, obstacles) >= margin

        n = len(start)
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i in range(n):
            bounds.setLow(i, float(self.lower[i]))
            bounds.setHigh(i, float(self.upper[i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        setup.setStateValidityChecker(lambda s: check(np.fromiter((s[i] for i in range(n)), float)))
        info = setup.getSpaceInformation()
        info.setStateValidityCheckingResolution(p.resolution / space.getMaximumExtent())
        planner = og.RRTConnect(info)
        planner.setRange(p.step)
        setup.setPlanner(planner)
        states = [space.allocState(), space.allocState()]
        for state, q in zip(states, (start, goal), strict=True):
            for i in range(n):
                state[i] = float(q[i])
        setup.setStartAndGoalStates(states[0], states[1])
        deadline = started + p.max_seconds

        def spent() -> bool:
            return checks[0] >= p.max_checks or time.perf_counter() > deadline

        path: FloatArray | None = None
        note = ""
        setup.setup()
        try:
            if info.checkMotion(states[0], states[1]):  # the straight segment will do
                path = np.array([start, goal])
                return done("", path)
            setup.solve(ob.PlannerTerminationCondition(spent))
            if setup.haveExactSolutionPath():
                # shortening: what the search left of the budget, at most a tenth of it and at
                # least a twentieth (the simplifier goes on while it finds anything)
                left = min(max(p.max_checks - checks[0], p.max_checks // 20), p.max_checks // 10)
                budget = checks[0] + left
                setup.simplifySolution(ob.PlannerTerminationCondition(lambda: checks[0] >= budget))
                solution = setup.getSolutionPath()
                path = np.array(
                    [
                        [solution.getState(k)[i] for i in range(n)]
                        for k in range(solution.getStateCount())
                    ]
                )
                path[0], path[-1] = start, goal
            else:
                note = (
                    f"no path found in {checks[0]} checks ({time.perf_counter() - started:.1f} s)"
                )
        finally:
            # OMPL's objects hold the checker, the checker this frame: undone here, or
            # nanobind reports them leaked when the interpreter exits
            del setup, planner, info, states
        return done(note, path)
