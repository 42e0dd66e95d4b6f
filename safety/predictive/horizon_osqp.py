""":class:`OsqpHorizonQP`: the horizon QP solved natively by OSQP (ADMM), sparsity built once.

OSQP's form is min 1/2 x^T P x + q^T x s.t. l <= A_o x <= u, with bounds as rows:

    P = upper triangle of H_x   (dense 3N x 3N block on dU, diagonal on the slacks)
    A_o = [A; I]                (A: acceleration rows and barrier slots, I: the bounds of x)

Both are CSC matrices whose structure is fixed per configuration (the layout's masks; an unused
slot keeps its nonzeros, valued zero), so each step only replaces their values
(``update(Px=..., Ax=...)``, one KKT refactorisation) and the vectors.

Tolerances: ADMM stops when ||A_o x - z||_inf <= eps_abs + eps_rel max(||A_o x||, ||z||) and the
dual residual meets the same test; then polishing solves the KKT system of the guessed active
set, which is exact to rounding when it succeeds. :data:`EPS_ABS` = :data:`EPS_REL` = 1e-7 keep an
unpolished answer's row violation below the filter's 1e-6 (:data:`~.horizon_qp.ROW_TOLERANCE`)
for rows of norm up to about 10. Every call sets the warm start (the shifted previous answer,
or zero) and the step size rho, so an answer does not depend on which problems came before
(rounding apart).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .config import PredictiveFilterConfig
from .horizon_qp import HorizonAnswer, HorizonProblem, HorizonQP, HorizonWarmStart

#: OSQP's absolute and relative stopping tolerances (see the module docstring)
EPS_ABS = 1e-7
EPS_REL = 1e-7
#: ADMM iterations before OSQP gives up (an unsolved answer is a failed one)
MAX_ITER = 4000
#: OSQP's initial step size (its default), set again before every solve
RHO = 0.1
#: magnitudes past this are infinite bounds to OSQP
_INFINITY = 1e30


def _csc_structure(mask: np.ndarray) -> sp.csc_matrix:
    """A CSC matrix with a stored entry at each True of ``mask`` whose values, in storage
    order, are ``M.T[mask.T]`` of a dense M (column-major, rows ascending)."""
    r, c = np.nonzero(mask.T)  # column-major walk: (column, row) pairs in storage order
    matrix = sp.csc_matrix((np.arange(1.0, len(r) + 1.0), (c, r)), shape=mask.shape)
    matrix.sort_indices()
    if not np.array_equal(matrix.data, np.arange(1.0, len(r) + 1.0)):
        raise AssertionError("CSC storage order differs from the column-major mask order")
    return matrix


class OsqpHorizonQP(HorizonQP):
    """The horizon QP in OSQP: P and A_o set up once with their structure, values updated per
    step, warm-started from :meth:`~.horizon_qp.HorizonLayout.shifted` previous answers."""

    name = "osqp"

    def __init__(self, config: PredictiveFilterConfig) -> None:
        import osqp

        super().__init__(config)
        lay = self.layout
        self._p_mask_t = np.triu(lay.h_mask).T.copy()
        self._a_mask_t = np.vstack([lay.a_mask, np.eye(lay.nx, dtype=bool)]).T.copy()
        self._identity = np.eye(lay.nx)
        P = _csc_structure(self._p_mask_t.T)
        P.data = (P.indices == np.repeat(np.arange(lay.nx), np.diff(P.indptr))).astype(float)  # identity: convex
        A = _csc_structure(self._a_mask_t.T)
        n_con = lay.m + lay.nx
        self.solver = osqp.OSQP()
        self.solver.setup(P=P, q=np.zeros(lay.nx), A=A, l=np.full(n_con, -_INFINITY), u=np.full(n_con, _INFINITY),
                          eps_abs=EPS_ABS, eps_rel=EPS_REL, max_iter=MAX_ITER, rho=RHO, polishing=True,
                          warm_starting=True, verbose=False)
        self._zero_x = np.zeros(lay.nx)
        self._zero_y = np.zeros(n_con)

    def solve(self, problem: HorizonProblem, warm_start: HorizonWarmStart | None = None) -> HorizonAnswer:
        lay = self.layout
        Hx, A = lay.matrices(problem)
        gx, lba, uba, lbx, ubx = lay.vectors(problem)
        A_o = np.vstack([A, self._identity])
        lower = np.clip(np.concatenate([lba, lbx]), -_INFINITY, _INFINITY)
        upper = np.clip(np.concatenate([uba, ubx]), -_INFINITY, _INFINITY)
        s = self.solver
        s.update_settings(rho=RHO)
        s.update(Px=Hx.T[self._p_mask_t], Ax=A_o.T[self._a_mask_t], q=gx, l=lower, u=upper)
        if warm_start is None:
            s.warm_start(x=self._zero_x, y=self._zero_y)
        else:
            s.warm_start(x=warm_start.x, y=warm_start.y)
        result = s.solve(raise_error=False)
        status = str(result.info.status)
        if status != "solved":
            return HorizonAnswer.failed(status, int(result.info.iter))
        return self._answer(problem, np.asarray(result.x, float), np.asarray(result.y, float), "ok",
                            int(result.info.iter))
