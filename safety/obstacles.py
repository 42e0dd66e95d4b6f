"""Obstacles in the robot base frame: exact primitives (privileged) or a perceived point cloud.

Both kinds are plain containers; distances to them are computed in
:mod:`recal.safety.distances`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import coal
import numpy as np
import pinocchio as pin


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

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "PrimitiveObstacles":
        """The same obstacles seen from another frame: ``x' = R x + t`` applied to each pose."""
        T = coal.Transform3s(np.asarray(rotation, float), np.asarray(translation, float))
        return PrimitiveObstacles(
            self.shapes, [T * tf for tf in self.transforms], self.names
        )


class CloudGrid(NamedTuple):
    """Valid points sorted by cell (see :meth:`PointCloudObstacles.grid`)."""

    order: np.ndarray  # (N,) int64: sorted position -> index into valid_points
    points_soa: np.ndarray  # (3, N) float64 valid points in sorted order (rows x, y, z)
    key: np.ndarray  # (N,) cell id of each sorted point (nondecreasing)
    cell_size: float
    origin: np.ndarray  # (3,) centre of the cloud's bounding box
    radius: float  # max |x - origin| over the points (bounding-box half-diagonal)
    sphere32: np.ndarray  # (5, N) float32 rows x - o, 1, |x - o|^2 (sorted), for ball tests by one matmul


def _sorted_grid(pts: np.ndarray, cell_size: float) -> CloudGrid:
    n = len(pts)
    P = np.ascontiguousarray(pts.T)  # (3, N): reductions along contiguous rows are fast
    if n == 0:
        z = np.zeros(0, dtype=np.int64)
        return CloudGrid(z, np.zeros((3, 0)), z, cell_size, np.zeros(3), 0.0, np.zeros((5, 0), np.float32))
    lo, hi = P.min(axis=1), P.max(axis=1)
    # integer cells as exact float integers; the key orders cells by (z, y, x)
    inv = 1.0 / cell_size
    c = np.floor(P * inv)
    c0 = np.floor(lo * inv)
    c -= c0[:, None]
    span = np.floor(hi * inv) - c0 + 1.0
    key = c[2]
    key *= span[1]
    key += c[1]
    key *= span[0]
    key += c[0]
    # radix sort on 16-bit keys: about 4x faster than a comparison sort. Sorted points also
    # make the cull's masks runs, which its nonzero scans several times faster
    key = key.astype(np.int16 if span[0] * span[1] * span[2] < (1 << 15) else np.int64)
    order = key.argsort(kind="stable").astype(np.int64, copy=False)
    ps = P.take(order, axis=1)
    origin = 0.5 * (lo + hi)
    sphere = np.empty((5, n), dtype=np.float32)
    np.subtract(ps, origin[:, None], out=sphere[:3])
    sphere[3] = 1.0
    s3 = sphere[:3] * sphere[:3]
    np.add(s3[0], s3[1], out=sphere[4])
    sphere[4] += s3[2]
    radius = 0.5 * math.dist(lo.tolist(), hi.tolist())
    return CloudGrid(order, ps, key.take(order), float(cell_size), origin, radius, sphere)


@dataclass(frozen=True)
class PointCloudObstacles:
    """A point cloud (N, 3) in the base frame with a validity mask (N,).

    Rows that are masked out or contain NaN/inf are dropped at construction; ``n_ignored``
    counts the non-finite rows among the valid ones (what a filter reports as ignored points).
    ``ValueError`` names ``points`` or ``mask`` on a wrong shape.
    """

    points: np.ndarray
    mask: np.ndarray | None = None
    name: str = "cloud"
    n_ignored: int = field(init=False)
    valid_points: np.ndarray = field(init=False, repr=False)
    _cells: dict = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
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
        pts = pts.astype(np.float64, copy=False)
        if self.mask is None and np.isfinite(pts).all():
            # the common case, no per-row test (20x slower); a private copy: the filters must
            # not see later edits of the caller's array
            n_ignored, valid = 0, pts.copy()
        else:
            finite = np.isfinite(pts).all(axis=1)
            n_ignored = int(len(pts) - np.count_nonzero(finite)) if self.mask is None else int(np.count_nonzero(mask & ~finite))
            valid = pts[mask & finite]
        object.__setattr__(self, "n_ignored", n_ignored)
        object.__setattr__(self, "valid_points", np.ascontiguousarray(valid))
        object.__setattr__(self, "_cells", {})

    @cached_property
    def points32h(self) -> np.ndarray:
        """(4, N) float32 homogeneous valid points (rows x, y, z, 1), for the distance cull."""
        ph = np.ones((4, len(self.valid_points)), dtype=np.float32)
        ph[:3] = self.valid_points.T
        return ph

    def grid(self, cell_size: float) -> "CloudGrid":
        """The valid points sorted by cubic cell of side ``cell_size`` [m] (computed once per
        cloud and size): every cell's points are contiguous, so per-cell groups of any subset
        taken in sorted order are contiguous runs (no sort per step). See :class:`CloudGrid`."""
        key = ("grid", float(cell_size))
        if key not in self._cells:
            self._cells[key] = _sorted_grid(self.valid_points, float(cell_size))
        return self._cells[key]

    def cells(self, cell_size: float) -> np.ndarray:
        """Integer id (N,) of the cubic cell of side ``cell_size`` [m] holding each valid point
        (computed once per cloud and size)."""
        if cell_size not in self._cells:
            c = np.floor(self.valid_points / cell_size).astype(np.int64)
            c -= c.min(axis=0) if len(c) else 0
            span = c.max(axis=0) + 1 if len(c) else np.ones(3, dtype=np.int64)
            self._cells[cell_size] = c[:, 0] + span[0] * (c[:, 1] + span[1] * c[:, 2])
        return self._cells[cell_size]

    def __len__(self) -> int:
        return len(self.valid_points)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "PointCloudObstacles":
        """The same valid points seen from another frame: ``x' = R x + t``."""
        p = self.valid_points @ np.asarray(rotation, float).T + np.asarray(translation, float)
        return PointCloudObstacles(p, None, self.name)
