"""The SQP step's QP in the command step dU, with a fixed sparsity.

The QP in dU (CasADi ``conic``, DAQP by default, sparse) has the box and acceleration rows, a
trust region, and the barrier rows softened by one slack per node (exact penalty: zero whenever the linearised rows
can hold; it keeps the QP feasible from an iterate that penetrates). By default one SQP
iteration runs per control step (real-time iteration: the warm start carries the previous
steps' iterations). Rows are kept on a subset of nodes (every node for the first 0.5 s, every
other node after), at most ``pairs_per_obstacle`` primitives per obstacle and node and
``rows_per_node`` rows per node (the nearest).
"""

from __future__ import annotations

import numpy as np

from .config import PredictiveFilterConfig


class HorizonQP:
    """The SQP step as a CasADi ``conic`` QP with a fixed sparsity (built once per config).

    Variables x = (dU (3N), s (M)): the command step and one barrier slack per row node.

        min 1/2 dU^T H dU + g^T dU + sum_j (rho_1 s_j + rho_2 s_j^2 / 2)
        s.t. box and trust region on dU, s >= 0,
             lo <= D dU <= hi                        (acceleration rows, D: u_k - u_{k-1})
             a_p dU + s_node(p) >= lower_p           (barrier rows, R slots per row node)

    A barrier row of node k only involves u_0 .. u_{k-1} (causality): the slots have that
    sparsity, unused slots are zero rows with infinite bounds.
    """

    #: exact-penalty weights of the slack [1/m], [1/m^2], against a cost whose terms are O(1)
    #: (a 0.5 m pose error costs about 1)
    SLACK_LINEAR = 1e2
    SLACK_QUADRATIC = 1e4

    def __init__(self, config: PredictiveFilterConfig) -> None:
        import casadi as ca

        c = config
        N, R = c.horizon, c.rows_per_node
        self.nodes = c.nodes
        M = len(self.nodes)
        n = 3 * N
        self.n, self.M, self.R = n, M, R
        self.nx = n + M
        self.m = n + M * R
        mask = np.zeros((self.m, self.nx), dtype=bool)
        self.difference = np.eye(n) - np.eye(n, k=-3)
        mask[:n, :n] = self.difference != 0
        for j, k in enumerate(self.nodes.tolist()):
            rows = slice(n + j * R, n + (j + 1) * R)
            mask[rows, : 3 * k] = True
            mask[rows, n + j] = True
        self._mask_t = mask.T.copy()  # CasADi stores column-major: values in A.T[mask.T] order
        r, col = np.nonzero(mask)
        sp_a = ca.Sparsity.triplet(self.m, self.nx, r.tolist(), col.tolist())
        self._sp_a = sp_a
        hm = np.zeros((self.nx, self.nx), dtype=bool)
        hm[:n, :n] = True
        hm[np.arange(n, self.nx), np.arange(n, self.nx)] = True
        hr, hc = np.nonzero(hm)
        self._sp_h = ca.Sparsity.triplet(self.nx, self.nx, hr.tolist(), hc.tolist())
        self._mask_h_t = hm.T.copy()
        opts = {"error_on_fail": False}
        if c.solver == "qpoases":
            opts.update(printLevel="none")
        self.solver = ca.conic("horizon_qp", c.solver, {"h": self._sp_h, "a": sp_a}, opts)
        self._ca = ca

    def solve(self, H, g, accel_lo, accel_hi, lbx, ubx, rows, lower, slot):
        """(dU, slack, status); dU None on solver failure. ``slot`` (P,): row slot of each
        barrier row (row node j * R + position)."""
        ca = self._ca
        n, M, R = self.n, self.M, self.R
        A = np.zeros((self.m, self.nx))
        A[:n, :n] = self.difference
        lba = np.full(self.m, -np.inf)
        uba = np.full(self.m, np.inf)
        lba[:n], uba[:n] = accel_lo, accel_hi
        if len(lower):
            A[n + slot, :n] = rows
            A[n + slot, n + slot // R] = 1.0
            lba[n + slot] = lower
        Hx = np.zeros((self.nx, self.nx))
        Hx[:n, :n] = H
        Hx[np.arange(n, self.nx), np.arange(n, self.nx)] = self.SLACK_QUADRATIC
        gx = np.concatenate([g, np.full(M, self.SLACK_LINEAR)])
        sol = self.solver(h=ca.DM(self._sp_h, Hx.T[self._mask_h_t]), g=gx,
                          a=ca.DM(self._sp_a, A.T[self._mask_t]), lba=lba, uba=uba,
                          lbx=np.concatenate([lbx, np.zeros(M)]), ubx=np.concatenate([ubx, np.full(M, np.inf)]))
        stats = self.solver.stats()
        if not stats.get("success", False):
            return None, None, str(stats.get("return_status", "failed"))
        x = sol["x"].full().reshape(-1)
        if not np.all(np.isfinite(x)):
            return None, None, "non-finite solution"
        return x[:n], np.maximum(x[n:], 0.0), "ok"
