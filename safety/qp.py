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

import daqp
import numba as nb
import numpy as np

from .geometry import all_finite

_INF = 1e30
#: safest_command's weights: the slack t first (metres), the command term only breaks ties
SAFEST_EPS, SAFEST_RHO = 1e-4, 1e4


_DAQP_STATUS = {1: "optimal", 2: "optimal (soft)", -1: "infeasible", -2: "cycling", -3: "unbounded",
                -4: "iteration limit", -5: "nonconvex", -6: "infeasible start"}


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
    if solver == "daqp":
        m = len(b)
        bupper, blower = np.empty(n + m), np.empty(n + m)  # filled by the kernel (cheaper than returned)
        if not _daqp_bounds(np.ascontiguousarray(lb), np.ascontiguousarray(ub), np.ascontiguousarray(b, dtype=float),
                            bupper, blower):
            return QPSolution(None, False, "infeasible bounds", 0.0)
        try:
            x, _, exitflag, _ = daqp.solve(
                np.ascontiguousarray(H, float),
                np.ascontiguousarray(g, float),
                np.ascontiguousarray(A, float),
                bupper,
                blower,
                np.zeros(n + m, dtype=np.int32),  # DAQP keeps its working set here: a fresh one per call
            )
        except Exception as exc:  # pragma: no cover - defensive
            return QPSolution(None, False, f"daqp error: {exc}", _ms(t0))
        ok = exitflag in (1, 2)
        x = np.asarray(x, float)
        if ok and not all_finite(x):
            ok = False
        status = _DAQP_STATUS[exitflag] if exitflag in _DAQP_STATUS else f"exitflag {exitflag}"
        return QPSolution(x if ok else None, ok, status, _ms(t0))
    if (lb > ub).any():
        return QPSolution(None, False, "infeasible bounds", 0.0)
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
    if x is None or not np.isfinite(x).all():
        return QPSolution(None, False, "infeasible", _ms(t0))
    return QPSolution(np.asarray(x, float), True, "optimal", _ms(t0))


def solve_qp_lazy(
    H: np.ndarray,
    g: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    lb: np.ndarray | None = None,
    ub: np.ndarray | None = None,
    solver: str = "daqp",
    full_below: int = 128,
    max_rounds: int = 6,
    x_guess: np.ndarray | None = None,
    guess_margin: float = 0.0,
) -> QPSolution:
    """:func:`solve_qp` for many rows of which few bind: solve with the rows that the clipped
    unconstrained minimiser violates (and those ``x_guess`` violates or comes within
    ``guess_margin`` of, e.g. the previous control step's solution: rows about to bind), then
    add every row the iterate violates (``A x > b``) and solve again, until none is violated.

    H must be positive definite: the QP then has one minimiser, and an iterate that meets
    every row minimises the full problem too (it minimises a relaxation and is feasible), so
    the result is :func:`solve_qp`'s. A failed subproblem, or more than ``max_rounds`` rounds,
    falls back to the full solve (a subset that is infeasible makes the full problem
    infeasible too, and the full solve reports it the same way). Below ``full_below`` rows
    it is the full solve.
    """
    t0 = time.perf_counter()
    m = len(b)
    if m < full_below:
        return solve_qp(H, g, A, b, lb, ub, solver)
    # first rows: those the clipped unconstrained minimiser violates (a guess; the loop checks)
    n = len(g)
    lo = np.full(n, -_INF) if lb is None else np.asarray(lb, float)
    hi = np.full(n, _INF) if ub is None else np.asarray(ub, float)
    c = np.ascontiguousarray
    try:
        use = _violated_by_clipped_minimiser(c(H, dtype=float), c(g, dtype=float), c(A, dtype=float), c(b, dtype=float),
                                             c(lo), c(hi))
    except np.linalg.LinAlgError:  # singular: the full solve
        return solve_qp(H, g, A, b, lb, ub, solver)
    if x_guess is not None and x_guess.shape == g.shape:
        use |= A @ x_guess > b - guess_margin
    for _ in range(max_rounds):
        idx = use.nonzero()[0]
        sol = solve_qp(H, g, A.take(idx, axis=0), b.take(idx), lb, ub, solver)
        if not sol.success:
            break
        violated = A @ sol.x > b
        violated &= ~use
        if not violated.any():
            return sol._replace(solve_ms=_ms(t0))
        use |= violated
    sol = solve_qp(H, g, A, b, lb, ub, solver)
    return sol._replace(solve_ms=_ms(t0))


@nb.njit(cache=True)
def _violated_by_clipped_minimiser(H, g, A, b, lo, hi):
    """``A clip(-H^-1 g, lo, hi) > b`` (one compiled pass: numpy's solve costs ~15 us of
    overhead at the filters' sizes)."""
    x = np.linalg.solve(H, -g)
    for i in range(x.shape[0]):
        x[i] = min(max(x[i], lo[i]), hi[i])
    return A @ x > b


@nb.njit(cache=True)
def _daqp_bounds(lb, ub, b, upper, lower):
    """DAQP's upper (ub, then b) and lower (lb, then none: -1e30) bounds, written to ``upper``
    and ``lower``; whether lb <= ub everywhere."""
    n, m = lb.shape[0], b.shape[0]
    ordered = True
    for i in range(n):
        upper[i], lower[i] = ub[i], lb[i]
        if lb[i] > ub[i]:
            ordered = False
    for i in range(m):
        upper[n + i], lower[n + i] = b[i], -_INF
    return ordered


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the kernels above for the filters' types."""
    f1, f11 = np.zeros(1), np.eye(1)
    _daqp_bounds(f1, f1, f1, np.zeros(2), np.zeros(2))
    _violated_by_clipped_minimiser(f11, f1, f11, f1, f1, f1)


def safest_command(rows, W: np.ndarray, lb: np.ndarray, ub: np.ndarray, solver: str = "daqp"):
    """The command when no command meets every row: the smallest uniform slack t, then the
    smallest weighted command,

        min 1/2 eps x^T W x + 1/2 rho t^2   s.t.  G x - t <= h,  lb <= x <= ub,  t >= 0,

    which moves along the rows' gradients (away from the obstacles) as little as it must and
    otherwise brakes. ``rows``: anything with ``G`` (m, n) and ``h`` (m,). Returns (x, t, qp_ms);
    x is zero (full brake / no motion) if even this QP fails.
    """
    n = W.shape[0]
    eps, rho = SAFEST_EPS, SAFEST_RHO
    H = np.zeros((n + 1, n + 1))
    H[:n, :n] = eps * W
    H[n, n] = rho
    A = np.hstack([rows.G, -np.ones((len(rows.h), 1))])
    lbx = np.append(lb, 0.0)
    ubx = np.append(ub, 1e3)
    sol = solve_qp(H, np.zeros(n + 1), A, rows.h, lbx, ubx, solver)
    if not sol.success:
        return np.zeros(n), float(np.max(-rows.h, initial=0.0)), sol.solve_ms
    return sol.x[:n], float(sol.x[n]), sol.solve_ms
