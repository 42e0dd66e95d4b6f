"""The SQP step's QP in the command step dU: its data, its fixed sparsity, and the backends' contract.

One SQP iteration of :class:`~.filter.PredictiveBaseFilter` solves, in x = (dU (3N), s (M)),
the command step over the horizon and one barrier slack per row node:

    min  1/2 dU^T H dU + g^T dU + sum_j (rho_1 s_j + rho_2 s_j^2 / 2)
    s.t. lbx <= dU <= ubx                       (velocity box and trust region)
         s >= 0
         accel_lo <= D dU <= accel_hi           (acceleration rows, D: u_k - u_{k-1})
         a_p dU + s_node(p) >= lower_p          (barrier rows, R slots per row node)

The slack is an exact penalty: zero whenever the linearised rows can hold; it keeps the QP
feasible from an iterate that penetrates. Rows are kept on a subset of nodes (every node for
the first 0.5 s, every other node after), at most ``pairs_per_obstacle`` primitives per
obstacle and node and ``rows_per_node`` rows per node (the nearest).

Sparsity (the same for every step of a configuration, so a backend builds its matrices once
and updates their values): H is a dense 3N x 3N block plus a diagonal on the slacks; D is
banded (identity minus the identity shifted by one command); a barrier row of node k only
involves u_0 .. u_{k-1} (causality) and its node's slack. Unused slots are zero rows with
infinite bounds.

Backends (``PredictiveFilterConfig.solver``, :data:`HORIZON_QP_BACKENDS`): ``"daqp"`` and
``"qpoases"`` through CasADi's ``conic`` (:mod:`.horizon_casadi`), ``"osqp"`` natively with
its CSC structure and a warm start (:mod:`.horizon_osqp`). DAQP is the default: on real horizon
QPs it is exact and no other backend is clearly faster (the measurements and the rule are in
:mod:`.horizon_bench`). Each answer carries the largest violation of its rows and bounds; the
filter never uses an answer that violates one by more than :data:`ROW_TOLERANCE`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .config import PredictiveFilterConfig

#: the backends :func:`recal.safety.predictive.backends.make_horizon_qp` builds
HORIZON_QP_BACKENDS = ("daqp", "osqp", "qpoases")

#: [m for a barrier row, m/s or rad/s for the box and acceleration rows]: an answer that violates
#: a row or bound by more than this is not used (the filter falls back, reason ``"violation: ..."``)
ROW_TOLERANCE = 1e-6


class HorizonProblem(NamedTuple):
    """One SQP step's QP (plain data: what the backends solve and what is recorded).

    H (3N, 3N), g (3N,): cost in dU; accel_lo, accel_hi (3N,): bounds of D dU; lbx, ubx (3N,):
    bounds of dU; rows (P, 3N), lower (P,): the barrier rows a_p dU + s >= lower_p; slot (P,):
    the QP slot of each barrier row (row node j * R + position).
    """

    H: np.ndarray
    g: np.ndarray
    accel_lo: np.ndarray
    accel_hi: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    rows: np.ndarray
    lower: np.ndarray
    slot: np.ndarray


class HorizonWarmStart(NamedTuple):
    """A guess of the answer: x (3N + M,) primal, y (m + 3N + M,) multipliers of the rows
    then of the bounds (positive where an upper bound is active, negative for a lower one)."""

    x: np.ndarray
    y: np.ndarray


class RowViolation(NamedTuple):
    """The largest violation of an answer's rows and bounds: amount (>= 0) and which row."""

    amount: float
    where: str


class HorizonAnswer(NamedTuple):
    """A backend's answer: dU (3N,) and slack (M,) (None on solver failure), the status, the
    solver's iteration count (None where the backend does not report it), the largest row
    violation, and the full primal/dual pair (the next step's warm start)."""

    dU: np.ndarray | None
    slack: np.ndarray | None
    status: str
    iterations: int | None
    violation: RowViolation
    solution: HorizonWarmStart | None

    @classmethod
    def failed(cls, status: str, iterations: int | None = None) -> HorizonAnswer:
        return cls(None, None, status, iterations, RowViolation(float("nan"), ""), None)


class HorizonLayout:
    """The QP's fixed structure for one configuration: sizes, the sparsity of H and A, and the
    assembly of their values.

    A = [D 0; B S] is m x nx with m = 3N + M R rows (acceleration rows, then the barrier
    slots) and nx = 3N + M columns; B's slot rows of node k are nonzero in columns 0 .. 3k-1,
    S puts a 1 in the column of the slot's node slack.
    """

    def __init__(self, config: PredictiveFilterConfig) -> None:
        N, R = config.horizon, config.rows_per_node
        self.nodes = config.nodes
        M = len(self.nodes)
        n = 3 * N
        self.n, self.M, self.R = n, M, R
        self.nx = n + M
        self.m = n + M * R
        self.difference = np.eye(n) - np.eye(n, k=-3)
        mask = np.zeros((self.m, self.nx), dtype=bool)
        mask[:n, :n] = self.difference != 0
        for j, k in enumerate(self.nodes.tolist()):
            rows = slice(n + j * R, n + (j + 1) * R)
            mask[rows, : 3 * k] = True
            mask[rows, n + j] = True
        self.a_mask = mask
        h_mask = np.zeros((self.nx, self.nx), dtype=bool)
        h_mask[:n, :n] = True
        h_mask[np.arange(n, self.nx), np.arange(n, self.nx)] = True
        self.h_mask = h_mask

    def matrices(self, problem: HorizonProblem) -> tuple[np.ndarray, np.ndarray]:
        """Dense (H_x (nx, nx), A (m, nx)) of the problem (zero outside the masks)."""
        n, R = self.n, self.R
        A = np.zeros((self.m, self.nx))
        A[:n, :n] = self.difference
        if len(problem.lower):
            A[n + problem.slot, :n] = problem.rows
            A[n + problem.slot, n + problem.slot // R] = 1.0
        Hx = np.zeros((self.nx, self.nx))
        Hx[:n, :n] = problem.H
        Hx[np.arange(n, self.nx), np.arange(n, self.nx)] = HorizonQP.SLACK_QUADRATIC
        return Hx, A

    def vectors(self, problem: HorizonProblem):
        """(g_x (nx,), lba, uba (m,), lbx_x, ubx_x (nx,)) of the problem."""
        n, M = self.n, self.M
        lba = np.full(self.m, -np.inf)
        uba = np.full(self.m, np.inf)
        lba[:n], uba[:n] = problem.accel_lo, problem.accel_hi
        lba[n + problem.slot] = problem.lower
        gx = np.concatenate([problem.g, np.full(M, HorizonQP.SLACK_LINEAR)])
        lbx = np.concatenate([problem.lbx, np.zeros(M)])
        ubx = np.concatenate([problem.ubx, np.full(M, np.inf)])
        return gx, lba, uba, lbx, ubx

    def violation(self, problem: HorizonProblem, x: np.ndarray) -> RowViolation:
        """The largest amount by which x violates a row or bound of the problem."""
        n, R = self.n, self.R
        dU, s = x[:n], x[n:]
        accel = self.difference @ dU
        parts = {
            "acceleration row": np.maximum(problem.accel_lo - accel, accel - problem.accel_hi),
            "barrier row": problem.lower - problem.rows @ dU - s[problem.slot // R],
            "box bound": np.maximum(problem.lbx - dU, dU - problem.ubx),
            "slack bound": -s,
        }
        worst = RowViolation(0.0, "")
        for name, v in parts.items():
            if len(v):
                i = int(np.argmax(v))
                if v[i] > worst.amount:
                    worst = RowViolation(float(v[i]), f"{name} {i}")
        return worst

    def shifted(self, solution: HorizonWarmStart, fraction: float) -> HorizonWarmStart:
        """The previous answer moved forward by ``fraction`` of a planned step (the control
        period over the step): the command steps, the acceleration rows' and the box bounds'
        multipliers interpolated between their node and the next (the last held); the slacks
        and the barrier slots' multipliers kept per slot (slots are re-assigned each step, the
        nearest rows of a node first)."""
        n, m = self.n, self.m

        def shift(v: np.ndarray) -> np.ndarray:
            P = v.reshape(-1, 3)
            return ((1.0 - fraction) * P + fraction * np.vstack([P[1:], P[-1:]])).reshape(-1)

        x, y = solution.x.copy(), solution.y.copy()
        x[:n] = shift(x[:n])
        y[:n] = shift(y[:n])
        y[m:m + n] = shift(y[m:m + n])
        return HorizonWarmStart(x, y)


class HorizonQP(ABC):
    """The contract of a horizon-QP backend: :meth:`solve` one :class:`HorizonProblem`."""

    #: exact-penalty weights of the slack [1/m], [1/m^2], against a cost whose terms are O(1)
    #: (a 0.5 m pose error costs about 1)
    SLACK_LINEAR = 1e2
    SLACK_QUADRATIC = 1e4

    #: the backend's name (a :data:`HORIZON_QP_BACKENDS` entry)
    name: str = ""

    def __init__(self, config: PredictiveFilterConfig) -> None:
        self.config = config
        self.layout = HorizonLayout(config)

    @property
    def difference(self) -> np.ndarray:
        """D (3N, 3N): (D U)_k = u_k - u_{k-1}."""
        return self.layout.difference

    @abstractmethod
    def solve(self, problem: HorizonProblem, warm_start: HorizonWarmStart | None = None) -> HorizonAnswer:
        """The answer to ``problem``; ``warm_start`` is a guess (backends may ignore it)."""

    def _answer(self, problem: HorizonProblem, x: np.ndarray, y: np.ndarray, status: str,
                iterations: int | None) -> HorizonAnswer:
        """The answer from a solver's primal/dual pair (failed when not finite)."""
        if not np.all(np.isfinite(x)):
            return HorizonAnswer.failed("non-finite solution", iterations)
        n = self.layout.n
        return HorizonAnswer(x[:n], np.maximum(x[n:], 0.0), status, iterations,
                             self.layout.violation(problem, x), HorizonWarmStart(x, y))


class RecordingHorizonQP(HorizonQP):
    """A backend that records every problem it is given (with the warm start) and passes it to
    ``inner``: how the bench and the tests' data collect real horizon QPs."""

    def __init__(self, inner: HorizonQP) -> None:
        self.config, self.layout, self.inner, self.name = inner.config, inner.layout, inner, inner.name
        self.problems: list[HorizonProblem] = []
        self.warm_starts: list[HorizonWarmStart | None] = []

    def solve(self, problem: HorizonProblem, warm_start: HorizonWarmStart | None = None) -> HorizonAnswer:
        self.problems.append(HorizonProblem(*(np.array(v, copy=True) for v in problem)))
        self.warm_starts.append(None if warm_start is None else HorizonWarmStart(warm_start.x.copy(),
                                                                                 warm_start.y.copy()))
        return self.inner.solve(problem, warm_start)


def save_horizon_problems(path: str | Path, problems: list[HorizonProblem],
                          warm_starts: list[HorizonWarmStart | None]) -> None:
    """Write problems and their warm starts to one compressed npz (``p{i}_{field}`` arrays)."""
    arrays: dict[str, np.ndarray] = {"count": np.array(len(problems))}
    for i, (p, w) in enumerate(zip(problems, warm_starts)):
        H = p.H
        arrays[f"p{i}_H_upper"] = H[np.triu_indices(len(H))]  # H is symmetric: half of it is the data
        for field in HorizonProblem._fields[1:]:
            arrays[f"p{i}_{field}"] = getattr(p, field)
        if w is not None:
            arrays[f"p{i}_warm_x"], arrays[f"p{i}_warm_y"] = w.x, w.y
    np.savez_compressed(path, **arrays)


def load_horizon_problems(path: str | Path) -> tuple[list[HorizonProblem], list[HorizonWarmStart | None]]:
    """The problems and warm starts :func:`save_horizon_problems` wrote."""
    problems, warm_starts = [], []
    with np.load(path) as data:
        for i in range(int(data["count"])):
            upper = data[f"p{i}_H_upper"]
            n = int(round((np.sqrt(8 * len(upper) + 1) - 1) / 2))
            H = np.zeros((n, n))
            H[np.triu_indices(n)] = upper
            H = H + np.triu(H, 1).T
            fields = [data[f"p{i}_{field}"] for field in HorizonProblem._fields[1:]]
            problems.append(HorizonProblem(H, *fields))
            key = f"p{i}_warm_x"
            warm_starts.append(HorizonWarmStart(data[key], data[f"p{i}_warm_y"]) if key in data else None)
    return problems, warm_starts
