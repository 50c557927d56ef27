"""The fields against their own mathematics: forces are minus the gradients of the potentials."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from aapf_service.fields import (
    adaptive_factor,
    adaptive_repulsion,
    classic_repulsion,
    pair_geometry,
    parabolic_conic_force,
    parabolic_conic_potential,
    surface_distance_matrix,
)

coordinate = st.floats(-1.0, 1.0, allow_nan=False)
vector = st.tuples(coordinate, coordinate, coordinate).map(np.array)


def numerical_gradient(function, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    gradient = np.zeros_like(x)
    for i in range(len(x)):
        step = np.zeros_like(x)
        step[i] = h
        gradient[i] = (function(x + step) - function(x - step)) / (2 * h)
    return gradient


# -- attraction ----------------------------------------------------------------------------------
@given(position=vector, goal=vector, gain=st.floats(0.1, 1000), distance=st.floats(0.01, 0.5))
def test_attractive_force_is_minus_gradient(position, goal, gain, distance):
    error = position - goal
    assume(abs(np.linalg.norm(error) - distance) > 1e-4 and np.linalg.norm(error) > 1e-4)
    force = parabolic_conic_force(error, gain, distance)
    gradient = numerical_gradient(
        lambda x: parabolic_conic_potential(x - goal, gain, distance), position
    )
    np.testing.assert_allclose(force, -gradient, rtol=1e-5, atol=1e-6 * gain)


@given(direction=vector, gain=st.floats(0.1, 1000), distance=st.floats(0.01, 0.5))
def test_attraction_is_continuous_at_switch_distance(direction, gain, distance):
    assume(np.linalg.norm(direction) > 1e-3)
    unit = direction / np.linalg.norm(direction)
    inner, outer = unit * distance * (1 - 1e-9), unit * distance * (1 + 1e-9)
    assert parabolic_conic_potential(inner, gain, distance) == pytest.approx(
        parabolic_conic_potential(outer, gain, distance), rel=1e-7
    )
    np.testing.assert_allclose(
        parabolic_conic_force(inner, gain, distance),
        parabolic_conic_force(outer, gain, distance),
        rtol=1e-7,
    )


@given(error=vector, gain=st.floats(0.1, 1000), distance=st.floats(0.01, 0.5))
def test_attraction_points_to_goal_and_is_bounded(error, gain, distance):
    force = parabolic_conic_force(error, gain, distance)
    assert np.linalg.norm(force) <= gain * distance * (1 + 1e-12)
    assert float(force @ error) <= 0.0


def test_attraction_is_zero_at_goal():
    assert parabolic_conic_potential(np.zeros(3), 50.0, 0.1) == 0.0
    np.testing.assert_array_equal(parabolic_conic_force(np.zeros(3), 50.0, 0.1), np.zeros(3))


# -- classic repulsion ---------------------------------------------------------------------------
def repulsion_at(point, center, point_radius, radius, influence, gain, adaptive=None):
    geometry = pair_geometry(
        point[None, :], np.array([point_radius]), center[None, :], np.array([radius])
    )
    if adaptive is None:
        potential, magnitude = classic_repulsion(
            geometry.distance, np.array([influence]), np.array([gain]), 1e-9
        )
        return potential[0], magnitude[0] * geometry.direction[0]
    goal, exponent, scale = adaptive
    to_goal = goal - point
    goal_distance = np.array([np.linalg.norm(to_goal)])
    potential, rep1, rep2 = adaptive_repulsion(
        geometry.distance,
        np.array([influence]),
        np.array([gain]),
        goal_distance,
        exponent,
        scale,
        1e-9,
    )
    toward = to_goal / goal_distance[0] if goal_distance[0] > 0 else np.zeros(3)
    return potential[0], rep1[0] * geometry.direction[0] + rep2[0] * toward


obstacle_case = st.fixed_dictionaries(
    {
        "point": vector,
        "center": vector,
        "point_radius": st.floats(0.0, 0.06),
        "radius": st.floats(0.0, 0.2),
        "influence": st.floats(0.02, 0.5),
        "gain": st.floats(1e-5, 1e-2),
    }
)


def _place_inside(values) -> dict:
    """A case whose point lies inside the obstacle's influence, 1 cm or more from its surface."""
    case, direction, fraction = values
    unit = direction / np.linalg.norm(direction)
    rho = 0.01 + fraction * (case["influence"] - 0.011)
    point = case["center"] + unit * (case["radius"] + case["point_radius"] + rho)
    return {**case, "point": point}


inside_case = st.tuples(
    obstacle_case,
    vector.filter(lambda v: np.linalg.norm(v) > 1e-2),
    st.floats(0.0, 1.0),
).map(_place_inside)


def surface_distance(case) -> float:
    return float(
        np.linalg.norm(case["point"] - case["center"]) - case["point_radius"] - case["radius"]
    )


@given(case=inside_case)
def test_classic_repulsion_is_minus_gradient(case):
    _, force = repulsion_at(**case)

    def potential(x):
        return repulsion_at(**{**case, "point": x})[0]

    gradient = numerical_gradient(potential, case["point"], h=1e-7)
    np.testing.assert_allclose(force, -gradient, rtol=2e-4, atol=1e-6 * np.linalg.norm(force))
    # It pushes away from the obstacle.
    assert float(force @ (case["point"] - case["center"])) > 0.0


@given(case=obstacle_case)
def test_classic_repulsion_is_exactly_zero_beyond_influence(case):
    assume(surface_distance(case) > case["influence"])
    potential, force = repulsion_at(**case)
    assert potential == 0.0
    assert np.all(force == 0.0)


def test_classic_repulsion_vanishes_continuously_at_influence():
    center = np.zeros(3)
    for rho in (0.1 - 1e-9, 0.1):
        potential, force = repulsion_at(np.array([rho, 0, 0]), center, 0.0, 0.0, 0.1, 1e-3)
        assert potential == pytest.approx(0.0, abs=1e-12)
        assert np.linalg.norm(force) == pytest.approx(0.0, abs=1e-4)


def test_classic_repulsion_grows_toward_the_obstacle():
    center = np.zeros(3)
    magnitudes = [
        np.linalg.norm(repulsion_at(np.array([rho, 0, 0]), center, 0.0, 0.0, 0.2, 1e-3)[1])
        for rho in (0.19, 0.15, 0.1, 0.05, 0.02)
    ]
    assert all(a < b for a, b in itertools.pairwise(magnitudes))


def test_pair_geometry_distances_between_surfaces():
    points = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    centers = np.zeros((2, 3))
    geometry = pair_geometry(points, np.array([0.1, 0.0]), centers, np.array([0.2, 0.2]))
    np.testing.assert_allclose(geometry.distance, [0.7, -0.2])
    np.testing.assert_allclose(geometry.direction[0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(geometry.direction[1], [0.0, 0.0, 1.0])  # degenerate: pushed up
    np.testing.assert_allclose(np.linalg.norm(geometry.direction, axis=1), 1.0)


def test_distance_matrix_matches_pairwise_geometry(rng):
    points, centers = rng.uniform(-1, 1, (7, 3)), rng.uniform(-1, 1, (5, 3))
    point_radii, radii = rng.uniform(0, 0.1, 7), rng.uniform(0, 0.1, 5)
    matrix = surface_distance_matrix(points, point_radii, centers, radii)
    n, m = np.meshgrid(np.arange(7), np.arange(5), indexing="ij")
    exact = pair_geometry(
        points[n.ravel()], point_radii[n.ravel()], centers[m.ravel()], radii[m.ravel()]
    )
    np.testing.assert_allclose(matrix.ravel(), exact.distance, atol=1e-9)


# -- AAPF ----------------------------------------------------------------------------------------
@given(
    case=inside_case,
    goal=vector,
    exponent=st.sampled_from([1.0, 2.0, 3.0, 1.5]),
    scale=st.sampled_from([1.0, 0.2]),
)
def test_adaptive_force_is_minus_gradient(case, goal, exponent, scale):
    assume(np.linalg.norm(goal - case["point"]) > 1e-3)
    adaptive = (goal, exponent, scale)
    _, force = repulsion_at(**case, adaptive=adaptive)

    def potential(x):
        return repulsion_at(**{**case, "point": x}, adaptive=adaptive)[0]

    gradient = numerical_gradient(potential, case["point"], h=1e-7)
    np.testing.assert_allclose(force, -gradient, rtol=2e-4, atol=1e-6 * np.linalg.norm(force))


@given(case=inside_case, goal=vector)
def test_adaptive_components_follow_equations_11_and_12(case, goal):
    """F_rep1 along obstacle->point with eq. 11, F_rep2 along point->goal with eq. 12 (L = 1)."""
    rho = surface_distance(case)
    rho_g = float(np.linalg.norm(goal - case["point"]))
    assume(rho_g > 1e-3)
    n, eta, rho0 = 2.0, case["gain"], case["influence"]
    geometry = pair_geometry(
        case["point"][None],
        np.array([case["point_radius"]]),
        case["center"][None],
        np.array([case["radius"]]),
    )
    _, rep1, rep2 = adaptive_repulsion(
        geometry.distance, np.array([rho0]), np.array([eta]), np.array([rho_g]), n, 1.0, 1e-9
    )
    excess = 1 / rho - 1 / rho0
    assert rep1[0] == pytest.approx(eta * excess * rho_g**n / (rho**2 * (1 + rho_g**n)), rel=1e-9)
    assert rep2[0] == pytest.approx(
        n / 2 * eta * excess**2 * rho_g ** (n - 1) / (1 + rho_g**n) ** 2, rel=1e-9
    )


def test_adaptive_equals_classic_far_from_goal():
    point, center = np.array([0.0, 0.0, 0.05]), np.zeros(3)
    classic_potential, classic_force = repulsion_at(point, center, 0.0, 0.0, 0.15, 1e-3)
    for far in (1e3, 1e5):
        goal = np.array([far, 0.0, 0.0])
        potential, force = repulsion_at(
            point, center, 0.0, 0.0, 0.15, 1e-3, adaptive=(goal, 2.0, 1.0)
        )
        tolerance = 2.0 / far**2  # 1 - f = 1/(1 + rho_g^2)
        assert potential == pytest.approx(classic_potential, rel=tolerance)
        np.testing.assert_allclose(
            force, classic_force, rtol=tolerance, atol=classic_potential * tolerance
        )


@pytest.mark.parametrize("exponent", [1.5, 2.0, 3.0])
def test_adaptive_potential_and_force_vanish_at_goal(exponent):
    """A goal inside the influence zone is an equilibrium of AAPF (n > 1), not of classic APF."""
    center = np.zeros(3)
    goal = np.array([0.0, 0.0, 0.075])  # the paper's goal, 0.075 m above the tray, influence 0.15
    potential, force = repulsion_at(
        goal, center, 0.0, 0.0, 0.15, 1e-3, adaptive=(goal, exponent, 1.0)
    )
    assert potential == 0.0
    assert np.linalg.norm(force) == 0.0
    near = goal + np.array([1e-4, 0.0, 0.0])
    _, force_near = repulsion_at(near, center, 0.0, 0.0, 0.15, 1e-3, adaptive=(goal, exponent, 1.0))
    assert np.linalg.norm(force_near) < 1e-3 * np.linalg.norm(
        repulsion_at(goal, center, 0.0, 0.0, 0.15, 1e-3)[1]
    )
    classic_potential, classic_force = repulsion_at(goal, center, 0.0, 0.0, 0.15, 1e-3)
    assert classic_potential > 0.0 and np.linalg.norm(classic_force) > 0.1


def test_adaptive_with_unit_exponent_keeps_a_bounded_pull_at_goal():
    center, goal = np.zeros(3), np.array([0.0, 0.0, 0.075])
    rho, rho0, eta = 0.075, 0.15, 1e-3
    near = goal + np.array([1e-6, 0.0, 0.0])
    potential, force = repulsion_at(near, center, 0.0, 0.0, rho0, eta, adaptive=(goal, 1.0, 1.0))
    expected = 0.5 * eta * (1 / rho - 1 / rho0) ** 2
    assert potential == pytest.approx(expected * 1e-6, rel=1e-3)  # U = F_rep2 * rho_g near the goal
    assert np.linalg.norm(force) == pytest.approx(expected, rel=1e-3)
    assert force[0] < 0.0  # toward the goal


def test_adaptive_factor_limits():
    np.testing.assert_allclose(
        adaptive_factor(np.array([0.0, 1.0, 1e6]), 2.0, 1.0), [0.0, 0.5, 1.0]
    )
    np.testing.assert_allclose(adaptive_factor(np.array([0.1]), 2.0, 0.1), [0.5])
