"""Compiled (numba) kernels of the barrier rows, their reference levels and the end-effector
vertex maps.

:func:`vertex_rows` is :func:`recal.safety.barriers.barrier_rows` for per-vertex bounds and a
precomputed map: one pass over the (pair, vertex slot) candidates instead of some thirty numpy
calls, the same rows in the same order (pair-major, then vertex slot), the same float64
arithmetic. :func:`joint_vertex_maps` builds the end-effector filter's vertex maps
``A(v) = [J_v[:, columns], height column]`` and the motion bound ``smax`` of every core vertex
over the step box in one pass. :func:`pairs_meeting_planes` is the end-effector filter's exact
check: every row vertex at the candidate configuration against its pair's supporting plane;
:func:`vertex_motion` the largest linear motion of each primitive's vertices over a step;
:func:`frame_point_maps` the hand positions and their maps; :func:`rows_hold_with_slack` the
test that a linear step is exact (:func:`rows_hold_with_remainder` with the step's own
remainder bound); :func:`arm_step_terms` the end-effector filter's step box, vertex maps, cost
and remainder bounds in one call (a call from Python costs more than these kernels' arithmetic,
and every array a kernel returns costs numba ~0.3 us to box: the filter passes arrays to write).
They compile on first use and are cached on disk, like :mod:`recal.safety.cloud_kernel`;
:func:`warm_up` loads them (and :func:`recal.safety.geometry.place_primitives`) ahead of the
control loop.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .chain_kernel import frame_points
from .geometry import MAX_VERTICES, all_finite, chain_placed_primitives, place_primitives  # MAX_VERTICES: core-vertex slots per primitive
from .distances import coal_pairs, coal_witnesses
from .obstacles import near_oriented_boxes, oriented_box_distances
from . import qp


@nb.njit(cache=True)
def barrier_levels(g, obstacle, h, n_geometries):
    """H per pair: the smallest h of the cloud pairs (obstacle -1) of its primitive g for a
    cloud pair, its own h for a primitive obstacle."""
    low = np.full(n_geometries, np.inf)
    for p in range(g.shape[0]):
        if obstacle[p] == -1 and h[p] < low[g[p]]:
            low[g[p]] = h[p]
    out = np.empty(g.shape[0])
    for p in range(g.shape[0]):
        out[p] = low[g[p]] if obstacle[p] == -1 else h[p]
    return out


@nb.njit(cache=True)
def vertex_rows(vertices, vertex_mask, g, obstacle, distance, normal, core, offset, margin, d_min, gamma,
                second_order, max_displacement, maps, dt):
    """Rows ``-n^T A(v_k) x <= sigma_k + h - tau - (1 - gamma) H - E_k`` of every pair's core
    vertices whose right side is below ``max_displacement`` (the rest can never bind).

    vertices (G, 8, 3), vertex_mask (G, 8); per pair (P,): primitive g, obstacle (-1: the
    cloud, whose pairs share one reference barrier H per primitive), distance, normal (P, 3),
    core point (P, 3), offset tau and margin (or one value (1,) for every pair); second_order E and max_displacement per core vertex
    (G, 8); maps: A per core vertex (G, 8, 3, nx), or an empty (0, 8, 3, 3) array for the base
    velocity map with period ``dt`` (``A(p) = dt [[1, 0, -p_y], [0, 1, p_x], [0, 0, 0]]``).

    Returns (G (m, nx), rhs (m,), pair (m,), points (m, 3), flat vertex id (m,) = g * 8 + slot).
    """
    n_pairs = g.shape[0]
    base_map = maps.shape[0] == 0
    nx = 3 if base_map else maps.shape[3]
    h = np.empty(n_pairs)
    per_pair_margin, per_pair_offset = margin.shape[0] == n_pairs, offset.shape[0] == n_pairs
    for p in range(n_pairs):
        h[p] = distance[p] - d_min - margin[p if per_pair_margin else 0]
    levels = barrier_levels(g, obstacle, h, vertices.shape[0])
    cap = n_pairs * MAX_VERTICES
    G = np.empty((cap, nx))
    rhs = np.empty(cap)
    pair = np.empty(cap, dtype=np.int64)
    points = np.empty((cap, 3))
    vflat = np.empty(cap, dtype=np.int64)
    m = 0
    for p in range(n_pairs):
        gp = g[p]
        n0, n1, n2 = normal[p, 0], normal[p, 1], normal[p, 2]
        base = h[p] - (1.0 - gamma) * levels[p] - offset[p if per_pair_offset else 0]
        cn = core[p, 0] * n0 + core[p, 1] * n1 + core[p, 2] * n2
        for k in range(MAX_VERTICES):
            if not vertex_mask[gp, k]:
                continue
            v0, v1, v2 = vertices[gp, k, 0], vertices[gp, k, 1], vertices[gp, k, 2]
            sigma = max(v0 * n0 + v1 * n1 + v2 * n2 - cn, 0.0)  # >= 0 in exact arithmetic
            r = sigma + base - second_order[gp, k]
            if not r < max_displacement[gp, k]:
                continue
            rhs[m] = r
            pair[m] = p
            vflat[m] = gp * MAX_VERTICES + k
            points[m, 0], points[m, 1], points[m, 2] = v0, v1, v2
            if base_map:
                G[m, 0] = -dt * n0
                G[m, 1] = -dt * n1
                G[m, 2] = dt * (n0 * v1 - n1 * v0)
            else:
                for j in range(nx):
                    G[m, j] = -(n0 * maps[gp, k, 0, j] + n1 * maps[gp, k, 1, j] + n2 * maps[gp, k, 2, j])
            m += 1
    return G[:m], rhs[:m], pair[:m], points[:m], vflat[:m]


@nb.njit(cache=True)
def joint_vertex_maps(vertices, primitives, support, jacobian, nx, virtual_height, umax, remainder):
    """Vertex maps and motion bounds of the end-effector filter.

    vertices (G, 8, 3); primitives (k,) the protected ones; support (G, c) 0/1 per primitive
    and decision column (the columns that move it); jacobian (6, c) world-frame joint-space
    Jacobian of the decision columns (rows v at the base origin, then omega); nx >= c the
    decision size; virtual_height: the column c is a height that lifts every protected part
    (dz along z); umax (nx,) the step box's half-widths; remainder (G,) the bound E_max.

    Returns A (G, 8, 3, nx), ``J_v - v x J_w`` on the supported columns of the protected
    primitives and zero elsewhere, and smax (G, 8) = ``sum_j |A_j(v)| umax_j + E_max``, a bound
    on the displacement of each core vertex over the box (E_max alone for the others).
    """
    n_geo = vertices.shape[0]
    c = jacobian.shape[1]
    A = np.zeros((n_geo, MAX_VERTICES, 3, nx))
    smax = np.empty((n_geo, MAX_VERTICES))
    for gi in range(n_geo):
        for k in range(MAX_VERTICES):
            smax[gi, k] = remainder[gi]
    for gi in primitives:
        for k in range(MAX_VERTICES):
            px, py, pz = vertices[gi, k, 0], vertices[gi, k, 1], vertices[gi, k, 2]
            s = 0.0
            for j in range(c):
                if support[gi, j] == 0.0:
                    continue
                wx, wy, wz = jacobian[3, j], jacobian[4, j], jacobian[5, j]
                a0 = jacobian[0, j] - (py * wz - pz * wy)
                a1 = jacobian[1, j] - (pz * wx - px * wz)
                a2 = jacobian[2, j] - (px * wy - py * wx)
                A[gi, k, 0, j], A[gi, k, 1, j], A[gi, k, 2, j] = a0, a1, a2
                s += np.sqrt(a0 * a0 + a1 * a1 + a2 * a2) * umax[j]
            if virtual_height:
                A[gi, k, 2, c] = 1.0
                s += umax[c]
            smax[gi, k] = s + remainder[gi]
    return A, smax


@nb.njit(cache=True)
def pairs_meeting_planes(vertices, vertex, pair, normal, core, base):
    """Per pair, whether every row vertex meets its supporting plane at the moved vertices:
    ``n_p^T (v - c_p) + base_p >= 0`` for each row (vertex id ``vertex``, pair ``pair``), with
    ``vertices`` (G * 8, 3) the core vertices at the candidate configuration."""
    ok = np.ones(normal.shape[0], dtype=np.bool_)
    for r in range(vertex.shape[0]):
        p, v = pair[r], vertex[r]
        val = (base[p] + normal[p, 0] * (vertices[v, 0] - core[p, 0]) + normal[p, 1] * (vertices[v, 1] - core[p, 1])
               + normal[p, 2] * (vertices[v, 2] - core[p, 2]))
        if val < 0.0:
            ok[p] = False
    return ok


@nb.njit(cache=True)
def vertex_motion(maps, primitives, x):
    """Per primitive (G,), the largest ``|A(v) x|`` over its core-vertex slots (maps (G, 8, 3,
    nx) as from :func:`joint_vertex_maps`; 0 for the primitives not listed)."""
    out = np.zeros(maps.shape[0])
    nx = maps.shape[3]
    for gi in primitives:
        best = 0.0
        for k in range(MAX_VERTICES):
            s = 0.0
            for a in range(3):
                t = 0.0
                for j in range(nx):
                    t += maps[gi, k, a, j] * x[j]
                s += t * t
            best = max(best, s)
        out[gi] = np.sqrt(best)
    return out


@nb.njit(cache=True)
def frame_point_maps(joint_poses, joints, local_points, support, jacobian, nx):
    """Base-frame positions (H, 3) of points fixed in joint frames (``local_points`` (H, 3) in
    ``joint_poses[joints]``) and their linear maps (H, 3, nx): ``J_v - p x J_w`` on the
    decision columns that move each (``support`` (H, c) 0/1, ``jacobian`` (6, c) as in
    :func:`joint_vertex_maps`), zero in the other columns."""
    n = joints.shape[0]
    c = jacobian.shape[1]
    pos = frame_points(joint_poses, joints, local_points)
    A = np.zeros((n, 3, nx))
    for k in range(n):
        px, py, pz = pos[k, 0], pos[k, 1], pos[k, 2]
        for j in range(c):
            if support[k, j] == 0.0:
                continue
            wx, wy, wz = jacobian[3, j], jacobian[4, j], jacobian[5, j]
            A[k, 0, j] = jacobian[0, j] - (py * wz - pz * wy)
            A[k, 1, j] = jacobian[1, j] - (pz * wx - px * wz)
            A[k, 2, j] = jacobian[2, j] - (px * wy - py * wx)
    return pos, A


@nb.njit(cache=True)
def remainder_bounds(moves, lever, x, growth, pad, cap):
    """E per primitive [m]: ``lever/2 (sum_i moves[g, i] s_i)^2`` over the arm columns, with
    the step magnitudes ``s_i = min(growth |x_i| + pad, cap_i)`` (``moves`` (G, n) 0/1, the
    columns that move each primitive; x and cap (>= n,))."""
    G, n = moves.shape
    s = np.empty(n)
    for i in range(n):
        s[i] = min(growth * abs(x[i]) + pad, cap[i])
    out = np.empty(G)
    for g in range(G):
        total = 0.0
        for i in range(n):
            if moves[g, i] != 0.0:
                total += s[i]
        out[g] = 0.5 * lever[g] * total * total
    return out


@nb.njit(cache=True)
def step_box(velocity_lower, velocity_upper, position_lower, position_upper):
    """The per-step box (lb, ub, umax = max(|lb|, |ub|)) of the velocity bounds ``-v dt <= x
    <= v dt`` and the position bounds ``q_min - q <= x <= q_max - q`` intersected: where they
    cross (outside a position limit), moving back in is allowed and moving further out is not
    (below the lower limit the step moves back at most v dt; above the upper limit the box is
    the one displacement back to it)."""
    n = velocity_lower.shape[0]
    lb, ub, umax = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        lo = max(velocity_lower[i], position_lower[i])
        hi = min(velocity_upper[i], position_upper[i])
        lo = min(lo, max(hi, -abs(lo)))
        lo = min(lo, hi)
        lb[i], ub[i], umax[i] = lo, hi, max(abs(lo), abs(hi))
    return lb, ub, umax


@nb.njit(cache=True)
def tracking_cost(J, pos, targets, hand_weight, H0, arm_offset, posture_weight, height_gradient):
    """Hessian and gradient of the hand-tracking least squares ``hand_weight |pos + J x -
    targets|^2`` (J (H, 3, nx)) plus the constant part ``H0`` (nx, nx), the posture term's
    gradient ``posture_weight * arm_offset`` (n,) and the height term's (the last column, when
    nx > n)."""
    nh, _, nx = J.shape
    H = H0.copy()
    g = np.zeros(nx)
    for k in range(nh):
        for r in range(3):
            e = pos[k, r] - targets[k, r]
            for i in range(nx):
                a = J[k, r, i]
                if a == 0.0:
                    continue
                g[i] += hand_weight * a * e
                for j in range(nx):
                    H[i, j] += hand_weight * a * J[k, r, j]
    n = arm_offset.shape[0]
    for i in range(n):
        g[i] += posture_weight * arm_offset[i]
    if nx > n:
        g[n] += height_gradient
    return H, g


@nb.njit(cache=True)
def tightened(h, remainder, pair, pair_geometry):
    """Right sides lowered by their primitive's remainder bound, but never below 0 from a side
    >= 0 (x = 0 stays feasible): ``h - clip(h, 0, remainder[pair_geometry[pair]])``."""
    out = np.empty_like(h)
    for r in range(h.shape[0]):
        e = remainder[pair_geometry[pair[r]]]
        out[r] = h[r] - min(max(h[r], 0.0), e)
    return out


@nb.njit(cache=True)
def rows_hold_with_slack(G, h, x, pair, pair_geometry, slack):
    """Whether every row holds at x with at least its primitive's ``slack`` to spare:
    ``h_r - G_r x >= slack[pair_geometry[pair[r]]] + 1e-12`` for all r."""
    nx = x.shape[0]
    for r in range(G.shape[0]):
        s = h[r]
        for j in range(nx):
            s -= G[r, j] * x[j]
        if not s >= slack[pair_geometry[pair[r]]] + 1e-12:
            return False
    return True


@nb.njit(cache=True)
def arm_step_terms(out, velocity_lower, velocity_upper, position_lower, position_upper, q, arm_q, height,
                   use_height, moves, lever, no_cap, with_maps, vertices, primitives, support, world_jacobian, columns,
                   virtual_height, joint_poses, hand_joints, hand_points, hand_support, targets, hand_weight, H0,
                   posture, posture_weight, height_gradient, last_step, growth, pad):
    """Everything the end-effector filter derives from its state before the distances, in one
    pass of the kernels above (the same values as calling them one by one):

    * the step box (lb, ub, umax) of the velocity bounds and the position bounds ``q_min - q
      <= x <= q_max - q`` (the height, last, when ``use_height``) (:func:`step_box`);
    * with ``with_maps``, the vertex maps A and motion bounds smax (:func:`joint_vertex_maps`,
      with E_max = the remainder bound over the box, :func:`remainder_bounds`) and the band
      ``max_k smax + 1e-6`` per primitive;
    * the tracking cost (H, g) of the hands (:func:`frame_point_maps`, :func:`tracking_cost`)
      with the posture offset ``q[arm_q] - posture``;
    * with ``last_step`` (nx,) (else empty), the remainder bound of the grown step ``growth
      |last_step| + pad`` capped by umax, per primitive.

    ``world_jacobian`` (6, nv) is the geometry's; ``columns`` the decision columns in it. The
    results are written to ``out`` = (lb, ub, umax (nx,), A (G, 8, 3, nx), smax (G, 8), band
    (G,), H (nx, nx), g (nx,), e_rows (G,)), left as they were where not computed (a returned
    array costs numba ~0.3 us to box, more than all this arithmetic).
    """
    n, nx = arm_q.shape[0], velocity_lower.shape[0]
    pos = np.empty(nx)
    for i in range(n):
        pos[i] = q[arm_q[i]]
    if use_height:
        pos[n] = height
    lb, ub, umax = step_box(velocity_lower, velocity_upper, position_lower - pos, position_upper - pos)
    out[0][:], out[1][:], out[2][:] = lb, ub, umax
    jacobian = np.empty((6, columns.shape[0]))
    for r in range(6):
        for j in range(columns.shape[0]):
            jacobian[r, j] = world_jacobian[r, columns[j]]
    if with_maps:
        e_max = remainder_bounds(moves, lever, umax, 1.0, 0.0, no_cap)
        A, smax = joint_vertex_maps(vertices, primitives, support, jacobian, nx, virtual_height, umax, e_max)
        out[3][:], out[4][:] = A, smax
        for gi in range(smax.shape[0]):
            out[5][gi] = smax[gi].max() + 1e-6
    hand_pos, J = frame_point_maps(joint_poses, hand_joints, hand_points, hand_support, jacobian, nx)
    offset = np.empty(n)
    for i in range(n):
        offset[i] = q[arm_q[i]] - posture[i]
    H, g = tracking_cost(J, hand_pos, targets, hand_weight, H0, offset, posture_weight, height_gradient)
    out[6][:], out[7][:] = H, g
    if last_step.shape[0]:
        out[8][:] = remainder_bounds(moves, lever, last_step, growth, pad, umax)


@nb.njit(cache=True)
def rows_hold_with_remainder(G, h, x, pair, pair_geometry, moves, lever):
    """:func:`rows_hold_with_slack` with each primitive's slack the remainder bound of the step
    x itself (:func:`remainder_bounds` with growth 1, no pad, no cap)."""
    cap = np.full(x.shape[0], np.inf)
    return rows_hold_with_slack(G, h, x, pair, pair_geometry, remainder_bounds(moves, lever, x, 1.0, 0.0, cap))


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the kernels for the argument types the
    filters pass."""
    V = np.zeros((1, MAX_VERTICES, 3))
    mask = np.ones((1, MAX_VERTICES), dtype=np.bool_)
    i1 = np.zeros(1, dtype=np.int64)
    f1 = np.zeros(1)
    f3 = np.zeros((1, 3))
    per_vertex = np.zeros((1, MAX_VERTICES))
    for maps in (np.zeros((0, MAX_VERTICES, 3, 3)), np.zeros((1, MAX_VERTICES, 3, 2))):
        vertex_rows(V, mask, i1, i1, f1, f3, f3, f1, f1, 0.0, 0.5, per_vertex, per_vertex, maps, 0.02)
    joint_vertex_maps(V, i1, np.ones((1, 1)), np.zeros((6, 1)), 2, True, np.ones(2), f1)
    barrier_levels(i1, i1, f1, 1)
    place_primitives(np.eye(4)[None], i1, np.eye(3)[None], f3, V)
    chain_placed_primitives(f1, i1, np.eye(4)[None], i1, f3, i1, f1, f1, i1, 0.0, i1, np.eye(3)[None], f3, V,
                            (np.eye(4)[None], f3.copy(), np.eye(3)[None], f3.copy(), V.copy()))
    pairs_meeting_planes(f3, i1, i1, f3, f3, f1)
    vertex_motion(np.zeros((1, MAX_VERTICES, 3, 2)), i1, np.zeros(2))
    frame_point_maps(np.eye(4)[None], i1, f3, np.ones((1, 1)), np.zeros((6, 1)), 2)
    rows_hold_with_slack(np.zeros((1, 2)), f1, np.zeros(2), i1, i1, f1)
    rows_hold_with_remainder(np.zeros((1, 2)), f1, np.zeros(2), i1, i1, np.ones((1, 2)), f1)
    oriented_box_distances(f3, f3, np.eye(3)[None], f3, f1)
    near_oriented_boxes(f3, f1, np.ones(1, dtype=np.bool_), f3, np.eye(3)[None], f3, f1)
    coal_witnesses(np.zeros((1, 3, 3)), f1, f1)
    coal_pairs(i1, i1, f1, 0.3, np.zeros((3, 3)), f1, i1.copy(), i1.copy(), f1.copy(), f3.copy(), f3.copy(), f3.copy(),
               f3.copy())
    qp.warm_up()
    remainder_bounds(np.ones((1, 1)), f1, f1, 1.0, 0.0, f1)
    step_box(f1, f1, f1, f1)
    all_finite(f1)
    all_finite(f3)
    tightened(f1, f1, i1, i1)
    tracking_cost(np.zeros((1, 3, 2)), f3, f3, 1.0, np.eye(2), f1, 1.0, 0.0)
    f2 = np.zeros(2)
    # data.J is column-major; a Jacobian with the mimic joints' columns dropped is row-major
    for height, jac in ((True, np.asfortranarray(np.zeros((6, 2)))), (False, np.asfortranarray(np.zeros((6, 2)))),
                        (True, np.zeros((6, 2))), (False, np.zeros((6, 2)))):
        out = (f2, f2.copy(), f2.copy(), np.zeros((1, MAX_VERTICES, 3, 2)), per_vertex.copy(), f1.copy(), np.eye(2),
               f2.copy(), f1.copy())
        arm_step_terms(out, f2, f2, f2, f2, f1, i1, 0.0, height, np.ones((1, 1)), f1, f2, True, V, i1, np.ones((1, 1)), jac,
                       i1, height, np.eye(4)[None], i1, f3, np.ones((1, 1)), f3, 1.0, np.eye(2), f1, 1.0, 0.0, f2, 1.25,
                       1e-3)
