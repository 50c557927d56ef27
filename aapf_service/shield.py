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
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from aapf_service.clearance import ArmClearance
from aapf_service.errors import PlannerError
from aapf_service.obstacles import ObstacleArrays
from aapf_service.smoothing import MotionLimits, SmoothedState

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
        self._input = InputParameter(N_JOINTS)
        self._input.control_interface = ControlInterface.Velocity
        self._input.max_velocity = list(limits.max_velocity)
        self._input.max_acceleration = list(limits.max_acceleration)
        self._input.max_jerk = list(limits.max_jerk)
        self._input.target_velocity = [0.0] * N_JOINTS
        self._input.target_acceleration = [0.0] * N_JOINTS
        self._verified: Trajectory | None = None
        self._verified_time = 0.0
        self.interventions = 0

    def reset(self) -> None:
        """Forget the verified stop (the smoother was re-seeded from a measurement)."""
        self._verified = None

    def stop_trajectory(self, state: SmoothedState) -> Trajectory:
        """The jerk-limited stop from ``state`` (Ruckig, velocity interface, target zero)."""
        self._input.current_position = [float(v) for v in state.position]
        self._input.current_velocity = [float(v) for v in state.velocity]
        self._input.current_acceleration = [float(v) for v in state.acceleration]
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
        self, trajectory: Trajectory, start: float, obstacles: ObstacleArrays, allowance: FloatArray
    ) -> tuple[float, int]:
        """Deepest incursion below a safety distance along the stop [m], and the ticks checked.

        ``allowance`` (obstacle pairs flattened, then self pairs) is how far each pair was
        already inside its safety distance: that much is not counted again.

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
        reach = self.robot.lever_bounds @ excursion  # how far each sphere can move [m]
        start_positions = self.robot.configuration(first, jacobians=False).point_positions
        has_obstacles = bool(len(obstacles) and len(arm.obstacle_rows))
        matrix = arm.obstacle_distances(start_positions, obstacles) if has_obstacles else None
        gaps = arm.self_distances(start_positions) if len(arm.self_pairs) else None
        n_obstacle_pairs = 0 if matrix is None else matrix.size
        self_allowance = allowance[n_obstacle_pairs:]

        def doubtful(reach: FloatArray) -> tuple[IntArray, IntArray]:
            obstacle_pairs = np.zeros(0, dtype=np.int64)
            if matrix is not None:
                margin = matrix - reach[arm.obstacle_rows][:, None] - p.safety_distance
                obstacle_pairs = np.flatnonzero(margin.ravel() + allowance[:n_obstacle_pairs] < 0.0)
            self_pairs = np.zeros(0, dtype=np.int64)
            if gaps is not None:
                a, b = arm.self_pairs[:, 0], arm.self_pairs[:, 1]
                margin = gaps - reach[a] - reach[b] - p.self_safety_distance
                self_pairs = np.flatnonzero(margin + self_allowance < 0.0)
            return obstacle_pairs, self_pairs

        obstacle_pairs, self_pairs = doubtful(reach)
        if obstacle_pairs.size == 0 and self_pairs.size == 0:
            return 0.0, 0
        samples = self._sample(trajectory, start)
        positions = self.robot.point_positions_batch(samples)  # (K, N, 3)
        moved = np.linalg.norm(positions - start_positions[None], axis=2).max(axis=0)
        exact_reach = np.concatenate((moved, np.zeros(len(self.robot.base_radii))))
        obstacle_pairs, self_pairs = doubtful(exact_reach)
        worst = 0.0
        if obstacle_pairs.size:
            rows, columns = np.divmod(obstacle_pairs, len(obstacles))
            spheres = arm.obstacle_rows[rows]
            distance = (
                np.linalg.norm(positions[:, spheres] - obstacles.centers[columns][None], axis=2)
                - arm.radii[spheres][None]
                - obstacles.radii[columns][None]
            )
            depth = p.safety_distance - distance - allowance[obstacle_pairs][None]
            worst = max(worst, float(depth.max()))
        if self_pairs.size:
            base = np.broadcast_to(
                self.robot.base_centers, (len(positions), *self.robot.base_centers.shape)
            )
            centres = np.concatenate((positions, base), axis=1)
            a, b = arm.self_pairs[self_pairs, 0], arm.self_pairs[self_pairs, 1]
            distance = (
                np.linalg.norm(centres[:, a] - centres[:, b], axis=2)
                - arm.all_radii[a][None]
                - arm.all_radii[b][None]
            )
            depth = p.self_safety_distance - distance - self_allowance[self_pairs][None]
            worst = max(worst, float(depth.max()))
        return (worst if worst > TOLERANCE else 0.0), len(samples)

    def allowance(self, position: FloatArray, obstacles: ObstacleArrays) -> FloatArray:
        """How far each pair is inside its safety distance at ``position`` (0 when clear) [m]."""
        arm = self.clearance
        p = arm.params
        config = self.robot.configuration(position, jacobians=False)
        parts = []
        if len(obstacles) and len(arm.obstacle_rows):
            matrix = arm.obstacle_distances(config.point_positions, obstacles)
            parts.append(np.maximum(p.safety_distance - matrix, 0.0).ravel())
        else:
            parts.append(np.zeros(len(obstacles) * len(arm.obstacle_rows)))
        if len(arm.self_pairs):
            gaps = arm.self_distances(config.point_positions)
            parts.append(np.maximum(p.self_safety_distance - gaps, 0.0))
        return np.concatenate(parts)

    def choose(
        self, current: SmoothedState, candidate: SmoothedState, obstacles: ObstacleArrays
    ) -> ShieldDecision:
        """The candidate if its stop keeps every clearance, else the verified stop's next state."""
        if not self.clearance.params.enabled:
            return ShieldDecision(candidate, False, 0.0, 0)
        allowance = self.allowance(current.position, obstacles)
        candidate_stop = self.stop_trajectory(candidate)
        candidate_violation, ticks = self.violation(candidate_stop, 0.0, obstacles, allowance)
        if candidate_violation == 0.0:
            self._verified, self._verified_time = candidate_stop, 0.0
            return ShieldDecision(candidate, False, 0.0, ticks)
        backup = self._verified if self._verified is not None else self.stop_trajectory(current)
        backup_time = (
            self._verified_time + self.period if self._verified is not None else self.period
        )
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
