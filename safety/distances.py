"""Signed distances between protected robot primitives and obstacles, with witnesses.

For every pair (robot primitive i, obstacle j) closer than ``detection_range``:

* ``distance`` d: signed distance in [m] (negative when penetrating),
* ``robot_point`` p, ``obstacle_point`` o: nearest points, base frame,
* ``normal`` n: unit vector from the obstacle to the robot, ``p - o = d n``; moving the
  robot part by a small displacement e changes d by ``n^T e`` to first order,
* ``core_point`` c = p + r n: the witness on the primitive's core (centre / segment / box
  surface), used by the barrier rows,
* ``offset`` tau >= 0 [m]: 0 for a single obstacle; for a cluster of cloud points see below.

Primitives go through Coal (``coal.distance``, signed on penetration; Coal's normal points
from object 1 to object 2 and the robot part is object 1, so ``n = -normal``). Point clouds
use exact float64 point-to-primitive maths in each primitive's local frame: the core point is
the clamp of the local point to ``[-H, H]`` with H = 0 (sphere), (0, 0, half_length)
(capsule) or the box half-extents, and points inside a box get the nearest face. No octree is
used (Coal's octree distances are conservative by up to res*sqrt(3) and return swapped
witnesses, see stack_notes).

Candidate points: every point whose float32 core distance is within 1e-4 m (far above float32
rounding at these magnitudes) of the limit is kept, so no point in range is ever lost; kept
points are recomputed in float64, and the per-primitive minimum is exact. Without clusters a
dense float32 pass over every (primitive, point) pair finds them (local coordinates
``R^T (x - c)`` from one matmul on homogeneous points, clamped and squared in place). With
clusters (:func:`_ball_candidates`) one float32 matmul gives every point's squared distance to
every primitive's centre; a point can be within a primitive's limit L only if it lies within
``rho + L`` of the centre (rho the core's bounding radius), so the exact clamp pass runs on
those pairs only (about 6 % of them on the Digit benchmark).

``band`` (optional, [m], scalar or per primitive): keep only the cloud points within ``band``
of that primitive's nearest point. A filter passes a bound on how far any vertex can move in
one step: a point farther than that from the nearest one cannot bind a barrier row relative to
the cloud's minimum (see :mod:`recal.safety.barriers`), so dropping it is exact.

Cluster reduction (``cluster_size`` not None), rigorous. Points are grouped per primitive by
cubic cells of side ``cluster_size``. One pair is kept per cluster: its nearest point p*
(exact distance d*, normal n*, core witness c*), with ``offset``
``tau = max_{x in cluster} n*^T (x - p*)`` (>= 0). Every point x of the cluster satisfies
``n*^T x <= n*^T p* + tau``, so for any rigid motion T of the primitive (core vertices v_k,
radius r) the supporting-plane bound gives

    d_T(x) >= min_k n*^T (T v_k - x) - r >= min_k n*^T (T v_k - c*) + d* - tau,

which is exactly what a row built from (p*, n*, c*) with d* - tau asserts (see
:mod:`recal.safety.barriers`): the row covers the whole cluster. For a convex patch of points
(a flat wall cut by a cell) tau is 0 up to noise and sampling, since the nearest point of a
convex set has the whole set behind its tangent plane; the cell diameter bounds it always.
Two refinements keep the clusters from being conservative where it matters: every point
within float32 rounding of a primitive's minimum is evaluated exactly and kept on its own
(tau 0), so the minimum is exact; and a cluster whose bound would fall below the
primitive's minimum (``d* - tau < min d``) is split into its points (tau 0), so no cluster row
is ever tighter than the nearest point's. ``max_points_per_geometry`` K: at most K clusters
per primitive, the farther ones merged into one (same bound, larger tau).
``cluster_size=None`` keeps every point in range (offset 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np

from .geometry import BOX, CAPSULE, ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles

#: obstacle index used for point-cloud pairs (the point index is in ``point_index``)
CLOUD = -1

#: float32 slack on the cull [m]: rounding of |R^T (x - c)| is below 1e-6 m for |x| < 10 m
_CULL_SLACK = 1e-4

@dataclass(frozen=True)
class PairDistances:
    """Distances of all robot-obstacle pairs in range (arrays of length P, base frame)."""

    geometry: np.ndarray  # (P,) int, index into ProtectedGeometry
    obstacle: np.ndarray  # (P,) int, index into PrimitiveObstacles, or CLOUD
    point_index: np.ndarray  # (P,) int, index into the cloud's valid points, -1 for primitives
    distance: np.ndarray  # (P,) [m]
    robot_point: np.ndarray  # (P, 3)
    obstacle_point: np.ndarray  # (P, 3)
    normal: np.ndarray  # (P, 3), obstacle -> robot
    core_point: np.ndarray  # (P, 3)
    n_ignored_points: int = 0
    offset: np.ndarray | None = None  # (P,) cluster offset tau [m] (None: all 0)

    def __len__(self) -> int:
        return len(self.distance)

    @property
    def offsets(self) -> np.ndarray:
        """tau per pair [m] (zeros when no cluster reduction was applied)."""
        return np.zeros(len(self.distance)) if self.offset is None else self.offset

    def pair_names(self, geometry: ProtectedGeometry, obstacles: PrimitiveObstacles | None, cloud_name="cloud"):
        out = []
        for g, o, k in zip(self.geometry, self.obstacle, self.point_index):
            obs = f"{cloud_name}[{k}]" if o == CLOUD else obstacles.names[o]
            out.append((geometry.names[g], obs))
        return out

    def min_by_geometry_obstacle(self) -> dict:
        """min distance per (geometry index, obstacle index); the cloud counts as one obstacle."""
        out: dict = {}
        for g, o, d in zip(self.geometry.tolist(), self.obstacle.tolist(), self.distance.tolist()):
            key = (g, o)
            if key not in out or d < out[key]:
                out[key] = d
        return out


_FIELDS = (
    "geometry",
    "obstacle",
    "point_index",
    "distance",
    "robot_point",
    "obstacle_point",
    "normal",
    "core_point",
)


def _empty(n_ignored: int = 0) -> PairDistances:
    z3 = np.zeros((0, 3))
    zi = np.zeros(0, dtype=np.int64)
    return PairDistances(zi, zi, zi, np.zeros(0), z3, z3, z3, z3, n_ignored)


def _concat(parts: list[PairDistances], n_ignored: int) -> PairDistances:
    parts = [p for p in parts if len(p)]
    if not parts:
        return _empty(n_ignored)
    if len(parts) == 1:
        p = parts[0]
        return PairDistances(*[getattr(p, f) for f in _FIELDS], n_ignored, p.offset)
    offset = None
    if any(p.offset is not None for p in parts):
        offset = np.concatenate([p.offsets for p in parts])
    return PairDistances(*[np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS], n_ignored, offset)


_REQUEST = coal.DistanceRequest()  # default request: signed distance, no tolerance to tune


def primitive_distances(
    geometry: ProtectedGeometry,
    obstacles: PrimitiveObstacles,
    detection_range: float,
    geometry_mask: np.ndarray | None = None,
) -> PairDistances:
    """Coal distances between every protected primitive and every obstacle primitive in range."""
    if obstacles is None or len(obstacles) == 0:
        return _empty()
    gap = geometry.positions[:, None, :] - obstacles.positions[None, :, :]
    centre_gap = np.sqrt(np.einsum("goi,goi->go", gap, gap))
    lower = centre_gap - geometry.bounding_radii[:, None] - obstacles.bounding_radii[None, :]
    near = lower <= detection_range
    if geometry_mask is not None:
        near &= geometry_mask[:, None]
    gi, oi = np.nonzero(near)
    if len(gi) == 0:
        return _empty()
    shapes, tfs = geometry.shapes, geometry.transforms
    oshapes, otfs = obstacles.shapes, obstacles.transforms
    res = coal.DistanceResult()
    found = []
    for g, o in zip(gi.tolist(), oi.tolist()):
        res.clear()
        d = coal.distance(shapes[g], tfs[g], oshapes[o], otfs[o], _REQUEST, res)
        if d <= detection_range:
            # getNearestPoint1/2 return fresh arrays; ``normal`` is a view of res, which the
            # next pair reuses: copy it
            found.append((g, o, d, res.getNearestPoint1(), res.getNearestPoint2(), res.normal.copy()))
    if not found:
        return _empty()
    g_l, o_l, d_l, p1_l, p2_l, n_l = zip(*found)
    g = np.array(g_l, dtype=np.int64)
    o = np.array(o_l, dtype=np.int64)
    d = np.array(d_l, dtype=float)
    w = np.array((p1_l, p2_l, n_l), dtype=float)  # (3, P, 3)
    p1, p2, n = w[0], w[1], -w[2]
    norm = np.sqrt(np.einsum("pi,pi->p", n, n))
    # Coal's normal is unit; recompute from witnesses if it is degenerate
    bad = norm < 0.5
    if bad.any():
        diff = p1[bad] - p2[bad]
        dn = np.linalg.norm(diff, axis=1, keepdims=True)
        n[bad] = np.where(dn > 1e-12, diff / np.maximum(dn, 1e-12) * np.sign(d[bad])[:, None], [1.0, 0, 0])
        norm = np.linalg.norm(n, axis=1)
    n = n / norm[:, None]
    core = p1 + geometry.radii[g][:, None] * n
    return PairDistances(g, o, np.full(len(g), -1, dtype=np.int64), d, p1, p2, n, core)


def point_primitive_distances(
    geometry: ProtectedGeometry,
    geometry_index: np.ndarray,
    points: np.ndarray,
    half_extents: np.ndarray | None = None,
):
    """Exact signed distance of points to primitives, one (primitive, point) pair per row.

    Returns ``(distance (P,), robot_point (P,3), normal (P,3), core_point (P,3))``.
    """
    if half_extents is None:
        half_extents = geometry.local_half_extents
    geometry_index = np.asarray(geometry_index, dtype=np.int64)
    R = geometry.rotations.take(geometry_index, axis=0)
    c = geometry.positions.take(geometry_index, axis=0)
    H = half_extents.take(geometry_index, axis=0)
    r = geometry.radii.take(geometry_index)
    xl = np.einsum("pj,pja->pa", points - c, R)  # R^T (x - c)
    ql = np.minimum(np.maximum(xl, -H), H)
    diff_l = ql - xl
    dist = np.sqrt(np.einsum("pi,pi->p", diff_l, diff_l))
    d = dist - r
    if len(dist) == 0 or dist.min() > 1e-12:
        n_l = diff_l / dist[:, None]
    else:
        outside = dist > 1e-12
        n_l = np.empty_like(diff_l)
        n_l[outside] = diff_l[outside] / dist[outside, None]
        inside = ~outside
        xi, hi = xl[inside], H[inside]
        is_box = geometry.kinds[geometry_index[inside]] == BOX
        depth = hi - np.abs(xi)
        k = np.argmin(np.where(hi > 0, depth, np.inf), axis=1)
        rows = np.arange(len(k))
        sgn = np.where(xi[rows, k] >= 0, 1.0, -1.0)
        nl = np.zeros_like(xi)
        # a box penetrated by the point: push the point out through the nearest face
        nl[rows, k] = -sgn
        qi = xi.copy()
        qi[rows, k] = np.where(is_box, sgn * hi[rows, k], qi[rows, k])
        # a point exactly on a capsule axis / sphere centre: any direction, take local x
        nl[~is_box] = [1.0, 0.0, 0.0]
        n_l[inside] = nl
        ql[inside] = qi
        d[inside] = np.where(is_box, -depth[rows, k], -r[inside])
    # back to the base frame: normal R n_l and core point c + R q_l
    n = np.einsum("pj,paj->pa", n_l, R)
    core = np.einsum("pj,paj->pa", ql, R)
    core += c
    robot = core - r[:, None] * n
    return d, robot, n, core


def _band_of(band, order: np.ndarray):
    """The band of the primitives ``order`` (a scalar band applies to all)."""
    band = np.asarray(band, dtype=float)
    return band.take(order) if band.ndim else band


def _candidates_float32(geometry, cloud, detection_range, geometry_mask, band, points32h=None):
    """(primitive, point) pairs whose float32 core distance is within the limit.

    Limit per primitive: ``range + r``, and with ``band`` also ``min core distance + band``.
    ``points32h`` (4, N): the homogeneous float32 points to use (default the cloud's, in
    valid-point order; pass a sorted copy to get the candidates in that order).
    Returns (geometry index (M,), point index (M,), float32 squared core distance (M,),
    float32 squared nearest core distance per primitive (G,), inf where not computed); the
    candidates are ordered by cull row (``geometry.cull_order``), then point index.
    """
    order = geometry.cull_order
    if geometry_mask is not None:
        order = order[geometry_mask[order]]
    if points32h is None:
        points32h = cloud.points32h
    m, n = len(order), points32h.shape[1]
    if m == 0 or n == 0:
        z = np.zeros(0, dtype=np.int64)
        return z, z, np.zeros(0, dtype=np.float32), np.full(geometry.size, np.inf, dtype=np.float32)
    kinds = geometry.kinds[order]
    n_box = int(np.count_nonzero(kinds == BOX))
    n_clamp_z = n_box + int(np.count_nonzero(kinds == CAPSULE))
    R = geometry.rotations[order]
    c = geometry.positions[order]
    # row (axis a, primitive k): x -> (R_k^T (x - c_k))_a, rows grouped by axis
    M = np.empty((3, m, 4))
    M[:, :, :3] = R.transpose(2, 0, 1)
    M[:, :, 3] = -np.einsum("kja,kj->ak", R, c)
    M32 = M.reshape(3 * m, 4).astype(np.float32)
    H32 = geometry.local_half_extents[order].T.astype(np.float32)  # (3, m)
    xl = geometry.scratch("cull_local", (3 * m, n), np.float32)
    np.matmul(M32, points32h, out=xl)
    # clamp excess max(|x_a| - H_a, 0) only where H_a > 0 (boxes: all axes, capsules: z)
    for a, cnt in ((0, n_box), (1, n_box), (2, n_clamp_z)):
        if cnt:
            s = xl[a * m : a * m + cnt]
            np.abs(s, out=s)
            np.subtract(s, H32[a, :cnt, None], out=s)
            np.maximum(s, np.float32(0.0), out=s)
    np.multiply(xl, xl, out=xl)
    d2 = geometry.scratch("cull_d2", (m, n), np.float32)
    np.add(xl[:m], xl[m : 2 * m], out=d2)
    np.add(d2, xl[2 * m :], out=d2)
    rowmin = d2.min(axis=1)
    limit = detection_range + geometry.radii[order]
    if band is not None:
        nearest = np.sqrt(rowmin.astype(float))
        limit = np.minimum(limit, nearest + _band_of(band, order))
    limit = limit + _CULL_SLACK
    keep = geometry.scratch("cull_keep", (m, n), np.bool_)
    np.less_equal(d2, (limit * limit).astype(np.float32)[:, None], out=keep)
    flat = keep.ravel().nonzero()[0]
    ri, pi = np.divmod(flat, n)
    nearest2 = np.full(geometry.size, np.inf, dtype=np.float32)
    nearest2[order] = rowmin
    return order.take(ri), pi, (d2.reshape(-1)).take(flat), nearest2


def _core_distance2_32(C: np.ndarray, X: np.ndarray) -> np.ndarray:
    """float32 squared core distance (n,) of points X (3, n) for per-column coefficients C
    (15, n): R (row j*3 + a = R_ja), R^T c, H (all in the same frame as X)."""
    loc = C[0:3] * X[0]
    tmp = C[3:6] * X[1]
    loc += tmp
    np.multiply(C[6:9], X[2], out=tmp)
    loc += tmp
    loc -= C[9:12]
    np.abs(loc, out=loc)
    loc -= C[12:15]
    np.maximum(loc, np.float32(0.0), out=loc)
    np.multiply(loc, loc, out=loc)
    dd = loc[0] + loc[1]
    dd += loc[2]
    return dd


def _ball_candidates(geometry, grid, detection_range, geometry_mask, band):
    """As :func:`_candidates_float32` (same candidates and float32 distances, up to float32
    rounding), with the point indices as sorted positions of ``grid``, without the dense
    pass over every (primitive, point) pair.

    1. Ball distances (float32, one matmul): ``|x - c|^2`` of every point to every
       primitive's centre c, as rows ``[-2 (c - o), |c - o|^2, 1] @ [x - o; 1; |x - o|^2]``
       (o the cloud's centre). The core distance of each primitive's centre-nearest point
       bounds its nearest core distance from above (U).
    2. Ball cull: a point whose core distance is within ``L = min(range + r, U + band)``
       lies within ``T = rho + L`` of c (rho: the core's bounding radius); the test
       ``|x - c|^2 <= T^2`` keeps a margin above float32 rounding, so no such point is lost.
    3. Pair pass (float32, in the cloud's centred frame): the core distance of every
       surviving pair; pairs beyond ``min(range + r, D + band)`` (+ slack, D the minimum:
       the nearest point survives) are dropped, as in the dense pass.
    """
    order = geometry.cull_order
    if geometry_mask is not None:
        order = order[geometry_mask[order]]
    m, n = len(order), grid.points_soa.shape[1]
    nearest2 = np.full(geometry.size, np.inf, dtype=np.float32)
    z = np.zeros(0, dtype=np.int64)
    if m == 0 or n == 0:
        return z, z, np.zeros(0, dtype=np.float32), nearest2
    R = geometry.rotations.take(order, axis=0)  # (m, 3, 3)
    H = geometry.local_half_extents.take(order, axis=0)  # (m, 3)
    co = geometry.positions.take(order, axis=0) - grid.origin
    # coefficient rows per primitive (centred frame): R (row j*3 + a = R_ja), R^T (c - o), H
    coef = np.empty((15, m))
    coef[:9] = R.reshape(m, 9).T
    coef[9:12] = np.einsum("kja,kj->ak", R, co)
    coef[12:] = H.T
    coef = coef.astype(np.float32)
    X32 = grid.sphere32[:3]
    cc = np.einsum("ka,ka->k", co, co)
    A = np.empty((m, 5), dtype=np.float32)
    A[:, :3] = -2.0 * co
    A[:, 3] = cc
    A[:, 4] = 1.0
    S = geometry.scratch("ball_test", (m, n), np.float32)
    np.matmul(A, grid.sphere32, out=S)  # |x - c|^2 up to float32 rounding
    limit = detection_range + geometry.radii.take(order)
    if band is not None:
        probe = S.argmin(axis=1)
        upper = np.sqrt(_core_distance2_32(coef, X32.take(probe, axis=1)).astype(float))
        limit = np.minimum(limit, upper + _band_of(band, order))
    T = np.sqrt(np.einsum("ka,ka->k", H, H)) + limit + 2.0 * _CULL_SLACK
    # float32 rounding of the five-term row product is below 1e-6 of the sum of magnitudes
    eps = 4e-6 * ((grid.radius + np.sqrt(cc)) ** 2 + T * T)
    near = geometry.scratch("ball_near", (m, n), np.bool_)
    np.less_equal(S, (T * T + eps).astype(np.float32)[:, None], out=near)
    sel = near.ravel().nonzero()[0]
    if len(sel) == 0:
        return z, z, np.zeros(0, dtype=np.float32), nearest2
    bounds = np.searchsorted(sel, np.arange(m + 1) * n)
    row_pairs = np.diff(bounds)
    pos = sel - np.arange(0, m * n, n).repeat(row_pairs)
    present = row_pairs.nonzero()[0]
    row_pairs = row_pairs.take(present)
    # rows are runs: repeat each present row's coefficients over its pairs
    d2 = _core_distance2_32(coef.take(present, axis=1).repeat(row_pairs, axis=1), X32.take(pos, axis=1))
    low2 = np.minimum.reduceat(d2, bounds.take(present))
    limit = limit.take(present)
    if band is not None:
        limit = np.minimum(limit, np.sqrt(low2.astype(float)) + _band_of(band, order.take(present)))
    limit += _CULL_SLACK
    keep = (d2 <= (limit * limit).astype(np.float32).repeat(row_pairs)).nonzero()[0]
    g_present = order.take(present)
    nearest2[g_present] = low2
    g = g_present.repeat(row_pairs)
    if len(keep) == len(d2):
        return g, pos, d2, nearest2
    return g.take(keep), pos.take(keep), d2.take(keep), nearest2


def cloud_distances(
    geometry: ProtectedGeometry,
    cloud: PointCloudObstacles,
    detection_range: float,
    cluster_size: float | None = None,
    max_points_per_geometry: int | None = None,
    geometry_mask: np.ndarray | None = None,
    band: np.ndarray | float | None = None,
) -> PairDistances:
    """Exact distances from each protected primitive to the cloud points in range.

    With ``cluster_size``, one pair per (primitive, cell) cluster with its offset tau (see the
    module docstring; rigorous), plus every point tied with the primitive's exact minimum;
    ``max_points_per_geometry`` caps the clusters per primitive by merging the farthest.
    ``band`` keeps only points within ``band`` [m] of each primitive's nearest point. The
    per-primitive minimum distance is always exact.
    """
    pts = cloud.valid_points
    if len(pts) == 0:
        return _empty(cloud.n_ignored)
    if cluster_size is None:
        gi, pi, d2f, nearest2 = _candidates_float32(geometry, cloud, detection_range, geometry_mask, band)
        if len(gi) == 0:
            return _empty(cloud.n_ignored)
        x = pts.take(pi, axis=0)
        d, robot, normal, core = point_primitive_distances(geometry, gi, x)
        sel = (d <= detection_range).nonzero()[0]
        return PairDistances(gi[sel], np.full(len(sel), CLOUD, dtype=np.int64), pi[sel], d[sel], robot[sel],
                             x[sel], normal[sel], core[sel], cloud.n_ignored)
    # the cloud sorted by cell (once per cloud): the candidates, ordered by primitive then
    # sorted point, form one contiguous run per (primitive, cell) cluster
    grid = cloud.grid(cluster_size)
    gi, pj, d2f, nearest2 = _ball_candidates(geometry, grid, detection_range, geometry_mask, band)
    m = len(gi)
    if m == 0:
        return _empty(cloud.n_ignored)
    X = grid.points_soa.take(pj, axis=1)  # (3, m) float64
    ck = grid.key.take(pj)
    brk = (gi[1:] != gi[:-1]) | (ck[1:] != ck[:-1])
    inv = np.zeros(m, dtype=np.int64)
    np.cumsum(brk, out=inv[1:])
    starts = np.empty(int(inv[-1]) + 1, dtype=np.int64)
    starts[0] = 0
    starts[1:] = brk.nonzero()[0] + 1
    # representative: the float32-nearest member (the first one on ties)
    low32 = np.minimum.reduceat(d2f, starts)
    rep = np.minimum.reduceat(np.where(d2f <= low32.take(inv), np.arange(m), m), starts)
    contiguous = True
    if max_points_per_geometry is not None:
        inv2, rep2 = _cap_groups(inv, rep, gi, d2f, int(max_points_per_geometry))
        contiguous = inv2 is inv
        inv, rep = inv2, rep2
    # near-ties of the float32 minimum are evaluated exactly: the minimum per primitive is exact
    tie_r = np.sqrt(nearest2.astype(float)) + 2.0 * _CULL_SLACK
    mark = d2f <= (tie_r * tie_r).take(gi)
    mark[rep] = True
    ev = mark.nonzero()[0]
    g_ev = gi.take(ev)
    d_ev, robot_ev, n_ev, core_ev = point_primitive_distances(geometry, g_ev, X.take(ev, axis=1).T)
    slot = np.empty(m, dtype=np.int64)
    slot[ev] = np.arange(len(ev))
    rs = slot.take(rep)
    # tau of each cluster with its representative's exact normal: max n*^T x - n*^T p*
    n_mem = n_ev.T.take(rs.take(inv), axis=1)
    proj = n_mem[0] * X[0]
    proj += n_mem[1] * X[1]
    proj += n_mem[2] * X[2]
    if contiguous:
        top = np.maximum.reduceat(proj, starts)
    else:
        top = np.full(len(rep), -np.inf)
        np.maximum.at(top, inv, proj)
    tau = np.maximum(top - proj.take(rep), 0.0)  # the same arithmetic: 0 where p* is the top
    low = np.full(geometry.size, np.inf)
    np.minimum.at(low, g_ev, d_ev)
    # a cluster whose bound would undercut the primitive's minimum (d* - tau < min d) is
    # split into its points (tau 0): the clusters never tighten the nearest point's row
    split = d_ev.take(rs) - tau < low.take(gi.take(rep))
    tau_ev = np.zeros(len(ev))
    tau_ev[rs] = np.where(split, 0.0, tau)
    extra = (split.take(inv) & ~mark).nonzero()[0] if split.any() else ev[:0]
    rows_o = np.concatenate((ev, extra))  # candidate rows of the pairs: marked, then split members
    g_o = gi.take(rows_o)
    x_o = X.take(rows_o, axis=1).T
    p_o = grid.order.take(pj.take(rows_o))
    if len(extra):
        d_x, robot_x, n_x, core_x = point_primitive_distances(geometry, g_o[len(ev):], x_o[len(ev):])
        d_o, robot_o = np.concatenate((d_ev, d_x)), np.concatenate((robot_ev, robot_x))
        n_o, core_o = np.concatenate((n_ev, n_x)), np.concatenate((core_ev, core_x))
        tau_o = np.concatenate((tau_ev, np.zeros(len(extra))))
    else:
        d_o, robot_o, n_o, core_o, tau_o = d_ev, robot_ev, n_ev, core_ev, tau_ev
    out = d_o - tau_o <= detection_range
    if not out.all():
        keep = out.nonzero()[0]
        g_o, p_o, d_o, robot_o, x_o, n_o, core_o, tau_o = (
            g_o[keep], p_o[keep], d_o[keep], robot_o[keep], x_o[keep], n_o[keep], core_o[keep], tau_o[keep])
    return PairDistances(
        g_o, np.full(len(g_o), CLOUD, dtype=np.int64), p_o, d_o, robot_o, np.ascontiguousarray(x_o), n_o, core_o,
        cloud.n_ignored, tau_o,
    )


def _group_nearest(key: np.ndarray, value: np.ndarray):
    """(inverse (M,) group of each member, rep (K,) index of each group's smallest value)."""
    _, inv = np.unique(key, return_inverse=True)
    k = int(inv.max()) + 1
    low = np.full(k, np.inf, dtype=value.dtype)
    np.minimum.at(low, inv, value)
    is_min = (value <= low[inv]).nonzero()[0]
    rep = np.full(k, -1, dtype=np.int64)
    np.maximum.at(rep, inv[is_min], is_min)  # one representative per group, deterministic
    return inv, rep


def _cap_groups(inv, rep, gi, value, cap: int):
    """Keep the cap - 1 nearest groups of each primitive, merge the rest into one group."""
    g_of = gi[rep]
    order = np.lexsort((value[rep], g_of))
    gs = g_of[order]
    start = np.ones(len(gs), dtype=bool)
    start[1:] = gs[1:] != gs[:-1]
    rank = np.arange(len(gs)) - np.maximum.accumulate(np.where(start, np.arange(len(gs)), 0))
    merged = np.zeros(len(rep), dtype=bool)
    merged[order] = rank >= max(cap - 1, 0)
    if not merged.any():
        return inv, rep
    return _group_nearest(np.where(merged[inv], -1 - gi, inv), value)


def compute_distances(
    geometry: ProtectedGeometry,
    primitives: PrimitiveObstacles | None = None,
    cloud: PointCloudObstacles | None = None,
    detection_range: float = 0.4,
    cluster_size: float | None = None,
    max_points_per_geometry: int | None = None,
    geometry_mask: np.ndarray | None = None,
    band: np.ndarray | float | None = None,
) -> PairDistances:
    """All pairs in range, primitives first, then cloud points (call ``geometry.update`` first).

    ``geometry_mask`` (G,) bool restricts the robot primitives considered; ``cluster_size``,
    ``max_points_per_geometry`` and ``band`` act on the cloud (see :func:`cloud_distances`).
    """
    parts = []
    n_ignored = 0
    if primitives is not None and len(primitives):
        parts.append(primitive_distances(geometry, primitives, detection_range, geometry_mask))
    if cloud is not None:
        parts.append(
            cloud_distances(
                geometry, cloud, detection_range, cluster_size, max_points_per_geometry, geometry_mask, band
            )
        )
        n_ignored = cloud.n_ignored
    return _concat(parts, n_ignored)
