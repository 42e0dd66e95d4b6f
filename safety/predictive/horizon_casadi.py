""":class:`CasadiHorizonQP`: the horizon QP through a CasADi ``conic`` plugin (DAQP, qpOASES).

CasADi takes the sparsity of H and A once (:class:`~.horizon_qp.HorizonLayout`'s masks) and
the nonzeros per call, column-major. Tolerances are the plugins' own defaults: DAQP (dual
active set) is exact up to its primal tolerance 1e-6 on a row, in practice to rounding;
qpOASES (primal-dual active set, hot-started by the plugin from its previous call's active
set) likewise. Neither takes the warm start given here: DAQP starts from an empty active set,
qpOASES from its own last one. DAQP's plugin does not report its iterations (None).
"""

from __future__ import annotations

import ctypes
import os
import sys
from contextlib import contextmanager

import numpy as np

from .config import PredictiveFilterConfig
from .horizon_qp import HorizonAnswer, HorizonProblem, HorizonQP, HorizonWarmStart


@contextmanager
def _stdout_silenced():
    """The process's stdout (file descriptor 1) sent to /dev/null: qpOASES prints its licence
    banner when its solver is built, whatever its print level, which would break ``--json`` output."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)  # C's buffered stdout goes to /dev/null too, not out later
        os.dup2(saved, 1)
        os.close(saved)


class CasadiHorizonQP(HorizonQP):
    """The horizon QP solved by the CasADi conic plugin ``config.solver`` (``"daqp"``,
    ``"qpoases"``), its sparsity built once per configuration."""

    def __init__(self, config: PredictiveFilterConfig) -> None:
        import casadi as ca

        super().__init__(config)
        self.name = config.solver
        lay = self.layout
        self._a_mask_t = lay.a_mask.T.copy()  # CasADi stores column-major: values in A.T[mask.T] order
        self._h_mask_t = lay.h_mask.T.copy()
        r, col = np.nonzero(lay.a_mask)
        self._sp_a = ca.Sparsity.triplet(lay.m, lay.nx, r.tolist(), col.tolist())
        hr, hc = np.nonzero(lay.h_mask)
        self._sp_h = ca.Sparsity.triplet(lay.nx, lay.nx, hr.tolist(), hc.tolist())
        opts: dict = {"error_on_fail": False}
        if config.solver == "qpoases":
            opts.update(printLevel="none")
        with _stdout_silenced():
            self.solver = ca.conic("horizon_qp", config.solver, {"h": self._sp_h, "a": self._sp_a}, opts)
        self._ca = ca

    def solve(self, problem: HorizonProblem, warm_start: HorizonWarmStart | None = None) -> HorizonAnswer:
        ca, lay = self._ca, self.layout
        Hx, A = lay.matrices(problem)
        gx, lba, uba, lbx, ubx = lay.vectors(problem)
        sol = self.solver(h=ca.DM(self._sp_h, Hx.T[self._h_mask_t]), g=gx,
                          a=ca.DM(self._sp_a, A.T[self._a_mask_t]), lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        stats = self.solver.stats()
        count = int(stats.get("iter_count", -1))
        iterations = count if count >= 0 else None
        if not stats.get("success", False):
            return HorizonAnswer.failed(str(stats.get("return_status", "failed")), iterations)
        x = sol["x"].full().reshape(-1)
        y = np.concatenate([sol["lam_a"].full().reshape(-1), sol["lam_x"].full().reshape(-1)])
        return self._answer(problem, x, y, "ok", iterations)
