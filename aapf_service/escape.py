"""Escaping a local minimum: retrace the way the arm came, then approach again with the joint
attraction.

The fields stall where attraction and repulsion balance (or where the clearance layer holds the
arm) away from the goal. On this arm the typical case is a branch choice: from the upright,
singular start the grasp frame's task alone picks which way the elbow and the wrist fold, and a
fold that meets the shelf or the window frame leaves the arm stuck 20 cm short. Whole-arm AAPF
knows a collision-free goal configuration; a joint-space attraction to it picks the right fold,
but, always on, it costs the goals that need none (docs/safety.md: the printer approach 19 %
slower, a moving ball avoided less well). So it is the escape, not the default:

1. **Retrace.** The positions commanded since the goal was accepted are a path the shield
   verified against the obstacles of that time (:class:`PathRecorder`, one point every
   ``record_step``). The arm follows it backwards to where the approach began
   (:class:`PathFollower`), through the clearance layer and the shield like any other motion.
2. **Joint path.** From there through joint space to the configuration of the pre-grasp pose
   (the goal configuration without a pre-grasp), solved near the goal configuration, so that
   the arm arrives on the goal's branch: along the path the sampling planner found
   (:mod:`aapf_service.joint_paths`, asked for when the escape began and planned off the tick
   while the arm retraces; the arm holds at the retrace's end for up to ``path_wait`` if it is
   not there yet, and asks once more from where it is if it is not at the path's start),
   or, where it found none, straight.
3. **Approach again** with the fields plus the joint attraction (``configuration_gain``)
   toward the goal configuration.
4. **Final path.** Should an approach (the first or the second) stall within ``final_reach``
   of the goal configuration, and the straight joint-space segment to it keep every clearance
   (the loop samples it before taking it), the arm follows that segment and is held at its
   end: the goal configuration, where the grasp frame is on the goal pose to the inverse
   kinematics' precision. Near a goal the fields balance attraction against the repulsion of
   the boards around the wrist and stop centimetres short (in a shelf slot 1.8 to 3.2 cm);
   the goal configuration has no such balance to strike.

A path that gets no nearer its end for ``stuck_time`` while the clearance layer holds the arm
(or for ``UNHELD_STUCK_FACTOR`` times that with nothing holding it) is left for the next step;
after the final path the fields settle the arm (``settle``). A stall after the last step ends
the goal ``stalled``. Each goal gets one escape (:class:`Escape`).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
UNHELD_STUCK_FACTOR = 4.0
"""A path that gets no nearer its end while nothing holds the arm (the shield stopped it,
say) is given up after this many ``stuck_time``."""


@dataclass(frozen=True)
class EscapeParams:
    """The local-minimum escape.

    Attributes:
        enabled: Escape a stall (needs whole-arm AAPF's goal configuration); False: a stall
            ends the goal.
        configuration_gain: ``k_q`` of the joint attraction on the second approach [N m/rad].
        path_speed: Peak joint speed while retracing [rad/s].
        path_gain: Retracing slows within ``path_speed / path_gain`` of the path's end [1/s].
        lookahead: The retrace heads for the first recorded point this far ahead [rad].
        arrival_tolerance: The retrace is done this close to its end (every joint) [rad].
        stuck_time: A path that gets no nearer its end for this long while the clearance layer
            holds the arm is given up (without a hold, after ``UNHELD_STUCK_FACTOR`` times
            this) [s].
        final_reach: The final path is taken when the second approach stalls this close to
            the goal configuration (every joint) [rad].
        record_step: Spacing of the recorded path [rad] (largest joint change).
        max_recorded: Most points recorded per goal (older ones are thinned out).
        path_wait: The longest the arm holds for the sampling planner's path [s]; then it
            retraces (waiting at the stall) or goes straight (at the retrace's end).
        plan_from_stall: Ask for the path from where the arm stalled first, and retrace only
            if none is found; False: retrace first and plan from the retrace's end.
        gain_boosts: A cheaper escape tried first: a stall multiplies the attraction's gains
            (the grasp point's and the orientation's) by ``gain_boost_factor`` and the
            approach goes on with a new stall window, up to this many times a goal, before
            the path escape above (the adaptive gains the paper leaves for future work; the
            clearance layer and the shield keep every distance whatever the gains). 0 (the
            default): off; measured in docs/scenarios.md.
        gain_boost_factor: The gains' factor at each boost (> 1).
    """

    enabled: bool = True
    configuration_gain: float = 1.0
    path_speed: float = 0.5
    path_gain: float = 2.0
    lookahead: float = 0.1
    arrival_tolerance: float = 0.02
    stuck_time: float = 1.0
    final_reach: float = 0.5
    record_step: float = 0.02
    max_recorded: int = 4096
    path_wait: float = 10.0
    plan_from_stall: bool = True
    gain_boosts: int = 0
    gain_boost_factor: float = 2.0

    def __post_init__(self) -> None:
        for name, unit in (
            ("configuration_gain", "N m/rad"),
            ("path_speed", "rad/s"),
            ("path_gain", "1/s"),
            ("lookahead", "rad"),
            ("arrival_tolerance", "rad"),
            ("stuck_time", "s"),
            ("final_reach", "rad"),
            ("record_step", "rad"),
            ("path_wait", "s"),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"escape.{name}", value, f"a finite value > 0 {unit}")
        if not (isinstance(self.max_recorded, int) and self.max_recorded >= 2):
            raise ConfigError("escape.max_recorded", self.max_recorded, "an integer >= 2")
        if not (isinstance(self.gain_boosts, int) and self.gain_boosts >= 0):
            raise ConfigError("escape.gain_boosts", self.gain_boosts, "an integer >= 0")
        if not (math.isfinite(self.gain_boost_factor) and self.gain_boost_factor > 1.0):
            raise ConfigError("escape.gain_boost_factor", self.gain_boost_factor, "a factor > 1")


class PathRecorder:
    """The commanded path since a goal was accepted: one point every ``record_step``."""

    def __init__(self, params: EscapeParams) -> None:
        self.params = params
        self._points: list[FloatArray] = []

    def clear(self) -> None:
        self._points = []

    def add(self, position: FloatArray) -> None:
        """A commanded position [rad]; kept if it is ``record_step`` from the last one kept."""
        points = self._points
        if points and float(np.max(np.abs(position - points[-1]))) < self.params.record_step:
            return
        points.append(np.array(position, dtype=np.float64))
        if len(points) > self.params.max_recorded:
            # Thin out every other point but the first and the last: the path stays whole.
            self._points = points[:-1:2] + [points[-1]]

    def backwards(self, position: FloatArray) -> FloatArray | None:
        """The recorded path from ``position`` back to its first point, shape (K, 6), or
        ``None`` if it leads nowhere (the arm is still where it started)."""
        if not self._points:
            return None
        path = np.array([position] + self._points[::-1])
        if float(np.max(np.abs(path[-1] - position))) < self.params.arrival_tolerance:
            return None
        return path

    def __len__(self) -> int:
        return len(self._points)


class PathFollower:
    """Joint velocities along a joint-space path, toward its last point."""

    def __init__(self, path: FloatArray, params: EscapeParams) -> None:
        if path.ndim != 2 or len(path) < 2:
            raise ConfigError("escape path", path.shape, "at least two configurations")
        self.params = params
        self.path = _densified(np.asarray(path, dtype=np.float64), params.lookahead / 4.0)
        """The path with points at most a quarter of the lookahead apart (per joint)."""
        self._index = 0
        self._progress: deque[tuple[float, float]] = deque()
        """(time [s], length left [rad]) over the last ``stuck_time``."""
        self._long: deque[tuple[float, float]] = deque()
        """The same over the last ``UNHELD_STUCK_FACTOR * stuck_time``."""
        self._held_at = -math.inf
        """When the clearance layer last held the arm [s]."""
        lengths = np.max(np.abs(np.diff(self.path, axis=0)), axis=1)
        self._remaining = np.concatenate((np.cumsum(lengths[::-1])[::-1], [0.0]))
        """Path length [rad, largest joint change per segment] from each point to the end."""

    @property
    def end(self) -> FloatArray:
        return np.asarray(self.path[-1])

    def done(self, position: FloatArray) -> bool:
        """Whether ``position`` [rad] is at the path's end (every joint within tolerance)."""
        return float(np.max(np.abs(position - self.end))) <= self.params.arrival_tolerance

    def _advance(self, position: FloatArray) -> None:
        """Move the current index to the path point nearest ``position``, at or after it (the
        path may double back on itself: never jump behind the point already reached)."""
        offsets = np.max(np.abs(self.path[self._index :] - position[None]), axis=1)
        self._index += int(np.argmin(offsets))

    def stuck(self, position: FloatArray, now: float, held: bool = True) -> bool:
        """Whether the arm, beyond the arrival tolerance, got less than a quarter of the
        lookahead (or of the length that was left, if that is shorter) nearer the end over the
        last ``stuck_time`` [s] while the clearance layer held it (``held``: its constraints
        bound at some tick of that window), or over ``UNHELD_STUCK_FACTOR`` times that long
        without: an arm that enters a path with the momentum of the approach before spends a
        second or more turning onto it, which is no hold (session 28: a stall with wrist 3
        still turning at 0.77 rad/s gave its planned path up after the 1 s, and the goal was
        lost; followed on, it converged). A follower slowing into the end of a short path
        covers most of what is left in that time, so it is not stuck."""
        self._advance(position)
        left = float(self._remaining[self._index]) + float(
            np.max(np.abs(self.path[self._index] - position))
        )
        window = self.params.stuck_time
        if held:
            self._held_at = now
        for history, span in ((self._progress, window), (self._long, UNHELD_STUCK_FACTOR * window)):
            history.append((now, left))
            while now - history[0][0] > span:
                history.popleft()
        if self.done(position):
            return False

        def no_progress(history: deque[tuple[float, float]], span: float) -> bool:
            oldest_time, oldest_left = history[0]
            return now - oldest_time >= 0.95 * span and (
                oldest_left - left < 0.25 * min(self.params.lookahead, oldest_left)
            )

        held_recently = now - self._held_at <= window
        return (held_recently and no_progress(self._progress, window)) or no_progress(
            self._long, UNHELD_STUCK_FACTOR * window
        )

    def velocity(self, position: FloatArray) -> FloatArray:
        """Joint velocity [rad/s] from ``position`` along the path: toward the first point at
        least ``lookahead`` ahead of the nearest one not yet passed, at ``path_speed``, slowing
        near the end so that the arm arrives at rest."""
        p = self.params
        path = self.path
        self._advance(position)
        target = self._index
        while target < len(path) - 1 and (
            float(np.max(np.abs(path[target] - position))) < p.lookahead
        ):
            target += 1
        direction = path[target] - position
        largest = float(np.max(np.abs(direction)))
        if largest < 1e-12:
            return np.zeros_like(position)
        left = largest + float(self._remaining[target])
        speed = min(p.path_speed, p.path_gain * left)
        return np.asarray(direction * (speed / largest), dtype=np.float64)


def _densified(path: FloatArray, spacing: float) -> FloatArray:
    """``path`` with points inserted so that no joint changes more than ``spacing`` [rad]
    between two of them."""
    points = [path[0]]
    for start, end in itertools.pairwise(path):
        count = max(1, math.ceil(float(np.max(np.abs(end - start))) / spacing))
        for k in range(1, count + 1):
            points.append(start + (end - start) * (k / count))
    return np.array(points)


class Escape:
    """One goal's escape: where it stands, and the joint velocity while it follows a path.

    Phases: ``""`` (none yet), ``"retrace"``, ``"await_path"`` (held at the retrace's end until
    the sampling planner's path comes), ``"joint_path"``, ``"reapproach"`` (the fields again,
    with the joint attraction; the loop runs them), ``"final_path"`` (to the goal
    configuration, and held there), ``"settle"`` (the fields once more, after a final path that
    was held back)."""

    PATH_START_TOLERANCE = 0.1
    """A planned path is followed from the retrace's end if it starts within this of it
    (every joint) [rad]: else the retrace ended elsewhere (held back) and the path is not
    for there."""

    def __init__(self, params: EscapeParams) -> None:
        self.params = params
        self.recorder = PathRecorder(params)
        self.phase = ""
        self.note = ""
        """The stall the escape started from."""
        self._follower: PathFollower | None = None
        self._approach: FloatArray | None = None
        self._final_taken = False
        """This goal has taken its final path (once per goal)."""
        self._final_from = ""
        """The phase the final path was taken from."""
        self.path_start: FloatArray | None = None
        """Where the joint path will begin: the stall or the retrace's end [rad]."""
        self._retrace: FloatArray | None = None
        self._planned: FloatArray | None = None
        self._wanted = False
        self._planning = False
        self._from_stall = False
        self._waiting_since: float | None = None
        self._asked_again = False
        """A path was asked for again from where a held-back retrace ended."""
        self.path_note = ""
        """How the joint path was chosen (planned, or straight and why)."""

    def reset(self) -> None:
        """A new goal (or none): nothing recorded, no escape used."""
        self.recorder.clear()
        self.phase, self.note = "", ""
        self._follower = None
        self._approach = None
        self._final_taken, self._final_from = False, ""
        self.path_start, self._retrace, self._planned = None, None, None
        self._wanted = self._planning = self._from_stall = self._asked_again = False
        self._waiting_since, self.path_note = None, ""

    @property
    def following(self) -> bool:
        """The escape, not the fields, moves the arm (retracing or on the joint path)."""
        return self.phase in ("retrace", "await_path", "joint_path", "final_path")

    @property
    def awaiting_path(self) -> bool:
        """A planned path was asked for and has not come."""
        return self._planning

    def record(self, position: FloatArray) -> None:
        """A commanded position of the first approach [rad]."""
        if not self.phase:
            self.recorder.add(position)

    def begin(
        self, reason: str, position: FloatArray, approach: FloatArray, planning: bool = False
    ) -> bool:
        """A stall at ``position`` because of ``reason``: head for ``approach`` (a
        configuration [rad]). With ``planning``, along the sampling planner's path: from the
        stall itself if ``plan_from_stall`` (and, if it finds none, retrace and ask again from
        the retrace's end), else from the retrace's end; the caller asks the planner whenever
        :attr:`path_wanted` (from :attr:`path_start`), says so with :meth:`path_asked` and
        brings the answer with :meth:`offer_path`. Without, retrace and go straight. False if
        this goal has had its escape or the escape is off."""
        if not self.params.enabled or self.phase:
            return False
        self.note = reason
        self._approach = np.asarray(approach, dtype=np.float64)
        self._retrace = self.recorder.backwards(position)
        self._planned, self.path_note, self._asked_again = None, "", False
        if planning and self.params.plan_from_stall:
            self._from_stall = True
            self.path_start = np.array(position, dtype=np.float64)
            self.phase, self._wanted = "await_path", True
        else:
            self._begin_retrace(position, planning)
        return True

    def _begin_retrace(self, position: FloatArray, planning: bool) -> None:
        """Retrace to where the approach began (nothing to retrace: wait here), and want a path
        from there if ``planning``."""
        self._from_stall = False
        if self._retrace is None:  # stalled where it began: from here to the approach
            self.path_start = np.array(position, dtype=np.float64)
            self.phase = "await_path"
        else:
            self.path_start = np.array(self._retrace[-1], dtype=np.float64)
            self._follower = PathFollower(self._retrace, self.params)
            self.phase = "retrace"
        self._wanted = planning

    @property
    def approach(self) -> FloatArray | None:
        """The configuration the joint path leads to [rad] (``None`` before an escape)."""
        return self._approach

    @property
    def path_wanted(self) -> bool:
        """A path from :attr:`path_start` to the approach configuration is to be asked for."""
        return self._wanted

    def path_asked(self) -> None:
        """The path :attr:`path_wanted` was asked for: wait for it."""
        self._wanted, self._planning, self._waiting_since = False, True, None

    def offer_path(self, path: FloatArray | None, note: str) -> None:
        """The planner's answer: a path from :attr:`path_start` to the approach configuration
        (K, 6) [rad], or ``None`` and why (from the stall: then retrace and ask again)."""
        if not self._planning:
            return
        self._planning = False
        self._planned = None if path is None else np.asarray(path, dtype=np.float64)
        self.path_note = note
        if path is None and self._from_stall:
            assert self.path_start is not None
            self._begin_retrace(self.path_start, planning=True)

    def within_final_reach(self, position: FloatArray, goal_configuration: FloatArray) -> bool:
        """Whether a stall at ``position`` may take the final path to ``goal_configuration``
        [rad]: an approach stalled (the first or the second), the escape is enabled, this goal
        has not taken its final path yet and the goal configuration is within ``final_reach``
        (every joint)."""
        return (
            self.params.enabled
            and not self._final_taken
            and self.phase in ("", "reapproach")
            and float(np.max(np.abs(goal_configuration - position))) <= self.params.final_reach
        )

    def begin_final(self, position: FloatArray, goal_configuration: FloatArray) -> bool:
        """An approach stalled at ``position``: the final path to the goal configuration
        [rad], if :meth:`within_final_reach`; the caller has checked that the straight segment
        keeps every clearance. False otherwise."""
        if not self.within_final_reach(position, goal_configuration):
            return False
        self._follower = PathFollower(np.array([position, goal_configuration]), self.params)
        self._final_from = self.phase
        self.phase = "final_path"
        self._final_taken = True
        return True

    def _start_joint_path(self, position: FloatArray) -> None:
        """Follow the planned path from ``position`` (the retrace's end), else the straight
        segment; :attr:`path_note` says which and why.

        The arm may not be where the path was planned from: a retrace the clearance layer held
        back, or an arm that moved on while it waited at its stall (the end-to-end
        clutter-001: more than 0.1 rad; what moved it was not traced). The straight segment
        from there to the goal's branch crosses the clutter the path went round (there: held
        again 0.5 m from the goal, then stalled). So a path is asked for once more, from where
        the arm is, and the arm holds for it (up to ``path_wait``); only without one does it
        go straight."""
        assert self._approach is not None
        planned = self._planned
        gaps = None if planned is None else np.abs(planned[0] - position)
        off = math.inf if gaps is None else float(np.max(gaps))
        if gaps is not None and off > self.PATH_START_TOLERANCE and not self._asked_again:
            self._asked_again, self._planned = True, None
            self.path_start = np.array(position, dtype=np.float64)
            self._wanted = True
            joint = int(np.argmax(gaps))
            self.path_note = (
                f"the arm is {off:.2f} rad (joint {joint + 1}) from the planned path's start: "
                "planning again from there"
            )
            return  # still awaiting a path
        if planned is not None and off <= self.PATH_START_TOLERANCE:
            path = np.vstack((position[None], planned[1:]))
            again = ", planned again from the retrace's end" if self._asked_again else ""
            self.path_note = f"the planned path ({len(planned)} waypoints{again})"
        else:
            why = self.path_note or "no path planned"
            if planned is not None:
                why = "the retrace ended away from the planned path's start"
            path = np.array([position, self._approach])
            self.path_note = f"the straight segment ({why})"
        self._follower = PathFollower(path, self.params)
        self.phase = "joint_path"

    def velocity(self, position: FloatArray, now: float, held: bool = True) -> FloatArray | None:
        """The joint velocity [rad/s] along the current path, or ``None`` once the paths are
        done (the second approach begins); ``held``: whether the clearance layer's constraints
        bound on the tick before (:meth:`PathFollower.stuck`)."""
        if self.phase == "await_path":
            if self._wanted:  # not asked for yet
                return np.zeros_like(position)
            if self._waiting_since is None:
                self._waiting_since = now
            if self._planning and now - self._waiting_since < self.params.path_wait:
                return np.zeros_like(position)
            if self._planning:
                self._planning = False
                self.path_note = f"no planned path within {self.params.path_wait:.0f} s"
                if self._from_stall:
                    self._begin_retrace(position, planning=True)
                    return np.zeros_like(position)
            self._start_joint_path(position)
            return np.zeros_like(position)
        follower = self._follower
        assert follower is not None and self.following
        if self.phase == "final_path":  # held at the goal configuration until it is stuck
            if not follower.stuck(position, now, held):
                return follower.velocity(position)
        elif not (follower.done(position) or follower.stuck(position, now, held)):
            return follower.velocity(position)
        if self.phase == "retrace":
            self._follower = None
            self.phase = "await_path"
            return self.velocity(position, now)
        self._follower = None
        if self.phase == "joint_path":
            self.phase = "reapproach"
        elif self.phase == "final_path" and self._final_from == "":
            self.phase = ""  # held back on the first approach: the fields, then the escape
        else:
            self.phase = "settle"
        return None
