"""A small dense QP wrapper that never raises on infeasibility.

    minimise   1/2 x^T H x + g^T x
    subject to A x <= b,   lb <= x <= ub

DAQP's native API is the default (a few microseconds for the filters' sizes, measured in
stack_notes); any solver name known to ``qpsolvers`` is accepted (``"quadprog"`` is the exact
cross-check used in tests).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

_INF = 1e30


class QPSolution(NamedTuple):
    x: np.ndarray | None  # None when no solution was found
    success: bool
    status: str
    solve_ms: float


def solve_qp(
    H: np.ndarray,
    g: np.ndarray,
    A: np.ndarray | None,
    b: np.ndarray | None,
    lb: np.ndarray | None = None,
    ub: np.ndarray | None = None,
    solver: str = "daqp",
) -> QPSolution:
    """Solve the QP; ``success=False`` (and ``x=None``) on infeasibility or solver failure."""
    n = len(g)
    if A is None:
        A, b = np.zeros((0, n)), np.zeros(0)
    lb = np.full(n, -_INF) if lb is None else np.asarray(lb, float)
    ub = np.full(n, _INF) if ub is None else np.asarray(ub, float)
    t0 = time.perf_counter()
    if np.any(lb > ub):
        return QPSolution(None, False, "infeasible bounds", 0.0)
    if solver == "daqp":
        import daqp

        bupper = np.concatenate([ub, b])
        blower = np.concatenate([lb, np.full(len(b), -_INF)])
        sense = np.zeros(n + len(b), dtype=np.int32)
        try:
            x, _, exitflag, _ = daqp.solve(
                np.ascontiguousarray(H, float),
                np.ascontiguousarray(g, float),
                np.ascontiguousarray(A, float),
                bupper,
                blower,
                sense,
            )
        except Exception as exc:  # pragma: no cover - defensive
            return QPSolution(None, False, f"daqp error: {exc}", _ms(t0))
        ok = exitflag in (1, 2)
        status = {1: "optimal", 2: "optimal (soft)", -1: "infeasible", -2: "cycling",
                  -3: "unbounded", -4: "iteration limit", -5: "nonconvex", -6: "infeasible start"}
        x = np.asarray(x, float)
        if ok and not np.all(np.isfinite(x)):
            ok = False
        return QPSolution(x if ok else None, ok, status.get(exitflag, f"exitflag {exitflag}"), _ms(t0))
    import qpsolvers

    try:
        big = np.abs(lb) >= _INF
        lbq = np.where(big, -np.inf, lb)
        ubq = np.where(np.abs(ub) >= _INF, np.inf, ub)
        x = qpsolvers.solve_qp(
            H, g, A if len(b) else None, b if len(b) else None, lb=lbq, ub=ubq, solver=solver
        )
    except Exception as exc:
        return QPSolution(None, False, f"{solver} error: {exc}", _ms(t0))
    if x is None or not np.all(np.isfinite(x)):
        return QPSolution(None, False, "infeasible", _ms(t0))
    return QPSolution(np.asarray(x, float), True, "optimal", _ms(t0))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
