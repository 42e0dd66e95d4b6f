"""The compiled dense QP solvers against quadprog (an exact Goldfarb-Idnani solver) on random
problems: the same minimiser to rounding, and infeasible problems reported as such."""

import numpy as np
import pytest

from recal.safety.dense_qp import dense_qp, dense_qp_full
from recal.safety.qp import solve_qp


def _random_problem(rng, n, m, feasible=True):
    B = rng.standard_normal((n, n))
    H = B @ B.T + 0.1 * np.eye(n)
    g = rng.standard_normal(n)
    A = rng.standard_normal((m, n))
    x0 = 0.1 * rng.standard_normal(n)  # a point every row leaves room around
    b = A @ x0 + rng.uniform(0.0, 0.5, m)
    lb, ub = x0 - rng.uniform(0.1, 1.0, n), x0 + rng.uniform(0.1, 1.0, n)
    if not feasible:  # two opposite rows with no room between them
        A = np.vstack([A, A[:1], -A[:1]])
        b = np.concatenate([b, [A[0] @ x0 - 0.2], [-(A[0] @ x0) - 0.2]])
    return H, g, A, b, lb, ub


@pytest.mark.parametrize("n,m", [(3, 5), (8, 40), (9, 400), (10, 1000)])
def test_the_full_hessian_qp_matches_quadprog(n, m):
    rng = np.random.default_rng(n * 1000 + m)
    active = 0
    for _ in range(20):
        H, g, A, b, lb, ub = _random_problem(rng, n, m)
        x, status = dense_qp_full(H, g, A, b, lb, ub)
        reference = solve_qp(H, g, A, b, lb, ub, "quadprog")
        assert status == 1 and reference.success
        np.testing.assert_allclose(x, reference.x, atol=1e-9)
        assert (A @ x <= b + 1e-9).all() and (x >= lb - 1e-12).all() and (x <= ub + 1e-12).all()
        active += int((A @ x > b - 1e-9).sum() > 0)
    assert active >= 10  # rows did bind: the comparison is not of unconstrained minimisers


def test_the_full_hessian_qp_with_a_diagonal_hessian_is_the_diagonal_qp():
    rng = np.random.default_rng(3)
    H, g, A, b, lb, ub = _random_problem(rng, 4, 60)
    d = np.diag(H).copy()
    x_full, s_full = dense_qp_full(np.diag(d), g, A, b, lb, ub)
    x_diag, s_diag = dense_qp(d, g, A, b, lb, ub)
    assert s_full == s_diag == 1
    np.testing.assert_allclose(x_full, x_diag, atol=1e-12)


def test_infeasible_rows_and_a_singular_hessian_are_reported():
    rng = np.random.default_rng(5)
    H, g, A, b, lb, ub = _random_problem(rng, 6, 30, feasible=False)
    assert dense_qp_full(H, g, A, b, lb, ub)[1] == -1
    assert not solve_qp(H, g, A, b, lb, ub, "quadprog").success
    H[:, 0] = H[0, :] = 0.0  # not positive definite
    assert dense_qp_full(H, g, A, b, lb, ub)[1] == -5
    no_bounds = np.full(6, 1e30)
    x, status = dense_qp_full(np.eye(6), np.ones(6), np.zeros((0, 6)), np.zeros(0), -no_bounds, no_bounds)
    assert status == 1
    np.testing.assert_allclose(x, -np.ones(6), atol=1e-12)  # unconstrained: -H^-1 g
