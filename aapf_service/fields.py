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

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from aapf_service import kernels

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def parabolic_conic_potential(error: FloatArray, gain: float, switch_distance: float) -> float:
    """Attractive potential of an error vector ``e = x - x_goal`` (eq. 1, 4 and 13).

    ``1/2 zeta |e|^2`` within ``d`` of the goal (the parabolic well), ``zeta d |e| - 1/2 zeta d^2``
    beyond (the conic well); value and gradient are continuous at ``|e| = d``.
    """
    distance = math.sqrt(float(error @ error))  # np.linalg.norm, without its call cost
    if distance <= switch_distance:
        return 0.5 * gain * distance**2
    return gain * switch_distance * distance - 0.5 * gain * switch_distance**2


def parabolic_conic_force(error: FloatArray, gain: float, switch_distance: float) -> FloatArray:
    """Attractive force ``-grad U`` of :func:`parabolic_conic_potential` (eq. 5 and 13).

    ``-zeta e`` within ``d``, ``-zeta d e/|e|`` beyond: its magnitude never exceeds ``zeta d``.
    """
    distance = math.sqrt(float(error @ error))  # np.linalg.norm, without its call cost
    if distance <= switch_distance:
        return -gain * error
    return -gain * switch_distance * error / distance


@dataclass(frozen=True, eq=False)
class PairGeometry:
    """Distances of K (control point, obstacle) pairs.

    Attributes:
        distance: ``rho``, distance between the two surfaces, shape (K,) [m]; negative when the
            spheres overlap.
        direction: Unit vectors from each obstacle centre to its point, shape (K, 3): the
            gradient of ``rho`` with respect to the point (eq. 7).
    """

    distance: FloatArray
    direction: FloatArray


def pair_geometry(
    points: FloatArray, point_radii: FloatArray, centers: FloatArray, radii: FloatArray
) -> PairGeometry:
    """Surface distances and directions of K pairs, row by row.

    Args:
        points: Control point centres, shape (K, 3) [m].
        point_radii: Their radii, shape (K,) [m].
        centers: Obstacle centres, shape (K, 3) [m].
        radii: Obstacle radii, shape (K,) [m] (0 for a point obstacle).
    """
    offsets = points - centers
    norms = np.sqrt(np.einsum("kd,kd->k", offsets, offsets))
    # A centre exactly on an obstacle's centre has no direction; push it up (+z) rather than
    # returning no force at all.
    degenerate = norms <= 1e-12
    direction = offsets / np.where(degenerate, 1.0, norms)[:, None]
    if np.any(degenerate):
        direction[degenerate] = (0.0, 0.0, 1.0)
    return PairGeometry(norms - point_radii - radii, direction)


def surface_distance_matrix(
    points: FloatArray, point_radii: FloatArray, centers: FloatArray, radii: FloatArray
) -> FloatArray:
    """Surface distances of every (point, obstacle) pair, shape (N, M) [m] (compiled:
    :func:`aapf_service.kernels.surface_distances`; :func:`surface_distance_matrix_reference`
    is its NumPy twin). For screening pairs and for clearances; the fields recompute the pairs
    they use with :func:`pair_geometry`."""
    return np.asarray(
        kernels.surface_distances(
            np.asarray(points, dtype=np.float64),
            np.asarray(point_radii, dtype=np.float64),
            np.asarray(centers, dtype=np.float64),
            np.asarray(radii, dtype=np.float64),
        )
    )


def surface_distance_matrix_reference(
    points: FloatArray, point_radii: FloatArray, centers: FloatArray, radii: FloatArray
) -> FloatArray:
    """:func:`surface_distance_matrix` in NumPy, as one matrix product (accurate to about
    1e-8 m)."""
    squared = (
        np.einsum("nd,nd->n", points, points)[:, None]
        + np.einsum("md,md->m", centers, centers)[None, :]
        - 2.0 * points @ centers.T
    )
    return np.asarray(
        np.sqrt(np.maximum(squared, 0.0)) - point_radii[:, None] - radii[None, :],
        dtype=np.float64,
    )


def classic_repulsion(
    distance: FloatArray, influence: FloatArray, gain: FloatArray, min_distance: float
) -> tuple[FloatArray, FloatArray]:
    """Classic APF repulsion (eq. 2 and 6) for every pair, as potential and force magnitude.

    ``U = 1/2 eta (1/rho - 1/rho0)^2`` and ``|F| = eta (1/rho - 1/rho0) / rho^2`` for
    ``rho <= rho0``, exactly zero beyond. The force points along :attr:`PairGeometry.direction`.
    Distances below ``min_distance`` (contact or penetration) are evaluated at ``min_distance``
    so that the field stays finite; there the force is no longer the potential's gradient.

    All arguments are element-wise (any shape, broadcast together).

    Args:
        distance: ``rho`` [m].
        influence: ``rho0`` [m].
        gain: ``eta`` [N m^3].
        min_distance: Floor applied to ``rho`` [m].

    Returns:
        ``(potential, magnitude)`` [J] and [N].
    """
    rho = np.maximum(distance, min_distance)
    inside = distance <= influence
    excess = np.where(inside, 1.0 / rho - 1.0 / influence, 0.0)
    potential = 0.5 * gain * excess**2
    magnitude = gain * excess / rho**2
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

    ``distance``, ``influence``, ``gain`` and ``goal_distance`` are element-wise (any shape,
    broadcast together).

    Args:
        distance: ``rho`` [m].
        influence: ``rho0`` [m].
        gain: ``eta`` [N m^3].
        goal_distance: ``rho_g`` of the control point [m].
        exponent: ``n > 0``.
        length_scale: ``L`` [m].
        min_distance: Floor applied to ``rho`` [m], as in :func:`classic_repulsion`.

    Returns:
        ``(potential, rep1, rep2)``: [J], [N] along obstacle->point, [N] along point->goal.
    """
    rho = np.maximum(distance, min_distance)
    inside = distance <= influence
    excess = np.where(inside, 1.0 / rho - 1.0 / influence, 0.0)
    scaled_distance = goal_distance / length_scale
    power = np.power(scaled_distance, exponent)
    weight = power / (1.0 + power)
    with np.errstate(divide="ignore", invalid="ignore"):
        power_minus_one = np.where(
            scaled_distance > 0.0, np.power(scaled_distance, exponent - 1.0), 0.0
        )
    if exponent == 1.0:
        power_minus_one = np.ones_like(np.asarray(scaled_distance, dtype=np.float64))
    slope = exponent * power_minus_one / (length_scale * (1.0 + power) ** 2)
    potential = 0.5 * gain * excess**2 * weight
    rep1 = gain * excess / rho**2 * weight
    rep2 = 0.5 * gain * excess**2 * slope
    return potential, rep1, rep2
