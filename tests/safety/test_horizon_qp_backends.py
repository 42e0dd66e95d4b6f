"""The horizon QP's backends (DAQP, OSQP, qpOASES) on real recorded horizon QPs, and the
filter's refusal of an answer that violates a row.

data/horizon_qps.npz: 24 horizon QPs of the predictive teacher on Hard locomotion episodes,
with the warm starts the filter gave them (written by data/record_horizon_qps.py).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import coal
import numpy as np
import pytest

from recal.safety import PredictiveBaseFilter, PredictiveFilterConfig, PrimitiveObstacles, ProtectedGeometry
from recal.safety.predictive import (
    HORIZON_QP_BACKENDS,
    ROW_TOLERANCE,
    HorizonAnswer,
    HorizonLayout,
    HorizonWarmStart,
    RowViolation,
    load_horizon_problems,
    make_horizon_qp,
)
from recal.safety.predictive.horizon_bench import BackendRun, default_backend, run_backend
from recal.safety.toy_models import single_primitive

DATA = Path(__file__).parent / "data" / "horizon_qps.npz"
COMMAND_AGREEMENT = 1e-5  # [m/s, rad/s] on the first command step
CONFIG = PredictiveFilterConfig(budget_ms=None)  # the planner's answers, not the machine's load


def _wide_body() -> ProtectedGeometry:
    """A 0.3 m deep, 0.8 m wide box: a humanoid with its arms out."""
    return ProtectedGeometry(*single_primitive("box", (0.3, 0.8, 1.0)))


def _wall_ahead() -> PrimitiveObstacles:
    """A 1.6 m wide wall 0.6 m ahead: the plan must turn the command aside."""
    return PrimitiveObstacles([coal.Box(0.2, 1.6, 1.0)], [np.array([0.6, 0.0, 0.0])], ["wall"])


@pytest.fixture(scope="module")
def recorded():
    problems, warm_starts = load_horizon_problems(DATA)
    return PredictiveFilterConfig(), problems, warm_starts


@pytest.fixture(scope="module")
def runs(recorded):
    config, problems, warm_starts = recorded
    return {name: run_backend(config, name, problems, warm_starts) for name in HORIZON_QP_BACKENDS}


def test_recorded_problems_are_real_constrained_horizon_qps(recorded):
    config, problems, warm_starts = recorded
    layout = HorizonLayout(config)
    assert 20 <= len(problems) <= 40 and DATA.stat().st_size < 500_000
    assert all(p.H.shape == (layout.n, layout.n) and p.rows.shape == (len(p.lower), layout.n) for p in problems)
    assert max(len(p.lower) for p in problems) >= 40  # hundreds of rows' worth of slots, tens used
    assert any(w is not None for w in warm_starts)


@pytest.mark.parametrize("backend", HORIZON_QP_BACKENDS)
def test_every_backend_solves_the_recorded_qps_within_the_row_tolerance(runs, backend):
    run = runs[backend]
    assert run.failures == 0
    assert run.max_violation <= ROW_TOLERANCE


@pytest.mark.parametrize("backend", [b for b in HORIZON_QP_BACKENDS if b != "daqp"])
def test_backends_agree_with_daqp_on_the_command(runs, backend):
    assert runs[backend].command_difference(runs["daqp"]) <= COMMAND_AGREEMENT
    for a, b in zip(runs[backend].answers, runs["daqp"].answers):
        np.testing.assert_allclose(a.dU, b.dU, atol=COMMAND_AGREEMENT)


def test_osqp_reports_iterations_and_the_warm_start_saves_some(recorded, runs):
    config, problems, _ = recorded
    cold = run_backend(config, "osqp", problems, [None] * len(problems))
    warm = runs["osqp"]
    assert np.all(warm.iterations > 0)
    assert warm.iterations.sum() < cold.iterations.sum()


def test_osqp_answer_does_not_depend_on_the_problems_solved_before_it(recorded):
    config, problems, warm_starts = recorded
    qp = make_horizon_qp(replace(config, solver="osqp"))
    first = qp.solve(problems[-1], warm_starts[-1])
    for p, w in zip(problems, warm_starts):
        qp.solve(p, w)
    again = qp.solve(problems[-1], warm_starts[-1])
    assert first.iterations == again.iterations
    np.testing.assert_allclose(first.dU, again.dU, rtol=0, atol=1e-12)  # rounding apart


def test_default_backend_is_the_fastest_exact_one_by_more_than_the_noise():
    def run(name, ms, violation):
        answer = HorizonAnswer(np.zeros(3), np.zeros(1), "ok", 1, RowViolation(violation, "barrier row 0"), None)
        return BackendRun(name, (answer,), np.array([ms]), np.array([1]))

    runs = {"daqp": run("daqp", 2.0, 1e-12), "osqp": run("osqp", 1.0, 1e-5), "qpoases": run("qpoases", 3.0, 0.0)}
    assert default_backend(runs) == "daqp"
    runs["osqp"] = run("osqp", 1.0, 1e-7)  # exact and twice as fast
    assert default_backend(runs) == "osqp"
    runs["osqp"] = run("osqp", 1.8, 1e-7)  # exact, 10 % faster: within the timing noise
    assert default_backend(runs) == "daqp"
    runs["daqp"] = run("daqp", 2.0, 1e-5)  # an incumbent that violates a row always gives way
    assert default_backend(runs) == "osqp"


def test_the_filter_default_backend_is_daqp():
    assert PredictiveFilterConfig().solver == "daqp"
    with pytest.raises(ValueError, match="solver"):
        make_horizon_qp(PredictiveFilterConfig(solver="proxqp"))


@pytest.mark.parametrize("backend", [b for b in HORIZON_QP_BACKENDS if b != "daqp"])
def test_the_filter_plans_the_same_command_with_every_backend(backend):
    obstacles = _wall_ahead()
    results = []
    for solver in ("daqp", backend):
        flt = PredictiveBaseFilter(_wide_body(), replace(CONFIG, solver=solver))
        u = np.array([0.5, 0.0, 0.0])
        for _ in range(5):  # later steps warm-start from the shifted previous answer
            res = flt.filter(np.zeros(0), [0.5, 0.0, 0.0], obstacles, previous_command=u)
            u = res.command
        results.append(res)
    daqp, other = results
    assert not other.fallback and other.iterations > 0
    np.testing.assert_allclose(other.command, daqp.command, atol=COMMAND_AGREEMENT)


def test_an_answer_that_violates_a_row_is_never_used(monkeypatch):
    flt = PredictiveBaseFilter(_wide_body(), CONFIG)
    n, M = flt.qp.layout.n, flt.qp.layout.M

    def violating(problem, warm_start=None):
        x = np.zeros(n + M)
        return HorizonAnswer(x[:n], x[n:], "ok", 3, RowViolation(2 * ROW_TOLERANCE, "barrier row 4"),
                             HorizonWarmStart(x, np.zeros(flt.qp.layout.m + n + M)))

    monkeypatch.setattr(flt.qp, "solve", violating)
    obstacles = _wall_ahead()
    res = flt.filter(np.zeros(0), [0.5, 0.0, 0.0], obstacles, previous_command=[0.5, 0.0, 0.0])
    assert res.fallback and res.reason.startswith("violation: barrier row 4 by 2.0e-06")
    assert res.plan is None
    one_step = flt.base_filter.filter(np.zeros(0), [0.5, 0.0, 0.0], obstacles, [0.5, 0.0, 0.0])
    np.testing.assert_allclose(res.command, one_step.command)


def test_layout_measures_the_largest_violation_of_each_row_kind(recorded):
    config, problems, _ = recorded
    layout = HorizonLayout(config)
    problem = max(problems, key=lambda p: len(p.lower))
    answer = make_horizon_qp(config).solve(problem)
    x = answer.solution.x.copy()
    assert layout.violation(problem, x).amount <= ROW_TOLERANCE
    x[layout.n + problem.slot[0] // layout.R] -= 1e-3 + max(0.0, (problem.rows[0] @ x[:layout.n]
                                                                  + x[layout.n + problem.slot[0] // layout.R]
                                                                  - problem.lower[0]))
    worst = layout.violation(problem, x)
    assert worst.where.startswith(("barrier row", "slack bound")) and worst.amount >= 1e-3 - 1e-12


def test_shifted_warm_start_moves_the_command_steps_by_the_control_period():
    layout = HorizonLayout(PredictiveFilterConfig(horizon=3))
    x = np.concatenate([np.arange(9.0), np.full(layout.M, 0.5)])
    y = np.arange(float(layout.m + layout.nx))
    shifted = layout.shifted(HorizonWarmStart(x, y), 0.2)
    np.testing.assert_allclose(shifted.x[:9], 0.8 * np.arange(9.0) + 0.2 * np.r_[3:9, 6:9])
    np.testing.assert_allclose(shifted.x[9:], 0.5)
    np.testing.assert_allclose(shifted.y[9:layout.m], y[9:layout.m])  # barrier slots kept
