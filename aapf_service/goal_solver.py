"""The whole-arm goal configuration: inverse kinematics of a goal pose among the obstacles, solved
off the tick (and, beside it, the escape's joint paths: :mod:`aapf_service.joint_paths`).

A solve takes some 3-5 ms on the UR arm (every branch of the closed-form IK, the one that sweeps the
arm least first, each checked against every obstacle and the arm itself until one is clear; 30 ms
where most collide) and 60-120 ms by damped least squares from seeds (a model that is not the UR
chain, or the closed form's fallbacks), up to fifteen 500 Hz periods. In the service it runs in a
worker process with a robot model of its own (:class:`ProcessGoalSolver`); the loop submits a
request and takes the result on a later tick, and follows the grasp point's field meanwhile. In
process (tests, the offline scenarios and benchmarks, whose clocks are simulated) the same solve
runs at once inside :meth:`GoalSolver.submit` (:class:`InlineGoalSolver`), so a run does not depend
on the machine's speed.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Protocol

import numpy as np
import numpy.typing as npt

from aapf_service.analytic_ik import AnalyticIk
from aapf_service.blas import single_blas_thread
from aapf_service.clearance import ArmClearance, ClearanceParams
from aapf_service.errors import ModelError
from aapf_service.inverse_kinematics import solve_grasp_pose
from aapf_service.joint_paths import JointPathPlanner, PathParams, PathRequest, PathResult
from aapf_service.kinematics import ModelParams, RobotModel
from aapf_service.obstacles import ObstacleArrays

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("aapf_service")

WORKER_NICENESS = 10
"""The worker process's niceness. It also runs in Linux's idle scheduling class
(:func:`_yield_the_cores`): it gets a core only when nothing else wants it, so its start
(seconds of imports and the model's load), its solves (0.1-0.75 s of a core measured by damped
least squares, 1.3 s once on a loaded host, 3-30 ms from the closed form; again whenever changed
obstacles make the goal configuration collide) and the escape's path searches (up to 20,000
checks, some 10-20 s) never take time from the loop, the sim or the perception beside it.
Found in the soaks: at the default niceness its start starved a 500 Hz bridge; at +10 alone
(session 21) the camera test's thrown ball hit the arm in 2 of 7 runs, as its re-solves came
with the ball, and in 0 of 8 in the idle class. The other side of it: with both cores busy
(two scenario benchmarks beside the tests, session 22) it got no core for 30 s."""
EXTRA_SEEDS = 4
"""IK seeds tried besides the current state (deterministic perturbations of it)."""
SEED_SPREAD = 0.5
"""Standard deviation of those perturbations, on every joint [rad]."""
WIDE_SEEDS = 4
"""Second round, when no solution of the first keeps its clearances: besides the seed's other
IK branches (:func:`branch_seeds`), this many wider perturbations of it."""
WIDE_SPREAD = 1.0
"""Their standard deviation, on every joint [rad]."""
SINGULAR_WRIST = 1e-6
"""``|sin(wrist 2)|`` under which the closed form's wrist is singular (wrist 1 and 3 on one
axis, a continuum of configurations of which it gives one): the seeds are asked instead."""


@dataclass(frozen=True, eq=False)
class GoalSolveRequest:
    """A goal pose whose configuration is wanted.

    Attributes:
        ticket: Names the request; the result carries it back (a newer request supersedes).
        position: Grasp point at the goal, in the world [m].
        rotation: Grasp frame's orientation at the goal, in the world (3, 3).
        seed: Joint positions the solutions should be nearest to [rad] (the commanded state).
        obstacles: The obstacles the configuration must keep its clearances from (a snapshot;
            never modified).
        pregrasp: The pre-grasp point [m] (the goal backed off along the tool axis, same
            orientation), whose configuration nearest the goal's is wanted too, or ``None``.
    """

    ticket: int
    position: FloatArray
    rotation: FloatArray
    seed: FloatArray
    obstacles: ObstacleArrays
    pregrasp: FloatArray | None = None


@dataclass(frozen=True, eq=False)
class GoalSolveResult:
    """What a solve found.

    Attributes:
        ticket: The request's.
        configuration: The clear solution nearest the seed [rad], or ``None``.
        note: Why there is none (``""`` when found).
        seconds: Wall time of the solve [s].
        pregrasp_configuration: The clear solution at the pre-grasp pose seeded by
            ``configuration`` [rad], or ``None`` (none asked, none found, or it collides).
    """

    ticket: int
    configuration: FloatArray | None
    note: str
    seconds: float
    pregrasp_configuration: FloatArray | None = None


def branch_seeds(seed: FloatArray) -> list[FloatArray]:
    """The seed moved onto the UR arm's other IK branches, approximately: the shoulder turned
    half a turn (the upper arm mirrored), the elbow flipped (the forearm mirrored about the
    upper arm), the wrist flipped; the seven combinations besides the seed's own, each joint
    wrapped into [-pi, pi). Damped least squares from one of them converges on its branch:
    the perturbations of the seed alone stay on the seed's, and where every solution there
    collides (the elbow through an obstacle, or under the table) the goal had no configuration."""
    seeds = []
    for shoulder in (False, True):
        for elbow in (False, True):
            for wrist in (False, True):
                if not (shoulder or elbow or wrist):
                    continue
                q = np.array(seed, dtype=np.float64)
                if shoulder:
                    q[0] += np.pi
                    q[1] = -np.pi - q[1]
                    q[2] = -q[2]
                    q[3] = -np.pi - q[3]
                if elbow:
                    q[1] += q[2]
                    q[3] += q[2]
                    q[2] = -q[2]
                if wrist:
                    q[3] += np.pi
                    q[4] = -q[4]
                    q[5] += np.pi
                seeds.append((q + np.pi) % (2.0 * np.pi) - np.pi)
    return seeds


class ConfigurationSearch:
    """Finds goal configurations for one robot model among the obstacles.

    On a UR arm the closed-form IK (:class:`~aapf_service.analytic_ik.AnalyticIk`) gives every
    branch of the pose exactly (at most eight, each joint on its turn nearest the seed inside the
    limits): they are tried least :meth:`sweep` from the seed first, and the first that keeps every
    clearance is the answer. Damped least squares from seeds (the seed, perturbations of it, its
    other branches) is what a model that is not the UR chain gets, and the fallback where the closed
    form finds no configuration in the limits or the pose is at the wrist's singularity (where it
    gives one of a continuum). Where every exact branch collides, the pose has no clear
    configuration: no seed of damped least squares could reach another.

    Args:
        robot: The model the configurations are of.
        pairs: The arm's clearances (obstacles, itself, the floor) a configuration must keep.
        exact: Whether to use the closed form where the model allows it.
    """

    def __init__(self, robot: RobotModel, pairs: ArmClearance, exact: bool = True) -> None:
        self.robot, self.pairs = robot, pairs
        self.exact: AnalyticIk | None = None
        if exact:
            try:
                self.exact = AnalyticIk(robot)
            except ModelError as error:
                log.info("goal configurations by damped least squares only: %s", error)

    def solve(self, request: GoalSolveRequest) -> GoalSolveResult:
        """A configuration that puts the grasp frame at the goal pose within the joint limits
        and keeps every clearance (of the closed form's, the one of least :meth:`sweep` from
        ``request.seed``; of damped least squares', the nearest it), and the pre-grasp's on its
        branch (if asked and clear)."""
        started = time.perf_counter()
        seed = np.asarray(request.seed, dtype=np.float64)
        nearest, note = self._exact(request.position, request.rotation, seed, request.obstacles)
        if nearest is None and note is None:
            nearest, note = self._by_seeds(request, seed)
        if nearest is None:
            seconds = time.perf_counter() - started
            return GoalSolveResult(request.ticket, None, note or "", seconds)
        pregrasp = None if request.pregrasp is None else self._pregrasp(request, nearest)
        seconds = time.perf_counter() - started
        return GoalSolveResult(request.ticket, nearest, "", seconds, pregrasp)

    def sweep(self, q: FloatArray, seed: FloatArray) -> float:
        """How far the straight joint motion from ``seed`` to ``q`` [rad] can move any sphere of
        the arm, at most [m] (``RobotModel.lever_bounds``): the branch a goal is solved on is
        the one with the least, not the nearest in joint space. Nearest in joint space turned
        the shoulder half a turn to save a wrist turn (the arm swung round the back, through a
        table the wrist would have missed), since a radian of the shoulder and of the wrist
        counted the same."""
        return float(np.max(self.robot.lever_bounds @ np.abs(q - seed)))

    def _clear(self, q: FloatArray, obstacles: ObstacleArrays) -> bool:
        at = self.robot.configuration(q)
        return self.pairs.clear(self.pairs.measure(at, obstacles))

    def _candidates(
        self, position: FloatArray, rotation: FloatArray, seed: FloatArray
    ) -> FloatArray | None:
        """The closed form's configurations, least :meth:`sweep` from ``seed`` first, or
        ``None`` where it cannot say (no closed form, none in the limits, or a wrist
        singularity)."""
        if self.exact is None:
            return None
        candidates = self.exact.nearest_turns(self.exact.solutions(position, rotation), seed)
        if len(candidates) == 0 or np.any(np.abs(np.sin(candidates[:, 4])) < SINGULAR_WRIST):
            return None
        order = np.argsort([self.sweep(q, seed) for q in candidates], kind="stable")
        return np.asarray(candidates[order])

    def _exact(
        self,
        position: FloatArray,
        rotation: FloatArray,
        seed: FloatArray,
        obstacles: ObstacleArrays,
    ) -> tuple[FloatArray | None, str | None]:
        """The closed form's clear configuration of least :meth:`sweep` from ``seed``, or
        ``None`` and why;
        ``(None, None)`` where it cannot say: the seeds are to be asked."""
        candidates = self._candidates(position, rotation, seed)
        if candidates is None:
            return None, None
        for q in candidates:
            if self._clear(q, obstacles):
                return q, ""
        return None, f"of {len(candidates)} exact IK solutions {len(candidates)} collide"

    def _pregrasp(self, request: GoalSolveRequest, goal: FloatArray) -> FloatArray | None:
        """The pre-grasp configuration on the goal configuration's branch, if there is one and
        it is clear (``None`` otherwise: the escape's path then ends at the goal configuration
        itself). The approach from the pre-grasp to the goal is a short motion, which only a
        configuration on the same branch allows: the closed form's least :meth:`sweep` was
        taken before, and where the goal's branch could not reach the pre-grasp pose
        (open_box-007: the tool down into a box, 20 cm back up out of that branch's reach) it
        was a branch with three wrist joints half a turn off, which the second approach then
        had to turn through the box."""
        assert request.pregrasp is not None
        candidates = self._candidates(request.pregrasp, request.rotation, goal)
        if candidates is not None:
            assert self.exact is not None
            branch = [c for c in candidates if self.exact.same_branch(c, goal)]
            if not branch:
                return None
            q = min(branch, key=lambda c: float(np.max(np.abs(c - goal))))
        else:
            solution = solve_grasp_pose(self.robot, request.pregrasp, request.rotation, goal)
            if not solution.reached(1e-6, 1e-6):
                return None
            q = solution.q
        return q if self._clear(q, request.obstacles) else None

    def _by_seeds(
        self, request: GoalSolveRequest, seed: FloatArray
    ) -> tuple[FloatArray | None, str]:
        """Damped least squares from the seed and ``EXTRA_SEEDS`` perturbations of it (the same
        ones for the same seed); if none of their solutions is clear, from the seed's other
        branches and ``WIDE_SEEDS`` wider perturbations."""
        rng = np.random.default_rng(0)  # the same seeds for the same state: the same outcome
        near = [seed] + [seed + rng.normal(0.0, SEED_SPREAD, len(seed)) for _ in range(EXTRA_SEEDS)]
        wide = branch_seeds(seed) + [
            seed + rng.normal(0.0, WIDE_SPREAD, len(seed)) for _ in range(WIDE_SEEDS)
        ]
        found: list[FloatArray] = []
        colliding = tried = 0
        for seeds in (near, wide):
            for start in seeds:
                tried += 1
                solution = solve_grasp_pose(self.robot, request.position, request.rotation, start)
                if not solution.reached(1e-6, 1e-6):
                    continue
                if self._clear(solution.q, request.obstacles):
                    found.append(solution.q)
                else:
                    colliding += 1
            if found:
                break
        if not found:
            why = f"{colliding} collide" if colliding else "none reaches the pose in the limits"
            return None, f"of {tried} IK solutions {why}"
        return min(found, key=lambda q: float(np.linalg.norm(q - seed))), ""


def solve_goal_configuration(
    robot: RobotModel, pairs: ArmClearance, request: GoalSolveRequest
) -> GoalSolveResult:
    """One :meth:`ConfigurationSearch.solve` (a search built for it)."""
    return ConfigurationSearch(robot, pairs).solve(request)


class GoalSolver(Protocol):
    """Solves goal configurations for the loop: submit a request, poll for its result."""

    def submit(self, request: GoalSolveRequest) -> None:
        """Solve ``request``; a request still waiting is replaced (only the newest matters)."""

    def poll(self) -> GoalSolveResult | None:
        """The newest finished result not taken yet, else ``None``."""

    def submit_path(self, request: PathRequest) -> None:
        """Plan ``request`` (:mod:`aapf_service.joint_paths`); a path request still waiting is
        replaced. Goal configurations are solved first."""

    def poll_path(self) -> PathResult | None:
        """The newest finished path not taken yet, else ``None``."""

    def close(self) -> None:
        """Stop solving (a solve under way is abandoned)."""


class InlineGoalSolver:
    """Solves each request inside :meth:`submit` (paths inside :meth:`submit_path`), on the
    caller's robot model."""

    def __init__(
        self, robot: RobotModel, pairs: ArmClearance, paths: PathParams | None = None
    ) -> None:
        self._search = ConfigurationSearch(robot, pairs)
        self._paths = PathPlanning(robot, pairs, paths if paths is not None else PathParams())
        self._result: GoalSolveResult | None = None
        self._path: PathResult | None = None

    def submit(self, request: GoalSolveRequest) -> None:
        self._result = _guarded(self._search, request)

    def poll(self) -> GoalSolveResult | None:
        result, self._result = self._result, None
        return result

    def submit_path(self, request: PathRequest) -> None:
        self._path = self._paths.plan(request)

    def poll_path(self) -> PathResult | None:
        path, self._path = self._path, None
        return path

    def close(self) -> None:
        self._result = None
        self._path = None


class PathPlanning:
    """The sampling planner, made when the first path is asked for (OMPL is imported then,
    not by every process that solves goals), and whose failures are results saying so."""

    def __init__(self, robot: RobotModel, pairs: ArmClearance, params: PathParams) -> None:
        self.robot, self.pairs, self.params = robot, pairs, params
        self._planner: JointPathPlanner | None = None

    def plan(self, request: PathRequest) -> PathResult:
        started = time.perf_counter()
        if not self.params.enabled:
            return PathResult(request.ticket, None, "path planning off", 0.0)
        try:
            if self._planner is None:
                self._planner = JointPathPlanner(self.robot, self.pairs, self.params)
            return self._planner.plan(request)
        except Exception as error:
            log.exception("joint path planning failed")
            note = f"the path search failed: {type(error).__name__}: {error}"
            return PathResult(request.ticket, None, note, time.perf_counter() - started)


class ProcessGoalSolver:
    """Solves in a worker process with a robot model of its own.

    Not a thread: the solve is some 100 ms of Python calls into Pinocchio and coal, and while a
    thread of the service's process solved, the loop's ticks waited for the interpreter lock at
    every NumPy call (measured: tick p50 3 -> 9 ms, max 38 ms, against 104 ms once for the solve
    inside a tick). The process is started once (it takes 2-3 s to load the model; a request
    sent meanwhile waits), skips requests superseded while it solved, ends when its pipe closes
    (the service ended, however), and is started again by the next request if it died.
    """

    def __init__(
        self, model: ModelParams, clearance: ClearanceParams, paths: PathParams | None = None
    ) -> None:
        self._params = (model, clearance, paths if paths is not None else PathParams())
        self._context = multiprocessing.get_context("spawn")  # no fork of Zenoh's threads
        self._sent = 0
        self._answered = 0
        self._result: GoalSolveResult | None = None
        self._path_sent = 0
        self._path_answered = 0
        self._path: PathResult | None = None
        self._start()

    def _start(self) -> None:
        self._conn, child = self._context.Pipe()
        niceness = min(19, os.getpriority(os.PRIO_PROCESS, 0) + WORKER_NICENESS)
        self._process = self._context.Process(
            target=_serve,
            args=(child, *self._params),
            name="aapf-goal-solver",
            daemon=True,
        )
        self._process.start()
        child.close()
        # From the worker's first instant (the spawn's imports and the model load included),
        # before it has a thread of its own (those inherit it): a process may lower its own
        # children's priority. Set once, here: a child this fails for has died already.
        assert self._process.pid is not None
        with contextlib.suppress(ProcessLookupError):  # died at once: the next request restarts it
            _yield_the_cores(self._process.pid, niceness)

    def _send(self, request: GoalSolveRequest | PathRequest) -> None:
        if not self._process.is_alive():
            code = self._process.exitcode
            log.warning("goal solver process ended (exit code %s): starting it again", code)
            self._conn.close()
            self._answered, self._path_answered = self._sent, self._path_sent
            self._start()
        self._conn.send(request)

    def submit(self, request: GoalSolveRequest) -> None:
        self._sent = request.ticket
        self._send(request)

    def submit_path(self, request: PathRequest) -> None:
        self._path_sent = request.ticket
        self._send(request)

    def _drain(self) -> None:
        """Take every answer that came, each kind's newest kept."""
        try:
            while self._conn.poll():
                answer: GoalSolveResult | PathResult = self._conn.recv()
                if isinstance(answer, PathResult):
                    self._path_answered = max(self._path_answered, answer.ticket)
                    self._path = answer
                else:
                    self._answered = max(self._answered, answer.ticket)
                    self._result = answer
        except (EOFError, OSError):  # the process died: what it was solving will not come
            ended = "the goal solver process ended"
            if self._answered < self._sent:
                self._result = GoalSolveResult(self._sent, None, ended, 0.0)
                self._answered = self._sent
            if self._path_answered < self._path_sent:
                self._path = PathResult(self._path_sent, None, ended, 0.0)
                self._path_answered = self._path_sent

    def poll(self) -> GoalSolveResult | None:
        self._drain()
        result, self._result = self._result, None
        return result

    def poll_path(self) -> PathResult | None:
        self._drain()
        path, self._path = self._path, None
        return path

    @property
    def busy(self) -> bool:
        """Whether a request sent is not answered yet."""
        return self._answered < self._sent

    def close(self) -> None:
        self._conn.close()  # the worker's recv ends: it exits
        self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=2.0)


def _yield_the_cores(pid: int, niceness: int) -> None:
    """Give process ``pid`` the niceness ``niceness`` and put it in the idle
    scheduling class where Linux has one (``WORKER_NICENESS`` says why)."""
    os.setpriority(os.PRIO_PROCESS, pid, niceness)
    idle = getattr(os, "SCHED_IDLE", None)
    if idle is not None:
        os.sched_setscheduler(pid, idle, os.sched_param(0))


def _serve(
    conn: Connection, model: ModelParams, clearance: ClearanceParams, paths: PathParams
) -> None:
    """The worker process: a reader thread keeps the newest request of each kind (so the
    service's sends never wait for a solve), the main thread answers them, a goal
    configuration before a path, and sends the results. Ctrl-C in a terminal reaches the whole
    process group: the worker leaves it to the service, and ends when the service's end of the
    pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    single_blas_thread()  # its products are small too, and the loop's cores are not its own
    wake = threading.Condition()
    newest: dict[type, GoalSolveRequest | PathRequest] = {}
    open_ = [True]

    def read() -> None:
        try:
            while True:
                request = conn.recv()
                with wake:
                    newest[type(request)] = request
                    wake.notify()
        except (EOFError, OSError):
            with wake:
                open_[0] = False
                wake.notify()

    threading.Thread(target=read, name="requests", daemon=True).start()
    robot = RobotModel(model)  # requests sent meanwhile: the newest is solved first
    pairs = ArmClearance(robot, clearance)
    search = ConfigurationSearch(robot, pairs)
    planning = PathPlanning(robot, pairs, paths)
    while True:
        with wake:
            while not newest and open_[0]:
                wake.wait()
            if not open_[0]:
                return
            request = newest.pop(GoalSolveRequest, None) or newest.pop(PathRequest)
        if isinstance(request, GoalSolveRequest):
            result: GoalSolveResult | PathResult = _guarded(search, request)
        else:
            result = planning.plan(request)
        try:
            conn.send(result)
        except (BrokenPipeError, OSError):
            return


def _guarded(search: ConfigurationSearch, request: GoalSolveRequest) -> GoalSolveResult:
    """A solve whose failure is a result saying so (logged with its traceback), never a raise:
    the loop goes on without a goal configuration."""
    started = time.perf_counter()
    try:
        return search.solve(request)
    except Exception as error:
        log.exception("goal configuration solve failed")
        note = f"the IK failed: {type(error).__name__}: {error}"
        return GoalSolveResult(request.ticket, None, note, time.perf_counter() - started)
