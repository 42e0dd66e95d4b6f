"""A compiled (numba) exact QP solver for the batched filters' small dense problems.

    minimise   1/2 x^T diag(d) x + g^T x
    subject to A x <= b,   lb <= x <= ub          (x of 3 or 4 entries, rows by the hundred)

The batched filters solve one such problem per robot inside one compiled loop, where
DAQP (a C library behind a Python call) cannot be reached. The method is Goldfarb and
Idnani's dual active set: with ``y = sqrt(d) x + g / sqrt(d)`` the problem is the projection of
the origin onto the polyhedron ``{y : c_j^T y <= e_j}`` (rows scaled to unit ``c_j``); starting
from the unconstrained minimiser, the most violated row enters the active set, active rows
whose multiplier would turn negative leave it, and the iterate stays the minimiser over the
rows made active so far. It ends in at most a few dozen steps at the exact minimiser (the QP is
strictly convex: there is one), or proves the problem infeasible (a violated row that no
combination of active rows can meet). Bounds enter as rows.

Tolerances: a row counts as violated above ``1e-12`` (unit rows, metres of ``y``), against
DAQP's primal tolerance of 1e-6: where DAQP stops with a row violated by less than that, the
two answers differ by as much; where both are exact (quadprog's Goldfarb-Idnani too) they agree
to rounding.
"""

from __future__ import annotations

import numba as nb
import numpy as np

#: bounds at or beyond this magnitude are no bound (as in :mod:`recal.safety.qp`)
NO_BOUND = 1e30
#: violation [unit rows] above which a row enters the active set
VIOLATION_TOL = 1e-12
#: primal step norm^2 below which the entering row is dependent on the active ones
_DEPENDENT = 1e-20


@nb.njit(cache=True)
def _solve_small(M, r, k):
    """Solve the k x k symmetric positive definite system ``M z = r`` (Cholesky, in place on
    copies); k <= 5."""
    L = np.zeros((k, k))
    for i in range(k):
        for j in range(i + 1):
            s = M[i, j]
            for t in range(j):
                s -= L[i, t] * L[j, t]
            if i == j:
                L[i, i] = np.sqrt(max(s, 1e-300))
            else:
                L[i, j] = s / L[j, j]
    z = np.empty(k)
    for i in range(k):
        s = r[i]
        for t in range(i):
            s -= L[i, t] * z[t]
        z[i] = s / L[i, i]
    for i in range(k - 1, -1, -1):
        s = z[i]
        for t in range(i + 1, k):
            s -= L[t, i] * z[t]
        z[i] = s / L[i, i]
    return z


@nb.njit(cache=True)
def dense_qp(d, g, A, b, lb, ub, max_iterations=200):
    """Minimiser of ``1/2 x^T diag(d) x + g^T x`` s.t. ``A x <= b``, ``lb <= x <= ub``
    (``d > 0``; a bound beyond ``NO_BOUND`` is none). Returns ``(x, status)``: status 1
    optimal, -1 infeasible (x then the last iterate), -4 iteration limit."""
    n, m = d.shape[0], A.shape[0]
    sd = np.sqrt(d)
    shift = g / sd  # y = sd x + shift
    # rows c^T y <= e: the linear rows, then finite upper and lower bounds
    rows = m + 2 * n
    C = np.empty((rows, n))
    e = np.empty(rows)
    k = 0
    for j in range(m):
        norm2, ax = 0.0, 0.0
        for i in range(n):
            c = A[j, i] / sd[i]
            C[k, i] = c
            norm2 += c * c
            ax += c * shift[i]
        norm = np.sqrt(norm2)
        if norm > 0.0:
            for i in range(n):
                C[k, i] /= norm
            e[k] = (b[j] + ax) / norm
            k += 1
        elif b[j] < 0.0:  # 0 <= b violated: nothing meets it
            return np.zeros(n), -1
    for i in range(n):
        if ub[i] < NO_BOUND:
            C[k, :] = 0.0
            C[k, i] = 1.0
            e[k] = sd[i] * ub[i] + shift[i]
            k += 1
        if lb[i] > -NO_BOUND:
            C[k, :] = 0.0
            C[k, i] = -1.0
            e[k] = -(sd[i] * lb[i] + shift[i])
            k += 1
    rows = k
    y = np.zeros(n)
    active = np.empty(n + 1, dtype=np.int64)
    lam = np.zeros(n + 1)
    n_active = 0
    status = -4
    for _ in range(max_iterations):
        # the most violated row enters
        p, worst = -1, VIOLATION_TOL
        for j in range(rows):
            v = -e[j]
            for i in range(n):
                v += C[j, i] * y[i]
            if v > worst:
                p, worst = j, v
        if p < 0:
            status = 1
            break
        lam_p = 0.0
        entered = False
        for _inner in range(max_iterations):
            # multiplier direction r = (N^T N)^-1 N^T c_p and primal direction z = N r - c_p
            r = np.zeros(n_active)
            z = -C[p].copy()
            if n_active > 0:
                M = np.empty((n_active, n_active))
                rhs = np.empty(n_active)
                for a in range(n_active):
                    ja = active[a]
                    s = 0.0
                    for i in range(n):
                        s += C[ja, i] * C[p, i]
                    rhs[a] = s
                    for bb in range(a + 1):
                        jb = active[bb]
                        s = 0.0
                        for i in range(n):
                            s += C[ja, i] * C[jb, i]
                        M[a, bb] = s
                        M[bb, a] = s
                r = _solve_small(M, rhs, n_active)
                for a in range(n_active):
                    for i in range(n):
                        z[i] += r[a] * C[active[a], i]
            z2 = 0.0
            for i in range(n):
                z2 += z[i] * z[i]
            # partial step: the first active multiplier to reach zero
            t1, drop = np.inf, -1
            for a in range(n_active):
                if r[a] > 0.0 and lam[a] / r[a] < t1:
                    t1, drop = lam[a] / r[a], a
            viol = -e[p]
            for i in range(n):
                viol += C[p, i] * y[i]
            t2 = viol / z2 if z2 > _DEPENDENT else np.inf
            if t1 == np.inf and t2 == np.inf:
                return (y - shift) / sd, -1  # no active combination meets row p
            t = min(t1, t2)
            if t2 < np.inf:
                for i in range(n):
                    y[i] += t * z[i]
            for a in range(n_active):
                lam[a] -= t * r[a]
            lam_p += t
            if t2 <= t1:  # full step: row p is met with equality and becomes active
                active[n_active] = p
                lam[n_active] = lam_p
                n_active += 1
                entered = True
                break
            # partial step: the row whose multiplier vanished leaves
            for a in range(drop, n_active - 1):
                active[a] = active[a + 1]
                lam[a] = lam[a + 1]
            n_active -= 1
        if not entered:
            break
    return (y - shift) / sd, status


def warm_up() -> None:
    """Compile (or load from the on-disk cache) :func:`dense_qp` for float64 arrays."""
    dense_qp(np.ones(1), np.zeros(1), np.zeros((1, 1)), np.zeros(1), np.full(1, -1.0), np.ones(1))
