"""Receding-horizon barrier filter on the planar base: (x, y, yaw) over a horizon of ~1.5 s.

A one-step CBF-QP (:class:`~recal.safety.base_filter.BaseVelocityFilter`) is myopic: the
minimal change to a command pointing at a wide obstacle, or at a doorway narrower than the
shoulders, is to brake. This filter plans N body-frame commands ``u_k = (v_x, v_y, omega)_k``
[m/s, m/s, rad/s], each held for ``step`` [s], applies the first one, and plans again at the
next control step (warm-started from the previous plan, shifted by the control period).

Motion model, in the frame of the base at the start of the horizon. The executed velocity w
follows the command with a first-order lag tau (exact for piecewise-constant commands; tau = 0
for exact kinematics), and the pose integrates it with the midpoint heading:

    w_{k+1} = u_k + (w_k - u_k) e,          e = exp(-dt / tau),
    wbar_k  = u_k + (w_k - u_k) tau (1 - e) / dt        (mean over the step),
    theta_{k+1} = theta_k + dt wbar_k,omega,
    p_{k+1} = p_k + dt R(theta_k + dt wbar_k,omega / 2) wbar_k,v.

Reference: the command held over the horizon, its translation fixed in the start frame (the
way the operator wants to go) while the body turns at the commanded rate. Problem (least
squares, solved by SQP: Gauss-Newton cost, linearised barriers):

    minimise   sum_k |W (pose_{k+1} - ref_{k+1})|^2 + |W_v (u_k - u_ref)|^2 + |W_a (u_k - u_{k-1})|^2
    subject to |u_k| <= v_max,
               |u_0 - u_prev| <= a_max control_dt,   |u_k - u_{k-1}| <= a_max dt,
               d_ij(pose_k) >= d_min - (d_min - d_ij(pose_0))^+ (1 - gamma)^k   (k = 1..N)

for every (protected primitive i, obstacle j) within ``detection_range`` at node k. The pose
error is weighted along and across the reference motion (and in yaw); the velocity error is
taken in the start frame (turning the body while moving the same way costs only the yaw
term). The relaxation lets a pair that starts inside the margin recover geometrically
(gamma = 1 - exp(-alpha dt)); from a safe start it is plain ``d >= d_min`` at every node.

Each SQP iteration linearises the distances with Coal at the poses of the iterate: a pair with
unit normal n (obstacle to robot) and robot witness p at node pose (t_k, theta_k) gives

    d(pose_k + dpose) ~ d + [n_x, n_y, n . (z x (p - t_k))] dpose,   dpose = J_k dU,

with J_k the rollout Jacobian (CasADi, symbolic). The yaw column is the point's lever arm: it
is what lets the plan turn a body that is wider than deep through a gap. The QP in dU (CasADi
``conic``, DAQP by default, sparse) has the box and acceleration rows, a trust region, and the
barrier rows softened by one slack per node (exact penalty: zero whenever the linearised rows
can hold; it keeps the QP feasible from an iterate that penetrates). By default one SQP
iteration runs per control step (real-time iteration: the warm start carries the previous
steps' iterations). Rows are kept on a subset of nodes (every node for the first 0.5 s, every
other node after), at most ``pairs_per_obstacle`` primitives per obstacle and node and
``rows_per_node`` rows per node (the nearest).

Route (which way around). A local plan cannot tell that sliding sideways along a wide wall,
or turning sideways in a doorway, leads anywhere: tracking the blocked reference is a local
minimum (a stall). When the reference poses themselves are blocked (closer than ``d_min +
route_margin``), the filter looks for the cheapest shifted reference that is clear at the
blocked nodes: lateral offsets across the motion and headings turned by +-90 degrees to it
(cost: metres of offset + ``heading_cost`` per radian of turning), with hysteresis (the
previous heading is ``route_hysteresis`` cheaper; the previous route needs only ``d_min -
route_margin``; when nothing is clear the previous route is kept). A turned route holds the
reference's progress along the motion at the last clear node (go around first, then go on);
a turned route lets go once the body is within ``heading_hold`` of its heading (a body that
turns inside the opening wedges itself). The plan then tracks that reference. This only shapes
the cost: the barriers are the same.

Safety and real time. Only the first command is applied, and it goes through the one-step
base filter (its rows, acceleration limits and lag margin), so the one-step guarantee is kept
exactly. When the planner fails (QP infeasible, solver error) or runs past ``budget_ms``, the
one-step filter filters ``fallback_nominal`` instead, and the result says so
(``fallback=True`` and a ``reason``). No exception leaves :meth:`PredictiveBaseFilter.filter`
for a solver failure.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import coal
import numpy as np

from .base_filter import BaseFilterConfig, BaseVelocityFilter
from .validation import checked_vector
from .geometry import ProtectedGeometry
from .obstacles import ObstacleBounds, PrimitiveObstacles
from .result import FilterResult


@dataclass(frozen=True)
class PredictiveFilterConfig:
    """Parameters of :class:`PredictiveBaseFilter` (SI units)."""

    horizon: int = 15  # N planned steps
    step: float = 0.1  # [s] per planned step (N step = 1.5 s)
    control_dt: float = 0.02  # [s] period at which the filter is called (warm-start shift)
    d_min: float = 0.05  # clearance [m]
    detection_range: float = 0.3  # pairs farther than this at a node give no row [m]
    alpha: float = 5.0  # [1/s]: recovery rate of a pair that starts inside d_min
    v_max: tuple[float, float, float] = (1.0, 0.5, 1.0)
    a_max: tuple[float, float, float] = (2.0, 2.0, 4.0)
    tracking_lag: float = 0.0  # [s], first-order lag of the controller underneath
    # cost weights: pose along / across the reference motion [1/m], yaw [1/rad], velocity
    # deviation [s/m], turn-rate deviation [s/rad], smoothness per step (v_x, v_y, omega)
    w_along: float = 2.0
    w_lateral: float = 1.0
    w_yaw: float = 1.0
    w_velocity: float = 0.3
    w_turn: float = 0.1
    w_smooth: tuple[float, float, float] = (0.5, 0.5, 0.2)
    terminal: float = 2.0  # extra factor on the last node's pose error
    sqp_iterations: int = 1  # per control step (1: real-time iteration)
    trust_region: float = 0.5  # |dU| per SQP iteration [m/s, rad/s]
    dense_nodes: int = 5  # rows on every node up to this one, then on every other node (and the last)
    rows_per_node: int = 16
    pairs_per_obstacle: int = 6  # per node: the primitives nearest to each obstacle
    budget_ms: float = 15.0  # past this the one-step filter takes over
    solver: str = "daqp"  # CasADi conic plugin
    # route selection (see module docstring)
    route: bool = True
    route_margin: float = 0.005  # [m] above d_min for a reference pose to count as clear
    lateral_offsets: tuple[float, ...] = (0.15, 0.3, 0.5, 0.75, 1.0, 1.3, 1.6)  # [m], both sides
    heading_offsets: tuple[float, ...] = (np.pi / 2,)  # [rad] from the motion direction, both signs
    heading_lateral_offsets: tuple[float, ...] = (0.03, 0.06, 0.1, 0.15, 0.3)  # [m], with a heading
    heading_hold: float = 0.15  # [rad]: a turned route holds its progress until turned this close
    heading_cost: float = 0.35  # [m per rad] of turning, against metres of lateral offset
    route_hysteresis: float = 0.3  # [m]
    route_retry: int = 4  # control steps to keep a blocked route before searching again

    @property
    def gamma(self) -> float:
        return float(1.0 - np.exp(-self.alpha * self.step))

    @property
    def nodes(self) -> np.ndarray:
        """Nodes (1..N) that carry barrier rows."""
        N = self.horizon
        k = list(range(1, min(self.dense_nodes, N) + 1)) + list(range(self.dense_nodes + 2, N + 1, 2))
        return np.array(sorted(set(k) | {N}), dtype=np.int64)

    def base_config(self) -> BaseFilterConfig:
        """The one-step filter used for the first command and as the fallback."""
        return BaseFilterConfig(dt=self.control_dt, d_min=self.d_min, detection_range=max(self.detection_range, 0.5),
                                v_max=self.v_max, a_max=self.a_max, tracking_lag=self.tracking_lag)


@dataclass(frozen=True)
class PredictiveResult:
    """What :meth:`PredictiveBaseFilter.filter` returns.

    command: (v_x, v_y, omega) to apply [m/s, m/s, rad/s] (the one-step filter's output).
    fallback: True when the plan was not used (then ``reason`` says why: ``"late: ..."``,
        ``"qp: ..."``, ``"error: ..."``) and the one-step filter filtered the fallback nominal.
    plan: (N, 3) planned commands, poses: (N, 3) predicted (x, y, yaw) of nodes 1..N in the
        start frame (None on fallback).
    route: the reference used: ``"free"`` (no obstacle within reach: the command passes),
        ``"follow"`` (the command as given), ``"lateral+0.50"``, ``"heading+90"``,
        ``"heading-90,lateral+0.03"``, ... (a route; ``" (blocked)"`` appended when nothing is
        clear now and the previous route is kept), ``"blocked"`` (no clear route: the plan
        tracks the command and stops safely), or ``"fallback"``.
    min_barrier: smallest predicted d - d_min over the rows (linearised at the plan) [m].
    iterations: SQP iterations run; n_rows: barrier rows of the last QP; slack: largest
        barrier slack of the last QP [m] (0 when the linearised plan keeps every barrier).
    base: the one-step filter's result (first-command check or fallback).
    mpc_ms: time of the planner; total_ms: of the whole call.
    """

    command: np.ndarray
    fallback: bool
    reason: str
    plan: np.ndarray | None
    poses: np.ndarray | None
    route: str
    min_barrier: float
    iterations: int
    n_rows: int
    slack: float
    base: FilterResult
    mpc_ms: float
    total_ms: float

    @property
    def feasible(self) -> bool:
        return self.base.feasible


class HorizonPairs(NamedTuple):
    """Pairs in range at the poses of a planned trajectory (start frame)."""

    node: np.ndarray  # (P,) index into the poses
    geometry: np.ndarray  # (P,) protected primitive
    obstacle: np.ndarray  # (P,) obstacle (index into the bounds' obstacles)
    distance: np.ndarray  # (P,) signed distance [m]
    gradient: np.ndarray  # (P, 3) d distance / d (x, y, yaw) of the node pose

    @property
    def size(self) -> int:
        return len(self.distance)

    def take(self, index: np.ndarray) -> "HorizonPairs":
        return HorizonPairs(*(a[index] for a in self))


class _Failed(Exception):
    """The plan cannot be used (the message is the result's ``reason``)."""


class _Late(_Failed):
    pass


class _Plan(NamedTuple):
    commands: np.ndarray  # (N, 3)
    poses: np.ndarray  # (N, 3)
    route: str
    min_barrier: float
    iterations: int
    n_rows: int
    slack: float


# ---------------------------------------------------------------------------- distances
_REQUEST = coal.DistanceRequest()


def _yaw_rotations(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((len(theta), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _candidates(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray, limit: float,
                per_obstacle: int | None = None):
    """(node, primitive, obstacle, lower bound, node rotations, primitive centres) of the
    triples whose lower bound is within ``limit``; with ``per_obstacle``, at most that many
    primitives (the smallest bounds) per node and obstacle."""
    Rk = _yaw_rotations(poses[:, 2])
    centres = np.einsum("kij,gj->kgi", Rk, geometry.positions)
    centres[:, :, :2] += poses[:, None, :2]
    lb = bounds.lower_bounds(centres) - geometry.bounding_radii[None, :, None]  # (K, G, O)
    if per_obstacle is not None and per_obstacle < lb.shape[1]:
        # keep the per_obstacle smallest bounds along the primitive axis
        kth = np.partition(lb, per_obstacle - 1, axis=1)[:, per_obstacle - 1:per_obstacle, :]
        lb = np.where(lb <= kth, lb, np.inf)
    k, g, o = np.nonzero(lb <= limit)
    return k, g, o, lb[k, g, o], Rk, centres


def horizon_distances(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray,
                      detection_range: float, per_obstacle: int | None = None) -> HorizonPairs:
    """Coal distances of the primitives (at the geometry's last ``update``, base frame) to the
    obstacles (start frame) with the base at each pose (x, y, yaw) (K, 3) [m, rad], for the
    pairs within ``detection_range`` (at most ``per_obstacle`` primitives per obstacle and pose)."""
    k, g, o, _, Rk, centres = _candidates(geometry, bounds, poses, detection_range, per_obstacle)
    z = np.zeros(0, dtype=np.int64)
    if len(k) == 0:
        return HorizonPairs(z, z, z, np.zeros(0), np.zeros((0, 3)))
    rot = Rk[k] @ geometry.rotations[g]
    pos = centres[k, g]
    shapes, oshapes, otfs = geometry.shapes, bounds.shapes, bounds.transforms
    res = coal.DistanceResult()
    keep, dist, points, normals = [], [], [], []
    for i, (gi, oi) in enumerate(zip(g.tolist(), o.tolist())):
        res.clear()
        d = coal.distance(shapes[gi], coal.Transform3s(rot[i], pos[i]), oshapes[oi], otfs[oi], _REQUEST, res)
        if d > detection_range:
            continue
        keep.append(i)
        dist.append(d)
        # copies: the getters may return views of the result, which the next pair reuses
        points.append(res.getNearestPoint1().copy())
        normals.append(res.normal.copy())
    if not keep:
        return HorizonPairs(z, z, z, np.zeros(0), np.zeros((0, 3)))
    keep = np.array(keep)
    d = np.array(dist)
    p1 = np.array(points)
    n = -np.array(normals)  # obstacle -> robot (Coal's normal points from the robot part)
    norm = np.linalg.norm(n, axis=1)
    for j in np.flatnonzero(norm < 0.5).tolist():  # degenerate normal: from the witnesses
        i = int(keep[j])
        res.clear()
        coal.distance(shapes[g[i]], coal.Transform3s(rot[i], pos[i]), oshapes[o[i]], otfs[o[i]], _REQUEST, res)
        diff = p1[j] - np.asarray(res.getNearestPoint2())
        dn = float(np.linalg.norm(diff))
        n[j] = diff / dn * np.sign(d[j]) if dn > 1e-12 else (1.0, 0.0, 0.0)
        norm[j] = 1.0
    n /= norm[:, None]
    node = k[keep]
    r = p1[:, :2] - poses[node, :2]
    grad = np.column_stack([n[:, 0], n[:, 1], n[:, 1] * r[:, 0] - n[:, 0] * r[:, 1]])  # n . (z x r)
    return HorizonPairs(node, g[keep], o[keep], d, grad)


def first_clear(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray, clearance) -> int | None:
    """The first candidate c whose poses ``poses[c]`` (C, S, 3) all keep every primitive at
    least ``clearance`` [m] (scalar or (C,)) from every obstacle (None if none does). One
    vectorised cull for all candidates; each candidate tries its likeliest pairs first and
    stops at the first one that is too close."""
    C, S = poses.shape[:2]
    clearance = np.broadcast_to(np.asarray(clearance, float), (C,))
    k, g, o, lb, Rk, centres = _candidates(geometry, bounds, poses.reshape(-1, 3), float(clearance.max()))
    cand = k // S
    order = np.lexsort((lb, cand))
    starts = np.searchsorted(cand[order], np.arange(C + 1))
    shapes, oshapes, otfs = geometry.shapes, bounds.shapes, bounds.transforms
    res = coal.DistanceResult()
    for c in range(C):
        clear, limit = True, float(clearance[c])
        for i in order[starts[c]:starts[c + 1]].tolist():
            if lb[i] >= limit:
                break  # sorted: no later pair can be closer
            res.clear()
            tf = coal.Transform3s(Rk[k[i]] @ geometry.rotations[g[i]], centres[k[i], g[i]])
            if coal.distance(shapes[g[i]], tf, oshapes[o[i]], otfs[o[i]], _REQUEST, res) < limit:
                clear = False
                break
        if clear:
            return c
    return None


# ---------------------------------------------------------------------------- CasADi pieces
class HorizonModel:
    """The rollout and the cost residuals of a plan, as CasADi functions with Jacobians.

    ``linearise(U, ref, tangents, v_ref, w0, u_prev)`` -> (poses (N, 3), d poses / dU (3N, 3N),
    residuals r (9N,), dr/dU (9N, 3N)); ``rollout(U, w0)`` -> poses (N, 3). U (3N,) stacks
    the commands u_0 .. u_{N-1}; ref (N, 3) the reference poses of nodes 1..N, tangents (N, 2)
    the unit reference motion, v_ref (N, 3) the reference velocity (start frame) and turn rate.
    """

    def __init__(self, config: PredictiveFilterConfig) -> None:
        import casadi as ca

        c = config
        N, dt, tau = c.horizon, c.step, c.tracking_lag
        e = float(np.exp(-dt / tau)) if tau > 0 else 0.0
        beta = float(tau * (1.0 - e) / dt) if tau > 0 else 0.0
        U = ca.SX.sym("U", 3 * N)
        ref = ca.SX.sym("ref", 3 * N)
        tan = ca.SX.sym("tan", 2 * N)
        vref = ca.SX.sym("vref", 3 * N)
        w0 = ca.SX.sym("w0", 3)  # executed velocity now (body frame)
        u_prev = ca.SX.sym("u_prev", 3)
        x = y = th = 0.0
        w = w0
        poses, res = [], []
        for k in range(N):
            u = U[3 * k:3 * k + 3]
            wbar = u + (w - u) * beta
            w = u + (w - u) * e
            mid = th + 0.5 * dt * wbar[2]
            cm, sm = ca.cos(mid), ca.sin(mid)
            x = x + dt * (cm * wbar[0] - sm * wbar[1])
            y = y + dt * (sm * wbar[0] + cm * wbar[1])
            th = th + dt * wbar[2]
            poses += [x, y, th]
            ex, ey = x - ref[3 * k], y - ref[3 * k + 1]
            tx, ty = tan[2 * k], tan[2 * k + 1]
            f = c.terminal if k == N - 1 else 1.0
            res += [f * c.w_along * (tx * ex + ty * ey), f * c.w_lateral * (-ty * ex + tx * ey),
                    f * c.w_yaw * (th - ref[3 * k + 2])]
            res += [c.w_velocity * (cm * u[0] - sm * u[1] - vref[3 * k]),
                    c.w_velocity * (sm * u[0] + cm * u[1] - vref[3 * k + 1]),
                    c.w_turn * (u[2] - vref[3 * k + 2])]
            du = u - (u_prev if k == 0 else U[3 * k - 3:3 * k])
            res += [c.w_smooth[i] * du[i] for i in range(3)]
        P, r = ca.vertcat(*poses), ca.vertcat(*res)
        self._linearise = ca.Function("horizon_linearise", [U, ref, tan, vref, w0, u_prev],
                                      [P, ca.jacobian(P, U), r, ca.jacobian(r, U)])
        self._rollout = ca.Function("horizon_rollout", [U, w0], [P])

    def linearise(self, U, ref, tangents, v_ref, w0, u_prev):
        out = self._linearise(U, ref.reshape(-1), tangents.reshape(-1), v_ref.reshape(-1), w0, u_prev)
        P, JP, r, Jr = (o.full() for o in out)
        return P.reshape(-1, 3), JP, r.reshape(-1), Jr

    def rollout(self, U, w0) -> np.ndarray:
        return self._rollout(U, w0).full().reshape(-1, 3)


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


@lru_cache(maxsize=8)
def _model(config: PredictiveFilterConfig) -> HorizonModel:
    return HorizonModel(config)


@lru_cache(maxsize=8)
def _qp(config: PredictiveFilterConfig) -> HorizonQP:
    return HorizonQP(config)


# ---------------------------------------------------------------------------- the filter
class _Route(NamedTuple):
    lateral: float  # [m], + to the left of the motion
    heading: float | None  # [rad] from the motion direction, None: the commanded heading

    @property
    def name(self) -> str:
        if self.heading is None:
            return f"lateral{self.lateral:+.2f}"
        head = f"heading{np.degrees(self.heading):+.0f}"
        return head if self.lateral == 0.0 else f"{head},lateral{self.lateral:+.2f}"


class PredictiveBaseFilter:
    """Receding-horizon barrier filter on the planar base command (see module docstring).

    Args:
        geometry: the protected primitives (held boxes included), at the commanded arm pose.
        config: :class:`PredictiveFilterConfig`.
        base_filter: the one-step filter for the first command and the fallback (default one
            built from ``config.base_config()``).
    """

    def __init__(self, geometry: ProtectedGeometry, config: PredictiveFilterConfig | None = None,
                 base_filter: BaseVelocityFilter | None = None) -> None:
        self.geometry = geometry
        self.config = c = config or PredictiveFilterConfig()
        if c.horizon < 2 or c.step <= 0 or c.control_dt <= 0 or c.rows_per_node < 1:
            raise ValueError("config: horizon >= 2, rows_per_node >= 1 and positive step, control_dt are required")
        self.base_filter = base_filter or BaseVelocityFilter(geometry, c.base_config())
        self.model = _model(c)
        self.qp = _qp(c)
        a = np.asarray(c.a_max, float)
        self._accel = np.concatenate([a * c.control_dt, np.tile(a * c.step, c.horizon - 1)])
        self._vmax = np.tile(np.asarray(c.v_max, float), c.horizon)
        self._node_slot = np.full(c.horizon + 1, -1)
        self._node_slot[c.nodes] = np.arange(len(c.nodes))
        self._routes = self._route_candidates()
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and the route (a new episode)."""
        self._plan: np.ndarray | None = None
        self._route: _Route | None = None
        self._route_wait = 0

    # ------------------------------------------------------------------ main
    def filter(self, q: np.ndarray, nominal, obstacles: PrimitiveObstacles | None = None, previous_command=None,
               current_velocity=None, fallback_nominal=None) -> PredictiveResult:
        """Filter one base command.

        Args:
            q: configuration of the geometry's model (nq,), arms at their commanded pose.
            nominal: (v_x, v_y, omega) upstream command, held over the horizon.
            obstacles: PrimitiveObstacles in the base frame (or None).
            previous_command: the command applied last step (acceleration limits).
            current_velocity: executed base velocity (lag model and margin; default previous).
            fallback_nominal: what the one-step filter filters if the plan is not used
                (default ``nominal``).
        """
        t0 = time.perf_counter()
        u_nom = checked_vector(nominal, "nominal", 3)
        u_prev = np.zeros(3) if previous_command is None else checked_vector(previous_command, "previous_command", 3)
        w0 = u_prev if current_velocity is None else checked_vector(current_velocity, "current_velocity", 3)
        u_fb = u_nom if fallback_nominal is None else checked_vector(fallback_nominal, "fallback_nominal", 3)
        if obstacles is not None and not isinstance(obstacles, PrimitiveObstacles):
            raise ValueError(f"obstacles: expected PrimitiveObstacles (the horizon model uses exact primitives), "
                             f"got {type(obstacles).__name__}")
        self.geometry.update(q, jacobians=False)
        reason, plan = "", None
        try:
            plan = self._solve(u_nom, obstacles, u_prev, w0, t0)
        except _Failed as failed:
            reason = str(failed)
        except Exception as exc:  # never raise in the control loop: the one-step filter takes over
            reason = f"error: {type(exc).__name__}: {exc}"
        if plan is not None:
            self._plan = plan.commands.reshape(-1).copy()  # the next warm start, used now or not
            try:
                self._check_time(t0, "plan")
            except _Late as late:
                reason, plan = str(late), None
        elif not reason.startswith("late"):
            self._plan = None  # a failed plan is no warm start; an unfinished one keeps the last
        mpc_ms = (time.perf_counter() - t0) * 1e3
        if plan is None:
            base = self.base_filter.filter(q, u_fb, obstacles, u_prev, w0)
            return PredictiveResult(base.command, True, reason, None, None, "fallback", float("nan"), 0, 0,
                                    float("nan"), base, mpc_ms, (time.perf_counter() - t0) * 1e3)
        base = self.base_filter.filter(q, plan.commands[0], obstacles, u_prev, w0)
        return PredictiveResult(base.command, False, "", plan.commands, plan.poses, plan.route, plan.min_barrier,
                                plan.iterations, plan.n_rows, plan.slack, base, mpc_ms,
                                (time.perf_counter() - t0) * 1e3)

    # ------------------------------------------------------------------ the plan
    def _solve(self, u_nom, obstacles, u_prev, w0, t0) -> _Plan:
        """The plan (raises _Failed when it cannot be used)."""
        c = self.config
        N, nodes = c.horizon, c.nodes
        U_nom, ref, tangents, v_ref = self._reference(u_nom, w0)
        b = np.concatenate([u_prev, np.zeros(3 * N - 3)])
        accel_ok = bool(np.all(np.abs(self.qp.difference @ U_nom - b) <= self._accel + 1e-9))
        bounds = self._near_obstacles(obstacles)
        if bounds is None:
            self._route = None
            return _Plan(U_nom.reshape(N, 3), ref, "free", float("inf"), 0, 0, 0.0)
        start = horizon_distances(self.geometry, bounds, np.zeros((1, 3)), c.detection_range)
        at_ref = horizon_distances(self.geometry, bounds, ref[nodes - 1], c.detection_range, c.pairs_per_obstacle)
        at_ref = at_ref._replace(node=nodes[at_ref.node] - 1)
        required = self._required(at_ref, start)
        if accel_ok and np.all(at_ref.distance >= required):
            # minimal intervention: the command itself keeps every barrier over the horizon
            self._route = None
            h = at_ref.distance - c.d_min
            return _Plan(U_nom.reshape(N, 3), ref, "follow", float(h.min()) if len(h) else float("inf"), 0, 0, 0.0)
        route, previous_route = "follow", self._route
        node_min = np.full(N, np.inf)
        np.minimum.at(node_min, at_ref.node, at_ref.distance)
        blocked = node_min < c.d_min + c.route_margin
        if c.route and np.hypot(u_nom[0], u_nom[1]) > 0.05 and np.any(blocked):
            self._check_time(t0, "route")
            if self._route is not None and self._route_wait > 0:
                self._route_wait -= 1  # a search found nothing clear a moment ago: keep the route
                chosen = None
            else:
                chosen = self._choose_route(bounds, ref, tangents, blocked)
                self._route_wait = c.route_retry if chosen is None else 0
            if chosen is not None:
                self._route, route = chosen, chosen.name
            elif self._route is not None:  # nothing clear now: keep going the way chosen before
                route = f"{self._route.name} (blocked)"
            else:
                route = "blocked"
            if self._route is not None:
                ref = self._apply_route(self._route, ref, tangents, int(np.flatnonzero(blocked)[0]))
        else:
            self._route = None
        turned = (self._route is None) != (previous_route is None) or (
            self._route is not None and self._route.heading != previous_route.heading)
        U = self._initial_guess(U_nom, ref, u_prev, turned)
        iterations, n_rows, min_barrier, max_slack = 0, 0, float("inf"), 0.0
        poses = None
        for it in range(c.sqp_iterations):
            self._check_time(t0, f"SQP iteration {it}")
            poses, JP, r, Jr = self.model.linearise(U, ref, tangents, v_ref, w0, u_prev)
            pairs = horizon_distances(self.geometry, bounds, poses[nodes - 1], c.detection_range,
                                      c.pairs_per_obstacle)
            pairs = pairs._replace(node=nodes[pairs.node] - 1)
            req = self._required(pairs, start)
            pairs, req, slot = self._slots(pairs, req)
            rows = np.einsum("pi,pij->pj", pairs.gradient, JP.reshape(N, 3, 3 * N)[pairs.node])
            DU = self.qp.difference @ U - b
            dU, slack, status = self.qp.solve(
                Jr.T @ Jr + 1e-6 * np.eye(3 * N), Jr.T @ r, -self._accel - DU, self._accel - DU,
                np.maximum(-self._vmax - U, -c.trust_region), np.minimum(self._vmax - U, c.trust_region),
                rows, req - pairs.distance, slot)
            if dU is None:
                raise _Failed(f"qp: {status} (SQP iteration {it}, {pairs.size} barrier rows)")
            U = U + dU
            poses = poses + (JP @ dU).reshape(N, 3)  # first-order prediction at the new iterate
            iterations, n_rows, max_slack = it + 1, pairs.size, float(slack.max(initial=0.0))
            min_barrier = float(np.min(pairs.distance + rows @ dU - c.d_min)) if pairs.size else float("inf")
            if np.max(np.abs(dU)) < 1e-4:
                break
        if poses is None:
            poses = self.model.rollout(U, w0)
        return _Plan(U.reshape(N, 3), poses, route, min_barrier, iterations, n_rows, max_slack)

    def _check_time(self, t0: float, stage: str) -> None:
        ms = (time.perf_counter() - t0) * 1e3
        if ms > self.config.budget_ms:
            raise _Late(f"late: {ms:.1f} ms > {self.config.budget_ms:.1f} ms budget ({stage})")

    def _reference(self, u_nom: np.ndarray, w0: np.ndarray):
        """The command held over the horizon: its translation fixed in the start frame (the
        way the operator wants to go) while the body turns at its turn rate. Returns the
        commands that do that, U_ref (3N,) (u_0 is the command itself), the poses they reach
        (N, 3) (same lag model, so U_ref tracks them exactly), the unit motion direction
        (N, 2) and the start-frame velocity and turn rate (N, 3)."""
        N = self.config.horizon
        th = np.arange(N) * u_nom[2] * self.config.step
        c, s = np.cos(th), np.sin(th)
        U = np.column_stack([c * u_nom[0] + s * u_nom[1], -s * u_nom[0] + c * u_nom[1], np.full(N, u_nom[2])])
        poses = self.model.rollout(U.reshape(-1), w0)
        v = np.tile(u_nom, (N, 1))
        speed = np.hypot(u_nom[0], u_nom[1])
        if speed > 1e-3:
            tangents = v[:, :2] / speed
        else:  # not translating: "along" is the heading
            tangents = np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
        return U.reshape(-1), poses, tangents, v

    def _near_obstacles(self, obstacles: PrimitiveObstacles | None) -> ObstacleBounds | None:
        """Bounds of the obstacles the horizon can come within range of (None if none): the
        base travels at most N dt |v_max| and the robot reaches its primitives' extent."""
        if obstacles is None or len(obstacles) == 0:
            return None
        c = self.config
        geo = self.geometry
        robot = float(np.max(np.hypot(geo.positions[:, 0], geo.positions[:, 1]) + geo.bounding_radii))
        reach = c.horizon * c.step * float(np.hypot(c.v_max[0], c.v_max[1])) + robot + c.detection_range
        gap = np.hypot(obstacles.positions[:, 0], obstacles.positions[:, 1]) - obstacles.bounding_radii
        idx = np.flatnonzero(gap <= reach)
        return ObstacleBounds(obstacles, idx) if len(idx) else None

    def _required(self, pairs: HorizonPairs, start: HorizonPairs) -> np.ndarray:
        """d_min, relaxed for pairs that start inside it: d_min - (d_min - d_0)^+ (1 - gamma)^k."""
        c = self.config
        req = np.full(pairs.size, c.d_min)
        inside = start.distance < c.d_min
        if pairs.size and np.any(inside):
            deficit = {(int(g), int(o)): c.d_min - d for g, o, d in
                       zip(start.geometry[inside], start.obstacle[inside], start.distance[inside])}
            decay = (1.0 - c.gamma) ** (pairs.node + 1.0)
            for i, key in enumerate(zip(pairs.geometry.tolist(), pairs.obstacle.tolist())):
                if key in deficit:
                    req[i] -= deficit[key] * decay[i]
        return req

    def _slots(self, pairs: HorizonPairs, req: np.ndarray):
        """At most ``rows_per_node`` rows per node (the nearest to their bound) and the QP slot
        of each: (pairs, required, slot)."""
        R = self.config.rows_per_node
        if not pairs.size:
            return pairs, req, np.zeros(0, dtype=np.int64)
        order = np.lexsort((pairs.distance - req, pairs.node))
        node = pairs.node[order]
        first = np.searchsorted(node, node, side="left")
        rank = np.arange(len(node)) - first
        keep = order[rank < R]
        pairs, req = pairs.take(keep), req[keep]
        slot = self._node_slot[pairs.node + 1] * R + (rank[rank < R])
        return pairs, req, slot

    def _initial_guess(self, U_nom: np.ndarray, ref: np.ndarray, u_prev: np.ndarray, route_changed: bool) -> np.ndarray:
        """The previous plan shifted by one control period; without one (or on a new route) the
        commands that track the route's reference (finite differences, lag ignored) or the
        command. Projected into the box and the acceleration limits, so the QP is feasible."""
        c = self.config
        if self._plan is not None and not route_changed:
            P = self._plan.reshape(-1, 3)
            f = min(1.0, c.control_dt / c.step)
            U = (1.0 - f) * P + f * np.vstack([P[1:], P[-1:]])
        elif self._route is not None:
            prev = np.vstack([np.zeros(3), ref[:-1]])
            dth = ref[:, 2] - prev[:, 2]
            mid = prev[:, 2] + 0.5 * dth
            dx, dy = ref[:, 0] - prev[:, 0], ref[:, 1] - prev[:, 1]
            cm, sm = np.cos(mid), np.sin(mid)
            U = np.column_stack([cm * dx + sm * dy, -sm * dx + cm * dy, dth]) / c.step
        else:
            U = U_nom.reshape(-1, 3).copy()
        U = np.clip(U, -self._vmax.reshape(-1, 3), self._vmax.reshape(-1, 3))
        accel = self._accel.reshape(-1, 3)
        prev = u_prev
        for k in range(len(U)):
            U[k] = np.clip(U[k], prev - accel[k], prev + accel[k])
            prev = U[k]
        return U.reshape(-1)

    # ------------------------------------------------------------------ routes
    def _route_candidates(self) -> list[_Route]:
        """Lateral offsets at the commanded heading, and turned headings with small offsets
        (a turned body fits a gap only near its centre)."""
        c = self.config
        out = [_Route(s * a, None) for a in c.lateral_offsets for s in (1.0, -1.0)]
        small = [0.0] + [s * a for a in c.heading_lateral_offsets for s in (1.0, -1.0)]
        for h in c.heading_offsets:
            out += [_Route(s, sign * h) for sign in (1.0, -1.0) for s in small]
        return out

    def _choose_route(self, bounds, ref, tangents, blocked: np.ndarray) -> _Route | None:
        """The cheapest route whose shifted reference is clear at (up to 3 of) the blocked
        nodes, None if none is. Cost: |lateral| + heading_cost x the turn from the reference
        heading. Hysteresis: a route with the previous route's heading is cheaper by
        ``route_hysteresis`` (a turned body does not flip to the other side), and the previous
        route itself only needs ``d_min - route_margin`` (no flicker at the clearance limit)."""
        c = self.config
        nodes = np.flatnonzero(blocked)
        sample = nodes[np.unique(np.linspace(0, len(nodes) - 1, min(3, len(nodes))).round().astype(int))]
        normals = np.column_stack([-tangents[sample, 1], tangents[sample, 0]])
        motion = np.arctan2(tangents[sample, 1], tangents[sample, 0])
        routes = self._routes
        lateral = np.array([r.lateral for r in routes])
        heading = np.array([np.nan if r.heading is None else r.heading for r in routes])
        turn = np.where(np.isnan(heading)[:, None], 0.0, _wrap(motion[None, :] + np.nan_to_num(heading)[:, None]
                                                             - ref[sample, 2][None, :]))  # (C, S)
        cost = np.abs(lateral) + c.heading_cost * np.mean(np.abs(turn), axis=1)
        clearance = np.full(len(routes), c.d_min + c.route_margin)
        if self._route is not None:
            same = np.array([r.heading == self._route.heading for r in routes])
            cost[same] -= c.route_hysteresis
            if self._route in routes:
                clearance[routes.index(self._route)] = c.d_min - c.route_margin
        order = np.argsort(cost, kind="stable")
        poses = np.repeat(ref[sample][None], len(routes), axis=0)
        poses[:, :, :2] += lateral[:, None, None] * normals[None]
        poses[:, :, 2] += turn
        best = first_clear(self.geometry, bounds, poses[order], clearance[order])
        return None if best is None else routes[int(order[best])]

    def _apply_route(self, r: _Route, ref, tangents, first: int) -> np.ndarray:
        """The reference shifted by route r, ramped in up to the first blocked node, with its
        progress along the motion held at the last clear node: go around first, then go on
        (the reference is re-made from the robot every step, so a lateral route keeps holding
        until the command's own line is clear and the route is dropped). A turned route lets
        go once the body (heading 0 in the start frame) is within ``heading_hold`` of the
        route's heading there; a body that turns inside an opening wedges itself."""
        N = self.config.horizon
        ramp = np.minimum(1.0, (np.arange(N) + 1.0) / (first + 1.0))
        normals = np.column_stack([-tangents[:, 1], tangents[:, 0]])
        out = ref.copy()
        out[:, :2] += (ramp * r.lateral)[:, None] * normals
        hold = True
        if r.heading is not None:
            turn = _wrap(np.arctan2(tangents[:, 1], tangents[:, 0]) + r.heading - ref[:, 2])
            out[:, 2] += ramp * turn
            hold = abs(float(_wrap(out[first, 2]))) > self.config.heading_hold
        if hold:
            limit = float(tangents[first] @ ref[first - 1, :2]) if first > 0 else 0.0
            excess = np.maximum(np.einsum("ki,ki->k", tangents[first:], ref[first:, :2]) - limit, 0.0)
            out[first:, :2] -= excess[:, None] * tangents[first:]
        return out


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
