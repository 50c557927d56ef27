"""The clearance layer's QPs against an exact enumeration of their active sets.

``minimise |v - v_f|^2`` under damper rows and a box has one solution (a projection onto a
polytope). For small problems every active set can be tried: solve the equality-constrained
QP on it, keep the feasible candidate of least cost. The layer's solver must find that one,
say "infeasible" exactly when no candidate is feasible, and, in the slack form, find the
least-violating velocity."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from aapf_service.clearance import SLACK_WEIGHT, ClearanceLayer, _dense_qp

FloatArray = np.ndarray


def enumerate_qp(
    hessian: FloatArray,
    linear: FloatArray,
    G: FloatArray,
    h: FloatArray,
) -> FloatArray | None:
    """``argmin 1/2 x^T H x + g^T x`` subject to ``G x <= h`` by trying every active set."""
    n = len(linear)
    best, best_cost = None, np.inf
    for size in range(min(n, len(h)) + 1):
        for active in itertools.combinations(range(len(h)), size):
            rows = list(active)
            kkt = np.block([[hessian, G[rows].T], [G[rows], np.zeros((size, size))]])
            rhs = np.concatenate((-linear, h[rows]))
            try:
                solution = np.linalg.solve(kkt, rhs)
            except np.linalg.LinAlgError:
                continue
            x = solution[:n]
            if np.all(G @ x <= h + 1e-9):
                cost = 0.5 * x @ hessian @ x + linear @ x
                if cost < best_cost - 1e-12:
                    best, best_cost = x, cost
    return best


def as_inequalities(
    A: FloatArray, b: FloatArray, lower: FloatArray, upper: FloatArray
) -> tuple[FloatArray, FloatArray]:
    n = A.shape[1]
    return np.vstack((A, np.eye(n), -np.eye(n))), np.concatenate((b, upper, -lower))


def random_problem(rng: np.random.Generator, n: int, k: int, feasible: bool):
    desired = rng.normal(0.0, 2.0, n)
    upper = rng.uniform(0.3, 1.5, n)
    lower = -rng.uniform(0.3, 1.5, n)
    A = rng.normal(0.0, 1.0, (k, n))
    if feasible:
        inside = rng.uniform(lower, upper) * 0.9
        b = A @ inside + rng.uniform(0.0, 0.5, k)
    else:
        # Two opposite rows that no velocity meets, among others.
        A[1] = -A[0]
        b = rng.normal(0.0, 0.5, k)
        b[1] = -b[0] - rng.uniform(0.05, 0.5)
    return desired, A, b, lower, upper


@pytest.mark.parametrize("seed", range(40))
def test_the_hard_qp_finds_the_exact_projection_or_says_infeasible(seed):
    rng = np.random.default_rng(seed)
    feasible = seed % 4 != 3
    desired, A, b, lower, upper = random_problem(rng, 3, 5, feasible)
    G, h = as_inequalities(A, b, lower, upper)
    exact = enumerate_qp(np.eye(3), -desired, G, h)
    solved = ClearanceLayer._solve(desired, A, b, lower, upper)
    assert (exact is None) == (not feasible)
    if exact is None:
        assert solved is None
        return
    assert solved is not None
    assert np.allclose(solved, exact, atol=1e-7)
    # The problem of the seed constrains the answer: it is not the unconstrained one.
    if seed % 4 == 0:
        assert not np.allclose(solved, desired)


@pytest.mark.parametrize("seed", range(12))
def test_the_slack_qp_finds_the_least_violating_velocity(seed):
    rng = np.random.default_rng(100 + seed)
    desired, A, b, lower, upper = random_problem(rng, 3, 3, feasible=False)
    n, k = 3, 3
    hessian = np.diag(np.concatenate((np.ones(n), np.full(k, SLACK_WEIGHT))))
    # v and slacks s: A v - s <= b, s >= 0, lower <= v <= upper
    G = np.vstack(
        (
            np.hstack((A, -np.eye(k))),
            np.hstack((np.zeros((k, n)), -np.eye(k))),
            np.hstack((np.eye(n), np.zeros((n, k)))),
            np.hstack((-np.eye(n), np.zeros((n, k)))),
        )
    )
    h = np.concatenate((b, np.zeros(k), upper, -lower))
    exact = enumerate_qp(hessian, np.concatenate((-desired, np.zeros(k))), G, h)
    assert exact is not None
    assert ClearanceLayer._solve(desired, A, b, lower, upper) is None
    solved = ClearanceLayer._solve_softly(desired, A, b, lower, upper)
    assert np.allclose(solved, exact[:n], atol=1e-7)
    assert np.max(A @ solved - b) > 1e-3  # it does violate: the problem had no better answer


def test_hundreds_of_feasible_rows_are_solved_and_met():
    """The sizes of a tick near many obstacle spheres (the printer approach has up to 280
    damper rows): every feasible problem is solved, meeting every row."""
    rng = np.random.default_rng(7)
    unsolved = 0
    for _ in range(200):
        desired, A, b, lower, upper = random_problem(rng, 6, int(rng.integers(50, 300)), True)
        solved = ClearanceLayer._solve(desired, A, b, lower, upper)
        if solved is None:
            unsolved += 1
            continue
        assert np.all(A @ solved <= b + 1e-6)
        assert np.all((solved >= lower - 1e-9) & (solved <= upper + 1e-9))
    assert unsolved == 0


def test_no_rows_is_the_box_projection():
    desired = np.array([2.0, -2.0, 0.1, 0.0, 3.0, -0.2])
    lower, upper = -np.ones(6), np.ones(6)
    solved = _dense_qp(np.eye(6), -desired, np.zeros((0, 6)), np.zeros(0), lower, upper)
    assert solved is not None
    assert np.allclose(solved, np.clip(desired, lower, upper))
