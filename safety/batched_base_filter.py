"""The base velocity filter for many robots at once: N robots of one model in one compiled call.

Training a policy with the filter in the loop means thousands of environments per step; one
Python call per environment costs more than the filtering. :class:`BatchedBaseFilter` takes
every robot's configuration, command, point cloud and previous command as arrays and runs one
compiled (numba) loop over the robots. Each robot gets exactly what
:class:`~recal.safety.base_filter.BaseVelocityFilter` computes for it, from the same compiled
pieces: the joint chain (:mod:`~recal.safety.chain_kernel`), the cloud distances and clusters
(:mod:`~recal.safety.cloud_kernel`), the barrier rows with their SE(2) remainder and lag margin
(:mod:`~recal.safety.row_kernel`), the same bounds, the same order of retreats (acceleration
limits first, then the safest command with ``feasible=False``). Only the QP solver differs:
DAQP sits behind a Python call, so each robot's QP is solved by the exact dual active-set of
:mod:`~recal.safety.dense_qp` (agreeing with quadprog to rounding, with DAQP to its 1e-6
primal tolerance).

Held objects per robot: attach every box any robot may hold to the one geometry, and give each
robot the primitives it has (``primitive_mask``). The geometry moves rigidly with the base: a
single filter's ``relative_motion`` (a gait's legs) has no batched counterpart yet. Obstacles are
point clouds (the perceiving
robot's, or points sampled on a simulator's shapes); primitive obstacles go through Coal, one
Python call per pair, and stay with the single filter.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numba as nb
import numpy as np

from .barriers import discrete_gamma
from .base_filter import BaseFilterConfig, _se2_phi
from .chain_kernel import joint_poses
from .cloud_kernel import cloud_pairs, sort_cells
from .dense_qp import dense_qp
from .distances import CULL_CELL, _CULL_SLACK
from .geometry import BOX, MAX_VERTICES, ProtectedGeometry, place_primitives
from .obstacles import FAR_COORDINATE
from .qp import SAFEST_EPS, SAFEST_RHO
from .row_kernel import vertex_rows

#: active pairs kept per robot (the count says how many there were)
MAX_ACTIVE_PAIRS = 32
#: the QP solvers of the batch (see BatchedBaseFilter)
BATCH_SOLVERS = ("dense", "osqp")
#: [m] a stacked (OSQP) answer violating a row or bound of its robot by more is not used
ROW_TOLERANCE = 1e-6
#: OSQP's stopping tolerances: ADMM residuals of 1e-7 keep the polished or unpolished answers'
#: violations of the batch's rows (norms about dt = 0.02) well below ROW_TOLERANCE
OSQP_EPS = 1e-7
_BASE_MAP = np.zeros((0, MAX_VERTICES, 3, 3))  # vertex_rows: the base velocity map


@nb.njit(cache=True)
def _lag_margin(s, lag, decel):
    """barriers.lag_margin of one approach speed (decel <= 0: no deceleration limit)."""
    s = max(s, 0.0)
    if decel <= 0.0:
        return lag * s
    knee = decel * lag
    return lag * s if s <= knee else (s * s - knee * knee) / (2.0 * decel) + decel * lag * lag


@nb.njit(cache=True)
def _vertex_bounds(V, vertex_mask, dt, phi, phi_lin, v_b, w_max, lag, decel):
    """E, smax (G, 8) and the relevance band (G,) of BaseBarrierRows.vertex_bounds."""
    G = V.shape[0]
    E = np.empty((G, MAX_VERTICES))
    smax = np.empty((G, MAX_VERTICES))
    band = np.empty(G)
    for i in range(G):
        top = -np.inf
        for k in range(MAX_VERTICES):
            rxy = math.hypot(V[i, k, 0], V[i, k, 1])
            e = rxy * phi + v_b * dt * phi_lin
            s = dt * (v_b + w_max * rxy) + e
            E[i, k], smax[i, k] = e, s
            reach = s + e
            if lag > 0.0:
                reach = reach + _lag_margin(v_b + w_max * rxy, lag, decel)
            if not vertex_mask[i, k]:
                reach = 0.0
            top = max(top, reach)
        band[i] = top + 1e-6
    return E, smax, band


@nb.njit(cache=True)
def valid_cloud_points(points, count, point_mask, use_mask):
    """A robot's usable cloud rows, as PointCloudObstacles keeps them: (valid points (count, 3),
    their rows in ``points``, how many are valid, how many were dropped for NaN, inf or a
    coordinate beyond ``FAR_COORDINATE``); rows masked out by ``point_mask`` are neither."""
    valid = np.empty((count, 3))
    source = np.empty(count, dtype=np.int64)
    n_valid, n_ignored = 0, 0
    for j in range(count):
        if use_mask and not point_mask[j]:
            continue
        if abs(points[j, 0]) <= FAR_COORDINATE and abs(points[j, 1]) <= FAR_COORDINATE \
                and abs(points[j, 2]) <= FAR_COORDINATE:
            valid[n_valid] = points[j]
            source[n_valid] = j
            n_valid += 1
        else:
            n_ignored += 1
    return valid, source, n_valid, n_ignored


@nb.njit(cache=True)
def _robot_rows(q, u_nom, u_prev, has_prev, v_cur, points, count, point_mask, use_mask, primitive_mask,
                parent, placement, kind, axis, q_index, scaling, offset, joints_used, slot, place_R, place_t,
                local_vertices, vertex_mask, radii, half_extents, is_box,
                dt, gamma, d_min, detection_range, vmax, a_step, has_accel, lag, decel, cell, cluster, cap,
                phi, phi_lin, v_b, w_max):
    """One robot's QP: rows, bounds, the clipped nominal and whether it passes, and what
    :func:`_robot_finish` needs (pairs and their cloud rows)."""
    # geometry at q (ProtectedGeometry.update)
    T_all = joint_poses(q, parent, placement, kind, axis, q_index, scaling, offset)
    T = np.empty((joints_used.shape[0], 4, 4))
    for j in range(joints_used.shape[0]):
        T[j] = T_all[joints_used[j]]
    R, t, V = place_primitives(T, slot, place_R, place_t, local_vertices)
    E, smax, band = _vertex_bounds(V, vertex_mask, dt, phi, phi_lin, v_b, w_max, lag, decel)
    valid, source, n_valid, n_ignored = valid_cloud_points(points, count, point_mask, use_mask)
    # pairs in range (distances.cloud_distances)
    primitives = np.flatnonzero(primitive_mask)
    if n_valid > 0:
        order, sorted_points, start, centre, cell_radius = sort_cells(valid[:n_valid], cell)
        g, pos, dist, robot, normal, core, tau = cloud_pairs(
            sorted_points, start, centre, cell_radius, primitives, R, t, half_extents, radii, is_box, band,
            detection_range, _CULL_SLACK, cluster, cap)
    else:
        order = np.zeros(0, dtype=np.int64)
        g, pos = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        dist, tau = np.zeros(0), np.zeros(0)
        robot, normal, core = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
    n_pairs = g.shape[0]
    # barrier rows (BaseBarrierRows.compute_qp_inequalities)
    margin = np.zeros(1)
    if lag > 0.0 and n_pairs > 0:
        margin = np.empty(n_pairs)
        for p in range(n_pairs):  # as BaseBarrierRows: v + omega z x p against the normal
            approach = -(normal[p, 0] * (v_cur[0] - v_cur[2] * core[p, 1])
                         + normal[p, 1] * (v_cur[1] + v_cur[2] * core[p, 0]))
            margin[p] = _lag_margin(approach, lag, decel)
    obstacle = np.full(n_pairs, -1, dtype=np.int64)
    offsets = tau if (cluster and n_pairs > 0) else np.zeros(1)
    Gm, hm, pair, row_points, vflat = vertex_rows(V, vertex_mask, g, obstacle, dist, normal, core, offsets, margin,
                                                  d_min, gamma, E, smax, _BASE_MAP, dt)
    # bounds: the velocity box, the acceleration limits inside it (base_filter._within_box)
    lb, ub = -vmax, vmax.copy()
    lb_a, ub_a = lb.copy(), ub.copy()
    accel = has_accel and has_prev
    if accel:
        for i in range(3):
            lo, hi = max(lb[i], u_prev[i] - a_step[i]), min(ub[i], u_prev[i] + a_step[i])
            lo, hi = min(lo, ub[i]), max(hi, lb[i])
            lb_a[i], ub_a[i] = min(lo, hi), max(lo, hi)
    u_clip = np.empty(3)
    for i in range(3):
        u_clip[i] = min(max(u_nom[i], lb_a[i]), ub_a[i])
    passes = _holds(Gm, hm, row_points, vflat, E, u_clip, dt)
    return Gm, hm, pair, lb, ub, lb_a, ub_a, accel, u_clip, passes, g, dist, source[order[pos]], n_ignored


@nb.njit(cache=True)
def _robot_solve(weights, u_nom, Gm, hm, lb, ub, lb_a, ub_a, accel):
    """(command, feasible, slack) of one robot's QP, retreating as BaseVelocityFilter.filter
    does: without the acceleration limits, then the safest command (qp.safest_command)."""
    x, status = dense_qp(weights, -weights * u_nom, Gm, hm, lb_a, ub_a)
    if status != 1 and accel:
        x, status = dense_qp(weights, -weights * u_nom, Gm, hm, lb, ub)
    if status == 1:
        return x, True, 0.0
    m = hm.shape[0]
    d4 = np.empty(4)
    d4[:3] = SAFEST_EPS * weights
    d4[3] = SAFEST_RHO
    A4 = np.empty((m, 4))
    A4[:, :3] = Gm
    A4[:, 3] = -1.0
    lb4, ub4 = np.empty(4), np.empty(4)
    lb4[:3], ub4[:3] = lb, ub
    lb4[3], ub4[3] = 0.0, 1e3
    x4, status = dense_qp(d4, np.zeros(4), A4, hm, lb4, ub4)
    if status == 1:
        return x4[:3].copy(), False, x4[3]
    slack = 0.0
    for j in range(m):
        slack = max(slack, -hm[j])
    return np.zeros(3), False, slack


@nb.njit(cache=True)
def _robot_finish(u, slack, Gm, hm, pair, g, dist, point_row, d_min, active_geometry, active_point):
    """The command made finite, the smallest barrier, and the binding (primitive, cloud row)
    pairs at u (barriers.binding_pairs), each once; returns (u, min barrier, active count)."""
    for i in range(3):
        if not np.isfinite(u[i]):
            u[i] = 0.0
    n_pairs = g.shape[0]
    low = np.inf
    for p in range(n_pairs):
        low = min(low, dist[p])
    binding = np.zeros(n_pairs, dtype=np.bool_)
    for j in range(hm.shape[0]):
        Gu = Gm[j, 0] * u[0] + Gm[j, 1] * u[1] + Gm[j, 2] * u[2]
        if Gu >= hm[j] + slack - 1e-7 * (1.0 + abs(hm[j])):
            binding[pair[j]] = True
    n_active = 0
    for p in range(n_pairs):
        if not binding[p]:
            continue
        seen = False
        for a in range(min(n_active, MAX_ACTIVE_PAIRS)):
            if active_geometry[a] == g[p] and active_point[a] == point_row[p]:
                seen = True
                break
        if seen:
            continue
        if n_active < MAX_ACTIVE_PAIRS:
            active_geometry[n_active], active_point[n_active] = g[p], point_row[p]
        n_active += 1
    return u, low - d_min, n_active


@nb.njit(cache=True)
def _holds(Gm, hm, row_points, vflat, E, u, dt):
    """BaseBarrierRows.hold_at: every row met, with the remainder bound of u itself."""
    m = hm.shape[0]
    if m == 0:
        return True
    Gu = np.empty(m)
    plain = True
    for j in range(m):
        Gu[j] = Gm[j, 0] * u[0] + Gm[j, 1] * u[1] + Gm[j, 2] * u[2]
        if not Gu[j] <= hm[j]:
            plain = False
    if plain:
        return True
    theta = abs(u[2]) * dt
    phi_u = math.expm1(theta) - theta
    phi_lin_u = phi_u / theta if theta > 0.0 else 0.0
    speed = math.hypot(u[0], u[1])
    for j in range(m):
        e_u = math.hypot(row_points[j, 0], row_points[j, 1]) * phi_u + speed * dt * phi_lin_u
        v = vflat[j]
        if not Gu[j] <= hm[j] + E[v // MAX_VERTICES, v % MAX_VERTICES] - e_u:
            return False
    return True


@nb.njit(cache=True)
def _store(r, u, feasible, slack, Gm, hm, pair, g, dist, point_row, ignored, d_min, out_u, out_feasible, out_slack,
           out_barrier, out_rows, out_ignored, out_active, active_geometry, active_point):
    """Robot r's outputs: its command finished by :func:`_robot_finish` and its counts."""
    u, barrier, active = _robot_finish(u, slack, Gm, hm, pair, g, dist, point_row, d_min, active_geometry[r],
                                       active_point[r])
    out_u[r] = u
    out_feasible[r], out_slack[r], out_barrier[r] = feasible, slack, barrier
    out_rows[r], out_ignored[r], out_active[r] = hm.shape[0], ignored, active


@nb.njit(cache=True)
def _filter_robot(r, q, u_nom, u_prev, has_prev, v_cur, points, counts, point_mask, use_mask, primitive_mask, tables,
                  config, out_u, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active,
                  active_geometry, active_point):
    """Robot r of the batch, start to end: rows, QP (with its retreats), outputs."""
    (dt, gamma, d_min, detection_range, vmax, a_step, has_accel, weights, lag, decel, cell, cluster, cap, phi, phi_lin,
     v_b, w_max) = config
    Gm, hm, pair, lb, ub, lb_a, ub_a, accel, u, passes, g, dist, point_row, ignored = _robot_rows(
        q[r], u_nom[r], u_prev[r], has_prev[r], v_cur[r], points[r], counts[r], point_mask[r], use_mask,
        primitive_mask[r], *tables, dt, gamma, d_min, detection_range, vmax, a_step, has_accel, lag, decel, cell,
        cluster, cap, phi, phi_lin, v_b, w_max)
    feasible, slack = True, 0.0
    if not passes:
        u, feasible, slack = _robot_solve(weights, u_nom[r], Gm, hm, lb, ub, lb_a, ub_a, accel)
    _store(r, u, feasible, slack, Gm, hm, pair, g, dist, point_row, ignored, d_min, out_u, out_feasible, out_slack,
           out_barrier, out_rows, out_ignored, out_active, active_geometry, active_point)


# Two functions, not one compiled twice: numba's on-disk cache is keyed by the function, so a
# serial and a parallel compilation of the same function would load each other's machine code.
@nb.njit(cache=True)
def _batch_serial(q, u_nom, u_prev, has_prev, v_cur, points, counts, point_mask, use_mask, primitive_mask, tables,
                  config, out_u, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active,
                  active_geometry, active_point):
    """Every robot of the batch on this thread."""
    for r in range(q.shape[0]):
        _filter_robot(r, q, u_nom, u_prev, has_prev, v_cur, points, counts, point_mask, use_mask, primitive_mask, tables,
                      config, out_u, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active,
                      active_geometry, active_point)


@nb.njit(cache=True, parallel=True)
def _batch_parallel(q, u_nom, u_prev, has_prev, v_cur, points, counts, point_mask, use_mask, primitive_mask, tables,
                    config, out_u, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active,
                    active_geometry, active_point):
    """Every robot of the batch, spread over numba's threads (a parallel region takes arrays
    and scalars, not tuples of them: the tables and the configuration are unpacked here)."""
    t0, t1, t2, t3, t4, t5, t6, t7, t8, t9, t10, t11, t12, t13, t14, t15 = tables
    c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13, c14, c15, c16 = config
    for r in nb.prange(q.shape[0]):
        _filter_robot(r, q, u_nom, u_prev, has_prev, v_cur, points, counts, point_mask, use_mask, primitive_mask,
                      (t0, t1, t2, t3, t4, t5, t6, t7, t8, t9, t10, t11, t12, t13, t14, t15),
                      (c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13, c14, c15, c16),
                      out_u, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active, active_geometry,
                      active_point)


class StackedAnswer(NamedTuple):
    """OSQP's answer to a stack of robot QPs: one command per QP (None where not usable)."""

    commands: list  # (3,) arrays or None
    reasons: list  # "" where used, else why not
    status: str
    iterations: int
    solve_ms: float  # setup and solve


def solve_stacked(problems, weights: np.ndarray, u_nominal: np.ndarray, max_solves: int = 4) -> StackedAnswer:
    """Robot QPs ``min 1/2 (u - u_nom)^T W (u - u_nom)`` s.t. ``G u <= h``, ``lb <= u <= ub``
    (``problems``: (G, h, lb, ub) per robot; ``u_nominal`` (k, 3)) as one block-diagonal sparse
    QP for OSQP: P = diag(W, ..., W), A = [blockdiag(G_1, ..., G_k); I]. Its sparsity changes
    with the rows every step, so OSQP is set up (and factorises) per call.

    One infeasible robot makes the whole stack infeasible; OSQP's certificate of primal
    infeasibility is nonzero only on rows of infeasible blocks, so those robots are taken out
    (reason kept) and the rest solved again, at most ``max_solves`` times. A robot's answer is
    kept only if it meets its rows and bounds to ``ROW_TOLERANCE``."""
    import osqp
    import scipy.sparse as sparse

    k = len(problems)
    commands, reasons = [None] * k, ["osqp: not solved"] * k
    t0 = time.perf_counter()
    left, status, iterations = list(range(k)), "", 0
    for _ in range(max_solves):
        if not left:
            break
        probs = [problems[i] for i in left]
        n_rows = [len(p[1]) for p in probs]
        P = sparse.diags(np.tile(weights, len(left))).tocsc()
        q = -(np.asarray(u_nominal, float)[left] * weights).reshape(-1)
        A = sparse.vstack([sparse.block_diag([p[0] for p in probs], format="csc"), sparse.eye(3 * len(left))]).tocsc()
        lower = np.concatenate([np.full(sum(n_rows), -1e30)] + [p[2] for p in probs])
        upper = np.concatenate([p[1] for p in probs] + [p[3] for p in probs])
        solver = osqp.OSQP()
        solver.setup(P=P, q=q, A=A, l=lower, u=upper, eps_abs=OSQP_EPS, eps_rel=OSQP_EPS, max_iter=4000,
                     polishing=True, verbose=False)
        result = solver.solve(raise_error=False)
        status, iterations = str(result.info.status), iterations + int(result.info.iter)
        if status == "primal infeasible":
            cert = np.abs(np.asarray(result.prim_inf_cert, float))
            block = np.concatenate([np.repeat(np.arange(len(left)), n_rows), np.repeat(np.arange(len(left)), 3)])
            bad = np.unique(block[cert > 1e-9 * max(cert.max(), 1e-300)])
            for b in bad.tolist():
                reasons[left[b]] = "osqp: primal infeasible (its block carries the certificate)"
            left = [i for j, i in enumerate(left) if j not in set(bad.tolist())]
            continue
        if status != "solved":
            for i in left:
                reasons[i] = f"osqp: {status}"
            break
        for i, u in zip(left, np.asarray(result.x, float).reshape(-1, 3)):
            G, h, lb, ub = problems[i]
            worst = max(float(np.max(G @ u - h, initial=0.0)), float(np.max(lb - u)), float(np.max(u - ub)))
            if worst <= ROW_TOLERANCE:
                commands[i], reasons[i] = u.copy(), ""
            else:
                reasons[i] = f"osqp: a row violated by {worst:.1e} m"
        break
    return StackedAnswer(commands, reasons, status, iterations, (time.perf_counter() - t0) * 1e3)


def _batch_stacked(q, u_nom, u_prev, has_prev, v_cur, points, counts, point_mask, use_mask, primitive_mask, tables,
                   config, out_u, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active,
                   active_geometry, active_point):
    """:func:`_batch` with the QPs stacked for OSQP: the compiled pieces robot by robot (a
    Python loop: this path is for comparing solvers, the compiled loop is the fast one)."""
    (dt, gamma, d_min, detection_range, vmax, a_step, has_accel, weights, lag, decel, cell, cluster, cap, phi, phi_lin,
     v_b, w_max) = config
    rows = []
    for r in range(q.shape[0]):
        rows.append(_robot_rows(
            q[r], u_nom[r], u_prev[r], has_prev[r], v_cur[r], points[r], counts[r], point_mask[r], use_mask,
            primitive_mask[r], *tables, dt, gamma, d_min, detection_range, vmax, a_step, has_accel, lag, decel, cell,
            cluster, cap, phi, phi_lin, v_b, w_max))
    need = [r for r in range(q.shape[0]) if not rows[r][9]]
    answer = solve_stacked([(rows[r][0], rows[r][1], rows[r][5], rows[r][6]) for r in need], weights, u_nom[need]) \
        if need else None
    fallbacks = []
    stacked = {} if answer is None else dict(zip(need, zip(answer.commands, answer.reasons)))
    for r in range(q.shape[0]):
        Gm, hm, pair, lb, ub, lb_a, ub_a, accel, u, passes, g, dist, point_row, ignored = rows[r]
        feasible, slack = True, 0.0
        if not passes:
            u, reason = stacked[r]
            if u is None:
                fallbacks.append((r, reason))
                u, feasible, slack = _robot_solve(weights, u_nom[r], Gm, hm, lb, ub, lb_a, ub_a, accel)
        _store(r, u, feasible, slack, Gm, hm, pair, g, dist, point_row, ignored, d_min, out_u, out_feasible, out_slack,
               out_barrier, out_rows, out_ignored, out_active, active_geometry, active_point)
    return (0.0 if answer is None else answer.solve_ms), tuple(fallbacks)


@dataclass(frozen=True)
class BatchedFilterResult:
    """What :meth:`BatchedBaseFilter.filter` returns, one row per robot (see
    :class:`~recal.safety.result.FilterResult` for the meaning of each field).

    ``command`` is a torch tensor (the nominal's dtype and device) when the nominal was one.
    ``n_active`` counts each robot's binding (primitive, cloud point) pairs; the first
    ``MAX_ACTIVE_PAIRS`` are in ``active_geometry`` / ``active_point`` (primitive index, row of
    that robot's cloud), named by :meth:`active_pairs`."""

    command: object  # (N, 3) [m/s, m/s, rad/s]
    feasible: np.ndarray  # (N,) bool
    slack: np.ndarray  # (N,) [m]
    min_barrier: np.ndarray  # (N,) [m], inf without pairs
    n_rows: np.ndarray  # (N,)
    n_ignored_points: np.ndarray  # (N,)
    n_active: np.ndarray  # (N,)
    active_geometry: np.ndarray  # (N, MAX_ACTIVE_PAIRS)
    active_point: np.ndarray  # (N, MAX_ACTIVE_PAIRS)
    names: tuple  # the primitives' names
    total_ms: float
    qp_ms: float = 0.0  # the stacked solve (solver "osqp"); 0 for "dense" (inside the loop)
    qp_fallbacks: tuple = ()  # (robot, reason) whose stacked answer was not used

    def __len__(self) -> int:
        return len(self.feasible)

    def active_pairs(self, robot: int, cloud_name: str = "cloud") -> list[tuple[str, str]]:
        """(primitive name, ``cloud[<row>]``) of the rows binding for ``robot``, as the single
        filter's ``FilterResult.active_pairs`` names them."""
        k = min(int(self.n_active[robot]), MAX_ACTIVE_PAIRS)
        return [(self.names[g], f"{cloud_name}[{p}]")
                for g, p in zip(self.active_geometry[robot, :k].tolist(), self.active_point[robot, :k].tolist())]


def _array(x, name: str, shape: tuple, dtype=float) -> np.ndarray:
    """``x`` (numpy or torch) as a C-contiguous array of ``shape`` (None: any size there)."""
    if hasattr(x, "detach"):  # a torch tensor, on any device
        x = x.detach().cpu().numpy()
    a = np.ascontiguousarray(x, dtype=dtype)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = ", ".join("N" if s is None else str(s) for s in shape)
        raise ValueError(f"{name}: expected shape ({want}), got {a.shape}")
    return a


def batch_clouds(points, counts, mask, n: int):
    """The batch's clouds as the compiled loops take them: (points (N, P, 3) padded with zeros,
    real rows per robot (N,), the point mask (N, P) or a (N, 1) stand-in, whether it is used).
    ``points`` is (N, P, 3) or a list of N (P_i, 3) arrays; ``counts`` and ``mask`` as in
    :meth:`BatchedBaseFilter.filter`."""
    if isinstance(points, (list, tuple)):
        clouds = [_array(p, f"points[{i}]", (None, 3)) for i, p in enumerate(points)]
        if len(clouds) != n:
            raise ValueError(f"points: expected {n} clouds (one per robot), got {len(clouds)}")
        size = max((len(p) for p in clouds), default=0)
        pts = np.zeros((n, size, 3))
        for i, p in enumerate(clouds):
            pts[i, :len(p)] = p
        n_rows = np.array([len(p) for p in clouds], dtype=np.int64)
    else:
        pts = _array(points, "points", (n, None, 3))
        n_rows = np.full(n, pts.shape[1], dtype=np.int64)
    if counts is not None:
        given = _array(counts, "counts", (n,), dtype=np.int64)
        if ((given < 0) | (given > n_rows)).any():
            raise ValueError(f"counts: each must lie in [0, {pts.shape[1]}] (the rows of points)")
        n_rows = given
    use_mask = mask is not None
    point_mask = _array(mask, "mask", (n, pts.shape[1]), dtype=bool) if use_mask else np.ones((n, 1), dtype=bool)
    return pts, n_rows, point_mask, use_mask


def optional_rows(x, name: str, n: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-robot rows that a robot may not have yet (a previous command or step): (values (n,
    width), zero where absent; whether each robot has its row). None: no robot has one; a row
    of NaN: that robot has none. ValueError names ``name`` for a row partly NaN or infinite."""
    if x is None:
        return np.zeros((n, width)), np.zeros(n, dtype=bool)
    values = _array(x, name, (n, width))
    has = np.isfinite(values).all(axis=1)
    if (np.isnan(values).any(axis=1) & ~np.isnan(values).all(axis=1)).any() or np.isinf(values).any():
        raise ValueError(f"{name}: a row is finite or all NaN (none for that robot)")
    return np.where(has[:, None], values, 0.0), has


def run_batch(serial, parallel, args: tuple, threads: int) -> None:
    """``serial(*args)`` on this thread, or ``parallel(*args)`` on ``threads`` of numba's pool
    (its thread count restored afterwards)."""
    if threads <= 1:
        serial(*args)
        return
    before = nb.get_num_threads()
    nb.set_num_threads(min(int(threads), nb.config.NUMBA_NUM_THREADS))
    try:
        parallel(*args)
    finally:
        nb.set_num_threads(before)


class BatchedBaseFilter:
    """:class:`~recal.safety.base_filter.BaseVelocityFilter` for N robots of one model per call.

    Args:
        geometry: the protected primitives of the model (every held box any robot may carry
            attached; ``primitive_mask`` says which each robot has). Its model must be a tree
            of revolute and prismatic joints (:class:`~recal.safety.chain_kernel.JointChain`).
        config: :class:`~recal.safety.base_filter.BaseFilterConfig` (its ``solver`` is not
            used: see ``solver``).
        solver: ``"dense"`` (default): each robot's QP by :func:`~recal.safety.dense_qp.dense_qp`
            inside the compiled loop; ``"osqp"``: the QPs of every robot whose nominal does not
            pass stacked into one block-diagonal sparse QP for OSQP (:func:`solve_stacked`),
            each robot's answer used only if it violates none of its rows or bounds by more
            than ``ROW_TOLERANCE``, else (and for every robot when OSQP does not solve the stack)
            solved densely, the reason kept in ``qp_fallbacks``.
    """

    def __init__(self, geometry: ProtectedGeometry, config: BaseFilterConfig | None = None,
                 solver: str = "dense") -> None:
        if solver not in BATCH_SOLVERS:
            raise ValueError(f"solver: expected one of {BATCH_SOLVERS}, got {solver!r}")
        if geometry.chain is None:
            raise ValueError("geometry: the batched filter needs a model of revolute and prismatic joints "
                             "(JointChain.from_model returned None for this one)")
        self.geometry = geometry
        self.config = config or BaseFilterConfig()
        if self.config.safest_turn is not None:
            raise ValueError("config.safest_turn: the batched filter's safest command takes the whole velocity box "
                             "(None)")
        self.solver = solver
        self._tables_revision = None

    def _tables(self) -> tuple:
        """The geometry as flat tables (rebuilt after an attach or detach)."""
        geo = self.geometry
        if self._tables_revision != geo.revision:
            ch = geo.chain
            c = np.ascontiguousarray
            self._tables_cache = (
                ch.parent, ch.placement, ch.kind, ch.axis, ch.q_index, ch.scaling, ch.offset,
                c(geo.joints_used, dtype=np.int64), c(geo.geometry_joint_slot, dtype=np.int64), c(geo._place_R),
                c(geo._place_t), c(geo.local_vertices), c(geo.vertex_mask), c(geo.radii, dtype=float),
                c(geo.local_half_extents), c(geo.kinds == BOX))
            self._tables_revision = geo.revision
        return self._tables_cache

    def _config_tuple(self) -> tuple:
        c = self.config
        vmax = np.asarray(c.v_max, float)
        phi, phi_lin = _se2_phi(vmax[2] * c.dt)
        a_step = np.zeros(3) if c.a_max is None else np.asarray(c.a_max, float) * c.dt
        return (float(c.dt), float(discrete_gamma(c.alpha, c.dt)), float(c.d_min), float(c.detection_range), vmax,
                a_step, c.a_max is not None, np.asarray(c.weights, float), float(c.tracking_lag),
                -1.0 if c.tracking_accel is None else float(c.tracking_accel),
                float(c.cluster_size or CULL_CELL), c.cluster_size is not None, int(c.max_points_per_geometry or 0),
                phi, phi_lin, float(np.hypot(vmax[0], vmax[1])), float(vmax[2]))

    def filter(self, q, nominal, points, counts=None, mask=None, previous_command=None, current_velocity=None,
               primitive_mask=None, threads: int = 1) -> BatchedFilterResult:
        """Filter N base commands.

        Args:
            q: (N, nq) configurations of the geometry's model.
            nominal: (N, 3) commands (v_x, v_y, omega) [m/s, m/s, rad/s] (numpy or torch).
            points: (N, P, 3) point clouds in each robot's base frame [m], or a list of N
                (P_i, 3) arrays (padded here). Rows with NaN, inf or a coordinate beyond 1e6 m
                are dropped and counted, as by PointCloudObstacles.
            counts: (N,) rows of ``points`` that are real for each robot (default all).
            mask: (N, P) bool, the rows to use (a PointCloudObstacles mask per robot).
            previous_command: (N, 3) last filtered commands, for the acceleration limits; a
                row of NaN means none for that robot (its first step).
            current_velocity: (N, 3) executed base velocities (the lag margin's; default the
                previous command, or zero).
            primitive_mask: (N, G) bool, the primitives each robot has (default all).
            threads: compiled threads over the robots (1: this thread only).
        """
        t0 = time.perf_counter()
        geo = self.geometry
        is_torch = hasattr(nominal, "detach")
        u_nom = _array(nominal, "nominal", (None, 3))
        n = len(u_nom)
        qs = _array(q, "q", (n, geo.model.nq))
        pts, n_rows, point_mask, use_mask = batch_clouds(points, counts, mask, n)
        u_prev, has_prev = optional_rows(previous_command, "previous_command", n, 3)
        if current_velocity is None:
            v_cur = u_prev.copy()
        else:
            v_cur = _array(current_velocity, "current_velocity", (n, 3))
        for name, a in (("q", qs), ("nominal", u_nom), ("current_velocity", v_cur)):
            bad = ~np.isfinite(a).all(axis=1)
            if bad.any():
                raise ValueError(f"{name}: NaN or infinite values for robots {np.flatnonzero(bad)[:8].tolist()}")
        prims = np.ones((n, geo.size), dtype=bool) if primitive_mask is None else \
            _array(primitive_mask, "primitive_mask", (n, geo.size), dtype=bool)
        out_u = np.empty((n, 3))
        out_feasible = np.empty(n, dtype=bool)
        out_slack, out_barrier = np.empty(n), np.empty(n)
        out_rows, out_ignored, out_active = (np.empty(n, dtype=np.int64) for _ in range(3))
        active_geometry = np.full((n, MAX_ACTIVE_PAIRS), -1, dtype=np.int64)
        active_point = np.full((n, MAX_ACTIVE_PAIRS), -1, dtype=np.int64)
        args = (qs, u_nom, u_prev, has_prev, v_cur, pts, n_rows, point_mask, use_mask, prims, self._tables(),
                self._config_tuple(), out_u, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active,
                active_geometry, active_point)
        qp_ms, fallbacks = 0.0, ()
        if self.solver == "osqp":
            qp_ms, fallbacks = _batch_stacked(*args)
        else:
            run_batch(_batch_serial, _batch_parallel, args, threads)
        command = out_u
        if is_torch:
            import torch

            command = torch.as_tensor(out_u, dtype=nominal.dtype, device=nominal.device)
        return BatchedFilterResult(command, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_active,
                                   active_geometry, active_point, tuple(geo.names), (time.perf_counter() - t0) * 1e3,
                                   qp_ms, fallbacks)
