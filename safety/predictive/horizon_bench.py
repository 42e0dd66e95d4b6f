"""The horizon-QP backends side by side on the same recorded problems: time per solve,
iterations, the largest row violation, and how far each answer's command is from a reference
backend's. :func:`default_backend` applies the rule that picks the filter's default.

Measured by ``recal bench safety`` (``mpc_backends``) in one run on the QPs of one Hard
episode of each locomotion task (1027 QPs, 5 to 57 barrier rows, 45 + 11 variables, 221 rows),
2-core shared machine, median per solve (assembly and the violation check included): DAQP
1.68 ms (12 active-set iterations, native count), qpOASES 1.75 ms (0 iterations: its hot start
from the previous active set mostly holds), OSQP 5.71 ms (75 ADMM iterations with the warm
start, about 150 without); every answer of every backend within 3e-15 of its rows and of DAQP's
command. DAQP stays the default: exact, and no other backend is faster by more than the timing
noise (:data:`SWITCH_MARGIN`). Most of DAQP's time is CasADi's call: the same QP through the
native ``daqp`` takes about a fifth of it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .backends import make_horizon_qp
from .config import PredictiveFilterConfig
from .horizon_qp import (
    HORIZON_QP_BACKENDS,
    ROW_TOLERANCE,
    HorizonAnswer,
    HorizonLayout,
    HorizonProblem,
    HorizonWarmStart,
)


@dataclass(frozen=True)
class BackendRun:
    """One backend over a set of problems.

    answers: one per problem; solve_ms: wall time of each ``solve`` (assembly included) [ms];
    iterations: the solver's own count per problem (DAQP's from the native ``daqp`` on the
    same QP: CasADi's plugin does not report it; -1 where unknown)."""

    name: str
    answers: tuple[HorizonAnswer, ...]
    solve_ms: np.ndarray
    iterations: np.ndarray

    @property
    def failures(self) -> int:
        return sum(a.dU is None for a in self.answers)

    @property
    def max_violation(self) -> float:
        """Largest row or bound violation over the answers [m, m/s, rad/s] (inf on a failure)."""
        if self.failures:
            return float("inf")
        return max((a.violation.amount for a in self.answers), default=0.0)

    def command_difference(self, reference: BackendRun) -> float:
        """Largest |u_0 difference| [m/s, rad/s] of the first command step against ``reference``'s
        (the step the filter applies: u_0 + dU_0), over the problems both solved."""
        gaps = [np.max(np.abs(a.dU[:3] - b.dU[:3])) for a, b in zip(self.answers, reference.answers)
                if a.dU is not None and b.dU is not None]
        return float(max(gaps, default=0.0))

    def summary(self, reference: BackendRun | None = None) -> dict:
        known = self.iterations[self.iterations >= 0]
        out = {"mpc_ms_p50": float(np.percentile(self.solve_ms, 50)),
               "mpc_ms_p99": float(np.percentile(self.solve_ms, 99)),
               "iterations_p50": float(np.percentile(known, 50)) if len(known) else None,
               "iterations_max": int(known.max()) if len(known) else None,
               "max_violation": self.max_violation, "failures": self.failures}
        if reference is not None:
            out["max_command_difference"] = self.command_difference(reference)
        return out


def _daqp_iterations(layout: HorizonLayout, problem: HorizonProblem) -> int:
    """Iterations of the native ``daqp`` on the problem (the CasADi plugin's algorithm)."""
    import daqp

    Hx, A = layout.matrices(problem)
    gx, lba, uba, lbx, ubx = layout.vectors(problem)
    used = np.isfinite(lba) | np.isfinite(uba)
    big = 1e30  # DAQP reads bounds past 1e30 as infinite
    upper = np.clip(np.concatenate([ubx, uba[used]]), -big, big)
    lower = np.clip(np.concatenate([lbx, lba[used]]), -big, big)
    _, _, exitflag, info = daqp.solve(Hx, gx, np.ascontiguousarray(A[used]), upper, lower)
    return int(info["iterations"]) if exitflag >= 0 else -1


def run_backends(config: PredictiveFilterConfig, names: tuple[str, ...], problems: list[HorizonProblem],
                 warm_starts: list[HorizonWarmStart | None], repeats: int = 1) -> dict[str, BackendRun]:
    """Solve every problem (in order, each with its recorded warm start) with each backend,
    ``repeats`` times. The backends take turns on each problem, so a shared machine's load
    falls on all of them alike; the time per problem is the median over the repeats."""
    qps = {name: make_horizon_qp(replace(config, solver=name)) for name in names}
    times = {name: np.zeros((repeats, len(problems))) for name in names}
    answers: dict[str, list[HorizonAnswer]] = {}
    for r in range(repeats):
        answers = {name: [] for name in names}
        for i, (problem, warm) in enumerate(zip(problems, warm_starts)):
            for name, qp in qps.items():
                t0 = time.perf_counter()
                answers[name].append(qp.solve(problem, warm))
                times[name][r, i] = (time.perf_counter() - t0) * 1e3
    runs = {}
    for name, qp in qps.items():
        if name == "daqp":
            iterations = np.array([_daqp_iterations(qp.layout, p) for p in problems])
        else:
            iterations = np.array([-1 if a.iterations is None else a.iterations for a in answers[name]])
        runs[name] = BackendRun(name, tuple(answers[name]), np.median(times[name], axis=0), iterations)
    return runs


def run_backend(config: PredictiveFilterConfig, name: str, problems: list[HorizonProblem],
                warm_starts: list[HorizonWarmStart | None], repeats: int = 1) -> BackendRun:
    """:func:`run_backends` for one backend."""
    return run_backends(config, (name,), problems, warm_starts, repeats)[name]


#: the backend the filter has by default (``PredictiveFilterConfig.solver``)
INCUMBENT = "daqp"
#: share of the incumbent's median time another backend must save to replace it: a switch
#: changes the predictive teacher's episodes (and their committed replay reference), and
#: medians on a loaded shared machine moved by tens of percent from one run to the next
SWITCH_MARGIN = 0.25


def default_backend(runs: dict[str, BackendRun], incumbent: str = INCUMBENT, margin: float = SWITCH_MARGIN) -> str:
    """The backend the filter should have by default: among those that solved every problem
    with no row violated by more than :data:`~.horizon_qp.ROW_TOLERANCE`, the fastest (median
    time per solve), unless the incumbent is exact and within ``margin`` of it."""
    exact = {name: float(np.percentile(r.solve_ms, 50)) for name, r in runs.items()
             if r.max_violation <= ROW_TOLERANCE}
    if not exact:
        raise ValueError("no backend solved every problem within the row tolerance")
    fastest = min(exact, key=exact.get)
    if incumbent in exact and exact[fastest] > (1.0 - margin) * exact[incumbent]:
        return incumbent
    return fastest


def compare_backends(config: PredictiveFilterConfig, problems: list[HorizonProblem],
                     warm_starts: list[HorizonWarmStart | None], backends: tuple[str, ...] = HORIZON_QP_BACKENDS,
                     repeats: int = 3) -> dict:
    """Every backend on the same problems: ``{"backends": {name: summary}, "default": name,
    "problems": count}``; command differences are against the first backend."""
    runs = run_backends(config, backends, problems, warm_starts, repeats)
    reference = runs[backends[0]]
    return {"backends": {name: run.summary(None if run is reference else reference) for name, run in runs.items()},
            "default": default_backend(runs), "problems": len(problems)}
