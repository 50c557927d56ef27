"""The last check before a command leaves: from it, a smooth stop must keep every clearance.

Ruckig follows the clearance layer's velocity with bounded acceleration and jerk, so the
commanded motion lags it and could carry the arm past a safety distance the layer respects.
This shield closes that gap by construction, as a backup-trajectory safety filter:

- every candidate command (Ruckig's next state) is accepted only if the jerk-limited stop from
  it, at the same limits, keeps every sphere pair, near body pair and floor pair
  (:mod:`aapf_service.floor`) at or above its safety distance at every tick of the stop (the
  positions that would then be commanded);
- otherwise the command is the next state of the stop that was verified last, which by
  induction stays clear as long as the obstacles do not move.

The check is cheap where it can be: the stop's joint excursions bound how far each sphere can
move (``RobotModel.lever_bounds``), and only pairs closer than that bound are checked tick by
tick, with batched forward kinematics. A pair already inside its safety distance (an obstacle
that appeared on the arm) may not get any deeper; if neither the candidate nor the backup meets
that, the one that violates least is taken.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from ruckig import Trajectory

from aapf_service import kernels
from aapf_service.clearance import ArmClearance, PairDistances
from aapf_service.errors import PlannerError
from aapf_service.obstacles import ObstacleArrays
from aapf_service.smoothing import (
    MotionLimits,
    SmoothedState,
    StopPlanner,
    sample_every,
    state_at,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
N_JOINTS = 6
NEAR_ANCHORS = 32
"""Measured configurations of the near body pairs the shield remembers: a tick measures some
ten, and the next tick's stop lies close to this one's, so the last few ticks' measurements
vouch for most of it (on the shelf approach, 32 against 8: tick p50 15 ms against 21, p99 24
against 45, a third of the measurements; this machine, in process)."""
NEAR_MEASUREMENTS = 64
"""Most near-pair measurements one stop may need; a stop that needs more is not verified and
does not go out (the bound on a tick's cost where the arm works close to itself)."""
UNVERIFIED = 1e-3
"""The violation counted for a stop that could not be verified within its budget [m]."""
TOLERANCE = 1e-6
"""Violations below this [m] are round-off."""


def doubtful_pairs_reference(
    reach: FloatArray,
    obstacle_slack: FloatArray,
    self_slack: FloatArray,
    first: IntArray,
    second: IntArray,
) -> tuple[IntArray, IntArray]:
    """:func:`kernels.doubtful_pairs` in NumPy: the obstacle pairs (flattened) and the self
    pairs whose margin [m] spheres moving up to ``reach`` [m] could close."""
    n = obstacle_slack.shape[0]
    obstacle_pairs = np.flatnonzero((obstacle_slack - reach[:n, None]).ravel() < 0.0)
    self_pairs = np.flatnonzero(self_slack - reach[first] - reach[second] < 0.0)
    return obstacle_pairs.astype(np.int64), self_pairs.astype(np.int64)


@dataclass(frozen=True, eq=False)
class NearReference:
    """Where the near body pairs were last measured.

    Attributes:
        q: The joint positions [rad].
        placements: The joints' placements there, shape (njoints, 4, 4).
        distances: The pairs' distances there (lower bounds) [m].
    """

    q: FloatArray
    placements: FloatArray
    distances: FloatArray


@dataclass(frozen=True, eq=False)
class ShieldDecision:
    """What the shield let through.

    Attributes:
        state: The state to command.
        intervened: The candidate was replaced by the verified stop.
        violation: How far the chosen stop goes below a safety distance [m] (0: none).
        checked_ticks: Stop ticks checked pair by pair (0: the excursion bound sufficed).
        stop_origin: Where the stop that goes with ``state`` starts: ``state`` itself, or,
            when the shield intervened, the state the verified stop was planned from.
        stop_elapsed: How far into that stop ``state`` lies [s] (0 unless it intervened).
    """

    state: SmoothedState
    intervened: bool
    violation: float
    checked_ticks: int
    stop_origin: SmoothedState
    stop_elapsed: float = 0.0


class StopShield:
    """Accepts a commanded state only if the smooth stop from it keeps every clearance."""

    def __init__(self, clearance: ArmClearance, limits: MotionLimits, period: float) -> None:
        self.clearance = clearance
        self.robot = clearance.robot
        self.period = period
        self._stops = StopPlanner(limits)
        self._verified: Trajectory | None = None
        self._verified_origin: SmoothedState | None = None
        self._verified_time = 0.0
        self.interventions = 0
        self._sampled: dict[tuple[int, float], tuple[Trajectory, FloatArray]] = {}
        self._sampled_kinematics: dict[int, tuple[Trajectory, tuple[FloatArray, FloatArray]]] = {}
        pairs = len(clearance.near) if clearance.near is not None else 0
        joints = self.robot.model.njoints
        self._anchor_placements = np.zeros((NEAR_ANCHORS, joints, 4, 4))
        self._anchor_distances = np.full((NEAR_ANCHORS, pairs), -np.inf)
        self._anchor_count = 0

    def reset(self) -> None:
        """Forget the verified stop (the smoother was re-seeded from a measurement)."""
        self._verified, self._verified_origin = None, None

    def stop_trajectory(self, state: SmoothedState) -> Trajectory:
        """The jerk-limited stop from ``state`` (:class:`StopPlanner`)."""
        return self._stops.plan(state)

    def _sample(self, trajectory: Trajectory, start: float) -> FloatArray:
        """Positions of ``trajectory`` at ``start + k period`` until it ends, then its end.

        Remembered while the trajectory is this tick's candidate or the verified stop: the
        reach check and the check itself both sample the candidate's stop, and the next tick's
        reach check samples it again as the verified stop. (The entry holds the trajectory, so
        its ``id`` cannot be reused while the entry lives.)"""
        key = (id(trajectory), start)
        if key not in self._sampled:
            self._sampled[key] = (trajectory, sample_every(trajectory, start, self.period)[1])
        return self._sampled[key][1]

    def violation(
        self,
        trajectory: Trajectory,
        start: float,
        obstacles: ObstacleArrays,
        allowance: PairDistances,
        near_reference: NearReference | None = None,
        near: bool = True,
        first_found: bool = False,
    ) -> tuple[float, int]:
        """Deepest incursion below a safety distance along the stop from ``start`` [m], and the
        ticks checked: :meth:`path_violation` of its positions at every tick."""
        samples = self._sample(trajectory, start)
        # from its start a stop's kinematics are shared with the reach's check (a verified
        # stop checked from later on, tick after tick, is placed afresh: not kept)
        return self.path_violation(
            samples,
            obstacles,
            allowance,
            near_reference,
            near,
            first_found,
            (lambda: self._sample_kinematics(trajectory)) if start == 0.0 else None,
        )

    def path_violation(
        self,
        samples: FloatArray,
        obstacles: ObstacleArrays,
        allowance: PairDistances,
        near_reference: NearReference | None = None,
        near: bool = True,
        first_found: bool = False,
        kinematics: Callable[[], tuple[FloatArray, FloatArray]] | None = None,
    ) -> tuple[float, int]:
        """Deepest incursion below a safety distance at the joint positions ``samples`` (K, 6)
        [rad] (a stop's ticks, or points along a joint path) [m], and the samples checked.

        ``allowance`` is how far each pair was already inside its safety distance (see
        :meth:`allowance`): that much is not counted again. ``near_reference``: where the near
        body pairs were last measured (else they are measured at the first sample). ``near``:
        check the near body pairs and the floor (a stop verified before needs no new check of
        them: the arm's own geometry does not change). ``first_found``: return as soon as an
        incursion is found, with the deepest found so far (a lower bound; 0 still means none).
        ``kinematics``: gives the samples' joint placements and control sphere centres when
        they are known already (else they are computed here, if needed).

        Three stages, each exact for what it lets pass: the joint excursions from the first
        sample bound how far each sphere can move (``lever_bounds``); where that bound leaves a
        pair in doubt, every sample is placed with batched forward kinematics and each
        sphere's largest displacement bounds the pairs again; the pairs still in doubt are
        measured at every sample.
        """
        arm = self.clearance
        p = arm.params
        # The samples' spread is the excursion (for a stop, Ruckig's position_extrema can
        # include 0 rad on some joints, which is safe but far too loose).
        samples = np.ascontiguousarray(samples, dtype=np.float64)
        first = samples[0]
        excursion = kernels.excursions(samples, first)
        at_start = self.robot.configuration(first)
        start_positions = at_start.point_positions
        start_distances = arm.distances(at_start, obstacles, near=False, floor=near)
        if near and near_reference is None and arm.near is not None:
            measured = arm.near_distances(at_start.joint_placements)
            assert measured is not None
            near_reference = NearReference(first, at_start.joint_placements, measured.distance)
        # Margin left to each pair once both spheres moved as far as they can [m].
        obstacle_slack = start_distances.obstacles - p.safety_distance + allowance.obstacles
        self_slack = start_distances.self - p.self_safety_distance + allowance.self
        a, b = arm.self_pair_first, arm.self_pair_second

        def doubtful(reach: FloatArray) -> tuple[IntArray, IntArray]:
            """Pairs whose spheres could close their margin (obstacle pairs flattened; compiled:
            :func:`doubtful_pairs_reference` is its NumPy twin)."""
            return kernels.doubtful_pairs(reach, obstacle_slack, self_slack, a, b)

        obstacle_pairs, self_pairs = doubtful(self.robot.lever_bounds @ excursion)
        # The floor, like the arm's own geometry, does not change: a stop verified before
        # needs no new check of it.
        floor_bodies = np.zeros(0, dtype=np.int64)
        if near and arm.floor is not None:
            floor_slack = start_distances.floor - p.floor_safety_distance + allowance.floor
            floor_bodies = np.flatnonzero(floor_slack - arm.floor.levers @ excursion < 0.0)
        near_pairs = np.zeros(0, dtype=np.int64)
        if near and arm.near is not None and near_reference is not None:
            near_slack = near_reference.distances - p.near_safety_distance + allowance.near
            reach = excursion + np.abs(first - near_reference.q)
            near_pairs = np.flatnonzero(near_slack - arm.near.levers @ reach < 0.0)
        if (
            obstacle_pairs.size == 0
            and self_pairs.size == 0
            and near_pairs.size == 0
            and floor_bodies.size == 0
        ):
            return 0.0, 0
        if kinematics is not None:
            placements, positions = kinematics()
        else:
            placements = self.robot.joint_placements_batch(samples)
            positions = self.robot.point_positions_at(placements)  # (K, N, 3)
        moved = kernels.largest_displacements(positions, start_positions)
        obstacle_pairs, self_pairs = doubtful(
            np.concatenate((moved, np.zeros(len(self.robot.base_radii))))
        )
        worst = 0.0
        if obstacle_pairs.size:
            spheres, columns = np.divmod(obstacle_pairs, len(obstacles))
            allowed = p.safety_distance - allowance.obstacles.ravel()[obstacle_pairs]
            worst = max(
                worst,
                kernels.deepest_incursion(
                    positions,
                    spheres,
                    obstacles.centers[None],
                    columns,
                    arm.radii[spheres],
                    obstacles.radii[columns],
                    allowed,
                ),
            )
        if self_pairs.size:
            base = np.broadcast_to(
                self.robot.base_centers, (len(positions), *self.robot.base_centers.shape)
            )
            centres = np.concatenate((positions, base), axis=1)
            first_sphere, second_sphere = a[self_pairs], b[self_pairs]
            allowed = p.self_safety_distance - allowance.self[self_pairs]
            worst = max(
                worst,
                kernels.deepest_incursion(
                    centres,
                    first_sphere,
                    centres,
                    second_sphere,
                    arm.all_radii[first_sphere],
                    arm.all_radii[second_sphere],
                    allowed,
                ),
            )
        if floor_bodies.size and not (first_found and worst > TOLERANCE):
            assert arm.floor is not None
            heights = arm.floor.distances_batch(placements, floor_bodies)
            allowed = p.floor_safety_distance - allowance.floor[floor_bodies]
            worst = max(worst, float(np.max(allowed[None] - heights)))
        if near_pairs.size and not (first_found and worst > TOLERANCE):
            assert near_reference is not None
            worst = max(
                worst,
                self._near_violation(
                    placements, near_reference, allowance, near_pairs, first_found
                ),
            )
        return (worst if worst > TOLERANCE else 0.0), len(samples)

    def _near_violation(
        self,
        placements: FloatArray,
        reference: NearReference,
        allowance: PairDistances,
        pairs: IntArray,
        first_found: bool = False,
    ) -> float:
        """Deepest incursion of the near body ``pairs`` along the stop's ticks [m] (joint
        placements (K, njoints, 4, 4)).

        Conservative advancement over remembered measurements: a pair's distance differs from
        its distance at any configuration where it was measured (an *anchor*) by at most how
        far its second body moved relative to its first (``NearPairs.motion_bound``). The
        arm's own geometry does not change, so anchors stay true: the current configuration
        and the last ``NEAR_ANCHORS`` measured ticks. A tick no anchor vouches for is measured
        and becomes one, the latest first: a stop that goes too deep is deepest near its end
        (on benchmark 1's returns home, measuring the earliest first took some 40 measurements
        to find the incursion that the last tick shows at once). A stop much like the previous
        tick's needs no new measurement.
        """
        near = self.clearance.near
        assert near is not None
        safety = self.clearance.params.near_safety_distance
        influence = self.clearance.params.self_influence_distance
        allowed = safety - allowance.near[pairs]
        self._remember(reference.placements, reference.distances)
        count = min(self._anchor_count, NEAR_ANCHORS)
        known = self._anchor_distances[:count][:, pairs]
        covered = near.coverage(self._anchor_placements[:count], known, placements, pairs, allowed)
        worst = 0.0
        for _ in range(NEAR_MEASUREMENTS):
            open_ticks = np.flatnonzero(~np.all(covered, axis=1))
            if open_ticks.size == 0:
                return worst
            k = int(open_ticks[-1])
            measured = near.measure(placements[k], influence, only=pairs).distance
            worst = max(worst, float(np.max(allowed - measured[pairs])))
            self._remember(placements[k], measured)
            if first_found and worst > TOLERANCE:
                return worst
            covered |= near.coverage(
                placements[k][None], measured[pairs][None], placements, pairs, allowed
            )
            covered[k] = True
        if np.all(covered):
            return worst
        # Not verified within the budget: this stop does not go out (the verified one does).
        return max(worst, UNVERIFIED)

    def _remember(self, placements: FloatArray, distances: FloatArray) -> None:
        """Keep a measurement of the near pairs as an anchor (pairs not measured: none)."""
        slot = self._anchor_count % NEAR_ANCHORS
        self._anchor_placements[slot] = placements
        self._anchor_distances[slot] = np.where(np.isinf(distances), -np.inf, distances)
        self._anchor_count += 1

    def _reach(
        self,
        position: FloatArray,
        start_positions: FloatArray,
        stops: list[Trajectory],
        enough: float,
    ) -> float:
        """How far any control sphere gets from where it is at ``position`` (its centres
        ``start_positions`` (N, 3)) at the ticks of any of ``stops`` [m], or a bound of that
        which is below ``enough`` [m]: the ticks are where the check looks, and every obstacle
        further than this plus the safety distance stays clear at all of them.

        First the cheap bound (the joints' excursions times the levers); where that is not
        below ``enough``, the displacements at the stops' ticks themselves (forward
        kinematics of their positions). The bound alone reached 0.27-0.75 m (median 0.59) on
        the printer approach among 10,000 spheres, past the near list's skin, so a quarter of
        the ticks checked their stops against the shield's wide list (5,400 spheres)."""
        excursion = np.zeros(N_JOINTS)
        origin = np.ascontiguousarray(position, dtype=np.float64)
        for stop in stops:
            excursion = np.maximum(excursion, kernels.excursions(self._sample(stop, 0.0), origin))
        n = len(self.clearance.radii)
        bound = float(np.max(self.robot.lever_bounds[:n] @ excursion))
        if bound < enough:
            return bound
        moved = 0.0
        for stop in stops:
            _, positions = self._sample_kinematics(stop)
            moved = max(
                moved, float(np.max(kernels.largest_displacements(positions, start_positions)))
            )
        return moved

    def _sample_kinematics(self, trajectory: Trajectory) -> tuple[FloatArray, FloatArray]:
        """The joint placements (K, njoints, 4, 4) and control sphere centres (K, N, 3) [m] at
        :meth:`_sample`'s positions from the stop's start, remembered while the stop is this
        tick's candidate or the verified one (the reach and the check of a candidate's stop
        both need them)."""
        key = id(trajectory)
        if key not in self._sampled_kinematics:
            placements = self.robot.joint_placements_batch(self._sample(trajectory, 0.0))
            self._sampled_kinematics[key] = (
                trajectory,
                (placements, self.robot.point_positions_at(placements)),
            )
        return self._sampled_kinematics[key][1]

    def allowance(self, distances: PairDistances) -> PairDistances:
        """How far each pair is inside its safety distance (0 when clear) [m]."""
        p = self.clearance.params
        return PairDistances(
            np.maximum(p.safety_distance - distances.obstacles, 0.0),
            np.maximum(p.self_safety_distance - distances.self, 0.0),
            np.maximum(p.near_safety_distance - distances.near, 0.0),
            floor=np.maximum(p.floor_safety_distance - distances.floor, 0.0),
        )

    def choose(
        self,
        current: SmoothedState,
        candidate: SmoothedState,
        obstacles: ObstacleArrays,
        current_distances: PairDistances | None = None,
        periods: int = 1,
        omitted_clearance: float = math.inf,
        within: Callable[[FloatArray, float], ObstacleArrays] | None = None,
    ) -> ShieldDecision:
        """The candidate if its stop keeps every clearance, else the verified stop's state
        ``periods`` periods on (the candidate is that far from ``current`` too).

        ``current_distances``: the pair distances at ``current`` when the caller has them.
        ``obstacles`` may be the ones near the arm (:mod:`aapf_service.culling`): every other
        one is at least ``omitted_clearance`` [m] from every control sphere at ``current``;
        when a stop could move a sphere that far, the check takes ``within(positions,
        reach)`` instead: every obstacle within ``reach`` [m] of the control spheres at
        ``positions`` (those at ``current``), asked for as far as the stops can carry a sphere
        plus the safety distance (any obstacle further stays clear along every stop).
        """
        if not self.clearance.params.enabled:
            return ShieldDecision(candidate, False, 0.0, 0, candidate)
        self._sampled = {k: v for k, v in self._sampled.items() if v[0] is self._verified}
        self._sampled_kinematics = {
            k: v for k, v in self._sampled_kinematics.items() if v[0] is self._verified
        }
        candidate_stop = self.stop_trajectory(candidate)
        config = self.robot.configuration(current.position)
        if math.isfinite(omitted_clearance):
            stops = [candidate_stop] + ([self._verified] if self._verified is not None else [])
            safety = self.clearance.params.safety_distance
            reach = (
                self._reach(
                    current.position, config.point_positions, stops, omitted_clearance - safety
                )
                + safety
            )
            if reach >= omitted_clearance:
                if within is None:
                    raise PlannerError("shield", "the stop reaches obstacles it was not given")
                obstacles = within(config.point_positions, reach)
                if current_distances is not None:
                    # Only the obstacle pairs change with the set: the arm's own pairs (and
                    # their costly mesh distances) stay as measured at ``current``.
                    current_distances = replace(
                        current_distances, obstacles=config.obstacle_distances(obstacles)
                    )
        if current_distances is None:
            current_distances = self.clearance.distances(config, obstacles)
        allowance = self.allowance(current_distances)
        near_reference = (
            NearReference(current.position, config.joint_placements, current_distances.near)
            if current_distances.near.size
            else None
        )
        # The candidate's check stops at its first incursion: the backup is taken unless it
        # goes deeper, and only then is the candidate's deepest incursion needed.
        candidate_violation, ticks = self.violation(
            candidate_stop, 0.0, obstacles, allowance, near_reference, first_found=True
        )
        if candidate_violation == 0.0:
            self._verify(candidate_stop, candidate, 0.0)
            return ShieldDecision(candidate, False, 0.0, ticks, candidate)
        if self._verified is not None and self._verified_origin is not None:
            backup, backup_origin = self._verified, self._verified_origin
        else:
            backup, backup_origin = self.stop_trajectory(current), current
        elapsed = periods * self.period
        backup_time = self._verified_time + elapsed if self._verified is not None else elapsed
        backup_time = min(backup_time, backup.duration)
        backup_violation, more = self.violation(
            backup, backup_time, obstacles, allowance, near_reference, near=self._verified is None
        )
        ticks += more
        if backup_violation > candidate_violation:
            candidate_violation, more = self.violation(
                candidate_stop, 0.0, obstacles, allowance, near_reference
            )
            ticks += more
        if backup_violation <= candidate_violation:
            state = state_at(backup, backup_time)
            self._verify(backup, backup_origin, backup_time)
            self.interventions += 1
            return ShieldDecision(state, True, backup_violation, ticks, backup_origin, backup_time)
        self._verify(candidate_stop, candidate, 0.0)
        return ShieldDecision(candidate, False, candidate_violation, ticks, candidate)

    def adopt(self, stop: Trajectory, origin: SmoothedState, time: float) -> None:
        """The commanded state is now ``time`` [s] into ``stop`` (planned from ``origin`` by
        :meth:`stop_trajectory`, verified when it was sent): it is the stop verified last."""
        self._verify(stop, origin, time)

    def _verify(self, stop: Trajectory, origin: SmoothedState, time: float) -> None:
        """``stop`` (planned from ``origin``), ``time`` [s] in, is the stop verified last."""
        self._verified, self._verified_origin, self._verified_time = stop, origin, time
