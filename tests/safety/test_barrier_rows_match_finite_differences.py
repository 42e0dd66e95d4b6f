"""The barrier gradient rows equal central finite differences of the exact distance."""

from __future__ import annotations

import coal
import numpy as np
import pytest

from recal.safety import (
    EndEffectorFilter,
    PointCloudObstacles,
    PrimitiveObstacles,
    ProtectedGeometry,
    barrier_gradient,
    base_velocity_map,
    compute_distances,
)
from recal.safety.toy_models import planar_arm, single_primitive

from safety_scenes import random_rotation, se2_step, world_to_base

EPS = 1e-6
REL = 1e-5


def _pair_distance(geo, q, obstacles, g, o, k):
    geo.update(q)
    prims = obstacles if isinstance(obstacles, PrimitiveObstacles) else None
    cloud = obstacles if isinstance(obstacles, PointCloudObstacles) else None
    pairs = compute_distances(geo, prims, cloud, 10.0, None, None)
    sel = (pairs.geometry == g) & (pairs.obstacle == o) & (pairs.point_index == k)
    assert np.count_nonzero(sel) == 1
    return float(pairs.distance[sel][0])


def _assert_close(row, fd):
    err = np.abs(row - fd)
    scale = np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)) + 1e-12)
    assert np.all(err <= REL * np.max(np.abs(fd)) + 1e-9), (row, fd, err / scale)


def _generic_scene(rng, robot_kind, obstacle_kind):
    size = {"sphere": (0.12,), "capsule": (0.08, 0.5), "box": (0.3, 0.2, 0.4)}[robot_kind]
    model, gmodel = single_primitive(robot_kind, size)
    # tilt and offset the primitive so rotations of the base move it non-trivially
    gmodel.geometryObjects[0].placement = __import__("pinocchio").SE3(random_rotation(rng), np.array([0.3, -0.2, 0.1]))
    geo = ProtectedGeometry(model, gmodel)
    if obstacle_kind == "cloud":
        obs = PointCloudObstacles(rng.uniform([0.8, -0.6, -0.4], [1.4, 0.6, 0.6], (30, 3)))
    else:
        shape = {"sphere": coal.Sphere(0.2), "capsule": coal.Capsule(0.1, 0.6), "box": coal.Box(0.3, 0.5, 0.4)}[obstacle_kind]
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [1.2, 0.3, 0.1]
        obs = PrimitiveObstacles([shape], [T])
    return geo, obs


@pytest.mark.parametrize("robot_kind", ["sphere", "capsule", "box"])
@pytest.mark.parametrize("obstacle_kind", ["sphere", "capsule", "box", "cloud"])
def test_base_velocity_rows_match_finite_differences(robot_kind, obstacle_kind):
    rng = np.random.default_rng(hash((robot_kind, obstacle_kind)) % 2**32)
    geo, obs = _generic_scene(rng, robot_kind, obstacle_kind)
    q = np.zeros(0)
    geo.update(q)
    prims = obs if isinstance(obs, PrimitiveObstacles) else None
    cloud = obs if isinstance(obs, PointCloudObstacles) else None
    pairs = compute_distances(geo, prims, cloud, 10.0, None, None)
    rows = barrier_gradient(pairs, base_velocity_map(1.0))  # d(distance)/d(u) per unit time
    for p in range(min(len(pairs), 8)):
        g, o, k = int(pairs.geometry[p]), int(pairs.obstacle[p]), int(pairs.point_index[p])
        fd = np.zeros(3)
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1.0
            ds = []
            for sgn in (1.0, -1.0):
                pose = se2_step(np.zeros(3), sgn * e, EPS)
                moved = world_to_base(obs, pose)
                ds.append(_pair_distance(geo, q, moved, g, o, k))
            fd[i] = (ds[0] - ds[1]) / (2 * EPS)
        _assert_close(rows[p], fd)


@pytest.mark.parametrize("obstacle_kind", ["sphere", "capsule", "box", "cloud"])
def test_joint_displacement_rows_match_finite_differences(obstacle_kind):
    rng = np.random.default_rng(7 + len(obstacle_kind))
    model, gmodel = planar_arm(4, spatial=True)
    geo = ProtectedGeometry(model, gmodel)
    flt = EndEffectorFilter(geo, [f"joint{k}" for k in range(1, 5)], ["hand"], use_height=True)
    q = rng.uniform(-1.0, 1.0, model.nq)
    if obstacle_kind == "cloud":
        obs = PointCloudObstacles(rng.uniform([0.1, -0.8, 0.0], [1.0, 0.8, 1.0], (40, 3)))
    else:
        shape = {"sphere": coal.Sphere(0.1), "capsule": coal.Capsule(0.05, 0.4), "box": coal.Box(0.2, 0.3, 0.25)}[obstacle_kind]
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [0.5, 0.5, 0.9]
        obs = PrimitiveObstacles([shape], [T])
    prims = obs if isinstance(obs, PrimitiveObstacles) else None
    cloud = obs if isinstance(obs, PointCloudObstacles) else None
    geo.update(q)
    pairs = compute_distances(geo, prims, cloud, 10.0, None, None)
    rows = barrier_gradient(pairs, flt.point_map())
    for p in range(0, len(pairs), max(1, len(pairs) // 10)):
        g, o, k = int(pairs.geometry[p]), int(pairs.obstacle[p]), int(pairs.point_index[p])
        fd = np.zeros(5)
        for i in range(4):
            qp, qm = q.copy(), q.copy()
            qp[i] += EPS
            qm[i] -= EPS
            fd[i] = (_pair_distance(geo, qp, obs, g, o, k) - _pair_distance(geo, qm, obs, g, o, k)) / (2 * EPS)
        # virtual height: every protected part lifted by dz, i.e. obstacles lowered by dz
        ds = []
        for sgn in (1.0, -1.0):
            moved = obs.transformed(np.eye(3), np.array([0.0, 0.0, -sgn * EPS]))
            ds.append(_pair_distance(geo, q, moved, g, o, k))
        fd[4] = (ds[0] - ds[1]) / (2 * EPS)
        _assert_close(rows[p], fd)
