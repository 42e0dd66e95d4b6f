"""Obstacles in the robot base frame: exact primitives (privileged) or a perceived point cloud.

Both kinds are plain containers; distances to them are computed in
:mod:`recal.safety.distances`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import coal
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

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "PrimitiveObstacles":
        """The same obstacles seen from another frame: ``x' = R x + t`` applied to each pose."""
        T = coal.Transform3s(np.asarray(rotation, float), np.asarray(translation, float))
        return PrimitiveObstacles(
            self.shapes, [T * tf for tf in self.transforms], self.names
        )


class CloudCells(NamedTuple):
    """Valid points sorted by cubic cell (see :meth:`PointCloudObstacles.grid`)."""

    order: np.ndarray  # (N,) int64: sorted position -> index into valid_points
    points: np.ndarray  # (3, N) float64 valid points in sorted order (rows x, y, z)
    start: np.ndarray  # (K + 1,) int64: first sorted position of each occupied cell, then N
    centre: np.ndarray  # (3, K) centre of the bounding box of each cell's points
    radius: np.ndarray  # (K,) half-diagonal of that box
    cell_size: float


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

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "PointCloudObstacles":
        """The same valid points seen from another frame: ``x' = R x + t``."""
        p = self.valid_points @ np.asarray(rotation, float).T + np.asarray(translation, float)
        return PointCloudObstacles(p, None, self.name)
