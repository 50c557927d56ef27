"""The potential fields of the paper, as pure functions of positions (no robot, no network).

Every force here is exactly minus the gradient of the potential next to it, with respect to the
position of the control point (the tests check this by finite differences). Notation of the
paper: zeta attractive gain, d switch distance, eta repulsive gain, rho0 influence distance,
rho distance between the surfaces of an obstacle and a control point, rho_g distance of a
control point to its goal, n the AAPF exponent.

Units: positions [m]; forces [N]; potentials [J]; eta [N m^3] so that the repulsive potential is
in joules; orientation errors [rad], orientation gain [N m/rad].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def parabolic_conic_potential(error: FloatArray, gain: float, switch_distance: float) -> float:
    """Attractive potential of an error vector ``e = x - x_goal`` (eq. 1, 4 and 13).

    ``1/2 zeta |e|^2`` within ``d`` of the goal (the parabolic well), ``zeta d |e| - 1/2 zeta d^2``
    beyond (the conic well); value and gradient are continuous at ``|e| = d``.
    """
    distance = float(np.linalg.norm(error))
    if distance <= switch_distance:
        return 0.5 * gain * distance**2
    return gain * switch_distance * distance - 0.5 * gain * switch_distance**2


def parabolic_conic_force(error: FloatArray, gain: float, switch_distance: float) -> FloatArray:
    """Attractive force ``-grad U`` of :func:`parabolic_conic_potential` (eq. 5 and 13).

    ``-zeta e`` within ``d``, ``-zeta d e/|e|`` beyond: its magnitude never exceeds ``zeta d``.
    """
    distance = float(np.linalg.norm(error))
    if distance <= switch_distance:
        return -gain * error
    return -gain * switch_distance * error / distance


@dataclass(frozen=True, eq=False)
class PairGeometry:
    """Distances between N control point spheres and M obstacle spheres.

    Attributes:
        distance: ``rho``, distance between the two surfaces, shape (N, M) [m]; negative when
            the spheres overlap.
        direction: Unit vectors from each obstacle centre to each point, shape (N, M, 3): the
            gradient of ``rho`` with respect to the point (eq. 7).
    """

    distance: FloatArray
    direction: FloatArray


def pair_geometry(
    points: FloatArray, point_radii: FloatArray, centers: FloatArray, radii: FloatArray
) -> PairGeometry:
    """Surface distances and directions of every (control point, obstacle) pair.

    Args:
        points: Control point centres, shape (N, 3) [m].
        point_radii: Control point radii, shape (N,) [m].
        centers: Obstacle centres, shape (M, 3) [m].
        radii: Obstacle radii, shape (M,) [m] (0 for a point obstacle).
    """
    offsets = points[:, None, :] - centers[None, :, :]
    norms = np.linalg.norm(offsets, axis=2)
    # A centre exactly on an obstacle's centre has no direction; push it up (+z) rather than
    # returning no force at all.
    safe = np.where(norms > 1e-12, norms, 1.0)
    direction = np.where(norms[..., None] > 1e-12, offsets / safe[..., None], [0.0, 0.0, 1.0])
    distance = norms - point_radii[:, None] - radii[None, :]
    return PairGeometry(distance, direction)


def classic_repulsion(
    distance: FloatArray, influence: FloatArray, gain: FloatArray, min_distance: float
) -> tuple[FloatArray, FloatArray]:
    """Classic APF repulsion (eq. 2 and 6) for every pair, as potential and force magnitude.

    ``U = 1/2 eta (1/rho - 1/rho0)^2`` and ``|F| = eta (1/rho - 1/rho0) / rho^2`` for
    ``rho <= rho0``, exactly zero beyond. The force points along :attr:`PairGeometry.direction`.
    Distances below ``min_distance`` (contact or penetration) are evaluated at ``min_distance``
    so that the field stays finite; there the force is no longer the potential's gradient.

    Args:
        distance: ``rho``, shape (N, M) [m].
        influence: ``rho0`` of each obstacle, shape (M,) [m].
        gain: ``eta`` of each obstacle, shape (M,) [N m^3].
        min_distance: Floor applied to ``rho`` [m].

    Returns:
        ``(potential, magnitude)``, both shape (N, M), [J] and [N].
    """
    rho = np.maximum(distance, min_distance)
    inside = distance <= influence[None, :]
    excess = np.where(inside, 1.0 / rho - 1.0 / influence[None, :], 0.0)
    potential = 0.5 * gain[None, :] * excess**2
    magnitude = gain[None, :] * excess / rho**2
    return potential, magnitude


def adaptive_factor(goal_distance: FloatArray, exponent: float, length_scale: float) -> FloatArray:
    """AAPF weight ``s^n / (1 + s^n)``, ``s = rho_g / L`` (eq. 9): 0 at the goal, ->1 far away."""
    scaled = np.power(goal_distance / length_scale, exponent)
    return np.asarray(scaled / (1.0 + scaled), dtype=np.float64)


def adaptive_repulsion(
    distance: FloatArray,
    influence: FloatArray,
    gain: FloatArray,
    goal_distance: FloatArray,
    exponent: float,
    length_scale: float,
    min_distance: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """AAPF repulsion of Zhang et al. (eq. 9-12) for every pair.

    ``U = 1/2 eta (1/rho - 1/rho0)^2 f(s)``, ``f(s) = s^n / (1 + s^n)``, ``s = rho_g / L``. Its
    negative gradient splits into ``F_rep1`` along obstacle->point (eq. 11) and ``F_rep2`` along
    point->goal (eq. 12)::

        F_rep1 = eta (1/rho - 1/rho0) f(s) / rho^2
        F_rep2 = n/2 eta (1/rho - 1/rho0)^2 s^(n-1) / (L (1 + s^n)^2)

    With ``L = 1 m`` these are the paper's equations; ``L`` only makes "near the goal" a length
    of the user's choosing instead of one metre. For ``n > 1`` both components vanish at the
    goal; for ``n = 1``, ``F_rep2`` tends to ``1/2 eta (1/rho - 1/rho0)^2 / L`` there.

    Args:
        distance: ``rho``, shape (N, M) [m].
        influence: ``rho0`` of each obstacle, shape (M,) [m].
        gain: ``eta`` of each obstacle, shape (M,) [N m^3].
        goal_distance: ``rho_g`` of each control point, shape (N,) [m].
        exponent: ``n > 0``.
        length_scale: ``L`` [m].
        min_distance: Floor applied to ``rho`` [m], as in :func:`classic_repulsion`.

    Returns:
        ``(potential, rep1, rep2)``, each shape (N, M): [J], [N] along obstacle->point, [N]
        along point->goal.
    """
    rho = np.maximum(distance, min_distance)
    inside = distance <= influence[None, :]
    excess = np.where(inside, 1.0 / rho - 1.0 / influence[None, :], 0.0)
    scaled_distance = goal_distance / length_scale
    power = np.power(scaled_distance, exponent)
    weight = power / (1.0 + power)
    with np.errstate(divide="ignore", invalid="ignore"):
        power_minus_one = np.where(
            scaled_distance > 0.0, np.power(scaled_distance, exponent - 1.0), 0.0
        )
    if exponent == 1.0:
        power_minus_one = np.ones_like(scaled_distance)
    slope = exponent * power_minus_one / (length_scale * (1.0 + power) ** 2)
    potential = 0.5 * gain[None, :] * excess**2 * weight[:, None]
    rep1 = gain[None, :] * excess / rho**2 * weight[:, None]
    rep2 = 0.5 * gain[None, :] * excess**2 * slope[:, None]
    return potential, rep1, rep2
