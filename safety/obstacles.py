"""Obstacles in the robot base frame: exact primitives (privileged) or a perceived point cloud.

Both kinds are plain containers; distances to them are computed in
:mod:`recal.safety.distances`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import coal
import numba as nb
import numpy as np
import pinocchio as pin

from .cloud_kernel import sort_cells


def _as_transform(placement) -> coal.Transform3s:
    if isinstance(placement, coal.Transform3s):
        return coal.Transform3s(placement)
    if isinstance(placement, pin.SE3):
        return coal.Transform3s(placement.rotation, placement.translation)
    m = np.asarray(placement, dtype=float)
    if m.shape == (3,):
        return coal.Transform3s(np.eye(3), m)
    if m.shape != (4, 4):
        raise ValueError("placements: each entry must be pin.SE3, a 4 x 4 matrix or a (3,) position")
    return coal.Transform3s(m[:3, :3], m[:3, 3])


class PrimitiveObstacles:
    """Convex Coal shapes with base-frame placements.

    Args:
        shapes: coal shapes (Box, Sphere, Capsule, Cylinder, Ellipsoid, Convex, Halfspace...).
        placements: one pose per shape (``pin.SE3``, 4 x 4 matrix or a (3,) position).
        names: optional names (default ``obstacle_<k>``).
    """

    def __init__(self, shapes, placements, names: list[str] | None = None) -> None:
        shapes = list(shapes)
        placements = list(placements)
        if len(placements) != len(shapes):
            raise ValueError(
                f"placements: expected {len(shapes)} placements (one per shape), got {len(placements)}"
            )
        if names is None:
            names = [f"obstacle_{k}" for k in range(len(shapes))]
        names = list(names)
        if len(names) != len(shapes):
            raise ValueError(f"names: expected {len(shapes)} names, got {len(names)}")
        self.shapes = shapes
        self.names = names
        self.transforms = [_as_transform(p) for p in placements]
        self.positions = np.array([tf.getTranslation() for tf in self.transforms]).reshape(-1, 3)
        radii = []
        for s in shapes:
            if isinstance(s, coal.Halfspace) or isinstance(s, coal.Plane):
                radii.append(np.inf)
                continue
            s.computeLocalAABB()
            radii.append(float(s.aabb_radius) + float(np.linalg.norm(s.aabb_center)))
        self.bounding_radii = np.array(radii, dtype=float)

    def __len__(self) -> int:
        return len(self.shapes)

    @property
    def bounds(self) -> "ObstacleBounds":
        """The oriented bounds of every obstacle (built on first use), for culling."""
        if getattr(self, "_bounds", None) is None:
            self._bounds = ObstacleBounds(self)
        return self._bounds

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "PrimitiveObstacles":
        """The same obstacles seen from another frame: ``x' = R x + t`` applied to each pose."""
        R, t = np.asarray(rotation, float), np.asarray(translation, float)
        T = coal.Transform3s(R, t)
        out = PrimitiveObstacles(self.shapes, [T * tf for tf in self.transforms], self.names)
        out._bounds = self.bounds.moved(R, t, out.transforms)  # built once per scene, moved per step
        return out


class ObstacleBounds:
    """Oriented bounding boxes (plus a radius) of primitive obstacles, for a vectorised cull.

    Every obstacle lies within ``radius`` of the box ``|R^T (x - c)| <= half``: box (its
    half-sides, radius 0), cylinder (r, r, h/2), capsule (0, 0, h/2) and radius r, sphere
    (0, 0, 0) and r, anything else its bounding sphere. ``index`` selects obstacles.
    """

    def __init__(self, obstacles: PrimitiveObstacles, index=None) -> None:
        self.index = np.arange(len(obstacles)) if index is None else np.asarray(index, dtype=np.int64)
        self.shapes = [obstacles.shapes[i] for i in self.index]
        self.transforms = [obstacles.transforms[i] for i in self.index]
        n = len(self.index)
        self.rotations = np.zeros((n, 3, 3))
        self.centres = np.zeros((n, 3))
        self.half = np.zeros((n, 3))
        self.radius = np.zeros(n)
        for k, (s, tf) in enumerate(zip(self.shapes, self.transforms)):
            self.rotations[k] = tf.getRotation()
            self.centres[k] = tf.getTranslation()
            if isinstance(s, coal.Box):
                self.half[k] = np.asarray(s.halfSide)
            elif isinstance(s, coal.Cylinder):
                self.half[k] = (s.radius, s.radius, s.halfLength)
            elif isinstance(s, coal.Capsule):
                self.half[k] = (0.0, 0.0, s.halfLength)
                self.radius[k] = s.radius
            elif isinstance(s, coal.Sphere):
                self.radius[k] = s.radius
            else:
                self.rotations[k] = np.eye(3)
                self.radius[k] = obstacles.bounding_radii[self.index[k]]

    def __len__(self) -> int:
        return len(self.index)

    def moved(self, rotation: np.ndarray, translation: np.ndarray, transforms: list) -> "ObstacleBounds":
        """The same bounds seen from another frame (``x' = R x + t``), for the obstacles moved
        likewise (``transforms``: all their poses, as :class:`PrimitiveObstacles` holds them)."""
        out = object.__new__(ObstacleBounds)
        out.index, out.shapes, out.half, out.radius = self.index, self.shapes, self.half, self.radius
        out.transforms = [transforms[i] for i in self.index.tolist()]
        out.rotations = np.ascontiguousarray(np.matmul(rotation, self.rotations))
        out.centres = self.centres @ rotation.T + translation
        return out

    def lower_bounds(self, points: np.ndarray) -> np.ndarray:
        """(..., O) lower bound on the distance from points (..., 3) to each obstacle [m]."""
        points = np.asarray(points, dtype=float)
        flat = np.ascontiguousarray(points.reshape(-1, 3))
        out = oriented_box_distances(flat, self.centres, self.rotations, self.half, self.radius)
        return out.reshape(points.shape[:-1] + (len(self.index),))

    def near_pairs(self, points: np.ndarray, limits: np.ndarray, mask: np.ndarray | None = None):
        """(point index, obstacle index) int64 arrays of the pairs whose lower bound is at most
        the point's limit (points (N, 3), limits (N,); ``mask`` (N,) bool keeps only some
        points). Indices into ``index``'s obstacles."""
        keep = np.ones(len(points), dtype=np.bool_) if mask is None else np.asarray(mask, dtype=np.bool_)
        return near_oriented_boxes(np.ascontiguousarray(points, dtype=float), np.asarray(limits, dtype=float), keep,
                                   self.centres, self.rotations, self.half, self.radius)


@nb.njit(cache=True)
def near_oriented_boxes(points, limits, keep, centres, rotations, half, radius):
    """The (point, box) pairs of :func:`oriented_box_distances` at most ``limits[point]``,
    for the points with ``keep``, point-major."""
    d = oriented_box_distances(points, centres, rotations, half, radius)
    n, m = d.shape
    count = 0
    for i in range(n):
        if keep[i]:
            for o in range(m):
                if d[i, o] <= limits[i]:
                    count += 1
    pi, oi = np.empty(count, dtype=np.int64), np.empty(count, dtype=np.int64)
    k = 0
    for i in range(n):
        if keep[i]:
            for o in range(m):
                if d[i, o] <= limits[i]:
                    pi[k], oi[k] = i, o
                    k += 1
    return pi, oi


@nb.njit(cache=True)
def oriented_box_distances(points, centres, rotations, half, radius):
    """(N, O): distance from each point (N, 3) to each box ``|R^T (x - c)| <= half`` (O, ...)
    less its radius [m] (compiled: the cull runs every control step)."""
    n, m = points.shape[0], centres.shape[0]
    out = np.empty((n, m))
    for i in range(n):
        for o in range(m):
            acc = 0.0
            for j in range(3):
                local = 0.0
                for k in range(3):
                    local += (points[i, k] - centres[o, k]) * rotations[o, k, j]
                e = abs(local) - half[o, j]
                if e > 0.0:
                    acc += e * e
            out[i, o] = np.sqrt(acc) - radius[o]
    return out


class CloudCells(NamedTuple):
    """Valid points sorted by cubic cell (see :meth:`PointCloudObstacles.grid`)."""

    order: np.ndarray  # (N,) int64: sorted position -> index into valid_points
    points: np.ndarray  # (3, N) float64 valid points in sorted order (rows x, y, z)
    start: np.ndarray  # (K + 1,) int64: first sorted position of each occupied cell, then N
    centre: np.ndarray  # (3, K) centre of the bounding box of each cell's points
    radius: np.ndarray  # (K,) half-diagonal of that box
    cell_size: float


#: [m] a cloud coordinate beyond this is not a measurement (no depth sensor reaches 1000 km):
#: such rows are dropped and counted like non-finite ones
FAR_COORDINATE = 1.0e6


@nb.njit(cache=True)
def all_within(points, limit):
    """Whether every entry of ``points`` is finite with ``|x| <= limit`` (one pass, no copy)."""
    for v in points.ravel():
        if not abs(v) <= limit:  # NaN compares false
            return False
    return True


@dataclass(frozen=True)
class PointCloudObstacles:
    """A point cloud (N, 3) in the base frame with a validity mask (N,).

    Rows that are masked out, contain NaN/inf or a coordinate beyond ``FAR_COORDINATE``
    (1e6 m) are dropped at construction; ``n_ignored`` counts the non-finite or far rows among
    the valid ones (what a filter reports as ignored points). ``valid_points`` are the kept
    rows in order and ``source_index`` (M,) their row numbers in ``points`` (what
    ``PairDistances.point_index`` holds). ``ValueError`` names ``points`` or ``mask`` on a
    wrong shape.

    ``point_radius`` [m]: each point stands for a ball of this radius (distances are to the
    balls). :meth:`voxel_reduced` sets it: a dense cloud replaced by one ball per occupied
    voxel that contains every point of the voxel, so no distance is overestimated.
    """

    points: np.ndarray
    mask: np.ndarray | None = None
    name: str = "cloud"
    point_radius: float = 0.0
    n_ignored: int = field(init=False)
    valid_points: np.ndarray = field(init=False, repr=False)
    _cells: dict = field(init=False, repr=False, default_factory=dict)
    _source_index: np.ndarray | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.point_radius) and self.point_radius >= 0.0):
            raise ValueError(f"point_radius: expected a finite radius >= 0 [m], got {self.point_radius}")
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {pts.shape}")
        if not np.issubdtype(pts.dtype, np.number):
            raise ValueError(f"points: expected a numeric array, got dtype {pts.dtype}")
        if self.mask is None:
            mask = True
        else:
            mask = np.asarray(self.mask)
            if mask.shape != (len(pts),):
                raise ValueError(f"mask: expected shape ({len(pts)},), got {mask.shape}")
            mask = mask.astype(bool)
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        source = None  # identity: every row kept
        if self.mask is None and all_within(pts, FAR_COORDINATE):
            # the common case, no per-row test (20x slower); a private copy: the filters must
            # not see later edits of the caller's array
            n_ignored, valid = 0, pts.copy()
        else:
            usable = (np.abs(pts) <= FAR_COORDINATE).all(axis=1)
            n_ignored = int(len(pts) - np.count_nonzero(usable)) if self.mask is None else int(np.count_nonzero(mask & ~usable))
            source = np.flatnonzero(mask & usable)
            valid = pts[source]
        object.__setattr__(self, "n_ignored", n_ignored)
        object.__setattr__(self, "valid_points", np.ascontiguousarray(valid))
        object.__setattr__(self, "_cells", {})
        object.__setattr__(self, "_source_index", source)

    @property
    def source_index(self) -> np.ndarray:
        """(M,) int64: the row of ``points`` that each valid point came from."""
        if self._source_index is None:
            return np.arange(len(self.valid_points))
        return self._source_index

    def source_rows(self, valid_index: np.ndarray) -> np.ndarray:
        """Indices into ``valid_points`` mapped to rows of the caller's ``points``."""
        return valid_index if self._source_index is None else self._source_index.take(valid_index)

    def grid(self, cell_size: float) -> CloudCells:
        """The valid points sorted by cubic cell of side ``cell_size`` [m], with each cell's
        bounding box (computed once per cloud and size). See :class:`CloudCells`."""
        key = float(cell_size)
        if key not in self._cells:
            if not key > 0.0:
                raise ValueError(f"cell_size: expected a positive size [m], got {cell_size}")
            self._cells[key] = CloudCells(*sort_cells(self.valid_points, key), key)
        return self._cells[key]

    def __len__(self) -> int:
        return len(self.valid_points)

    def voxel_reduced(self, voxel_size: float) -> "PointCloudObstacles":
        """The cloud with the points of each occupied voxel (cube of side ``voxel_size`` [m] of
        the global lattice) replaced by one ball: centred on their bounding box, its radius the
        largest half-diagonal over the voxels (at most sqrt(3)/2 ``voxel_size``) plus this
        cloud's ``point_radius``. Every point lies in its voxel's ball, so a distance to the
        reduced cloud never exceeds the distance to the points it replaces and undercuts it by
        at most twice the added radius: rigorous for a barrier, conservative by at most
        sqrt(3) ``voxel_size``. It costs about what one filter call on this cloud costs (the
        cells' sort), so it pays where a cloud is used many times (a map, a memory of past
        clouds): every call on the reduced cloud then sees at most one point per voxel.
        ``source_index`` names one row of each voxel (its first); ``n_ignored`` is kept."""
        if not (np.isfinite(voxel_size) and voxel_size > 0.0):
            raise ValueError(f"voxel_size: expected a positive size [m], got {voxel_size}")
        cells = self.grid(voxel_size)
        grow = float(cells.radius.max()) if len(cells.radius) else 0.0
        out = PointCloudObstacles(np.ascontiguousarray(cells.centre.T), None, self.name, self.point_radius + grow)
        object.__setattr__(out, "n_ignored", self.n_ignored)
        object.__setattr__(out, "_source_index", self.source_rows(cells.order.take(cells.start[:-1])))
        return out

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "PointCloudObstacles":
        """The same valid points seen from another frame: ``x' = R x + t`` (its
        ``source_index`` still names rows of this cloud's ``points``)."""
        p = self.valid_points @ np.asarray(rotation, float).T + np.asarray(translation, float)
        out = PointCloudObstacles(p, None, self.name, self.point_radius)
        if self._source_index is not None or out._source_index is not None:
            object.__setattr__(out, "_source_index", self.source_rows(out.source_index))
        return out


def split_obstacles(obstacles) -> tuple[PrimitiveObstacles | None, PointCloudObstacles | None]:
    """(primitives, cloud) of what a filter was given as ``obstacles``: None, one
    :class:`PrimitiveObstacles` or :class:`PointCloudObstacles`, or a list / tuple of at most one
    of each. Every filter accepts the same forms, so they are told apart here, once;
    ``ValueError`` naming ``obstacles`` for anything else."""
    if obstacles is None:
        return None, None
    if isinstance(obstacles, PrimitiveObstacles):
        return obstacles, None
    if isinstance(obstacles, PointCloudObstacles):
        return None, obstacles
    prims, clouds = [], []
    items = obstacles if isinstance(obstacles, (list, tuple)) else [obstacles]
    for o in items:
        if isinstance(o, PrimitiveObstacles):
            prims.append(o)
        elif isinstance(o, PointCloudObstacles):
            clouds.append(o)
        else:
            raise ValueError(
                f"obstacles: expected PrimitiveObstacles / PointCloudObstacles, got {type(o).__name__}"
            )
    if len(prims) > 1 or len(clouds) > 1:
        raise ValueError("obstacles: pass at most one PrimitiveObstacles and one PointCloudObstacles")
    return (prims[0] if prims else None), (clouds[0] if clouds else None)
