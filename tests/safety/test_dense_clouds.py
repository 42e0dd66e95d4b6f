"""Dense clouds: the voxel reduction never overestimates a distance (one ball per voxel holds
all of its points), is conservative by at most sqrt(3) voxel sides, and both filters driven by
a reduced map keep every original point beyond d_min."""

from __future__ import annotations

import numpy as np
import pytest

from recal.safety import (BaseFilterConfig, BaseVelocityFilter, EndEffectorFilter, EndEffectorFilterConfig,
                          PointCloudObstacles, ProtectedGeometry, compute_distances)
from recal.safety.toy_models import planar_arm, single_primitive, toy_humanoid, toy_humanoid_arm_joints, neutral_arms


def _per_primitive_min(geometry, cloud) -> np.ndarray:
    pairs = compute_distances(geometry, None, cloud, 100.0)  # every point, no band, no clusters
    out = np.full(geometry.size, np.inf)
    np.minimum.at(out, pairs.geometry, pairs.distance)
    return out


@pytest.mark.parametrize("voxel", [0.005, 0.02, 0.1])
def test_reduced_distances_are_lower_bounds_within_sqrt3_voxels(voxel):
    model, gmodel = toy_humanoid(height_joint=True)
    geometry = ProtectedGeometry(model, gmodel)
    q = neutral_arms(model)
    geometry.update(q, jacobians=False)
    rng = np.random.default_rng(0)
    for _ in range(20):
        points = rng.uniform(-1.2, 1.2, (int(rng.integers(200, 5000)), 3))
        points[rng.random(len(points)) < 0.05] = np.nan  # dropped before the reduction
        cloud = PointCloudObstacles(points)
        reduced = cloud.voxel_reduced(voxel)
        assert reduced.point_radius <= np.sqrt(3) / 2 * voxel + 1e-12
        assert len(reduced) <= len(cloud) and reduced.n_ignored == cloud.n_ignored
        exact, bound = _per_primitive_min(geometry, cloud), _per_primitive_min(geometry, reduced)
        assert np.all(bound <= exact + 1e-12)  # never an overestimate
        assert np.all(bound >= exact - 2 * reduced.point_radius - 1e-12)
        pairs = compute_distances(geometry, None, reduced, 100.0)
        # the witnesses: on the robot's surface, on the ball's, d apart along the normal
        np.testing.assert_allclose(pairs.robot_point - pairs.obstacle_point, pairs.distance[:, None] * pairs.normal,
                                   atol=1e-9)
        assert np.all(np.isfinite(points[pairs.point_index]).all(axis=1))  # rows of the caller's array


def test_point_radius_and_voxel_size_are_checked_by_name():
    with pytest.raises(ValueError, match="point_radius"):
        PointCloudObstacles(np.zeros((3, 3)), point_radius=-0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        PointCloudObstacles(np.zeros((3, 3))).voxel_reduced(0.0)


def _wall(rng, n, x):
    return np.column_stack([x + rng.normal(0, 0.002, n), rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])


def test_base_filter_on_a_dense_wall_keeps_every_point_beyond_d_min():
    """A 200 000-point wall reduced once to 1 cm voxel balls: driven at 1 m/s into it, the
    sphere stops with every original point beyond d_min."""
    model, gmodel = single_primitive("sphere", (0.2,))
    geometry = ProtectedGeometry(model, gmodel)
    cfg = BaseFilterConfig(dt=0.02, d_min=0.05, a_max=None)
    flt = BaseVelocityFilter(geometry, cfg)
    rng = np.random.default_rng(1)
    wall = _wall(rng, 200_000, 1.0)
    reduced = PointCloudObstacles(wall).voxel_reduced(0.01)
    assert len(reduced) < len(wall) / 2
    x, worst = 0.0, np.inf
    for _ in range(100):
        cloud = reduced.transformed(np.eye(3), (-x, 0.0, 0.0))
        x += flt.filter(np.zeros(0), (1.0, 0.0, 0.0), cloud).command[0] * cfg.dt
        worst = min(worst, float(np.min(wall[:, 0])) - x - 0.2 - cfg.d_min)
    assert worst >= -1e-6
    assert worst < 0.03  # it got close: the reduction costs at most sqrt(3) cm, not a stop far short


def test_end_effector_filter_on_a_dense_wall_keeps_every_point_beyond_d_min():
    model, gmodel = planar_arm(3, link_length=0.25, radius=0.04)
    geometry = ProtectedGeometry(model, gmodel)
    cfg = EndEffectorFilterConfig(dt=0.02, d_min=0.02)
    flt = EndEffectorFilter(geometry, ["joint1", "joint2", "joint3"], ["hand"], use_height=False, config=cfg)
    rng = np.random.default_rng(2)
    wall = _wall(rng, 60_000, 0.6)
    full = PointCloudObstacles(wall)
    reduced = full.voxel_reduced(0.01)
    q = np.array([1.6, -0.6, -0.6])  # 19 cm from the wall
    for _ in range(80):
        res = flt.filter(q, None, np.array([[0.9, 0.0, 0.0]]), reduced)
        q = res.arm_joint_targets
        geometry.update(q, jacobians=False)
        assert _per_primitive_min(geometry, full).min() - cfg.d_min >= -1e-6
    assert res.hand_positions[0, 0] > 0.5  # up to the wall (0.6 - hand radius - d_min), not held back
