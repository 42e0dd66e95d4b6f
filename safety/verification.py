"""Check a recorded trajectory against the barrier conditions, for use in your own tests.

For every pair (protected primitive, obstacle) - a point cloud counts as one obstacle, with
h its minimum over the points - and every step k:

    safety:      h_k >= 0                       (h = d - d_min)
    invariance:  h_{k+1} >= (1 - gamma) h_k     (the discrete CBF condition)

The report gives the worst violation of each (positive = violated), with the step and pair.
Distances are exact (Coal for primitives, exact point maths for clouds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .distances import CLOUD, compute_distances
from .geometry import ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles


@dataclass(frozen=True)
class BarrierReport:
    """Worst violations along a trajectory (lengths in [m])."""

    min_barrier: float  # min over steps and pairs of h
    min_barrier_step: int
    min_barrier_pair: tuple | None
    worst_invariance_violation: float  # max of (1 - gamma) h_k - h_{k+1}; <= 0 is satisfied
    worst_invariance_step: int  # k of the worst (k -> k + 1) transition
    worst_invariance_pair: tuple | None
    barrier: dict  # (geometry name, obstacle name) -> (K,) h per step (nan: out of range)

    def ok(self, tol: float = 1e-9) -> bool:
        return self.min_barrier >= -tol and self.worst_invariance_violation <= tol


def _planar_pose(pose) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pose, dtype=float)
    if p.shape == (3,):
        c, s = np.cos(p[2]), np.sin(p[2])
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([p[0], p[1], 0.0])
    if p.shape == (4, 4):
        return p[:3, :3], p[:3, 3]
    raise ValueError(f"base_poses: each pose must be (x, y, yaw) or 4 x 4, got shape {p.shape}")


def barrier_history(
    geometry: ProtectedGeometry,
    configurations,
    obstacles,
    d_min: float,
    base_poses=None,
    detection_range: float = 2.0,
) -> dict:
    """h per (geometry name, obstacle name) and step; obstacles in the world frame if
    ``base_poses`` (K poses of the base in the world: (x, y, yaw) or 4 x 4) are given, else in
    the base frame."""
    qs = [np.asarray(q, dtype=float) for q in configurations]
    k_steps = len(qs)
    if base_poses is not None and len(base_poses) != k_steps:
        raise ValueError(f"base_poses: expected {k_steps} poses, got {len(base_poses)}")
    items = obstacles if isinstance(obstacles, (list, tuple)) else [obstacles]
    prims = next((o for o in items if isinstance(o, PrimitiveObstacles)), None)
    cloud = next((o for o in items if isinstance(o, PointCloudObstacles)), None)
    out: dict = {}
    for k, q in enumerate(qs):
        p_k, c_k = prims, cloud
        if base_poses is not None:
            R, t = _planar_pose(base_poses[k])
            Rt = R.T
            p_k = prims.transformed(Rt, -Rt @ t) if prims is not None else None
            c_k = cloud.transformed(Rt, -Rt @ t) if cloud is not None else None
        geometry.update(q, jacobians=False)
        pairs = compute_distances(geometry, p_k, c_k, detection_range, None, None)
        for (g, o), d in pairs.min_by_geometry_obstacle().items():
            name = (cloud.name if cloud is not None else "cloud") if o == CLOUD else prims.names[o]
            key = (geometry.names[g], name)
            if key not in out:
                out[key] = np.full(k_steps, np.nan)
            out[key][k] = d - d_min
    return out


def worst_violation(h: np.ndarray, gamma: float) -> tuple[float, int]:
    """max_k of (1 - gamma) h_k - h_{k+1} over steps where both are known, and its k."""
    h = np.asarray(h, dtype=float)
    if len(h) < 2:
        return -np.inf, -1
    v = (1.0 - gamma) * h[:-1] - h[1:]
    v = np.where(np.isnan(v), -np.inf, v)
    k = int(np.argmax(v))
    return float(v[k]), k


def check_barrier_trajectory(
    geometry: ProtectedGeometry,
    configurations,
    obstacles,
    gamma: float,
    d_min: float,
    base_poses=None,
    detection_range: float = 2.0,
) -> BarrierReport:
    """Report the worst violations of ``h >= 0`` and ``h_{k+1} >= (1 - gamma) h_k``.

    Args:
        geometry: the protected primitives (the same object the filter used).
        configurations: K configurations q_k of the geometry's model.
        obstacles: PrimitiveObstacles and/or PointCloudObstacles (world frame with
            ``base_poses``, base frame without).
        gamma: discrete decay of the filter (``config.gamma``); d_min: its clearance [m].
        base_poses: K base poses in the world ((x, y, yaw) or 4 x 4), or None.
        detection_range: pairs farther than this are not tracked [m].
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma: expected a value in (0, 1], got {gamma}")
    hist = barrier_history(geometry, configurations, obstacles, d_min, base_poses, detection_range)
    min_h, min_step, min_pair = np.inf, -1, None
    worst, worst_step, worst_pair = -np.inf, -1, None
    for pair, h in hist.items():
        if np.any(np.isfinite(h)):
            k = int(np.nanargmin(h))
            if h[k] < min_h:
                min_h, min_step, min_pair = float(h[k]), k, pair
        v, k = worst_violation(h, gamma)
        if v > worst:
            worst, worst_step, worst_pair = v, k, pair
    return BarrierReport(min_h, min_step, min_pair, worst, worst_step, worst_pair, hist)
