"""The planner loop's logic, one tick at a time, with no network (the service wires Zenoh to it).

One way: ``tick(inputs, now) -> output``. The inputs are what arrived since the last tick,
already decoded (:class:`TickInputs`); the tick applies them, decides the state, runs the
fields on the last commanded state (``loop.plan_from``), passes their joint velocity through
the clearance layer, turns it into a smooth command with Ruckig and lets the shield check it
(``docs/safety.md``); the output carries the command, with the stop that goes with it, and a
status snapshot (:class:`TickOutput`). States (:class:`~aapf_service.protocol.PlannerState`):

- ``waiting_for_robot``: no joint state yet, or a goal taken after a fault while the robot is
  still away; nothing but the stop is commanded, and the goal is followed once it is back.
- ``idle``: no goal; the arm holds (a smooth stop first if it was moving).
- ``moving``: following the fields toward the goal.
- ``converged``: within the goal's tolerances and every clearance above its safety distance; the
  arm keeps following the field, which near the goal is a well, and settles at its bottom.
  Outside the tolerance for longer than ``CONVERGED_GRACE``, at once beyond twice it, or
  closer than a safety distance, it is ``moving`` again.
- ``stalled``: no progress over ``loop.stall_window`` while not converged; the arm stops and
  holds; the message says which forces balance. A change of the obstacles or a new goal retries.
  While the goal's first whole-arm solve is under way the arm holds as ``moving`` instead
  (``STALL_WAIT_FOR_CONFIGURATION``).
- ``halted``: no joint state for ``loop.state_timeout``, or a required perception source is
  stale: the command stream brings the arm to a smooth stop. Fresh inputs resume the motion
  from the measured state.
- ``fault``: no joint state for ``loop.fault_timeout``, or an exception in a tick: the goal is
  dropped and the arm stops smoothly; a new goal (or a cancel) is needed once the robot is back.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Final

import numpy as np
import numpy.typing as npt

from aapf_service.clearance import ClearanceLayer, ClearanceResult, PairClearance, PairDistances
from aapf_service.config import ServiceConfig
from aapf_service.errors import AapfError, GoalError
from aapf_service.escape import Escape
from aapf_service.field_terms import FieldEvaluation
from aapf_service.goal_solver import (
    GoalSolver,
    GoalSolveRequest,
    GoalSolveResult,
    InlineGoalSolver,
)
from aapf_service.goals import AcceptedGoal, GoalValidator
from aapf_service.inbox import DecodedSet
from aapf_service.joint_paths import PathRequest
from aapf_service.kinematics import Configuration, RobotModel
from aapf_service.method import Goal
from aapf_service.obstacles import ObstacleArrays
from aapf_service.orientation import angle_between
from aapf_service.perception import ObstacleStore
from aapf_service.planner import FieldPlanner
from aapf_service.protocol import (
    CommandStop,
    GoalCancel,
    GoalRequest,
    JointCommand,
    JointState,
    ObstacleSet,
    PlannerState,
)
from aapf_service.shield import StopShield
from aapf_service.smoothing import MotionSmoother, SmoothedState, sample_every, state_at

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("aapf_service")

MAX_PERIODS_PER_TICK = 10
"""After missed ticks, the commanded state advances by the periods that passed, at most this."""
REJECTION_DISPLAY_TIME = 2.0
"""How long the last rejection stays in the status message when nothing else is wrong [s]."""
RESYNC_WINDOW = 0.25
"""How far back commanded positions count as the path the robot may still be on [s]: a robot
(or its bridge) paused by its host for tens of milliseconds is late, not diverged."""
REJOIN_WINDOW = 0.5
"""The stops of the commands sent over this long [s] are where a robot found off the commanded
path is looked for first (the robot side follows the stop of the last command it received
while commands are late, or while its host paused it)."""
REJOIN_TOLERANCE = 0.005
"""A measured position this close to a recent command's stop, on every joint [rad], is on it."""
WAITING_FOR_ARM = "the commanded state is at the goal: waiting for the arm to get there"
"""The status message while the fields have converged and the measured arm has not yet."""
RESUME_TOLERANCE = 0.005
"""After a stale joint-state stream, the first measurement re-seeds the commanded state if it
is further than this from every recent command [rad] (one tick at 0.6 rad/s)."""
GOAL_CHECK_INTERVAL = 0.02
"""Least time between two checks of the goal (its pose, its whole-arm configuration) against
obstacles that changed [s]: cameras change their sets every frame, from several sources, and
at 500 Hz checking on every tick cost more than the fields (the checks say whether the goal
can be reached; what keeps the arm clear, the clearance layer and the stop shield, takes every
change at once). A new goal, or an answer to a solve, is checked on its first tick."""
IK_RETRY_INTERVAL = 1.0
"""Whole-arm AAPF: least time between two IK solves after obstacle changes [s]; it doubles
after every solve that finds no clear configuration, up to ``IK_RETRY_MAX_INTERVAL`` (a solve
takes some 60-120 ms of a core, and a camera's obstacles change every frame)."""
IK_RETRY_MAX_INTERVAL = 16.0
"""The longest wait between two such solves [s]."""
SOLVING_NOTE = "solving its whole-arm configuration"
"""Said while the goal configuration is being solved (the grasp point's field leads meanwhile)."""
WAITING_FOR_CONFIGURATION = (
    "at the goal within its tolerance on the grasp point's field: waiting for its whole-arm "
    "configuration"
)
"""The status message while the arm is at the goal on the grasp point's field alone and the
goal's first whole-arm solve is still under way: ``converged`` is where the arm stays, and the
solved configuration moves it (the grasp field's equilibrium near an obstacle is millimetres
to centimetres off the whole-arm one)."""
HELD_FOR_CONFIGURATION = "held until its whole-arm configuration is solved"
"""Said after the stall's balance while a stalled arm waits for the goal's first whole-arm
solve (``STALL_WAIT_FOR_CONFIGURATION``)."""
CONFIGURATION_WAIT = 5.0
"""The longest such wait [s]: then ``converged`` on the grasp point's field (a solver starved
for cores answers later; its configuration still applies when it comes). Found in session 21:
two robots' stacks on this 2-core machine, the first solve came 2.5 s after ``converged``, and
the arm moved 14 mm in converging again on it."""
STALL_WAIT_FOR_CONFIGURATION = 30.0
"""The longest an arm held on the grasp point's field waits for the goal's first whole-arm solve
before it is said to be ``stalled`` [s]: the solve is something left to try (the grasp field's
equilibrium near an obstacle is centimetres off the whole-arm one), and a solver starved of
cores answers late. Found in session 23: two robots' stacks on this 2-core machine, the idle-
class worker got no core for 14 s, and the arm, held 1.9 cm from the printer goal, would have
been called stalled after the 3 s stall window."""
CONVERGED_GRACE = 0.5
"""How long the arm may be outside the goal's tolerances (inside twice them) while still said
to be ``converged`` [s]: a brief excursion does not flip the state, an arm that settles outside
is no longer said to be there. Found in session 23: two robots' stacks on this 2-core machine,
the goal solver's worker starved, the grasp point's field alone settled 1.9 cm from the
printer goal and the status said ``converged`` (the hold band was twice the tolerance, with no
time limit)."""
SEGMENT_CHECK_STEP = 0.01
"""The final path's segment is checked for clearance at points this far apart (any joint)
[rad]; the clearance layer and the shield still guard every tick of it."""


def _join(note: str, more: str) -> str:
    return f"{note}; {more}" if note else more


@dataclass(frozen=True, eq=False)
class TickInputs:
    """What arrived since the previous tick, decoded (the service decodes; the tick decides).

    Attributes:
        joint_state: The newest joint state, if a new one arrived.
        obstacles: The newest set of each source that sent one, packed.
        goals: Goals and cancels, in arrival order (each one counts).
        rejections: Messages that failed to decode, with why.
    """

    joint_state: JointState | None = None
    obstacles: tuple[DecodedSet, ...] = ()
    goals: tuple[GoalRequest | GoalCancel, ...] = ()
    rejections: tuple[AapfError, ...] = ()


NO_INPUTS: Final = TickInputs()
"""A tick with nothing new."""


@dataclass(frozen=True, eq=False)
class StatusSnapshot:
    """The planner as the status topic reports it, after a tick.

    Attributes:
        state: See the module's documentation.
        message: Why the state is what it is, when it is not plainly fine (or the last
            rejection, for a while).
        goal_id: The active goal, else the last one (``""``: none yet).
        evaluation: The fields at the last evaluation of the active goal (``None``: no goal).
        clearance: What the clearance layer did this tick, when it ran.
        rejected: Malformed or refused messages since the start.
        last_rejection: Why the last one was refused.
        shield_interventions: Commands the shield replaced since the start.
        obstacle_sources: The perception sources with a live set.
        obstacles: Spheres in those sets.
        near_obstacles: Of those, the ones near the arm this tick (culling).
        escape: ``""``, or where the goal's escape from a local minimum stands
            (``"retrace"``, ``"reapproach"``; ``aapf_service.escape``).
        target: Where the grasp point is attracted to now, in the world [m]: the pre-grasp
            point, then the goal (``None``: no goal).
        phase: ``"pregrasp"`` or ``"grasp"`` (``""``: no goal).
    """

    state: PlannerState
    message: str
    goal_id: str
    evaluation: FieldEvaluation | None
    clearance: ClearanceResult | None
    rejected: int
    last_rejection: str
    shield_interventions: int
    obstacle_sources: tuple[str, ...]
    obstacles: int
    near_obstacles: int
    escape: str = ""
    target: tuple[float, float, float] | None = None
    phase: str = ""


@dataclass(frozen=True, eq=False)
class TickOutput:
    """What one tick produced.

    Attributes:
        command: The joint command to publish, or ``None`` (no robot state yet).
        state_changed: The state differs from the previous tick's.
        status: The status after the tick.
        evaluation: The fields at the planning state, when this tick evaluated them.
    """

    command: JointCommand | None
    state_changed: bool
    status: StatusSnapshot
    evaluation: FieldEvaluation | None

    @property
    def state(self) -> PlannerState:
        return self.status.state

    @property
    def message(self) -> str:
        return self.status.message

    @property
    def clearance(self) -> ClearanceResult | None:
        return self.status.clearance


class FirstSolveWait:
    """A wait on the goal's first whole-arm solve that lasts at most ``limit`` [s] from the tick
    it began (the loop has two: at the goal on the grasp point's field, and stalled)."""

    def __init__(self, limit: float) -> None:
        self.limit = limit
        self._since: float | None = None

    def reset(self) -> None:
        """A new first solve was asked for: the next wait starts afresh."""
        self._since = None

    def waiting(self, awaited: bool, now: float) -> bool:
        """Whether to go on waiting at ``now`` [s]: the solve is ``awaited`` and the wait,
        begun at the first such tick, is younger than ``limit``."""
        if not awaited:
            self._since = None
            return False
        if self._since is None:
            self._since = now
        return now - self._since < self.limit


def _floats(values: FloatArray) -> tuple[float, ...]:
    """A joint array as a tuple of Python floats (the wire's layout)."""
    return tuple(values.tolist())


class PlannerLoop:
    """The planner's state machine and motion pipeline (fields, then Ruckig)."""

    def __init__(
        self,
        config: ServiceConfig,
        robot: RobotModel | None = None,
        goal_solver: GoalSolver | None = None,
    ) -> None:
        """``goal_solver``: where whole-arm goal configurations are solved (default: at once,
        inside the tick, on ``robot``; the service passes a
        :class:`~aapf_service.goal_solver.ProcessGoalSolver`)."""
        self.config = config
        self.robot = robot if robot is not None else RobotModel(config.model)
        loop = config.loop
        self.smoother = MotionSmoother(
            config.limits, loop.period, self.robot.lower_limits, self.robot.upper_limits
        )
        self.obstacles = ObstacleStore(
            config.fields.repulsive_gain, loop.required_sources, config.culling
        )
        self.near_obstacles = self.obstacles.arrays
        """The obstacles near the arm this tick (what the fields, the layer and the shield see)."""
        self._omitted_clearance = math.inf
        """Every obstacle left out of ``near_obstacles`` is at least this far from the arm [m]."""
        self.clearance = ClearanceLayer(self.robot, config.clearance, config.limits)
        self.shield = StopShield(self.clearance.pairs, config.limits, loop.period)
        self.goal_solver: GoalSolver = (
            goal_solver
            if goal_solver is not None
            else InlineGoalSolver(self.robot, self.clearance.pairs, config.paths)
        )
        self._solve_ticket = 0
        self._path_ticket = 0
        """The escape's newest path request (:mod:`aapf_service.joint_paths`)."""
        self._at_goal_wait = FirstSolveWait(CONFIGURATION_WAIT)
        """The arm at the goal on the grasp point's field, waiting for the first whole-arm
        solve."""
        self._stall_wait = FirstSolveWait(STALL_WAIT_FOR_CONFIGURATION)
        """A stalled arm held for the first whole-arm solve."""
        self._outside_since: float | None = None
        """Since when the converged arm has been outside the goal's tolerances [s]."""
        self._awaited: tuple[int, bool, int] | None = None
        """The solve the goal waits for: its ticket, whether it is the goal's first, and the
        obstacles' version it was asked with."""
        self.validator = GoalValidator(
            self.robot,
            config.method,
            loop.position_tolerance,
            loop.orientation_tolerance,
            loop.goal_reach_margin,
        )
        self.state: PlannerState = PlannerState.WAITING_FOR_ROBOT
        self.message = "no joint state received yet"
        self.goal: AcceptedGoal | None = None
        self.last_goal_id = ""
        self._fault_reason = ""  # what the last fault was, said again once the robot is back
        self.planner: FieldPlanner | None = None
        self.joint_state: JointState | None = None
        self.joint_state_time = -math.inf
        self.rejected = 0
        self.last_rejection = ""
        self.last_rejection_time = -math.inf
        self.last_evaluation: FieldEvaluation | None = None
        self.last_clearance: ClearanceResult | None = None
        self._periods = 1
        """Periods since the previous tick: the commanded motion advances by as many."""
        self._last_tick = -math.inf
        self._reseed = True
        """Seed Ruckig from the next measurement (at start, and after the robot was lost)."""
        self._ik_time = -math.inf
        """When the goal configuration was last asked for [s, loop clock]."""
        self._ik_interval = IK_RETRY_INTERVAL
        """The wait before the next re-solve [s] (doubled after each one that finds nothing)."""
        self._ik_version = -1
        """The obstacles' version the goal configuration was last asked among."""
        self._refresh_pending = False
        """A re-solve is due once the wait is over (the obstacles changed, the configuration
        collides with them, and the last solve was too recent)."""
        self._own_clearance: tuple[bytes, bool] | None = None
        """The whole-arm goal configuration (its bytes) and whether its own pairs (self, near
        bodies, floor) keep their safety distances: they do not change with the obstacles."""
        self._floor_problem: tuple[Goal, str] | None = None
        """A goal pose and what the floor says of it (see :meth:`_goal_pose_problem`)."""
        self._motion_ticks = 0
        """Ticks that followed the fields: the planner's own time, for stall detection."""
        self._command_seq = 0
        self._resynced = False
        """The commanded state was set from the measured robot since the last command
        (``JointCommand.resync``)."""
        self._progress: deque[tuple[float, float, float, float]] = deque()
        self._progress_phase = ""
        """The approach phase the stall window's samples were taken in."""
        self._stalled_obstacles_version = -1
        self._planner_obstacles_version = -1
        self._goal_checked_at = -math.inf
        self._checked_seq = -1
        self._recent_commands = np.zeros((max(1, round(RESYNC_WINDOW / loop.period)), 6))
        """Positions commanded over the last ``RESYNC_WINDOW`` [rad] (a ring, filled up to
        ``_recent_count``)."""
        self._recent_count = 0
        self._recent_stops: deque[tuple[SmoothedState, float]] = deque(
            maxlen=max(1, round(REJOIN_WINDOW / loop.period))
        )
        """The stop sent with each recent command: its origin and how far into it the command
        lies [s] (``JointCommand.stop``)."""
        self._escape = Escape(config.escape)
        self._gain_boosts = 0
        """How often this goal's attraction was boosted (``escape.gain_boosts``)."""
        """This goal's escape from a local minimum (it records the first approach's path)."""
        self._stop_origin: tuple[SmoothedState, float] | None = None
        """This tick's verified stop, when the shield chose the command: its origin state and
        how far into it the command lies [s] (else the stop starts at the command)."""

    # -- inputs -----------------------------------------------------------------------------------
    def on_joint_state(self, message: JointState, now: float) -> None:
        """A joint state arrived at ``now`` [s, loop clock]."""
        self.joint_state = message
        self.joint_state_time = now

    def on_obstacles(self, source: str, message: ObstacleSet, now: float) -> None:
        """An obstacle set of ``source`` arrived at ``now``."""
        self.obstacles.update(source, message, now)

    def on_packed_obstacles(
        self, source: str, arrays: ObstacleArrays, ttl: float, now: float
    ) -> None:
        """An obstacle set of ``source``, already packed (``perception.pack_set``), arrived."""
        self.obstacles.update_packed(source, arrays, ttl, now)

    def _select_obstacles(self) -> None:
        """The obstacles near the commanded configuration, for this tick."""
        position = self.smoother.state().position
        config = self.robot.configuration(position)
        self.near_obstacles, self._omitted_clearance = self.obstacles.near(
            config.point_positions, self.robot.radii
        )

    def on_goal(self, message: GoalRequest | GoalCancel, now: float) -> None:
        """A goal or a cancel arrived; accepted or rejected, never ignored."""
        if isinstance(message, GoalCancel):
            if self.goal is None or message.id not in (self.goal.id, "*"):
                current = self.goal.id if self.goal else "none"
                self.reject(
                    GoalError(f"cancel of goal {message.id}: current goal is {current}"), now
                )
                return
            log.info("goal %s cancelled", message.id)
            self._drop_goal()
            without_robot = self.state in (
                PlannerState.WAITING_FOR_ROBOT,
                PlannerState.HALTED,
                PlannerState.FAULT,
            )
            self._set_state(
                self.state if without_robot else PlannerState.IDLE, f"goal {message.id} cancelled"
            )
            return
        try:
            accepted = self.validator.accept(message)
            problem = self._goal_pose_problem(accepted.goal)
            if problem:
                raise GoalError(f"goal {accepted.id} rejected: {problem}")
        except AapfError as error:
            self.reject(error, now)
            return
        log.info(
            "goal %s accepted (%s)", accepted.id, "aapf" if accepted.method.adaptive else "apf"
        )
        self.goal = accepted
        self.last_goal_id = accepted.id
        self.planner = FieldPlanner(
            self.robot, self.config.fields, accepted.method, self.config.step
        )
        self.planner.set_goal(accepted.goal)
        self._planner_obstacles_version = -1
        self._progress.clear()
        self._escape.reset()
        self._gain_boosts = 0
        self._ik_time = now
        self._ik_interval = IK_RETRY_INTERVAL
        note = _join(accepted.note, self._ask_goal_configuration(first=True))
        note = f": {note}" if note else ""
        away = self._robot_away(now)
        if away:
            self._set_state(
                PlannerState.WAITING_FOR_ROBOT,
                f"goal {accepted.id} accepted{note}; waiting for the robot ({away})",
            )
        elif self.state in (
            PlannerState.IDLE,
            PlannerState.CONVERGED,
            PlannerState.STALLED,
            PlannerState.FAULT,
            PlannerState.MOVING,
        ):
            self._set_state(PlannerState.MOVING, f"goal {accepted.id} accepted{note}")

    def _robot_away(self, now: float) -> str:
        """Why the robot counts as away (its joint states stale past the fault timeout, after
        a fault), else ``""``. Before the first joint state the state is already
        ``waiting_for_robot``."""
        waiting = (PlannerState.FAULT, PlannerState.WAITING_FOR_ROBOT)
        if self.joint_state is None or self.state not in waiting:
            return ""
        age = now - self.joint_state_time
        if age <= self.config.loop.fault_timeout:
            return ""
        return f"no joint state for {age:.2f} s"

    def reject(self, error: AapfError, now: float) -> None:
        """Count and report a malformed or refused message; nothing else changes."""
        self.rejected += 1
        self.last_rejection = str(error)
        self.last_rejection_time = now
        log.warning("rejected: %s", error)

    def _ask_goal_configuration(self, first: bool) -> str:
        """For whole-arm AAPF: ask the goal solver for the goal's configuration, from the
        commanded state among the obstacles known now; returns what to say of it (``""``, why
        whole-arm AAPF is off, or that it is being solved). An inline solver has answered when
        this returns."""
        accepted = self.goal
        if accepted is None or not accepted.method.whole_arm:
            return ""
        goal = accepted.goal
        if goal.rotation is None:
            return ""
        if self.smoother.seeded:
            seed = self.smoother.state().position.copy()
        elif self.joint_state is not None:
            seed = np.array(self.joint_state.position)
        else:
            return "whole-arm AAPF off: no state"
        self._solve_ticket += 1
        self._awaited = (self._solve_ticket, first, self.obstacles.version)
        if first:
            self._at_goal_wait.reset()
            self._stall_wait.reset()
        self._ik_version = self.obstacles.version
        pregrasp = self.planner.pregrasp_position() if self.planner is not None else None
        self.goal_solver.submit(
            GoalSolveRequest(
                self._solve_ticket,
                goal.position,
                goal.rotation,
                seed,
                self.obstacles.arrays,
                pregrasp,
            )
        )
        said = self._take_goal_configuration()
        return SOLVING_NOTE if said is None else said

    def _take_goal_configuration(self) -> str | None:
        """The awaited solve's result, applied to the goal if it came; returns what to say of
        it (``None``: not yet)."""
        result = self.goal_solver.poll()
        if result is None or self._awaited is None or result.ticket != self._awaited[0]:
            return None  # nothing, or a superseded request's (its goal or obstacles are gone)
        _, first, version = self._awaited
        self._awaited = None
        if version != self.obstacles.version:
            # The obstacles changed while it was solved: the next tick checks the answer
            # against them (and asks again if it collides, as after any change).
            self._planner_obstacles_version = -1
        return self._apply_goal_configuration(result, first)

    def _apply_goal_configuration(self, result: GoalSolveResult, first: bool) -> str:
        accepted, planner = self.goal, self.planner
        if accepted is None or planner is None:
            return ""
        found = result.configuration is not None
        said = "" if found else f"whole-arm AAPF off: {result.note}"
        if first:
            log.info(
                "goal %s: %s (in %.0f ms)",
                accepted.id,
                "whole-arm configuration solved" if found else said,
                1e3 * result.seconds,
            )
        else:
            self._ik_interval = (
                IK_RETRY_INTERVAL if found else min(2.0 * self._ik_interval, IK_RETRY_MAX_INTERVAL)
            )
            if not found and accepted.goal.configuration is None:
                return said
            log.info(
                "goal configuration %s (solved in %.0f ms)",
                "updated" if found else "dropped: " + result.note,
                1e3 * result.seconds,
            )
        self.goal = replace(
            accepted,
            goal=replace(
                accepted.goal,
                configuration=result.configuration,
                pregrasp_configuration=result.pregrasp_configuration,
            ),
        )
        planner.set_goal_configuration(result.configuration)
        if found:
            self._progress.clear()  # a new field: the stall window starts again
        return said

    def _goal_configuration_arrived(self) -> None:
        """A solve under way may have finished: apply it; the status says how the goal's
        first one ended while the approach goes on."""
        if self._awaited is None:
            return
        first = self._awaited[1]
        said = self._take_goal_configuration()
        if said is None or not first or self.goal is None:
            return
        if self.state == PlannerState.MOVING and self.message.endswith(HELD_FOR_CONFIGURATION):
            self.message = f"{said or 'whole-arm configuration solved'}: moving on from the hold"
            return
        if self.state == PlannerState.MOVING and self.message.endswith(SOLVING_NOTE):
            self.message = self.message[: -len(SOLVING_NOTE)] + (
                said or "whole-arm configuration solved"
            )

    def _refresh_goal_configuration(self, now: float) -> None:
        """The obstacles changed: a whole-arm goal configuration that is missing or collides now
        is solved again (at most every ``IK_RETRY_INTERVAL``, backing off while none is found;
        the first try is at acceptance; never while a solve is under way)."""
        self._refresh_pending = False
        accepted, planner = self.goal, self.planner
        if accepted is None or planner is None or not accepted.method.whole_arm:
            return
        if self._awaited is not None:
            return  # its answer is checked against the obstacles as they are when it comes
        current = accepted.goal.configuration
        if current is not None:
            pairs = self.clearance.pairs
            at_goal = self.robot.configuration(current)
            safety = self.config.clearance.safety_distance
            near = self.obstacles.covering(
                at_goal.point_positions, self.robot.radii, safety, place="goal configuration"
            )
            key = current.tobytes()
            if self._own_clearance is None or self._own_clearance[0] != key:
                no_obstacles = ObstacleArrays.pack((), 1.0)
                self._own_clearance = (key, pairs.clear(pairs.measure(at_goal, no_obstacles)))
            distances = at_goal.obstacle_distances(near)
            if self._own_clearance[1] and (distances.size == 0 or distances.min() > safety):
                return
        if self.obstacles.version == self._ik_version:
            return  # asked among these very obstacles already
        if now - self._ik_time < self._ik_interval:
            self._refresh_pending = True  # asked again once the wait is over
            return
        self._ik_time = now
        self._ask_goal_configuration(first=False)

    def _goal_pose_problem(self, goal: Goal) -> str:
        """Why the arm may not be at ``goal`` among the known obstacles, or ``""``."""
        pairs = self.clearance.pairs
        safety = self.config.clearance.safety_distance
        centres, radii = pairs.goal_pose_spheres(goal.position, goal.rotation)
        near = self.obstacles.covering(centres, radii, safety, place="goal pose")
        distance, point, obstacle = pairs.goal_pose_clearance(goal.position, goal.rotation, near)
        if distance <= safety:
            return (
                f"at the goal pose {point} would be {distance:.3f} m from obstacle {obstacle}, "
                f"within the safety distance of {safety:.3f} m"
            )
        if self._floor_problem is None or self._floor_problem[0] is not goal:
            said = ""
            height, body = pairs.goal_pose_floor_clearance(goal.position, goal.rotation)
            floor_safety = self.config.clearance.floor_safety_distance
            if height <= floor_safety:
                said = (
                    f"at the goal pose the {body} would be {height:.3f} m above the floor, "
                    f"within its safety distance of {floor_safety:.3f} m"
                )
            self._floor_problem = (goal, said)  # the floor stays: asked once per goal
        return self._floor_problem[1]

    # -- the tick ---------------------------------------------------------------------------------
    def tick(self, inputs: TickInputs, now: float) -> TickOutput:
        """One planner tick at ``now`` [s, loop clock]: take ``inputs``, decide, command.
        Never raises: an exception inside is a ``fault`` with its reason and a smooth stop."""
        previous = self.state
        self.last_clearance = None
        elapsed = (now - self._last_tick) / self.config.loop.period
        self._periods = round(min(max(elapsed, 1.0), MAX_PERIODS_PER_TICK))
        self._last_tick = now
        self._stop_origin = None
        try:
            self._take(inputs, now)
            self._goal_configuration_arrived()
            self.obstacles.expire(now)
            command_state, evaluation = self._decide(now)
        except Exception as error:  # any failure of a tick must stop the arm, not the process
            command_state, evaluation = self._fail(error), None
        command = self._command(command_state, now)
        if command_state is not None and self.goal is not None:
            self._escape.record(command_state.position)
        self.last_evaluation = evaluation if evaluation is not None else self.last_evaluation
        return TickOutput(command, self.state != previous, self.snapshot(now), evaluation)

    def release(self, prepared: JointCommand, state: JointState | None) -> JointCommand | None:
        """The command the last tick prepared, as the answer to ``state`` (``None``: none
        arrived), if the state confirms it; else ``None``, and the answer must be computed
        from the state by a tick (``loop.answer``).

        With the fields on the commanded state (``loop.plan_from = "command"``) a tick uses a
        new measurement only to check that the robot is on the commanded path, and re-seeds
        the motion where it is not; this makes the same check, with the same threshold (the
        looser one after a silence), and lets the command go at once with the state's
        ``state_seq``. Refused exactly when the tick that takes the state will re-seed the
        commanded state from it, so the command stream never skips the refused command's
        step; a check passed here is recorded, and that tick does not repeat it. Stamped a
        period after the tick that prepared it, the time its position is the reference for: a
        tick after a late state advances by the periods that passed, and stamped when sent,
        its command would reach the robot as a step of several periods a period after the one
        before (the UR bridge's jump check stopped the arm on it)."""
        if not self.smoother.seeded:
            return None
        stamp = prepared.stamp + self.config.loop.period
        if state is None or (state.seq == self._checked_seq and not self._reseed):
            return replace(prepared, stamp=stamp)  # nothing new measured: the tick's command
        threshold = RESUME_TOLERANCE if self._reseed else self.config.loop.resync_threshold
        if self._divergence(np.asarray(state.position, dtype=float)) > threshold:
            return None
        if not self._reseed:  # after a silence the tick checks again, as it must (_resync)
            self._checked_seq = state.seq
        return replace(prepared, stamp=stamp, state_seq=state.seq)

    def _take(self, inputs: TickInputs, now: float) -> None:
        for error in inputs.rejections:
            self.reject(error, now)
        if inputs.joint_state is not None:
            self.on_joint_state(inputs.joint_state, now)
        for entry in inputs.obstacles:
            self.on_packed_obstacles(entry.source, entry.arrays, entry.ttl, entry.received)
        for goal in inputs.goals:
            self.on_goal(goal, now)

    def snapshot(self, now: float) -> StatusSnapshot:
        """The status as it stands at ``now``."""
        message = self.message
        if not message and now - self.last_rejection_time < REJECTION_DISPLAY_TIME:
            message = f"rejected: {self.last_rejection}"
        target, phase = None, ""
        if self.goal is not None and self.planner is not None and self.planner.goal is not None:
            x, y, z = (float(v) for v in self.planner.target_position())
            target, phase = (x, y, z), self.planner.phase
        return StatusSnapshot(
            state=self.state,
            message=message,
            goal_id=self.goal.id if self.goal is not None else self.last_goal_id,
            evaluation=self.last_evaluation if self.goal is not None else None,
            clearance=self.last_clearance,
            rejected=self.rejected,
            last_rejection=self.last_rejection,
            shield_interventions=self.shield.interventions,
            obstacle_sources=tuple(self.obstacles.sources),
            obstacles=self.obstacles.count(),
            near_obstacles=len(self.near_obstacles),
            escape=self._escape.phase,
            target=target,
            phase=phase,
        )

    def _fail(self, error: Exception) -> SmoothedState | None:
        """A tick failed: say why once, drop the goal, stop smoothly from the last command."""
        reason = f"internal error in a tick: {type(error).__name__}: {error}"
        if self.state != PlannerState.FAULT or self._fault_reason != reason:
            log.exception("tick failed; stopping")
        self._fault_reason = reason
        self._drop_goal()
        self._set_state(PlannerState.FAULT, f"{reason}: stopping; send a new goal")
        # This stop does not go through the shield: its verified stop no longer continues
        # from the commanded state, so a later backup must start from the state itself.
        self.shield.reset()
        if not self.smoother.seeded:
            return None
        try:
            return self.smoother.stop(self._periods)
        except Exception:  # the smoother itself failed: hold where the last command was
            log.exception("smooth stop failed; holding the last commanded position")
            held = self.smoother.state()
            return SmoothedState(
                held.position, np.zeros_like(held.position), np.zeros_like(held.position)
            )

    def _decide(self, now: float) -> tuple[SmoothedState | None, FieldEvaluation | None]:
        loop = self.config.loop
        if self.joint_state is None:
            return None, None
        age = now - self.joint_state_time
        if age > loop.state_timeout:
            self._reseed = True
        if age > loop.fault_timeout:
            # A goal taken while the robot was away waits for it (as at start-up); the goal
            # under way when the robot went away is dropped.
            if self.state not in (PlannerState.FAULT, PlannerState.WAITING_FOR_ROBOT):
                self._drop_goal()
                self._fault_reason = f"no joint state for {age:.2f} s"
                self._set_state(
                    PlannerState.FAULT, f"{self._fault_reason}: goal dropped, send a new goal"
                )
            return self._stop(), None
        if age > loop.state_timeout:
            if self.state != PlannerState.FAULT:
                self._set_state(PlannerState.HALTED, f"no joint state for {age:.3f} s: stopping")
            return self._stop(), None
        missing = self.obstacles.missing_required()
        if missing:
            self._set_state(
                PlannerState.HALTED, f"required perception source stale: {', '.join(missing)}"
            )
            return self._stop(), None

        measured = np.array(self.joint_state.position)
        self._resync(measured, np.array(self.joint_state.velocity))
        self._select_obstacles()
        if self.state in (PlannerState.WAITING_FOR_ROBOT, PlannerState.HALTED):
            self._set_state(PlannerState.MOVING if self.goal else PlannerState.IDLE, "")
        if self.state == PlannerState.FAULT and self.goal is None:
            self.message = f"robot is back after a fault ({self._fault_reason}): send a new goal"
            return self._stop(), None
        if self.goal is None or self.planner is None:
            if self.state != PlannerState.IDLE:
                self._set_state(
                    PlannerState.IDLE, self.message if self.state == PlannerState.IDLE else ""
                )
            return self._hold(), None

        planner = self.planner
        goal = self.goal.goal
        if planner.obstacles is not self.near_obstacles:
            planner.set_obstacles(self.near_obstacles)
        if self._refresh_pending:
            self._refresh_goal_configuration(now)
        changed = self._planner_obstacles_version != self.obstacles.version
        if changed and (
            self._planner_obstacles_version == -1
            or now - self._goal_checked_at >= GOAL_CHECK_INTERVAL - 1e-9
        ):
            self._planner_obstacles_version = self.obstacles.version
            self._goal_checked_at = now
            self._refresh_goal_configuration(now)
            goal = self.goal.goal
            problem = self._goal_pose_problem(goal)
            if problem:
                # Stalled until the obstacles change again (also when stalled already: a
                # camera's sets change every frame, and retrying on each of them while the goal
                # pose stays in collision would flap between moving and stalled).
                self._stalled_obstacles_version = self.obstacles.version
                self._set_state(
                    PlannerState.STALLED, f"goal pose in collision with the obstacles: {problem}"
                )
        planning = self.smoother.state().position if loop.plan_from == "command" else measured
        step = planner.step(planning)
        if step.phase != self._progress_phase:
            # The target moved (the pre-grasp reached, the goal attracts now): distances to the
            # pre-grasp say nothing about the way to the goal, so the stall window starts again
            # (compared across the switch, an approach still closing in at a few cm/s was
            # taken for a stall 3 s after it, and the escape cost 20 s: shelf_slot-001).
            self._progress.clear()
            self._progress_phase = step.phase
        evaluation = step.evaluation
        velocity = step.velocity
        if self._escape.following:
            velocity = self._escape_velocity(step.config, now)
        result = self.clearance.filter(
            step.config, velocity, self.near_obstacles, self._commanded_velocity()
        )
        self.last_clearance = result
        clear = self.clearance.pairs.clear(result.clearance)
        if self.state == PlannerState.CONVERGED:
            drifted = not clear or self._left_goal(evaluation, measured, goal, now)
            if not drifted:
                # Keep following the field: near the goal it is a well, so the arm settles at
                # its bottom instead of freezing on the edge of the tolerance.
                return self._track(result.velocity, result), evaluation
            reason = "closer than the safety distance" if not clear else "left the goal's tolerance"
            self._set_state(PlannerState.MOVING, f"{reason}: moving back")
            self._progress.clear()
        elif step.converged and clear:
            if self._arm_factor(measured, goal) <= 1.0:
                if self._awaiting_first_configuration(now):
                    self._set_state(PlannerState.MOVING, WAITING_FOR_CONFIGURATION)
                    return self._track(result.velocity, result), evaluation
                self._outside_since = None
                self._set_state(PlannerState.CONVERGED, "")
                return self._track(result.velocity, result), evaluation
            # the commanded state is there, the arm not yet: hold on the goal (no stall count)
            self._set_state(PlannerState.MOVING, WAITING_FOR_ARM)
            return self._track(result.velocity, result), evaluation
        if self.state == PlannerState.STALLED:
            unchecked = self._planner_obstacles_version != self.obstacles.version
            if self.obstacles.version == self._stalled_obstacles_version or unchecked:
                # (retried once the goal was checked among the changed obstacles)
                return self._stop(), evaluation
            self._set_state(PlannerState.MOVING, "obstacles changed: retrying")
            self._progress.clear()
        self._motion_ticks += 1
        if not self._escape.following and self._is_stalled(
            self._motion_ticks * loop.period, evaluation, step.config.q
        ):
            reason = self._stall_reason(evaluation, step.config)
            if self._holding_for_configuration(now):
                self._set_state(PlannerState.MOVING, f"{reason}: {HELD_FOR_CONFIGURATION}")
                return self._stop(), evaluation
            if self._boost_attraction(reason):
                return self._track(result.velocity, result), evaluation
            if self._start_escape(reason, step.config.q, result.clearance):
                return self._stop(), evaluation
            if self._escape.phase:
                reason = f"{reason} (after an escape from a local minimum, {self._escape.note})"
            self._stalled_obstacles_version = self.obstacles.version
            self._set_state(PlannerState.STALLED, reason)
            return self._stop(), evaluation
        if self.state != PlannerState.MOVING:
            self._set_state(PlannerState.MOVING, "")
        return self._track(result.velocity, result), evaluation

    # -- the escape from a local minimum (escape.py) -----------------------------------------
    def _boost_attraction(self, reason: str) -> bool:
        """A stall: the attraction's gains multiplied once more (``escape.gain_boosts``), if
        this goal may still; the approach goes on and the stall window starts again."""
        params, planner = self.config.escape, self.planner
        if planner is None or self._gain_boosts >= params.gain_boosts:
            return False
        self._gain_boosts += 1
        scale = params.gain_boost_factor**self._gain_boosts
        base = self.config.fields
        planner.set_fields(
            replace(
                planner.fields,
                attractive_gain=base.attractive_gain * scale,
                orientation_gain=base.orientation_gain * scale,
            )
        )
        self._progress.clear()
        self._escape_step(f"local minimum, {reason}: the attraction's gains times {scale:g}")
        return True

    def _start_escape(self, reason: str, position: FloatArray, clearance: PairClearance) -> bool:
        """A stall at ``position`` (``clearance``: its pairs, as the layer measured them this
        tick): the final path, or retrace and take the joint path, if this goal may still
        escape."""
        accepted, planner = self.goal, self.planner
        if accepted is None or planner is None or accepted.goal.configuration is None:
            return False  # nothing to approach again with: the stall is the answer
        configuration = accepted.goal.configuration
        if (
            self._escape.within_final_reach(position, configuration)
            and self._segment_clear(position, configuration, clearance)
            and self._escape.begin_final(position, configuration)
        ):
            planner.skip_pregrasp()  # the path ends at the goal: the fields settle it there
            self._progress.clear()
            self._escape_step(
                f"held close to the goal, {reason}: a joint-space path to the goal "
                "configuration"
                + (f" (after a local minimum, {self._escape.note})" if self._escape.note else "")
            )
            return True
        approach = self._pregrasp_configuration(accepted.goal)
        if not self._escape.begin(reason, position, approach, self.config.paths.enabled):
            return False
        self._ask_path(approach)
        self._progress.clear()
        if self._escape.phase == "retrace":
            self._escape_step(
                f"local minimum, {reason}: retracing the path back to where the approach "
                "began, then a joint-space path to the goal's branch",
            )
        else:
            self._escape_step(
                f"local minimum, {reason}: planning a joint-space path to the goal's branch",
            )
        return True

    def _ask_path(self, approach: FloatArray) -> None:
        """Ask the planner for the path the escape wants (to ``approach`` [rad]), if it does."""
        if not self._escape.path_wanted:
            return
        assert self._escape.path_start is not None
        if self._escape.path_note:  # asked again: say why
            log.info("escape path asked for again: %s", self._escape.path_note)
        self._path_ticket += 1
        self.goal_solver.submit_path(
            PathRequest(self._path_ticket, self._escape.path_start, approach, self.obstacles.arrays)
        )
        self._escape.path_asked()
        self._take_path()

    def _take_path(self) -> None:
        """The sampling planner's path for the escape, given to it if it came."""
        result = self.goal_solver.poll_path()
        if result is None or result.ticket != self._path_ticket:
            return  # nothing, or an earlier escape's
        if result.path is not None:
            log.info(
                "escape path planned: %d waypoints in %.0f ms (%d checks)",
                len(result.path),
                1e3 * result.seconds,
                result.checks,
            )
        else:
            log.info("escape path: %s", result.note)
        self._escape.offer_path(result.path, result.note)

    def _segment_clear(self, start: FloatArray, end: FloatArray, first: PairClearance) -> bool:
        """Whether the straight joint-space segment from ``start`` to ``end`` [rad] keeps every
        clearance, at points at most ``SEGMENT_CHECK_STEP`` apart (any joint) against every
        obstacle known now (``first``: the pairs at ``start``). A stalled arm is often held
        exactly at a safety distance: along the segment each kind of pair (obstacle, self, near
        bodies, floor) must keep its safety distance, or, if it starts closer, get no closer
        than the closest of its kind starts; the end keeps every safety distance.

        The points are checked as a stop's ticks are (:meth:`StopShield.path_violation`:
        batched, only the pairs the motion can bring near), not one full measurement each
        (some 0.45 ms a point: 13 ms inside one tick for a 0.3 rad segment)."""
        pairs, obstacles = self.clearance.pairs, self.obstacles.arrays
        p = self.clearance.params

        def inside(safety: float, closest: float, shape: tuple[int, ...]) -> FloatArray:
            """How far the closest pair of a kind starts inside its safety distance, for each
            pair of that kind (the allowance :meth:`StopShield.path_violation` takes)."""
            return np.full(shape, max(safety - closest, 0.0))

        count = max(1, math.ceil(float(np.max(np.abs(end - start))) / SEGMENT_CHECK_STEP))
        samples = start[None] + np.linspace(0.0, 1.0, count + 1)[:, None] * (end - start)[None]
        near_count = len(pairs.near.body_pairs) if pairs.near is not None else 0
        floor_count = len(pairs.floor) if pairs.floor is not None else 0
        allowance = PairDistances(
            inside(p.safety_distance, first.min_obstacle, (len(pairs.radii), len(obstacles))),
            inside(p.self_safety_distance, first.min_self, (len(pairs.self_pairs),)),
            inside(p.near_safety_distance, first.min_near, (near_count,)),
            floor=inside(p.floor_safety_distance, first.min_floor, (floor_count,)),
        )
        violation, _ = self.shield.path_violation(samples, obstacles, allowance, first_found=True)
        if violation > 0.0:
            return False
        return pairs.clear(pairs.measure(self.robot.configuration(end), obstacles))

    def _escape_step(self, message: str) -> None:
        """The escape moved on: say so on the status and in the log (the state stays)."""
        log.info("escape (%s): %s", self._escape.phase, message)
        self._set_state(PlannerState.MOVING, message)

    def _pregrasp_configuration(self, goal: Goal) -> FloatArray:
        """The configuration of the pre-grasp pose nearest the goal configuration (solved with
        it, off the tick) if it keeps every clearance among the obstacles known now; else the
        goal configuration."""
        assert goal.configuration is not None
        if goal.pregrasp_configuration is None:
            return goal.configuration
        pairs = self.clearance.pairs
        at_pregrasp = self.robot.configuration(goal.pregrasp_configuration)
        if not pairs.clear(pairs.measure(at_pregrasp, self.obstacles.arrays)):
            return goal.configuration
        return goal.pregrasp_configuration

    def _escape_velocity(self, config: Configuration, now: float) -> FloatArray:
        """While the escape follows a path: its joint velocity [rad/s]; at the end of the
        paths the second approach begins (the fields with the joint attraction)."""
        phase = self._escape.phase
        if self._escape.awaiting_path:
            self._take_path()
        if self._escape.path_wanted and self._escape.approach is not None:
            self._ask_path(self._escape.approach)
        held = self.last_clearance is not None and self.last_clearance.binding > 0
        velocity = self._escape.velocity(config.q, now, held)
        if velocity is not None:
            if self._escape.phase != phase:
                after = f"(after a local minimum, {self._escape.note})"
                doing = {
                    "await_path": "waiting for the planned path to the goal's branch",
                    "retrace": f"retracing the path back to where the approach began "
                    f"({self._escape.path_note})",
                }.get(
                    self._escape.phase,
                    f"following {self._escape.path_note} to the goal's branch",
                )
                self._escape_step(f"{doing} {after}")
            return velocity
        assert self.goal is not None
        if self._escape.phase in ("settle", ""):
            self._progress.clear()
            self._escape_step(
                "held back on the way to the goal configuration: the fields again"
                + (f" (after a local minimum, {self._escape.note})" if self._escape.note else "")
            )
            return np.zeros(len(config.q))
        fields = replace(
            self.config.fields, configuration_gain=self.config.escape.configuration_gain
        )
        planner = FieldPlanner(self.robot, fields, self.goal.method, self.config.step)
        planner.set_goal(self.goal.goal)
        goal_configuration = self.goal.goal.configuration
        approach = self._escape.approach
        if (
            approach is not None
            and goal_configuration is not None
            and np.array_equal(approach, goal_configuration)
        ):
            # The joint path led to the goal configuration itself (no pre-grasp configuration
            # on the goal's branch, or none clear): the arm is at the goal already, and a new
            # approach through the pre-grasp would pull it 20 cm back (gnron-001 at 1 mm: from
            # 9 mm off the goal to a stall at a kinematic limit 16.7 cm away).
            planner.skip_pregrasp()
        planner.set_obstacles(self.near_obstacles)
        self.planner = planner
        self._progress.clear()
        self._escape_step(
            f"approaching again with the joint attraction (after a local minimum, "
            f"{self._escape.note})",
        )
        return np.zeros(len(config.q))

    def stop_tick(self, now: float) -> JointCommand | None:
        """One tick of a smooth stop whatever the state (shutting down); ``None`` if unseeded."""
        if not self.smoother.seeded:
            return None
        self._stop_origin = None
        return self._command(self.smoother.stop(), now)

    # -- helpers ----------------------------------------------------------------------------------
    def _command(self, state: SmoothedState | None, now: float) -> JointCommand | None:
        """The command for ``state`` (``None``: none this tick), with the stop that goes with
        it (from the shield's verified stop's origin when it intervened)."""
        if state is None:
            return None
        self._command_seq += 1
        resync, self._resynced = self._resynced, False
        self._recent_commands[self._recent_count % len(self._recent_commands)] = state.position
        self._recent_count += 1
        origin, elapsed = self._stop_origin if self._stop_origin is not None else (state, 0.0)
        self._recent_stops.append((origin, elapsed))
        limits = self.config.limits
        stop = CommandStop(
            position=_floats(origin.position),
            velocity=_floats(origin.velocity),
            acceleration=_floats(origin.acceleration),
            elapsed=elapsed,
            max_velocity=limits.max_velocity,
            max_acceleration=limits.max_acceleration,
            max_jerk=limits.max_jerk,
        )
        return JointCommand(
            stamp=now,
            seq=self._command_seq,
            state_seq=self.joint_state.seq if self.joint_state is not None else -1,
            position=_floats(state.position),
            velocity=_floats(state.velocity),
            acceleration=_floats(state.acceleration),
            stop=stop,
            period=self.config.loop.period,
            resync=resync,
        )

    def _set_state(self, state: PlannerState, message: str) -> None:
        if state != self.state or message != self.message:
            if state != self.state:
                log.info("state %s -> %s%s", self.state, state, f": {message}" if message else "")
            self.state = state
            self.message = message

    def _drop_goal(self) -> None:
        self.goal = None
        self.planner = None
        self._awaited = None  # a solve under way is for a goal that is gone
        self._progress.clear()
        self._escape.reset()

    def _track(self, velocity: FloatArray, result: ClearanceResult | None = None) -> SmoothedState:
        """Ruckig toward ``velocity`` [rad/s], the result let through by the shield.

        ``result``: the clearance layer's at the current commanded state, whose pair distances
        the shield then reuses."""
        current = self.smoother.state()
        candidate = self.smoother.track(velocity, self._periods)
        reuse = result is not None and np.array_equal(result.q, current.position)
        distances = result.distances if reuse and result is not None else None
        decision = self.shield.choose(
            current,
            candidate,
            self.near_obstacles,
            distances,
            self._periods,
            self._omitted_clearance,
            lambda positions, reach: self.obstacles.within(positions, self.robot.radii, reach),
        )
        if decision.intervened:
            self.smoother.set_state(decision.state)
        self._stop_origin = (decision.stop_origin, decision.stop_elapsed)
        return decision.state

    def _hold(self) -> SmoothedState:
        """Hold still, except to keep the clearances (an obstacle coming at an idle arm)."""
        if len(self.near_obstacles) == 0:  # nothing can come at it: a plain stop
            stopped = self._stop()
            assert stopped is not None  # seeded by _resync before any hold
            return stopped
        config = self.robot.configuration(self.smoother.state().position)
        result = self.clearance.filter(
            config,
            np.zeros(len(self.robot.joint_names)),
            self.near_obstacles,
            self._commanded_velocity(),
        )
        self.last_clearance = result
        return self._track(result.velocity, result)

    def _commanded_velocity(self) -> FloatArray | None:
        """The joint velocity commanded last [rad/s] (``None`` before the first command)."""
        return self.smoother.state().velocity if self.smoother.seeded else None

    def _stop(self) -> SmoothedState | None:
        if not self.smoother.seeded:
            if self.joint_state is None:
                return None
            self._reset_smoother(np.array(self.joint_state.position), None)
        return self._track(np.zeros(len(self.robot.joint_names)))

    def _reset_smoother(self, position: FloatArray, velocity: FloatArray | None) -> None:
        self._resynced = self._command_seq > 0
        self.smoother.reset(position, velocity)
        self.shield.reset()
        self._recent_count = 0

    def _resync(self, measured: FloatArray, velocity: FloatArray) -> None:
        """Seed Ruckig from the measured state at the start, and whenever the robot is not
        on the commanded path (also after the state stream was stale: a robot that was only
        silent is where it was commanded, and the command stream goes on unbroken)."""
        if not self.smoother.seeded:
            self._reseed = False
            self._reset_smoother(measured, velocity)
            return
        threshold = self.config.loop.resync_threshold
        if self._reseed:
            self._reseed = False
            self._checked_seq = -1  # check this measurement whatever its sequence number
            # Back after a silence: a robot that only stopped reporting followed the commands
            # and is on them; one that lost them too stopped on its own, short of them, and
            # the motion must go on from where it is, not creep to the commanded position.
            threshold = RESUME_TOLERANCE
        # Only a new measurement says anything about divergence: a robot that stopped
        # reporting leaves a frozen state behind, which the state timeout deals with.
        seq = self.joint_state.seq if self.joint_state is not None else -1
        if seq == self._checked_seq:
            return
        self._checked_seq = seq
        divergence = self._divergence(measured)
        if divergence > threshold:
            if self._rejoin_stop(measured):
                log.warning(
                    "measured positions %.3f rad from every recent command, on the stop sent "
                    "with one: going on from there",
                    divergence,
                )
                return
            log.warning(
                "measured positions %.3f rad from every recent command: re-seeding from measured",
                divergence,
            )
            self._reset_smoother(measured, velocity)

    def _divergence(self, measured: FloatArray) -> float:
        """How far ``measured`` [rad] is from the commanded state and from the nearest recent
        command, on its worst joint [rad]."""
        recent = self._recent_commands[: min(self._recent_count, len(self._recent_commands))]
        divergence = float(np.max(np.abs(self.smoother.state().position - measured)))
        if len(recent):
            divergence = min(divergence, float(np.min(np.max(np.abs(recent - measured), axis=1))))
        return divergence

    def _rejoin_stop(self, measured: FloatArray) -> bool:
        """Whether the robot is on the stop sent with a recent command, and if so, go on from
        there: the commanded state becomes that stop's state (with its velocity and
        acceleration) and the stop stays the shield's verified one.

        The robot side follows the last command's stop while commands are late
        (:mod:`robot_bridge.node`), so a robot off the commanded path is often on a stop the
        shield verified. Re-seeding from the measured position and velocity instead (the
        acceleration unknown, taken as 0) breaks that chain: the stop planned from there is
        longer than the one the arm is on, and may not be clear.
        """
        period = self.config.loop.period
        # Between two samples a period apart the stop moves at most this far on a joint.
        slack = float(np.max(self.config.limits.max_velocity)) * period / 2.0
        for origin, elapsed in reversed(self._recent_stops):
            stop = self.shield.stop_trajectory(origin)
            times, positions = sample_every(stop, elapsed, period)
            k = int(np.argmin(np.max(np.abs(positions - measured[None]), axis=1)))
            if np.max(np.abs(positions[k] - measured)) > REJOIN_TOLERANCE + slack:
                continue
            fine = np.clip(times[k] + np.linspace(-period, period, 17), elapsed, stop.duration)
            positions = np.array([stop.at_time(float(t))[0] for t in fine])
            gaps = np.max(np.abs(positions - measured[None]), axis=1)
            k = int(np.argmin(gaps))
            if gaps[k] <= REJOIN_TOLERANCE:
                state = state_at(stop, float(fine[k]))
                self.smoother.set_state(state)
                self.shield.adopt(stop, origin, float(fine[k]))
                self._recent_count = 0
                self._resynced = True
                return True
        return False

    def _holding_for_configuration(self, now: float) -> bool:
        """Whether a stalled arm is held instead of ``stalled``: the goal's first whole-arm
        solve is under way, for less than ``STALL_WAIT_FOR_CONFIGURATION`` since the hold began
        (``now`` [s]). Its answer, when it comes, starts the stall window again."""
        return self._stall_wait.waiting(self._first_solve_awaited(), now)

    def _awaiting_first_configuration(self, now: float) -> bool:
        """Whether the goal's first whole-arm solve is still under way, the arm having been at
        the goal on the grasp point's field for less than ``CONFIGURATION_WAIT`` (``now`` [s])."""
        return self._at_goal_wait.waiting(self._first_solve_awaited(), now)

    def _first_solve_awaited(self) -> bool:
        """Whether the goal's first whole-arm solve was asked for and not yet answered."""
        return self._awaited is not None and self._awaited[1]

    def _left_goal(
        self, evaluation: FieldEvaluation, measured: FloatArray, goal: Goal, now: float
    ) -> bool:
        """Whether the converged arm has left ``goal``: outside twice its tolerances, or outside
        them for longer than ``CONVERGED_GRACE`` (the commanded state's ``evaluation``, the
        ``measured`` arm; ``now`` [s])."""
        factor = evaluation.position_error / goal.position_tolerance
        if goal.rotation is not None:
            factor = max(factor, evaluation.orientation_error / goal.orientation_tolerance)
        factor = max(factor, self._arm_factor(measured, goal))
        if factor <= 1.0:
            self._outside_since = None
            return False
        if self._outside_since is None:
            self._outside_since = now
        return factor > 2.0 or now - self._outside_since > CONVERGED_GRACE

    def _arm_factor(self, measured: FloatArray, goal: Goal) -> float:
        """How many times its tolerances the measured arm is from ``goal``, the larger of the
        position's and the orientation's (0 where the fields run on the measured state: their
        evaluation is of it already). The fields run on the commanded state: an arm that lags
        it (a loaded host, a robot side stopping on its own) must not be reported converged
        where it is not."""
        if self.config.loop.plan_from == "measured":
            return 0.0
        config = self.robot.configuration(measured)
        factor = float(np.linalg.norm(config.grasp_position - goal.position))
        factor /= goal.position_tolerance
        if goal.rotation is not None:
            angle = angle_between(config.grasp_rotation, goal.rotation)
            factor = max(factor, angle / goal.orientation_tolerance)
        return factor

    def _is_stalled(self, now: float, evaluation: FieldEvaluation, q: FloatArray) -> bool:
        """No progress over the stall window at ``q`` [rad]; ``now`` is the planner's motion
        time [s]. Progress: the grasp point nearer its target, its orientation error smaller,
        or, while the joint attraction acts, the arm nearer the goal configuration."""
        loop = self.config.loop
        orientation = evaluation.orientation_error
        orientation = 0.0 if math.isnan(orientation) else orientation
        joints = self.planner.joint_attraction_distance(q) if self.planner is not None else None
        joints = math.inf if joints is None else joints
        self._progress.append((now, evaluation.target_distance, orientation, joints))
        while self._progress and now - self._progress[0][0] > loop.stall_window:
            self._progress.popleft()
        oldest_time, oldest_distance, oldest_orientation, oldest_joints = self._progress[0]
        if now - oldest_time < loop.stall_window * 0.95:
            return False
        progressed = (
            oldest_distance - evaluation.target_distance >= loop.stall_position_progress
            or oldest_orientation - orientation >= loop.stall_orientation_progress
            or (
                math.isfinite(oldest_joints)
                and oldest_joints - joints >= loop.stall_configuration_progress
            )
        )
        return not progressed

    def _stall_reason(self, evaluation: FieldEvaluation, config: Configuration) -> str:
        closest = (
            f"; closest: {evaluation.closest[0]} to {evaluation.closest[1]} at "
            f"{evaluation.min_clearance:.3f} m"
            if evaluation.closest
            else ""
        )
        attraction = float(np.linalg.norm(evaluation.attractive_force))
        repulsion = evaluation.repulsive_force_norm
        reason = f"attraction {attraction:.2f} N balanced by repulsion {repulsion:.2f} N{closest}"
        held = self.last_clearance
        if held is not None and held.binding > 0:
            c = held.clearance
            pairs = [
                f"{' / '.join(pair)} at {distance:.3f} m"
                for pair, distance in (
                    (c.closest_obstacle, c.min_obstacle),
                    (c.closest_self, c.min_self),
                    ((c.closest_floor, "floor") if c.closest_floor else None, c.min_floor),
                )
                if pair is not None
            ]
            reason = (
                f"held by the clearance layer ({held.binding} of {held.constraints} "
                f"constraints bind; closest: {'; '.join(pairs)})"
            )
        elif repulsion < 0.1 * attraction:
            jacobian = config.grasp_jacobian
            smallest = float(np.linalg.svd(jacobian, compute_uv=False)[-1])
            reason = (
                f"attraction {attraction:.2f} N unbalanced by obstacles: the arm is at a "
                f"kinematic limit (smallest singular value of the grasp Jacobian "
                f"{smallest:.3f}); the goal pose may be out of reach"
            )
        return (
            f"no progress for {self.config.loop.stall_window:.1f} s at "
            f"{evaluation.position_error:.3f} m from the goal: {reason}"
        )
