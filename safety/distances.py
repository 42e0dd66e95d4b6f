"""Signed distances between protected robot primitives and obstacles, with witnesses.

For every pair (robot primitive i, obstacle j) closer than ``detection_range``:

* ``distance`` d: signed distance in [m] (negative when penetrating),
* ``robot_point`` p, ``obstacle_point`` o: nearest points, base frame,
* ``normal`` n: unit vector from the obstacle to the robot, ``p - o = d n``; moving the
  robot part by a small displacement e changes d by ``n^T e`` to first order,
* ``core_point`` c = p + r n: the witness on the primitive's core (centre / segment / box
  surface), used by the barrier rows.

Primitives go through Coal (``coal.distance``, signed on penetration; Coal's normal points
from object 1 to object 2 and the robot part is object 1, so ``n = -normal``). Point clouds
use exact float64 point-to-primitive maths in each primitive's local frame: the core point is
the clamp of the local point to ``[-H, H]`` with H = 0 (sphere), (0, 0, half_length)
(capsule) or the box half-extents, and points inside a box get the nearest face. Candidates
are culled by a float32 bounding-sphere test (inflated, so it never drops a point within
range); no octree is used (Coal's octree distances are conservative by up to res*sqrt(3) and
return swapped witnesses, see stack_notes).

To keep the QP small, cloud pairs are then reduced: per (primitive, cubic cell of side
``cluster_size``) only the nearest point is kept, and per primitive only the
``max_points_per_geometry`` nearest cells. The per-primitive minimum distance is always kept,
so the minimum reported over the cloud is exact, never an overestimate. Set
``cluster_size=None, max_points_per_geometry=None`` to keep every point in range.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np

from .geometry import BOX, CAPSULE, ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles

#: obstacle index used for point-cloud pairs (the point index is in ``point_index``)
CLOUD = -1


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

    def __len__(self) -> int:
        return len(self.distance)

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
        return PairDistances(*[getattr(p, f) for f in _FIELDS], n_ignored)
    return PairDistances(*[np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS], n_ignored)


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


def primitive_distances(
    geometry: ProtectedGeometry,
    obstacles: PrimitiveObstacles,
    detection_range: float,
    geometry_mask: np.ndarray | None = None,
) -> PairDistances:
    """Coal distances between every protected primitive and every obstacle primitive in range."""
    if obstacles is None or len(obstacles) == 0:
        return _empty()
    centre_gap = np.linalg.norm(
        geometry.positions[:, None, :] - obstacles.positions[None, :, :], axis=2
    )
    lower = centre_gap - geometry.bounding_radii[:, None] - obstacles.bounding_radii[None, :]
    near = lower <= detection_range
    if geometry_mask is not None:
        near &= geometry_mask[:, None]
    gi, oi = np.nonzero(near)
    req = coal.DistanceRequest()
    rows = []
    for g, o in zip(gi.tolist(), oi.tolist()):
        res = coal.DistanceResult()
        d = coal.distance(
            geometry.shapes[g], geometry.transforms[g], obstacles.shapes[o], obstacles.transforms[o], req, res
        )
        if d > detection_range:
            continue
        rows.append((g, o, d, res.getNearestPoint1(), res.getNearestPoint2(), res.normal))
    if not rows:
        return _empty()
    g = np.array([r[0] for r in rows], dtype=np.int64)
    o = np.array([r[1] for r in rows], dtype=np.int64)
    d = np.array([r[2] for r in rows], dtype=float)
    p1 = np.array([r[3] for r in rows], dtype=float)
    p2 = np.array([r[4] for r in rows], dtype=float)
    n = -np.array([r[5] for r in rows], dtype=float)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    # Coal's normal is unit; recompute from witnesses if it is degenerate
    bad = norm[:, 0] < 0.5
    if np.any(bad):
        diff = p1[bad] - p2[bad]
        dn = np.linalg.norm(diff, axis=1, keepdims=True)
        n[bad] = np.where(dn > 1e-12, diff / np.maximum(dn, 1e-12) * np.sign(d[bad])[:, None], [1.0, 0, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / norm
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
    R = geometry.rotations[geometry_index]
    c = geometry.positions[geometry_index]
    H = half_extents[geometry_index]
    r = geometry.radii[geometry_index]
    xl = np.einsum("pji,pj->pi", R, points - c)  # R^T (x - c)
    ql = np.clip(xl, -H, H)
    diff_l = ql - xl
    dist = np.sqrt(np.einsum("pi,pi->p", diff_l, diff_l))
    outside = dist > 1e-12
    n_l = np.empty_like(diff_l)
    n_l[outside] = diff_l[outside] / dist[outside, None]
    d = dist - r
    inside = ~outside
    if np.any(inside):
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
    n = np.einsum("pij,pj->pi", R, n_l)
    core = c + np.einsum("pij,pj->pi", R, ql)
    robot = core - r[:, None] * n
    return d, robot, n, core


def _cull_float32(geometry, cloud, detection_range, geometry_mask):
    """Float32 squared core distances of every (primitive, point) pair, and the pairs in range.

    ``|max(|R^T (x - c)| - H, 0)|^2`` is the exact squared point-to-core distance up to float32
    rounding (about 1e-7 m^2 here); a 1 mm slack on the range keeps the cull conservative, and
    kept pairs are recomputed in float64. Returns (flat indices into (G, N), d2 at those).
    """
    ph = cloud.points32h  # (4, N): homogeneous, float32
    g = geometry.size
    R = geometry.rotations
    # row (axis a, primitive k): x -> (R_k^T (x - c_k))_a ; rows grouped by axis
    M = np.empty((3, g, 4))
    M[:, :, :3] = R.transpose(2, 0, 1)  # M[a, k, :3] = R_k[:, a]
    M[:, :, 3] = -np.einsum("kja,kj->ak", R, geometry.positions)
    xl = M.reshape(3 * g, 4).astype(np.float32) @ ph
    np.abs(xl, out=xl)
    xl -= geometry._half_extents32_by_axis
    np.maximum(xl, np.float32(0.0), out=xl)
    xl *= xl
    d2 = xl[:g]
    d2 += xl[g : 2 * g]
    d2 += xl[2 * g :]
    reach = (detection_range + geometry.radii + 1e-3).astype(np.float32)
    limit = reach * reach
    if geometry_mask is not None:
        limit = np.where(geometry_mask, limit, np.float32(-1.0))
    flat = np.flatnonzero(d2 <= limit[:, None])
    return flat, d2.reshape(-1)[flat]


def _first_per_group(key: np.ndarray, value: np.ndarray, tol: float) -> np.ndarray:
    """Indices whose value is within ``tol`` of the smallest value of their key group."""
    # one float64 sort key: values are squared distances below 4 m^2 (range-limited)
    order = np.argsort(key * 4.0 + np.minimum(value, 3.999), kind="stable")
    ks, vs = key[order], value[order]
    start = np.ones(len(ks), dtype=bool)
    start[1:] = ks[1:] != ks[:-1]
    group_min = vs[np.maximum.accumulate(np.where(start, np.arange(len(ks)), 0))]
    return order[vs <= group_min + tol]


def cloud_distances(
    geometry: ProtectedGeometry,
    cloud: PointCloudObstacles,
    detection_range: float,
    cluster_size: float | None = 0.03,
    max_points_per_geometry: int | None = 32,
    geometry_mask: np.ndarray | None = None,
) -> PairDistances:
    """Exact distances from each protected primitive to the cloud points in range (reduced).

    Reduction (optional): per (primitive, cell of side ``cluster_size``) the nearest point,
    then per primitive the ``max_points_per_geometry`` nearest cells. Selection runs on float32
    squared distances with a 1e-6 m^2 tie allowance (near-ties are all kept and resolved in
    float64), so the per-primitive minimum is the exact one.
    """
    pts = cloud.valid_points
    n = len(pts)
    if n == 0:
        return _empty(cloud.n_ignored)
    flat, d2 = _cull_float32(geometry, cloud, detection_range, geometry_mask)
    if len(flat) == 0:
        return _empty(cloud.n_ignored)
    gi, pi = np.divmod(flat, n)
    tol2 = 1e-6
    if cluster_size:
        cells = cloud.cells(cluster_size)
        key = gi * (int(cells.max()) + 1) + cells[pi]
        sel = _first_per_group(key, d2, tol2)
        gi, pi, d2 = gi[sel], pi[sel], d2[sel]
    if max_points_per_geometry:
        order = np.argsort(gi * 4.0 + np.minimum(d2, 3.999))
        gs, vs = gi[order], d2[order]
        start = np.ones(len(gs), dtype=bool)
        start[1:] = gs[1:] != gs[:-1]
        first = np.maximum.accumulate(np.where(start, np.arange(len(gs)), 0))
        last = np.append(np.flatnonzero(start)[1:], len(gs)) - 1
        # the K-th smallest value of each primitive's group, then every near-tie of it (points
        # inside a box all read 0 in this form; their float64 depths differ)
        kth = np.minimum(first + max_points_per_geometry - 1, last[np.cumsum(start) - 1])
        sel = order[vs <= vs[kth] + tol2]
        gi, pi = gi[sel], pi[sel]
    x = pts[pi]
    d, robot, normal, core = point_primitive_distances(geometry, gi, x)
    keep = d <= detection_range
    if cluster_size:
        # resolve float32 near-ties exactly: one point per (primitive, cell)
        key = gi * (int(cells.max()) + 1) + cells[pi]
        keep &= _unique_min_mask(key, d)
    if max_points_per_geometry:
        keep &= _rank_mask(gi, np.where(keep, d, np.inf)) < max_points_per_geometry
    sel = np.flatnonzero(keep)
    return PairDistances(
        gi[sel],
        np.full(len(sel), CLOUD, dtype=np.int64),
        pi[sel],
        d[sel],
        robot[sel],
        x[sel],
        normal[sel],
        core[sel],
        cloud.n_ignored,
    )


def _unique_min_mask(key: np.ndarray, value: np.ndarray) -> np.ndarray:
    order = np.lexsort((value, key))
    ks = key[order]
    first = np.ones(len(ks), dtype=bool)
    first[1:] = ks[1:] != ks[:-1]
    mask = np.zeros(len(key), dtype=bool)
    mask[order[first]] = True
    return mask


def _rank_mask(group: np.ndarray, value: np.ndarray) -> np.ndarray:
    order = np.lexsort((value, group))
    gs = group[order]
    start = np.ones(len(gs), dtype=bool)
    start[1:] = gs[1:] != gs[:-1]
    rank_sorted = np.arange(len(gs)) - np.maximum.accumulate(np.where(start, np.arange(len(gs)), 0))
    rank = np.empty(len(group), dtype=np.int64)
    rank[order] = rank_sorted
    return rank


def compute_distances(
    geometry: ProtectedGeometry,
    primitives: PrimitiveObstacles | None = None,
    cloud: PointCloudObstacles | None = None,
    detection_range: float = 0.4,
    cluster_size: float | None = 0.03,
    max_points_per_geometry: int | None = 32,
    geometry_mask: np.ndarray | None = None,
) -> PairDistances:
    """All pairs in range, primitives first, then cloud points (call ``geometry.update`` first).

    ``geometry_mask`` (G,) bool restricts the robot primitives considered.
    """
    parts = []
    n_ignored = 0
    if primitives is not None and len(primitives):
        parts.append(primitive_distances(geometry, primitives, detection_range, geometry_mask))
    if cloud is not None:
        parts.append(
            cloud_distances(
                geometry, cloud, detection_range, cluster_size, max_points_per_geometry, geometry_mask
            )
        )
        n_ignored = cloud.n_ignored
    return _concat(parts, n_ignored)
