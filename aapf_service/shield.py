"""The last check before a command leaves: from it, a smooth stop must keep every clearance.

Ruckig follows the clearance layer's velocity with bounded acceleration and jerk, so the
commanded motion lags it and could carry the arm past a safety distance the layer respects.
This shield closes that gap by construction, as a backup-trajectory safety filter:

- every candidate command (Ruckig's next state) is accepted only if the jerk-limited stop from
  it, at the same limits, keeps every sphere pair at or above its safety distance at every
  tick of the stop (the positions that would then be commanded);
- otherwise the command is the next state of the stop that was verified last, which by
  induction stays clear as long as the obstacles do not move.

The check is cheap where it can be: the stop's joint excursions bound how far each sphere can
move (``RobotModel.lever_bounds``), and only pairs closer than that bound are checked tick by
tick, with batched forward kinematics. A pair already inside its safety distance (an obstacle
that appeared on the arm) may not get any deeper; if neither the candidate nor the backup meets
that, the one that violates least is taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from ruckig import Result, Ruckig, Trajectory

from aapf_service.clearance import ArmClearance, PairDistances
from aapf_service.errors import PlannerError
from aapf_service.obstacles import ObstacleArrays
from aapf_service.smoothing import MotionLimits, SmoothedState, load_state, velocity_input

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
N_JOINTS = 6
TOLERANCE = 1e-6
"""Violations below this [m] are round-off."""


@dataclass(frozen=True, eq=False)
class ShieldDecision:
    """What the shield let through.

    Attributes:
        state: The state to command.
        intervened: The candidate was replaced by the verified stop.
        violation: How far the chosen stop goes below a safety distance [m] (0: none).
        checked_ticks: Stop ticks checked pair by pair (0: the excursion bound sufficed).
    """

    state: SmoothedState
    intervened: bool
    violation: float
    checked_ticks: int


class StopShield:
    """Accepts a commanded state only if the smooth stop from it keeps every clearance."""

    def __init__(self, clearance: ArmClearance, limits: MotionLimits, period: float) -> None:
        self.clearance = clearance
        self.robot = clearance.robot
        self.period = period
        self._ruckig = Ruckig(N_JOINTS)
        self._input = velocity_input(limits)
        self._input.target_velocity = [0.0] * N_JOINTS
        self._verified: Trajectory | None = None
        self._verified_time = 0.0
        self.interventions = 0

    def reset(self) -> None:
        """Forget the verified stop (the smoother was re-seeded from a measurement)."""
        self._verified = None

    def stop_trajectory(self, state: SmoothedState) -> Trajectory:
        """The jerk-limited stop from ``state`` (Ruckig, velocity interface, target zero)."""
        load_state(self._input, state)
        trajectory = Trajectory(N_JOINTS)
        result = self._ruckig.calculate(self._input, trajectory)
        if result not in (Result.Working, Result.Finished):
            raise PlannerError("stop trajectory", f"Ruckig could not plan a stop: {result}")
        return trajectory

    def _sample(self, trajectory: Trajectory, start: float) -> FloatArray:
        """Positions of ``trajectory`` at ``start + k period`` until it ends, then its end."""
        times = np.arange(start, trajectory.duration, self.period)
        positions = [trajectory.at_time(float(t))[0] for t in times]
        positions.append(trajectory.at_time(trajectory.duration)[0])
        return np.array(positions, dtype=np.float64)

    def violation(
        self,
        trajectory: Trajectory,
        start: float,
        obstacles: ObstacleArrays,
        allowance: PairDistances,
    ) -> tuple[float, int]:
        """Deepest incursion below a safety distance along the stop from ``start`` [m], and the
        ticks checked.

        ``allowance`` is how far each pair was already inside its safety distance (see
        :meth:`allowance`): that much is not counted again.

        Three stages, each exact for what it lets pass: the joint excursions of the stop bound
        how far each sphere can move (``lever_bounds``); where that bound leaves a pair in
        doubt, the stop is sampled at every tick with batched forward kinematics and each
        sphere's largest displacement along it bounds the pairs again; the pairs still in
        doubt are measured at every tick.
        """
        arm = self.clearance
        p = arm.params
        first = np.array(trajectory.at_time(start)[0], dtype=np.float64)
        extrema = trajectory.position_extrema
        excursion = np.array(
            [
                max(first[i] - extrema[i].min, extrema[i].max - first[i], 0.0)
                for i in range(N_JOINTS)
            ]
        )
        at_start = self.robot.configuration(first, jacobians=False)
        start_positions = at_start.point_positions
        # Near body pairs: a lower bound beyond twice their safety distance is enough here.
        start_distances = arm.distances(at_start, obstacles, 2.0 * p.self_safety_distance)
        # Margin left to each pair once both spheres moved as far as they can [m].
        obstacle_slack = start_distances.obstacles - p.safety_distance + allowance.obstacles
        self_slack = start_distances.self - p.self_safety_distance + allowance.self
        a, b = arm.self_pairs[:, 0], arm.self_pairs[:, 1]

        def doubtful(reach: FloatArray) -> tuple[IntArray, IntArray]:
            """Pairs whose spheres could close their margin (obstacle pairs flattened)."""
            n = len(arm.radii)
            obstacle_pairs = np.flatnonzero((obstacle_slack - reach[:n, None]).ravel() < 0.0)
            self_pairs = np.flatnonzero(self_slack - reach[a] - reach[b] < 0.0)
            return obstacle_pairs, self_pairs

        obstacle_pairs, self_pairs = doubtful(self.robot.lever_bounds @ excursion)
        near_pairs = np.zeros(0, dtype=np.int64)
        if arm.near is not None:
            near_slack = start_distances.near - p.self_safety_distance + allowance.near
            near_pairs = np.flatnonzero(near_slack - arm.near.levers @ excursion < 0.0)
        if obstacle_pairs.size == 0 and self_pairs.size == 0 and near_pairs.size == 0:
            return 0.0, 0
        samples = self._sample(trajectory, start)
        positions = self.robot.point_positions_batch(samples)  # (K, N, 3)
        moved = np.linalg.norm(positions - start_positions[None], axis=2).max(axis=0)
        obstacle_pairs, self_pairs = doubtful(
            np.concatenate((moved, np.zeros(len(self.robot.base_radii))))
        )
        worst = 0.0
        if obstacle_pairs.size:
            spheres, columns = np.divmod(obstacle_pairs, len(obstacles))
            distance = (
                np.linalg.norm(positions[:, spheres] - obstacles.centers[columns][None], axis=2)
                - arm.radii[spheres][None]
                - obstacles.radii[columns][None]
            )
            depth = p.safety_distance - distance - allowance.obstacles.ravel()[obstacle_pairs][None]
            worst = max(worst, float(depth.max()))
        if self_pairs.size:
            base = np.broadcast_to(
                self.robot.base_centers, (len(positions), *self.robot.base_centers.shape)
            )
            centres = np.concatenate((positions, base), axis=1)
            first_sphere, second_sphere = a[self_pairs], b[self_pairs]
            distance = (
                np.linalg.norm(centres[:, first_sphere] - centres[:, second_sphere], axis=2)
                - arm.all_radii[first_sphere][None]
                - arm.all_radii[second_sphere][None]
            )
            depth = p.self_safety_distance - distance - allowance.self[self_pairs][None]
            worst = max(worst, float(depth.max()))
        if near_pairs.size:
            worst = max(
                worst, self._near_violation(samples, start_distances, allowance, near_pairs)
            )
        return (worst if worst > TOLERANCE else 0.0), len(samples)

    def _near_violation(
        self,
        samples: FloatArray,
        start: PairDistances,
        allowance: PairDistances,
        pairs: IntArray,
    ) -> float:
        """Deepest incursion of the near body ``pairs`` along the sampled stop [m].

        Conservative advancement: a pair's distance changes by at most ``levers @ |dq|``
        from the last configuration where it was measured, so a tick is measured only when
        that bound could bring a pair within its safety distance.
        """
        near = self.clearance.near
        assert near is not None
        safety = self.clearance.params.self_safety_distance
        levers = near.levers[pairs]
        allowed = safety - allowance.near[pairs]
        reference_q, reference = samples[0], start.near[pairs]
        placements: FloatArray | None = None
        worst = 0.0
        for k in range(1, len(samples)):
            moved = levers @ np.abs(samples[k] - reference_q)
            if np.all(reference - moved >= allowed):
                continue
            if placements is None:
                placements = self.robot.joint_placements_batch(samples)
            measured = near.measure(placements[k], 2.0 * safety, only=pairs).distance[pairs]
            worst = max(worst, float(np.max(allowed - measured)))
            reference_q, reference = samples[k], measured
        return worst

    def allowance(self, distances: PairDistances) -> PairDistances:
        """How far each pair is inside its safety distance (0 when clear) [m]."""
        p = self.clearance.params
        return PairDistances(
            np.maximum(p.safety_distance - distances.obstacles, 0.0),
            np.maximum(p.self_safety_distance - distances.self, 0.0),
            np.maximum(p.self_safety_distance - distances.near, 0.0),
        )

    def choose(
        self,
        current: SmoothedState,
        candidate: SmoothedState,
        obstacles: ObstacleArrays,
        current_distances: PairDistances | None = None,
        periods: int = 1,
    ) -> ShieldDecision:
        """The candidate if its stop keeps every clearance, else the verified stop's state
        ``periods`` periods on (the candidate is that far from ``current`` too).

        ``current_distances``: the pair distances at ``current`` when the caller has them.
        """
        if not self.clearance.params.enabled:
            return ShieldDecision(candidate, False, 0.0, 0)
        if current_distances is None:
            config = self.robot.configuration(current.position, jacobians=False)
            current_distances = self.clearance.distances(config, obstacles)
        allowance = self.allowance(current_distances)
        candidate_stop = self.stop_trajectory(candidate)
        candidate_violation, ticks = self.violation(candidate_stop, 0.0, obstacles, allowance)
        if candidate_violation == 0.0:
            self._verified, self._verified_time = candidate_stop, 0.0
            return ShieldDecision(candidate, False, 0.0, ticks)
        backup = self._verified if self._verified is not None else self.stop_trajectory(current)
        elapsed = periods * self.period
        backup_time = self._verified_time + elapsed if self._verified is not None else elapsed
        backup_time = min(backup_time, backup.duration)
        backup_violation, more = self.violation(backup, backup_time, obstacles, allowance)
        ticks += more
        if backup_violation <= candidate_violation:
            position, velocity, acceleration = backup.at_time(backup_time)
            state = SmoothedState(np.array(position), np.array(velocity), np.array(acceleration))
            if backup_time >= backup.duration:
                state = SmoothedState(np.array(position), np.zeros(N_JOINTS), np.zeros(N_JOINTS))
            self._verified, self._verified_time = backup, backup_time
            self.interventions += 1
            return ShieldDecision(state, True, backup_violation, ticks)
        self._verified, self._verified_time = candidate_stop, 0.0
        return ShieldDecision(candidate, False, candidate_violation, ticks)
