"""The end-effector filter for many robots at once: N arms of one model in one compiled call.

:class:`BatchedEndEffectorFilter` takes every robot's configuration, hand targets, point cloud
and previous step as arrays and runs one compiled (numba) loop over the robots. Each robot gets
what :class:`~recal.safety.ee_filter.EndEffectorFilter` computes for it, from the same compiled
pieces: the joint chain and its world Jacobian, the step box, vertex maps, motion bounds and
tracking cost (:func:`~recal.safety.row_kernel.arm_step_terms`), the cloud pairs
(:mod:`~recal.safety.cloud_kernel`), the rows tightened by the remainder bound of the grown
previous step, the safest command where no step meets every row, and the exact check that
halves a step until every pair meets its barrier condition at the exact forward kinematics.

What differs from the single filter, and why the results are still its:

* the QP is solved by the exact dual active set of :func:`~recal.safety.dense_qp.dense_qp_full`
  (DAQP sits behind a Python call): the single filter's answer with ``solver="quadprog"``
  (exact too) to rounding, DAQP's to its 1e-6 primal tolerance;
* every robot uses the full relevance band (the single filter's ``lazy_band=None``): the thin
  band is a way to fewer rows per call, which a batch gains little from;
* the previous step, which the single filter keeps, is an input (``previous_step``).

Held objects per robot: attach every box any robot may hold and give each robot the primitives
it has (``primitive_mask``). Obstacles are point clouds; primitive obstacles (Coal, one Python
call per pair) and self-collision rows stay with the single filter, as do chains with mimic
joints and arms with prismatic joints (no remainder bound).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numba as nb
import numpy as np

from .barriers import discrete_gamma
from .batched_base_filter import _array, batch_clouds, optional_rows, run_batch, valid_cloud_points
from .chain_kernel import REVOLUTE, ROOT, joint_poses
from .cloud_kernel import cloud_pairs, sort_cells
from .dense_qp import dense_qp, dense_qp_full
from .distances import CULL_CELL, _CULL_SLACK
from .ee_filter import EndEffectorFilter, EndEffectorFilterConfig
from .geometry import BOX, MAX_VERTICES, ProtectedGeometry, place_primitives
from .qp import SAFEST_EPS, SAFEST_RHO
from .row_kernel import arm_step_terms, barrier_levels, pairs_meeting_planes, rows_hold_with_remainder, tightened, \
    vertex_rows

_ZERO = np.zeros(1)  # vertex_rows: margin 0 for every pair


@nb.njit(cache=True)
def world_jacobian(T, kind, axis, v_index, nv):
    """(6, nv) world-frame joint-space Jacobian (rows: the velocity of the point at the base
    origin, then omega) of a chain of 1-dof joints at its joint poses T (J, 4, 4): a revolute
    joint's column is ``(o x a, a)``, a prismatic joint's ``(a, 0)``, a the world axis and o the
    joint's origin (Pinocchio's ``data.J``)."""
    J = np.zeros((6, nv))
    for j in range(T.shape[0]):
        if kind[j] == ROOT or v_index[j] < 0:
            continue
        a0 = T[j, 0, 0] * axis[j, 0] + T[j, 0, 1] * axis[j, 1] + T[j, 0, 2] * axis[j, 2]
        a1 = T[j, 1, 0] * axis[j, 0] + T[j, 1, 1] * axis[j, 1] + T[j, 1, 2] * axis[j, 2]
        a2 = T[j, 2, 0] * axis[j, 0] + T[j, 2, 1] * axis[j, 1] + T[j, 2, 2] * axis[j, 2]
        c = v_index[j]
        if kind[j] == REVOLUTE:
            o0, o1, o2 = T[j, 0, 3], T[j, 1, 3], T[j, 2, 3]
            J[0, c], J[1, c], J[2, c] = o1 * a2 - o2 * a1, o2 * a0 - o0 * a2, o0 * a1 - o1 * a0
            J[3, c], J[4, c], J[5, c] = a0, a1, a2
        else:
            J[0, c], J[1, c], J[2, c] = a0, a1, a2
    return J


@nb.njit(cache=True)
def _placed(q, chain, joints_used, slot, place_R, place_t, local_vertices, dz):
    """(every joint's pose, primitive rotations, positions, core vertices) at q, the vertices
    lifted by dz (a virtual height)."""
    parent, placement, kind, axis, q_index, scaling, offset = chain
    T_all = joint_poses(q, parent, placement, kind, axis, q_index, scaling, offset)
    T = np.empty((joints_used.shape[0], 4, 4))
    for j in range(joints_used.shape[0]):
        T[j] = T_all[joints_used[j]]
        T[j, 2, 3] += dz
    R, t, V = place_primitives(T, slot, place_R, place_t, local_vertices)
    return T_all, R, t, V


@nb.njit(cache=True)
def _arm_robot(r, q, z, z_nom, targets, last, has_last, points, count, point_mask, use_mask, protected, geometry, chain,
               arm, out_x, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_halvings):
    """Robot r of the batch, start to end (EndEffectorFilter.filter with the full band)."""
    (joints_used, slot, place_R, place_t, local_vertices, vertex_mask, radii, half_extents, is_box) = geometry
    (arm_q, height_q, use_height, virtual_height, columns, v_index, nv, moves, lever, no_cap, column_support,
     hand_joints, hand_points, hand_support, H0, posture, hand_weight, posture_weight, height_weight, v_step, q_lo,
     q_hi, growth, grow_on, remainder_valid, d_min, gamma, detection_range, cell, cluster, cap, backtracking) = arm
    n, nx = arm_q.shape[0], v_step.shape[0]
    n_geo = slot.shape[0]
    T_all, R, t, V = _placed(q, chain, joints_used, slot, place_R, place_t, local_vertices, 0.0)
    W = world_jacobian(T_all, chain[2], chain[3], v_index, nv)
    valid, _, n_valid, n_ignored = valid_cloud_points(points, count, point_mask, use_mask)
    has_cloud = n_valid > 0
    grow = has_cloud and grow_on and remainder_valid and has_last
    # step box, vertex maps, band, cost and the grown step's remainder (EndEffectorFilter._step_terms)
    out = (np.empty(nx), np.empty(nx), np.empty(nx), np.empty((n_geo, MAX_VERTICES, 3, nx)),
           np.empty((n_geo, MAX_VERTICES)), np.empty(n_geo), np.empty((nx, nx)), np.empty(nx), np.empty(n_geo))
    height_gradient = height_weight * (z - z_nom) if use_height else 0.0
    last_step = last if grow else np.zeros(0)
    arm_step_terms(out, -v_step, v_step, q_lo, q_hi, q, arm_q, z, use_height, moves, lever, no_cap, has_cloud, V,
                   protected, column_support, W, columns, virtual_height, T_all, hand_joints, hand_points,
                   hand_support, targets, hand_weight, H0, posture, posture_weight, height_gradient, last_step,
                   growth, 1e-3)
    lb, ub, _, A, smax, band, H, g, e_rows = out
    # pairs in range (distances.cloud_distances)
    if has_cloud:
        _, sorted_points, start, centre, cell_radius = sort_cells(valid[:n_valid], cell)
        pg, _, dist, _, normal, core, tau = cloud_pairs(
            sorted_points, start, centre, cell_radius, protected, R, t, half_extents, radii, is_box, band,
            detection_range, _CULL_SLACK, cluster, cap)
    else:
        pg, dist, tau = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)
        normal, core = np.zeros((0, 3)), np.zeros((0, 3))
    n_pairs = pg.shape[0]
    obstacle = np.full(n_pairs, -1, dtype=np.int64)
    offsets = tau if (cluster and n_pairs > 0) else np.zeros(n_pairs)
    if n_pairs > 0:  # barrier rows (ArmBarrierRows: the filter checks the remainder itself)
        row_offsets = offsets if cluster else _ZERO
        Gm, hm, pair, _, vflat = vertex_rows(V, vertex_mask, pg, obstacle, dist, normal, core, row_offsets, _ZERO,
                                             d_min, gamma, np.zeros((n_geo, MAX_VERTICES)), smax, A, 0.0)
    else:
        Gm, hm = np.zeros((0, nx)), np.zeros(0)
        pair, vflat = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    m = hm.shape[0]
    h_solved = hm
    if grow and m > 0:
        h_solved = tightened(hm, e_rows, pair, pg)
    # the QP, then the safest command where it has no solution (EndEffectorFilter._solve)
    x, status = dense_qp_full(H, g, Gm, h_solved, lb, ub)
    feasible, slack = status == 1, 0.0
    if not feasible:
        d = np.empty(nx + 1)
        d[:nx] = SAFEST_EPS
        d[nx] = SAFEST_RHO
        A1 = np.empty((m, nx + 1))
        A1[:, :nx] = Gm
        A1[:, nx] = -1.0
        lb1, ub1 = np.empty(nx + 1), np.empty(nx + 1)
        lb1[:nx], ub1[:nx] = lb, ub
        lb1[nx], ub1[nx] = 0.0, 1e3
        x1, status1 = dense_qp(d, np.zeros(nx + 1), A1, hm, lb1, ub1)
        if status1 == 1:
            x, slack = x1[:nx].copy(), x1[nx]
        else:
            x = np.zeros(nx)
            for j in range(m):
                slack = max(slack, -hm[j])
        for i in range(nx):
            if not np.isfinite(x[i]):
                x[i] = 0.0
    # the exact check: halve until every pair meets its condition (EndEffectorFilter._exact_step)
    halvings = 0
    if n_pairs > 0 and m > 0 and not (remainder_valid and rows_hold_with_remainder(Gm, hm, x, pair, pg, moves, lever)):
        h = dist - d_min
        need = (1.0 - gamma) * barrier_levels(pg, obstacle, h, n_geo)
        base = np.empty(n_pairs)
        for p in range(n_pairs):
            floor = min(need[p] - 1e-12, h[p] - offsets[p])
            base[p] = dist[p] - offsets[p] - d_min - floor
        for k in range(backtracking + 1):
            moving = False
            for i in range(nx):
                moving = moving or x[i] != 0.0
            if not moving:
                break
            q_next = q.copy()
            for i in range(n):
                q_next[arm_q[i]] += x[i]
            dz = 0.0
            if use_height:
                if height_q >= 0:
                    q_next[height_q] += x[n]
                else:
                    dz = x[n]
            V_next = _placed(q_next, chain, joints_used, slot, place_R, place_t, local_vertices, dz)[3]
            ok = pairs_meeting_planes(V_next.reshape(-1, 3), vflat, pair, normal, core, base)
            if ok.all():
                break
            x = 0.5 * x
            halvings += 1
            if k == backtracking:
                x = np.zeros(nx)
    low = np.inf
    for p in range(n_pairs):
        low = min(low, dist[p])
    out_x[r] = x
    out_feasible[r], out_slack[r], out_barrier[r] = feasible, slack, low - d_min
    out_rows[r], out_ignored[r], out_halvings[r] = m, n_ignored, halvings


# Two functions, not one compiled twice (see batched_base_filter: numba's cache is per function).
@nb.njit(cache=True)
def _batch_serial(q, z, z_nom, targets, last, has_last, points, counts, point_mask, use_mask, protected, n_protected,
                  geometry, chain, arm, out_x, out_feasible, out_slack, out_barrier, out_rows, out_ignored,
                  out_halvings):
    """Every robot of the batch on this thread."""
    for r in range(q.shape[0]):
        _arm_robot(r, q[r], z[r], z_nom[r], targets[r], last[r], has_last[r], points[r], counts[r], point_mask[r],
                   use_mask, protected[r, :n_protected[r]], geometry, chain, arm, out_x, out_feasible, out_slack,
                   out_barrier, out_rows, out_ignored, out_halvings)


@nb.njit(cache=True, parallel=True)
def _batch_parallel(q, z, z_nom, targets, last, has_last, points, counts, point_mask, use_mask, protected, n_protected,
                    geometry, chain, arm, out_x, out_feasible, out_slack, out_barrier, out_rows, out_ignored,
                    out_halvings):
    """Every robot of the batch over numba's threads (a parallel region takes arrays and
    scalars, not tuples: the tables are unpacked here)."""
    g0, g1, g2, g3, g4, g5, g6, g7, g8 = geometry
    c0, c1, c2, c3, c4, c5, c6 = chain
    (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15, a16, a17, a18, a19, a20, a21, a22, a23,
     a24, a25, a26, a27, a28, a29, a30, a31) = arm
    for r in nb.prange(q.shape[0]):
        _arm_robot(r, q[r], z[r], z_nom[r], targets[r], last[r], has_last[r], points[r], counts[r], point_mask[r],
                   use_mask, protected[r, :n_protected[r]], (g0, g1, g2, g3, g4, g5, g6, g7, g8),
                   (c0, c1, c2, c3, c4, c5, c6),
                   (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15, a16, a17, a18, a19, a20, a21,
                    a22, a23, a24, a25, a26, a27, a28, a29, a30, a31),
                   out_x, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_halvings)


@dataclass(frozen=True)
class BatchedArmResult:
    """What :meth:`BatchedEndEffectorFilter.filter` returns, one row per robot (see
    :class:`~recal.safety.result.EndEffectorResult`). ``command`` and ``arm_joint_targets`` are
    torch tensors (the targets' dtype and device) when the hand targets were one."""

    command: object  # (N, nx) the step x = (dq, dz) [rad, m]
    arm_joint_targets: object  # (N, n_arm) q_arm + dq [rad]
    height_target: np.ndarray | None  # (N,) z + dz [m] (None without a height)
    feasible: np.ndarray  # (N,) bool
    slack: np.ndarray  # (N,) [m]
    min_barrier: np.ndarray  # (N,) [m], inf without pairs
    n_rows: np.ndarray  # (N,)
    n_ignored_points: np.ndarray  # (N,)
    halvings: np.ndarray  # (N,) how often the exact check halved the step
    total_ms: float

    def __len__(self) -> int:
        return len(self.feasible)


class BatchedEndEffectorFilter:
    """:class:`~recal.safety.ee_filter.EndEffectorFilter` for N robots of one model per call.

    Takes the single filter's arguments (see there); ``config.lazy_band`` is not used (every
    robot solves with the full band) and ``config.solver`` neither (the compiled exact QP).
    ValueError names what the batched path does not cover: a model outside
    :class:`~recal.safety.chain_kernel.JointChain` or with mimic joints, a prismatic arm joint.
    """

    def __init__(self, geometry: ProtectedGeometry, arm_joint_names: list[str], hand_frame_names: list[str],
                 height_joint: str | None = None, config: EndEffectorFilterConfig | None = None,
                 protected_names: list[str] | None = None, posture: np.ndarray | None = None,
                 use_height: bool = True) -> None:
        config = replace(config or EndEffectorFilterConfig(), lazy_band=None)
        # the single filter derives the constants (protected set, levers, limits, hands) once
        self.single = EndEffectorFilter(geometry, arm_joint_names, hand_frame_names, height_joint, config,
                                        protected_names, posture, use_height)
        if geometry.chain is None:
            raise ValueError("geometry: the batched filter needs a tree of revolute and prismatic joints "
                             "(JointChain.from_model returned None for this one)")
        if not self.single._remainder_bound_valid:
            raise ValueError("arm_joint_names: the batched filter needs revolute arm joints and a height no arm "
                             "joint moves (the remainder bound)")
        self.geometry, self.config = geometry, config
        self._revision = None

    @property
    def nx(self) -> int:
        return self.single.nx

    def _tables(self) -> tuple:
        """(geometry, chain, arm) tables (rebuilt after an attach or detach)."""
        geo, flt = self.geometry, self.single
        if self._revision == geo.revision:
            return self._cache
        k = flt.constants()
        if k.column_support is None or k.hands.compiled is None:
            raise ValueError("hand_frame_names: the batched filter needs every hand and protected primitive's "
                             "Jacobian by masking (no mimic joints)")
        c, ch, model = self.config, geo.chain, geo.model
        a = np.ascontiguousarray
        geometry = (a(geo.joints_used, dtype=np.int64), a(geo.geometry_joint_slot, dtype=np.int64), a(geo._place_R),
                    a(geo._place_t), a(geo.local_vertices), a(geo.vertex_mask), a(geo.radii, dtype=float),
                    a(geo.local_half_extents), a(geo.kinds == BOX))
        tables = (ch.parent, ch.placement, ch.kind, ch.axis, ch.q_index, ch.scaling, ch.offset)
        v_index = np.array([model.joints[j].idx_v if j > 0 and model.joints[j].nv == 1 else -1
                            for j in range(len(ch.parent))], dtype=np.int64)
        self._check_jacobian(v_index)
        joints, local, support = k.hands.compiled
        lo, hi = k.position_limits.lower, k.position_limits.upper
        arm = (a(flt.arm_q, dtype=np.int64), -1 if flt.height_q is None else int(flt.height_q), flt.use_height,
               flt.use_height and flt.height_v is None, a(flt._columns, dtype=np.int64), v_index, int(model.nv),
               a(k.moves), a(k.lever), a(k.no_cap), a(k.column_support), a(joints, dtype=np.int64), a(local),
               a(support), a(k.hessian), a(flt.posture, dtype=float), float(c.hand_weight), float(c.posture_weight),
               float(c.height_weight), a(k.velocity_limits.bounds.upper, dtype=float), a(lo, dtype=float),
               a(hi, dtype=float), float(c.remainder_growth or 0.0), c.remainder_growth is not None, True,
               float(c.d_min), float(discrete_gamma(c.alpha, c.dt)), float(c.detection_range),
               float(c.cluster_size or CULL_CELL), c.cluster_size is not None, int(c.max_points_per_geometry or 0),
               int(c.backtracking_steps))
        self._cache = (geometry, tables, arm, k.protected)
        self._revision = geo.revision
        return self._cache

    def _check_jacobian(self, v_index: np.ndarray, checks: int = 3) -> None:
        """The compiled Jacobian's decision columns against Pinocchio's at random configurations
        (a mimic joint moving an arm column would differ): ValueError where they do not agree."""
        geo, cols, model = self.geometry, self.single._columns, self.geometry.model
        rng = np.random.default_rng(0)
        lo = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -np.pi)
        hi = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, np.pi)
        saved = None if geo._q is None else geo._q.copy()
        try:
            for _ in range(checks):
                q = rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi))
                geo.update(q, jacobians=True)
                ch = geo.chain
                J = world_jacobian(ch.poses(q), ch.kind, ch.axis, v_index, model.nv)
                if not np.allclose(J[:, cols], geo.world_jacobian()[:, cols], atol=1e-9):
                    raise ValueError("arm_joint_names: the compiled Jacobian of these joints differs from "
                                     "Pinocchio's (a mimic joint in the arm?): use the single filter")
        finally:
            if saved is not None:
                geo.update(saved)

    def filter(self, q, hand_targets, points, height=None, current_height=None, counts=None, mask=None,
               previous_step=None, primitive_mask=None, threads: int = 1) -> BatchedArmResult:
        """Filter N hand-target steps.

        Args:
            q: (N, nq) configurations of the geometry's model.
            hand_targets: (N, H, 3) base-frame hand targets [m] (numpy or torch).
            points: (N, P, 3) point clouds in each robot's base frame [m], or a list of N
                (P_i, 3) arrays; rows with NaN, inf or a coordinate beyond 1e6 m are dropped
                and counted, as by PointCloudObstacles.
            height: (N,) commanded heights (None: each holds its current one).
            current_height: (N,) current virtual heights [m] (no height joint; default 0).
            counts, mask: the real rows of ``points`` and the rows to use, as in
                :meth:`BatchedBaseFilter.filter`.
            previous_step: (N, nx) each robot's last step (the single filter's memory, for the
                remainder tightening); a row of NaN means none (its first step).
            primitive_mask: (N, G) bool, the primitives each robot has (default all).
            threads: compiled threads over the robots (1: this thread only).
        """
        t0 = time.perf_counter()
        geo, flt = self.geometry, self.single
        geometry, chain, arm, protected_mask = self._tables()
        is_torch = hasattr(hand_targets, "detach")
        targets = _array(hand_targets, "hand_targets", (None, len(flt.hand_frames), 3))
        n, nx = len(targets), flt.nx
        qs = _array(q, "q", (n, geo.model.nq))
        pts, n_rows, point_mask, use_mask = batch_clouds(points, counts, mask, n)
        if flt.height_q is not None:
            z = qs[:, flt.height_q].copy()
        elif current_height is None:
            z = np.zeros(n)
        else:
            z = _array(current_height, "current_height", (n,))
        z_nom = z.copy() if height is None else _array(height, "height", (n,))
        last, has_last = optional_rows(previous_step, "previous_step", n, nx)
        for name, v in (("q", qs), ("hand_targets", targets.reshape(n, -1)), ("current_height", z[:, None]),
                        ("height", z_nom[:, None])):
            bad = ~np.isfinite(v).all(axis=1)
            if bad.any():
                raise ValueError(f"{name}: NaN or infinite values for robots {np.flatnonzero(bad)[:8].tolist()}")
        have = np.ones((n, geo.size), dtype=bool) if primitive_mask is None else \
            _array(primitive_mask, "primitive_mask", (n, geo.size), dtype=bool)
        keep = have & protected_mask[None, :]
        n_protected = keep.sum(axis=1).astype(np.int64)
        # each robot's protected primitives in order, first in its row (the kernel reads n_protected of them)
        protected = np.ascontiguousarray(np.argsort(~keep, axis=1, kind="stable"), dtype=np.int64)
        out_x = np.empty((n, nx))
        out_feasible = np.empty(n, dtype=bool)
        out_slack, out_barrier = np.empty(n), np.empty(n)
        out_rows, out_ignored, out_halvings = (np.empty(n, dtype=np.int64) for _ in range(3))
        args = (qs, z, z_nom, targets, last, has_last, pts, n_rows, point_mask, use_mask, protected, n_protected,
                geometry, chain, arm, out_x, out_feasible, out_slack, out_barrier, out_rows, out_ignored, out_halvings)
        run_batch(_batch_serial, _batch_parallel, args, threads)
        arms = qs[:, flt.arm_q] + out_x[:, :flt.n_arm]
        height_target = z + out_x[:, flt.n_arm] if flt.use_height else None
        command = out_x
        if is_torch:
            import torch

            command = torch.as_tensor(out_x, dtype=hand_targets.dtype, device=hand_targets.device)
            arms = torch.as_tensor(arms, dtype=hand_targets.dtype, device=hand_targets.device)
        return BatchedArmResult(command, arms, height_target, out_feasible, out_slack, out_barrier, out_rows,
                                out_ignored, out_halvings, (time.perf_counter() - t0) * 1e3)
