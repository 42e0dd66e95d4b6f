"""A compiled (numba) exact QP solver for the batched filters' small dense problems.

    minimise   1/2 x^T diag(d) x + g^T x    (dense_qp; x of 3 or 4 entries, rows by the hundred)
    minimise   1/2 x^T H x + g^T x          (dense_qp_full; H positive definite, x of ~10 entries)
    subject to A x <= b,   lb <= x <= ub

The batched filters solve one such problem per robot inside one compiled loop, where
DAQP (a C library behind a Python call) cannot be reached. The method is Goldfarb and
Idnani's dual active set: with ``y = sqrt(d) x + g / sqrt(d)`` the problem is the projection of
the origin onto the polyhedron ``{y : c_j^T y <= e_j}`` (rows scaled to unit ``c_j``; with a full
H = L L^T, ``y = L^T x + L^-1 g``); starting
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
def _cholesky(M, k):
    """(L, ok): the lower-triangular L with ``L L^T = M`` of the leading k x k block of a
    symmetric M; ok is False where a pivot is not positive (it is then clamped to 1e-300)."""
    L = np.zeros((k, k))
    ok = True
    for i in range(k):
        for j in range(i + 1):
            s = M[i, j]
            for t in range(j):
                s -= L[i, t] * L[j, t]
            if i == j:
                ok = ok and s > 0.0
                L[i, i] = np.sqrt(max(s, 1e-300))
            else:
                L[i, j] = s / L[j, j]
    return L, ok


@nb.njit(cache=True)
def _backward(L, z):
    """``L^-T z`` for lower-triangular L."""
    k = z.shape[0]
    x = z.copy()
    for i in range(k - 1, -1, -1):
        s = x[i]
        for t in range(i + 1, k):
            s -= L[t, i] * x[t]
        x[i] = s / L[i, i]
    return x


@nb.njit(cache=True)
def _solve_small(M, r, k):
    """Solve the k x k symmetric positive definite system ``M z = r`` (Cholesky); k is at most
    the number of variables plus one."""
    L = _cholesky(M, k)[0]
    return _backward(L, _forward(L, r))


@nb.njit(cache=True)
def dense_qp(d, g, A, b, lb, ub, max_iterations=200):
    """Minimiser of ``1/2 x^T diag(d) x + g^T x`` s.t. ``A x <= b``, ``lb <= x <= ub``
    (``d > 0``; a bound beyond ``NO_BOUND`` is none). Returns ``(x, status)``: status 1
    optimal, -1 infeasible (x then the last iterate), -4 iteration limit."""
    n, m = d.shape[0], A.shape[0]
    sd = np.sqrt(d)
    shift = g / sd  # y = sd x + shift
    # rows c^T y <= e: the linear rows, then finite upper and lower bounds
    C = np.empty((m + 2 * n, n))
    e = np.empty(m + 2 * n)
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
    y, status = _project(C, e, k, max_iterations)
    return (y - shift) / sd, status


@nb.njit(cache=True)
def dense_qp_full(H, g, A, b, lb, ub, max_iterations=200):
    """Minimiser of ``1/2 x^T H x + g^T x`` s.t. ``A x <= b``, ``lb <= x <= ub`` (H symmetric
    positive definite; a bound beyond ``NO_BOUND`` is none): :func:`dense_qp` for a full
    Hessian, through ``y = L^T x + L^-1 g`` with ``H = L L^T``. Returns ``(x, status)`` as
    :func:`dense_qp`; status -5 where the Cholesky factorisation fails (H not positive definite)."""
    n, m = g.shape[0], A.shape[0]
    L, ok = _cholesky(H, n)
    if not ok:
        return np.zeros(n), -5
    shift = _forward(L, g)  # L^-1 g
    # a row a^T x <= b is (L^-1 a)^T y <= b + (L^-1 a)^T shift; a bound is the row of e_i
    C = np.empty((m + 2 * n, n))
    e = np.empty(m + 2 * n)
    k = 0
    for j in range(m + 2 * n):
        if j < m:
            rhs = b[j]
            for i in range(n):  # forward substitution into the row of C
                s = A[j, i]
                for t in range(i):
                    s -= L[i, t] * C[k, t]
                C[k, i] = s / L[i, i]
        else:
            i0, upper = (j - m) // 2, (j - m) % 2 == 0
            rhs = ub[i0] if upper else -lb[i0]
            if rhs >= NO_BOUND:
                continue
            for i in range(n):  # L^-1 (+-e_i0): zero above i0
                if i < i0:
                    C[k, i] = 0.0
                    continue
                s = (1.0 if upper else -1.0) if i == i0 else 0.0
                for t in range(i0, i):
                    s -= L[i, t] * C[k, t]
                C[k, i] = s / L[i, i]
        norm2, ax = 0.0, 0.0
        for i in range(n):
            norm2 += C[k, i] * C[k, i]
            ax += C[k, i] * shift[i]
        norm = np.sqrt(norm2)
        if norm > 0.0:
            for i in range(n):
                C[k, i] /= norm
            e[k] = (rhs + ax) / norm
            k += 1
        elif rhs < 0.0:
            return np.zeros(n), -1
    y, status = _project(C, e, k, max_iterations)
    return _backward(L, y - shift), status


@nb.njit(cache=True)
def _forward(L, v):
    """``L^-1 v`` for lower-triangular L."""
    n = v.shape[0]
    z = np.empty(n)
    for i in range(n):
        s = v[i]
        for t in range(i):
            s -= L[i, t] * z[t]
        z[i] = s / L[i, i]
    return z


@nb.njit(cache=True)
def _project(C, e, rows, max_iterations):
    """The point of ``{y : C[:rows] y <= e[:rows]}`` (unit rows) nearest the origin, by the
    dual active set (module docstring): ``(y, status)``, status 1 optimal, -1 infeasible (y the
    last iterate), -4 iteration limit."""
    n = C.shape[1]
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
                return y, -1  # no active combination meets row p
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
    return y, status


def warm_up() -> None:
    """Compile (or load from the on-disk cache) :func:`dense_qp` and :func:`dense_qp_full` for
    float64 arrays."""
    dense_qp(np.ones(1), np.zeros(1), np.zeros((1, 1)), np.zeros(1), np.full(1, -1.0), np.ones(1))
    dense_qp_full(np.eye(1), np.zeros(1), np.zeros((1, 1)), np.zeros(1), np.full(1, -1.0), np.ones(1))
