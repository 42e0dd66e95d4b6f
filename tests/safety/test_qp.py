"""The QP with rows added on demand gives the full QP's answer."""

from __future__ import annotations

import numpy as np

from recal.safety.qp import solve_qp, solve_qp_lazy


def test_rows_on_demand_match_the_full_solve():
    """Random strictly convex QPs with many rows, a few binding (some infeasible): the same
    success flag, and the same minimiser to solver precision."""
    rng = np.random.default_rng(7)
    n_infeasible = 0
    for trial in range(200):
        n, m = int(rng.integers(3, 16)), int(rng.integers(128, 1200))
        L = rng.normal(size=(n, n))
        H = L @ L.T + 1e-3 * np.eye(n)
        g = rng.normal(size=n) * 3.0
        A = rng.normal(size=(m, n))
        b = rng.uniform(0.0, 2.0, m) if trial % 10 else rng.uniform(-3.0, 0.5, m)  # some infeasible
        lb, ub = -np.ones(n), np.ones(n)
        full, lazy = solve_qp(H, g, A, b, lb, ub), solve_qp_lazy(H, g, A, b, lb, ub)
        # a first guess (here a random point of the box) changes which rows go first, not the answer
        guessed = solve_qp_lazy(H, g, A, b, lb, ub, x_guess=rng.uniform(-1.0, 1.0, n))
        near = solve_qp_lazy(H, g, A, b, lb, ub, x_guess=rng.uniform(-1.0, 1.0, n), guess_margin=0.3)
        assert full.success == lazy.success == guessed.success == near.success, trial
        if full.success:
            np.testing.assert_allclose(lazy.x, full.x, atol=1e-8)
            np.testing.assert_allclose(guessed.x, full.x, atol=1e-8)
            np.testing.assert_allclose(near.x, full.x, atol=1e-8)
            assert np.all(A @ lazy.x <= b + 1e-9)
        else:
            n_infeasible += 1
    assert n_infeasible > 0  # the infeasible branch was exercised
