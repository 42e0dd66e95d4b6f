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

Candidate points (compiled kernel, :mod:`recal.safety.cloud_kernel`): the cloud is sorted by
cubic cell once; a cell is skipped when the core distance of its bounding-box centre minus its
half-diagonal (a lower bound on every member's, the core distance being 1-Lipschitz) exceeds
the limit; the points of the other cells get their exact float64 core distance, and every
point within 1e-4 m of the limit is kept, so no point in range is ever lost and the
per-primitive minimum is exact.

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
import numba as nb
import numpy as np

from .cloud_kernel import cloud_pairs
from .geometry import BOX, ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles

#: obstacle index used for point-cloud pairs (the point index is in ``point_index``)
CLOUD = -1

#: slack on the candidate limit [m]: a point this far beyond it is still evaluated exactly
_CULL_SLACK = 1e-4

#: cell side [m] of the cloud cull when no clusters are asked for
CULL_CELL = 0.1

@dataclass(frozen=True)
class PairDistances:
    """Distances of all robot-obstacle pairs in range (arrays of length P, base frame)."""

    geometry: np.ndarray  # (P,) int, index into ProtectedGeometry
    obstacle: np.ndarray  # (P,) int, index into PrimitiveObstacles, or CLOUD
    point_index: np.ndarray  # (P,) int, row of the caller's cloud array (``points``), -1 for primitives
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
        if p.n_ignored_points == n_ignored:
            return p
        return PairDistances(*[getattr(p, f) for f in _FIELDS], n_ignored, p.offset)
    offset = None
    if any(p.offset is not None for p in parts):
        offset = np.concatenate([p.offsets for p in parts])
    return PairDistances(*[np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS], n_ignored, offset)


_REQUEST = coal.DistanceRequest()  # default request: signed distance, no tolerance to tune


@nb.njit(cache=True)
def point_cylinder_distance(p, centre, axis, radius, half_length):
    """Exact signed distance [m] from point p (3,) to the solid cylinder (centre, unit axis,
    radius, half-length), and the unit normal from the cylinder to the point (the direction
    in which moving p increases the distance fastest; inside: toward the nearest face)."""
    rel = p - centre
    a = rel[0] * axis[0] + rel[1] * axis[1] + rel[2] * axis[2]
    w = rel - a * axis
    rho = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if rho > 1e-15:
        radial = w / rho
    else:  # on the axis: any direction across it
        helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        radial = helper - (helper @ axis) * axis
        radial /= np.sqrt(radial @ radial)
    cap = axis if a >= 0.0 else -axis
    out_r, out_a = rho - radius, abs(a) - half_length
    if out_r > 0.0 and out_a > 0.0:  # beyond the rim: distance to the circle edge
        d = np.sqrt(out_r * out_r + out_a * out_a)
        return d, (out_r * radial + out_a * cap) / d
    if out_r >= out_a:  # beside the curved face (or inside, nearer to it than to a cap)
        return out_r, radial
    return out_a, cap


@nb.njit(cache=True)
def _cylinder_support(n, centre, axis, cyl_radius, half_length):
    """max over the solid cylinder of n^T b (n unit)."""
    na = n @ axis
    return n @ centre + half_length * abs(na) + cyl_radius * np.sqrt(max(0.0, 1.0 - na * na))


@nb.njit(cache=True)
def _nearest_on_cylinder(p, centre, axis, cyl_radius, half_length):
    """The point of the solid cylinder nearest to p (p itself inside)."""
    rel = p - centre
    a = rel @ axis
    w = rel - a * axis
    rho = np.sqrt(w @ w)
    a = min(max(a, -half_length), half_length)
    if rho > cyl_radius:
        w = w * (cyl_radius / rho)
    return centre + a * axis + w


@nb.njit(cache=True)
def core_cylinder_distance(core, radius, rotation, position, half_extents, centre, axis, cyl_radius, half_length,
                           guess):
    """Signed distance [m] between a primitive ``core (+) ball(radius)`` and a solid cylinder,
    never above the exact one, with its normal n (cylinder -> primitive) and the index of the
    core vertex that supports it. The core: vertices (K, 3), equally the clamp box
    ``|R^T (x - t)| <= H`` (``rotation``, ``position``, ``half_extents``; base frame).

    For convex sets, ``sd(A, B) = max_{|n| = 1} f(n)`` with ``f(n) = min_{a in A} n^T a -
    max_{b in B} n^T b`` (the gap, or minus the overlap, along n), separated or not: every f(n)
    is a lower bound and the optimal n attains it. Here ``min_A n^T a = min_k n^T v_k - r`` and
    ``max_B n^T b = n^T c + l |n^T u| + rho sqrt(1 - (n^T u)^2)`` (axis u, half-length l, radius
    rho). f is taken at a few candidate normals, the largest kept: ``guess`` (Coal's), each
    vertex's exact point-cylinder normal, the axis both ways, and the direction of the nearest
    pair found by alternating projections between core and cylinder (separated shapes). A
    sphere (K = 1) is exact. Coal's own GJK answer overestimates by up to its tolerance (about
    2e-6 m) and its EPA normals on penetration can point the wrong way.
    """
    k = core.shape[0]
    if k == 1:
        d, n = point_cylinder_distance(core[0], centre, axis, cyl_radius, half_length)
        return d - radius, n, 0
    cands = np.empty((k + 4, 3))
    cands[0] = guess
    for v in range(k):
        cands[v + 1] = point_cylinder_distance(core[v], centre, axis, cyl_radius, half_length)[1]
    cands[k + 1], cands[k + 2] = axis, -axis
    # alternating projections from the core's centre: converges to a nearest pair when apart
    x = position.copy()
    b = x
    for _ in range(64):
        b = _nearest_on_cylinder(x, centre, axis, cyl_radius, half_length)
        local = rotation.T @ (b - position)
        for i in range(3):
            local[i] = min(max(local[i], -half_extents[i]), half_extents[i])
        x_new = position + rotation @ local
        step = x_new - x
        x = x_new
        if step @ step < 1e-30:
            break
    cands[k + 3] = x - b
    best, best_n, best_v = -np.inf, np.zeros(3), 0
    for c in range(k + 4):
        n = cands[c]
        norm = np.sqrt(n @ n)
        if not norm > 1e-12:
            continue
        n = n / norm
        lo, arg = np.inf, 0
        for v in range(k):
            t = n @ core[v]
            if t < lo:
                lo, arg = t, v
        f = lo - radius - _cylinder_support(n, centre, axis, cyl_radius, half_length)
        if f > best:
            best, best_n, best_v = f, n, arg
    return best, best_n, best_v


def certified_distance(geometry: ProtectedGeometry, g: int, shape, transform, coal_result=None,
                       rotation: np.ndarray | None = None, position: np.ndarray | None = None) -> tuple:
    """(signed distance, robot point, obstacle point, normal obstacle -> robot) of primitive g
    and an obstacle ``shape`` at ``transform`` (base frame), never above the exact distance by
    more than rounding: Coal's for the shapes it answers exactly, :func:`core_cylinder_distance`
    for a coal.Cylinder. The primitive is at the geometry's last update, or at ``rotation``,
    ``position`` when given. ``coal_result``: Coal's result for the same pair and pose if
    already computed (its normal is a candidate)."""
    if rotation is None:
        rotation, position = geometry.rotations[g], geometry.positions[g]
    if coal_result is None:
        coal_result = coal.DistanceResult()
        d = coal.distance(geometry.shapes[g], coal.Transform3s(rotation, position), shape, transform, _REQUEST,
                          coal_result)
        if type(shape) is not coal.Cylinder:
            return d, coal_result.getNearestPoint1(), coal_result.getNearestPoint2(), -np.asarray(coal_result.normal)
    rotation, position = np.ascontiguousarray(rotation, dtype=float), np.ascontiguousarray(position, dtype=float)
    core = position + geometry.local_vertices[g][geometry.vertex_mask[g]] @ rotation.T
    R = transform.getRotation()
    d, n, v = core_cylinder_distance(np.ascontiguousarray(core), float(geometry.radii[g]), rotation, position,
                                     geometry.local_half_extents[g], np.ascontiguousarray(transform.getTranslation()),
                                     np.ascontiguousarray(R[:, 2]), float(shape.radius), float(shape.halfLength),
                                     -np.asarray(coal_result.normal, dtype=float))
    p = core[v] - geometry.radii[g] * n
    return float(d), p, p - d * n, n


def primitive_distances(
    geometry: ProtectedGeometry,
    obstacles: PrimitiveObstacles,
    detection_range: float,
    geometry_mask: np.ndarray | None = None,
) -> PairDistances:
    """Coal distances between every protected primitive and every obstacle primitive in range."""
    if obstacles is None or len(obstacles) == 0:
        return _empty()
    # a lower bound on every distance (the primitive's bounding sphere against the obstacle's
    # oriented bounds) within the range: Coal runs only on pairs that can be in range
    gi, oi = obstacles.bounds.near_pairs(geometry.positions, detection_range + geometry.bounding_radii, geometry_mask)
    if len(gi) == 0:
        return _empty()
    shapes, tfs = geometry.shapes, geometry.transforms
    oshapes, otfs = obstacles.shapes, obstacles.transforms
    res = coal.DistanceResult()
    d, w = [], []  # per candidate pair: distance; per pair in range: robot point, obstacle point, Coal's normal
    for g, o in zip(gi.tolist(), oi.tolist()):
        res.clear()
        dk = coal.distance(shapes[g], tfs[g], oshapes[o], otfs[o], _REQUEST, res)
        if type(oshapes[o]) is coal.Cylinder:  # Coal's GJK / EPA answer is not exact here
            dk, p1, p2, n = certified_distance(geometry, g, oshapes[o], otfs[o], res)
            if dk <= detection_range:
                w += (p1, p2, -n)  # as Coal's: normal robot -> obstacle
        elif dk <= detection_range:
            w += (res.getNearestPoint1(), res.getNearestPoint2(), res.normal.copy())  # normal: a view of res
        d.append(dk)
    if not w:
        return _empty()
    m = len(w) // 3
    # the fields are filled in one compiled pass (numba boxes a returned array in ~0.3 us, 4x an np.empty)
    out = PairDistances(np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.full(m, -1, dtype=np.int64),
                        np.empty(m), np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3)))
    coal_pairs(gi, oi, np.array(d), float(detection_range), np.array(w), geometry.radii, out.geometry, out.obstacle,
               out.distance, out.robot_point, out.obstacle_point, out.normal, out.core_point)
    return out


@nb.njit(cache=True)
def coal_pairs(gi, oi, d, detection_range, w, radii, g_out, o_out, d_out, p1_out, p2_out, n_out, core_out):
    """The fields of :class:`PairDistances` (geometry, obstacle, distance, then
    :func:`coal_witnesses`' robot point, obstacle point, normal, core point, written to the
    ``*_out`` arrays) of the candidate pairs ``(gi, oi)`` whose distance ``d`` is at most
    ``detection_range``, from Coal's (nearest point 1, nearest point 2, normal) of those pairs
    in order (3 K, 3)."""
    kept = np.flatnonzero(d <= detection_range)
    radii_kept = np.empty(kept.shape[0])
    for k in range(kept.shape[0]):
        radii_kept[k] = radii[gi[kept[k]]]
    d_kept = d[kept]
    p1, p2, n, core = coal_witnesses(w.reshape(-1, 3, 3), d_kept, radii_kept)
    g_out[:], o_out[:], d_out[:] = gi[kept], oi[kept], d_kept
    p1_out[:], p2_out[:], n_out[:], core_out[:] = p1, p2, n, core


@nb.njit(cache=True)
def coal_witnesses(w, d, radii):
    """(robot points, obstacle points, unit normals obstacle -> robot, core points) (P, 3) from
    Coal's (nearest point 1, nearest point 2, normal) per pair (P, 3, 3); a degenerate normal is
    rebuilt from the witnesses (sign of the distance), or (1, 0, 0) when they coincide.

    Public because :func:`recal.safety.row_kernel.warm_up` compiles it with the other kernels."""
    m = w.shape[0]
    p1, p2, n, core = np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3))
    for k in range(m):
        norm = 0.0
        for i in range(3):
            p1[k, i], p2[k, i], n[k, i] = w[k, 0, i], w[k, 1, i], -w[k, 2, i]
            norm += n[k, i] * n[k, i]
        norm = np.sqrt(norm)
        if norm < 0.5:  # Coal's normal is unit unless degenerate
            diff = 0.0
            for i in range(3):
                diff += (p1[k, i] - p2[k, i]) ** 2
            diff = np.sqrt(diff)
            if diff > 1e-12:
                sign = 1.0 if d[k] >= 0.0 else -1.0
                for i in range(3):
                    n[k, i] = (p1[k, i] - p2[k, i]) / diff * sign
            else:
                n[k, 0], n[k, 1], n[k, 2] = 1.0, 0.0, 0.0
            norm = 1.0
        for i in range(3):
            n[k, i] /= norm
            core[k, i] = p1[k, i] + radii[k] * n[k, i]
    return p1, p2, n, core


def _band_array(geometry: ProtectedGeometry, band) -> np.ndarray:
    """``band`` as one value per primitive (inf: no band)."""
    if band is None:
        return np.full(geometry.size, np.inf)
    return np.broadcast_to(np.asarray(band, dtype=float), (geometry.size,)).copy()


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
    per-primitive minimum distance is always exact. Computed by the compiled kernel
    :func:`recal.safety.cloud_kernel.cloud_pairs`.
    """
    if len(cloud) == 0:
        return _empty(cloud.n_ignored)
    cells = cloud.grid(cluster_size or CULL_CELL)
    primitives = np.arange(geometry.size) if geometry_mask is None else np.flatnonzero(geometry_mask)
    # balls of radius rho around the points: the distance of core (+) ball(r) to a ball is that
    # of core (+) ball(r + rho) to its centre, so the kernel runs with the radii grown by rho
    rho = cloud.point_radius
    g, pos, d, robot, normal, core, tau = cloud_pairs(
        cells.points, cells.start, cells.centre, cells.radius, primitives, geometry.rotations,
        geometry.positions, geometry.local_half_extents, geometry.radii + rho if rho else geometry.radii,
        geometry.kinds == BOX, _band_array(geometry, band), float(detection_range), _CULL_SLACK,
        cluster_size is not None, int(max_points_per_geometry or 0))
    obstacle = cells.points.take(pos, axis=1).T
    if rho:  # witnesses back on the robot's surface and on the ball's (normal: obstacle -> robot)
        robot += rho * normal
        obstacle = obstacle + rho * normal
    return PairDistances(g, np.full(len(g), CLOUD, dtype=np.int64), cloud.source_rows(cells.order.take(pos)), d, robot,
                         obstacle, normal, core, cloud.n_ignored, tau if cluster_size is not None else None)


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
