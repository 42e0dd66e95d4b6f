"""Compiled (numba) kernel of the point-cloud distances: cells, cull, exact pairs, clusters.

One pass per call instead of a few hundred numpy calls. All arithmetic is float64; the
semantics are those of :mod:`recal.safety.distances` (its module docstring), in four steps
per protected primitive g (core: centre, segment or box; radius r; local frame R, c):

1. Cell cull. The cloud is sorted once by cubic cell (:func:`sort_cells`); each cell has the
   bounding box of its points, centre b and half-diagonal rho. The core distance is
   1-Lipschitz, so every point of a cell lies at core distance >= core(b) - rho: a cell with
   ``core(b) - rho > range + r + slack`` holds no point in range and is skipped whole.
2. Exact core distances of the points of the kept cells; D = their minimum.
3. Candidates: core distance <= min(range + r, D + band) + slack. Without clusters each is one
   pair. With clusters, the candidates of one cell form a cluster represented by its nearest
   point (the first on ties); ``cap`` K keeps the K - 1 nearest clusters and merges the rest
   into one. Every candidate within 2 slack of D is also kept on its own (tau 0), so the
   minimum is exact.
4. Each kept pair gets its exact signed distance, witnesses and normal (a point on the core:
   a box's nearest face, or local x for a segment or a centre); a cluster its offset
   ``tau = max_x n*^T (x - x*)``; a cluster whose bound ``d* - tau`` undercuts the primitive's
   smallest exact distance is split into its points (tau 0). Pairs with ``d - tau`` beyond
   the range are dropped.

Compiled on first use and cached on disk (``cache=True``): the first compilation on a
machine takes about 10 s, later processes load the machine code in well under a second.
:func:`warm_up` does it ahead of the control loop (the filters call it when built).
"""

from __future__ import annotations

import numba as nb
import numpy as np

# signature-free njit: numba specialises on the argument types of the first call


@nb.njit(cache=True)
def _lexicographic_cells(points, inv, key):
    """Sorted order of the points by cell index triple (x, then y, then z), for lattices too
    large for one int64 key; ``key`` (N,) is overwritten with each point's cell rank."""
    n = points.shape[0]
    ix, iy, iz = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    for i in range(n):
        ix[i] = np.int64(np.floor(points[i, 0] * inv))
        iy[i] = np.int64(np.floor(points[i, 1] * inv))
        iz[i] = np.int64(np.floor(points[i, 2] * inv))
    # three stable sorts, least significant first: one lexicographic order
    order = np.argsort(iz, kind="mergesort")
    order = order[np.argsort(iy[order], kind="mergesort")]
    order = order[np.argsort(ix[order], kind="mergesort")]
    rank = -1
    for j in range(n):
        i = order[j]
        if j == 0 or ix[i] != ix[order[j - 1]] or iy[i] != iy[order[j - 1]] or iz[i] != iz[order[j - 1]]:
            rank += 1
        key[i] = rank
    return order


@nb.njit(cache=True)
def sort_cells(points: np.ndarray, cell_size: float):
    """Points (N, 3) sorted by cubic cell of side ``cell_size`` (the cells of the lattice of
    multiples of ``cell_size``).

    Returns ``order`` (N,) sorted position -> point index, ``sorted_points`` (3, N) (rows x, y,
    z: contiguous runs for the compiled loops), ``start`` (K + 1,) the first sorted position of
    each of the K occupied cells, and per cell the centre (3, K) and half-diagonal (K,) of the
    bounding box of its points."""
    n = points.shape[0]
    lx = ly = lz = np.inf
    hx = hy = hz = -np.inf
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        lx, ly, lz = min(lx, x), min(ly, y), min(lz, z)
        hx, hy, hz = max(hx, x), max(hy, y), max(hz, z)
    inv = 1.0 / cell_size
    # cells of the global lattice (multiples of cell_size), numbered from the lowest corner's.
    # The extents are checked in float64 first: a far point (|x| / cell_size beyond 2^62) or a
    # lattice with more cells than an int64 holds would wrap the integer key
    bx, by, bz = np.floor(lx * inv), np.floor(ly * inv), np.floor(lz * inv)
    fx, fy, fz = np.floor(hx * inv) - bx + 1.0, np.floor(hy * inv) - by + 1.0, np.floor(hz * inv) - bz + 1.0
    key = np.empty(n, dtype=np.int64)
    if n > 0 and not (fx * fy * fz < 4.0e18):
        if not (max(abs(lx), abs(ly), abs(lz), abs(hx), abs(hy), abs(hz)) * inv < 4.0e18):
            raise ValueError("points: a coordinate / cell_size exceeds the int64 cell lattice")
        order = _lexicographic_cells(points, inv, key)
    else:
        sx, sy, sz = np.int64(fx), np.int64(fy), np.int64(fz)
        for i in range(n):
            key[i] = np.int64(np.floor(points[i, 0] * inv) - bx) + sx * (
                np.int64(np.floor(points[i, 1] * inv) - by) + sy * np.int64(np.floor(points[i, 2] * inv) - bz))
        if sx * sy * sz <= 8 * n + 4096:
            # counting sort (stable) over the dense cell range
            count = np.zeros(sx * sy * sz + 1, dtype=np.int64)
            for i in range(n):
                count[key[i] + 1] += 1
            for b in range(1, len(count)):
                count[b] += count[b - 1]
            order = np.empty(n, dtype=np.int64)
            for i in range(n):
                order[count[key[i]]] = i
                count[key[i]] += 1
        else:
            order = np.argsort(key, kind="mergesort")
    sorted_points = np.empty((3, n))
    start = np.empty(n + 1, dtype=np.int64)
    centre = np.empty((3, n))
    radius = np.empty(n)
    k, prev = -1, -1
    x0 = x1 = y0 = y1 = z0 = z1 = 0.0  # bounding box of the current cell
    for j in range(n):
        i = order[j]
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        sorted_points[0, j], sorted_points[1, j], sorted_points[2, j] = x, y, z
        if key[i] != prev:
            if k >= 0:
                centre[0, k], centre[1, k], centre[2, k] = 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (z0 + z1)
                radius[k] = 0.5 * np.sqrt((x1 - x0) ** 2 + (y1 - y0) ** 2 + (z1 - z0) ** 2)
            k += 1
            start[k], prev = j, key[i]
            x0 = x1 = x
            y0 = y1 = y
            z0 = z1 = z
        else:
            x0, x1, y0, y1, z0, z1 = min(x0, x), max(x1, x), min(y0, y), max(y1, y), min(z0, z), max(z1, z)
    if k >= 0:
        centre[0, k], centre[1, k], centre[2, k] = 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (z0 + z1)
        radius[k] = 0.5 * np.sqrt((x1 - x0) ** 2 + (y1 - y0) ** 2 + (z1 - z0) ** 2)
    k += 1
    start[k] = n
    return order, sorted_points, start[: k + 1].copy(), centre[:, :k].copy(), radius[:k].copy()


@nb.njit(cache=True, inline="always")
def _frame(R, c, H, g):
    """Primitive g as one tuple of scalars (R row-major, c, H): kept in registers in loops."""
    return (R[g, 0, 0], R[g, 0, 1], R[g, 0, 2], R[g, 1, 0], R[g, 1, 1], R[g, 1, 2], R[g, 2, 0], R[g, 2, 1],
            R[g, 2, 2], c[g, 0], c[g, 1], c[g, 2], H[g, 0], H[g, 1], H[g, 2])


@nb.njit(cache=True, inline="always")
def _core_distance2(f, x0, x1, x2):
    """Squared distance of the point x to the core of the primitive ``f`` (:func:`_frame`):
    the clamp excess of R^T (x - c) beyond [-H, H]."""
    d0, d1, d2 = x0 - f[9], x1 - f[10], x2 - f[11]
    e0 = max(abs(f[0] * d0 + f[3] * d1 + f[6] * d2) - f[12], 0.0)
    e1 = max(abs(f[1] * d0 + f[4] * d1 + f[7] * d2) - f[13], 0.0)
    e2 = max(abs(f[2] * d0 + f[5] * d1 + f[8] * d2) - f[14], 0.0)
    return e0 * e0 + e1 * e1 + e2 * e2


@nb.njit(cache=True)
def _exact_pair(f, radius, is_box, x0, x1, x2, out_d, out_robot, out_normal, out_core, row):
    """Signed distance, robot point, normal (obstacle -> robot) and core point of the point x
    against the primitive ``f`` (:func:`_frame`) of radius ``radius``, written to row ``row``."""
    d0, d1, d2 = x0 - f[9], x1 - f[10], x2 - f[11]
    l0 = f[0] * d0 + f[3] * d1 + f[6] * d2  # R^T (x - c)
    l1 = f[1] * d0 + f[4] * d1 + f[7] * d2
    l2 = f[2] * d0 + f[5] * d1 + f[8] * d2
    q0, q1, q2 = min(max(l0, -f[12]), f[12]), min(max(l1, -f[13]), f[13]), min(max(l2, -f[14]), f[14])
    n0, n1, n2 = q0 - l0, q1 - l1, q2 - l2
    dist = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if dist > 1e-12:
        n0, n1, n2 = n0 / dist, n1 / dist, n2 / dist
        d = dist - radius
    elif is_box:
        # a box penetrated by the point: out through the nearest face (a box's radius is 0
        # unless the point stands for a ball: PointCloudObstacles.point_radius)
        e0, e1, e2 = f[12] - abs(l0), f[13] - abs(l1), f[14] - abs(l2)
        n0, n1, n2 = 0.0, 0.0, 0.0
        if e0 <= e1 and e0 <= e2:
            d, n0, q0 = -e0, (-1.0 if l0 >= 0.0 else 1.0), (f[12] if l0 >= 0.0 else -f[12])
        elif e1 <= e2:
            d, n1, q1 = -e1, (-1.0 if l1 >= 0.0 else 1.0), (f[13] if l1 >= 0.0 else -f[13])
        else:
            d, n2, q2 = -e2, (-1.0 if l2 >= 0.0 else 1.0), (f[14] if l2 >= 0.0 else -f[14])
        d -= radius
    else:
        # a point on a segment or at a centre: any direction, local x
        n0, n1, n2 = 1.0, 0.0, 0.0
        d = -radius
    out_d[row] = d
    for a in range(3):
        n_a = f[3 * a] * n0 + f[3 * a + 1] * n1 + f[3 * a + 2] * n2
        core_a = f[9 + a] + f[3 * a] * q0 + f[3 * a + 1] * q1 + f[3 * a + 2] * q2
        out_normal[row, a] = n_a
        out_core[row, a] = core_a
        out_robot[row, a] = core_a - radius * n_a


@nb.njit(cache=True)
def cloud_pairs(points, start, centre, radius, primitives, R, c, H, r, is_box, band, detection_range,
                slack, cluster, cap):
    """Pairs of the primitives ``primitives`` (indices into R, c, H, r, is_box, band) with the
    sorted cloud ``points`` (cells ``start``, ``centre``, ``radius`` from :func:`sort_cells`).

    ``band`` (G,) [m] (inf: none); ``cluster``: one pair per cell cluster (else every
    candidate); ``cap`` > 0: at most ``cap`` clusters per primitive. Returns (geometry (P,),
    sorted position (P,), distance, robot point (P, 3), normal, core point, tau (P,)) with
    the pairs of each primitive together, in cell order.
    """
    m = len(primitives)
    n_cells = len(radius)
    # 1. cell cull: lower and upper bounds core(b) -+ rho of every member's core distance; the
    # smallest upper bound bounds D, so a cell beyond min(range + r, upper + band) is skipped
    lower = np.empty(n_cells)
    upper = np.empty(n_cells)
    keep = np.zeros((m, n_cells), dtype=np.bool_)
    total = 0
    for gi in range(m):
        g = primitives[gi]
        f = _frame(R, c, H, g)
        for k in range(n_cells):  # no branch: vectorised
            v = np.sqrt(_core_distance2(f, centre[0, k], centre[1, k], centre[2, k]))
            lower[k] = v - radius[k]
            upper[k] = v + radius[k]
        limit = min(detection_range + r[g], upper.min() + band[g]) + slack
        for k in range(n_cells):
            if lower[k] <= limit:
                keep[gi, k] = True
                total += start[k + 1] - start[k]
    # 2. exact (squared) core distances of those points
    pos = np.empty(total, dtype=np.int64)
    cell = np.empty(total, dtype=np.int64)
    core_d = np.empty(total)
    first = np.empty(m + 1, dtype=np.int64)
    nearest = np.full(m, np.inf)
    t = 0
    for gi in range(m):
        f = _frame(R, c, H, primitives[gi])
        first[gi] = t
        for k in range(n_cells):
            if not keep[gi, k]:
                continue
            for j in range(start[k], start[k + 1]):
                v = _core_distance2(f, points[0, j], points[1, j], points[2, j])
                pos[t], cell[t], core_d[t] = j, k, v
                if v < nearest[gi]:
                    nearest[gi] = v
                t += 1
        nearest[gi] = np.sqrt(nearest[gi])
    first[m] = t
    # squared limits: candidates and near-ties of the minimum
    limit2 = np.empty(m)
    tie2 = np.empty(m)
    for gi in range(m):
        g = primitives[gi]
        lim = min(detection_range + r[g], nearest[gi] + band[g]) + slack
        limit2[gi] = lim * lim
        tie2[gi] = (nearest[gi] + 2.0 * slack) ** 2
    # outputs: at most one pair per candidate; scratch: the most candidates of one primitive
    n_cand, most = 0, 0
    for gi in range(m):
        k = 0
        for t in range(first[gi], first[gi + 1]):
            if core_d[t] <= limit2[gi]:
                k += 1
        n_cand += k
        most = max(most, k)
    o_g = np.empty(n_cand, dtype=np.int64)
    o_pos = np.empty(n_cand, dtype=np.int64)
    o_d = np.empty(n_cand)
    o_robot = np.empty((n_cand, 3))
    o_normal = np.empty((n_cand, 3))
    o_core = np.empty((n_cand, 3))
    o_tau = np.empty(n_cand)
    n_out = 0
    cand = np.empty(most, dtype=np.int64)
    group = np.empty(most, dtype=np.int64)
    rep = np.empty(most, dtype=np.int64)
    rep_d = np.empty(most)
    ev_d = np.empty(most)
    ev_robot = np.empty((most, 3))
    ev_normal = np.empty((most, 3))
    ev_core = np.empty((most, 3))
    slot = np.empty(most, dtype=np.int64)
    is_rep = np.empty(most, dtype=np.bool_)
    rep_slot = np.empty(most, dtype=np.int64)
    rep_index = np.empty(most, dtype=np.int64)
    tau = np.empty(most)
    split = np.empty(most, dtype=np.bool_)
    for gi in range(m):
        g = primitives[gi]
        lo, hi = first[gi], first[gi + 1]
        if lo == hi:
            continue
        f = _frame(R, c, H, g)
        limit, tie = limit2[gi], tie2[gi]
        # 3. candidates and their clusters (runs of one cell)
        nc, ng = 0, 0
        for t in range(lo, hi):
            if core_d[t] <= limit:
                if cluster and (nc == 0 or cell[t] != cell[cand[nc - 1]]):
                    rep[ng], rep_d[ng] = t, core_d[t]
                    ng += 1
                elif cluster and core_d[t] < rep_d[ng - 1]:
                    rep[ng - 1], rep_d[ng - 1] = t, core_d[t]
                cand[nc] = t
                group[nc] = ng - 1 if cluster else nc
                nc += 1
        if nc == 0:
            continue
        if not cluster:
            for i in range(nc):
                t = cand[i]
                j = pos[t]
                _exact_pair(f, r[g], is_box[g], points[0, j], points[1, j], points[2, j], o_d, o_robot, o_normal,
                            o_core, n_out)
                if o_d[n_out] <= detection_range:
                    o_g[n_out], o_pos[n_out], o_tau[n_out] = g, pos[t], 0.0
                    n_out += 1
            continue
        if cap > 0 and ng > cap:
            # keep the cap - 1 nearest clusters, merge the others into the last one
            by_distance = np.argsort(rep_d[:ng], kind="mergesort")
            new_id = np.empty(ng, dtype=np.int64)
            for rank in range(ng):
                new_id[by_distance[rank]] = min(rank, cap - 1)
            merged_rep, merged_d = -1, np.inf
            for rank in range(cap - 1, ng):
                q = by_distance[rank]
                if rep_d[q] < merged_d or (rep_d[q] == merged_d and rep[q] < merged_rep):
                    merged_rep, merged_d = rep[q], rep_d[q]
            kept_rep = rep[by_distance[: cap - 1]].copy()
            kept_d = rep_d[by_distance[: cap - 1]].copy()
            for q in range(cap - 1):
                rep[q], rep_d[q] = kept_rep[q], kept_d[q]
            rep[cap - 1], rep_d[cap - 1] = merged_rep, merged_d
            for i in range(nc):
                group[i] = new_id[group[i]]
            ng = cap
        # 4. exact pairs: the representatives and the near-ties of the minimum
        n_ev = 0
        low = np.inf
        for i in range(nc):
            t = cand[i]
            q = group[i]
            slot[i] = -1
            is_rep[i] = False
            if t == rep[q]:
                is_rep[i] = True
                rep_index[q] = i
            if is_rep[i] or core_d[t] <= tie:
                j = pos[t]
                _exact_pair(f, r[g], is_box[g], points[0, j], points[1, j], points[2, j], ev_d, ev_robot, ev_normal,
                            ev_core, n_ev)
                if ev_d[n_ev] < low:
                    low = ev_d[n_ev]
                slot[i] = n_ev
                if is_rep[i]:
                    rep_slot[q] = n_ev
                n_ev += 1
        # offsets: tau = max over members of n*^T (x - x*)
        tau[:ng] = 0.0
        for i in range(nc):
            q = group[i]
            s = rep_slot[q]
            xr = pos[cand[rep_index[q]]]
            p = pos[cand[i]]
            v = 0.0
            for a in range(3):
                v += ev_normal[s, a] * (points[a, p] - points[a, xr])
            if v > tau[q]:
                tau[q] = v
        for q in range(ng):
            split[q] = ev_d[rep_slot[q]] - tau[q] < low
        for i in range(nc):
            t = cand[i]
            q = group[i]
            if slot[i] >= 0:
                s = slot[i]
                o_d[n_out] = ev_d[s]
                for a in range(3):
                    o_robot[n_out, a] = ev_robot[s, a]
                    o_normal[n_out, a] = ev_normal[s, a]
                    o_core[n_out, a] = ev_core[s, a]
                o_tau[n_out] = tau[q] if is_rep[i] and not split[q] else 0.0
            elif split[q]:
                j = pos[t]
                _exact_pair(f, r[g], is_box[g], points[0, j], points[1, j], points[2, j], o_d, o_robot, o_normal,
                            o_core, n_out)
                o_tau[n_out] = 0.0
            else:
                continue
            if o_d[n_out] - o_tau[n_out] <= detection_range:
                o_g[n_out], o_pos[n_out] = g, pos[t]
                n_out += 1
    return (o_g[:n_out], o_pos[:n_out], o_d[:n_out], o_robot[:n_out], o_normal[:n_out], o_core[:n_out],
            o_tau[:n_out])


def warm_up() -> None:
    """Compile (or load from the on-disk cache) both kernels for the argument types the
    distances pass, so the first control step does not pay for it. The filters call it when
    they are built: the first build on a machine takes some seconds, later ones milliseconds."""
    points = np.zeros((1, 3))
    order, sorted_points, start, centre, radius = sort_cells(points, 0.1)
    eye = np.eye(3)[None].copy()
    zero = np.zeros((1, 3))
    cloud_pairs(sorted_points, start, centre, radius, np.zeros(1, dtype=np.int64), eye, zero, zero, np.zeros(1),
                np.zeros(1, dtype=np.bool_), np.full(1, np.inf), 0.1, 1e-4, True, 0)
