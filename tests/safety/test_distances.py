"""Distances: the cloud cull keeps every point in range, and primitive pairs keep their witnesses."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin

from recal.safety import PointCloudObstacles, PrimitiveObstacles, ProtectedGeometry, compute_distances
from recal.safety.distances import CLOUD
from recal.safety.toy_models import planar_arm, toy_humanoid, neutral_arms

from safety_scenes import random_rotation


def _exact_pairs(geo: ProtectedGeometry, points: np.ndarray):
    """(G, N) core distance and signed distance of every point to every primitive, float64,
    no cull."""
    xl = np.einsum("gja,gnj->gna", geo.rotations, points[None, :, :] - geo.positions[:, None, :])
    excess = np.maximum(np.abs(xl) - geo.local_half_extents[:, None, :], 0.0)
    core = np.sqrt(np.einsum("gna,gna->gn", excess, excess))
    return core, core - geo.radii[:, None]


def test_cloud_pairs_are_every_point_in_range_with_exact_witnesses():
    """Without clusters the pairs are exactly the (primitive, point) pairs of a brute-force
    float64 pass within the range (and within ``band`` of each primitive's nearest point),
    up to 1e-4 m at the limits, with their exact distances and ``p - o = d n``; also for
    clouds far from the base origin and for masked primitives."""
    model, gmodel = toy_humanoid()
    geo = ProtectedGeometry(model, gmodel)
    rng = np.random.default_rng(3)
    q0 = neutral_arms(model)
    for trial in range(40):
        q = q0 + rng.normal(0.0, 0.3, model.nq)
        geo.update(q, jacobians=False)
        offset = np.array([8.0, -6.0, 3.0]) if trial % 4 == 3 else np.zeros(3)
        pts = rng.uniform(-1.0, 1.0, (int(rng.integers(50, 3000)), 3))
        pts[: len(pts) // 2, 0] = rng.uniform(0.2, 0.5)  # a wall in front
        if offset.any():
            geo.update(q, jacobians=False, z_offset=offset[2])
            geo.positions[:, :2] += offset[:2]
            geo.vertices[:, :, :2] += offset[:2]
            pts = pts + offset
        detection_range = float(rng.choice([0.1, 0.3, 0.5]))
        band = None if trial % 3 == 0 else rng.uniform(0.0, 0.2, geo.size)
        mask = None if trial % 2 else rng.random(geo.size) < 0.6
        pairs = compute_distances(geo, None, PointCloudObstacles(pts), detection_range, geometry_mask=mask, band=band)
        core, signed = _exact_pairs(geo, pts)
        limit = np.full(geo.size, np.inf) if band is None else core.min(axis=1) + band
        if mask is not None:
            limit = np.where(mask, limit, -np.inf)
        inside = (signed <= detection_range) & (core <= limit[:, None])
        need = set(zip(*np.nonzero(inside & (signed <= detection_range - 1e-4) & (core <= limit[:, None] - 1e-4))))
        got = set(zip(pairs.geometry.tolist(), pairs.point_index.tolist()))
        assert need <= got, (trial, len(need - got))
        assert np.all(core[pairs.geometry, pairs.point_index] <= limit[pairs.geometry] + 1e-4), trial
        outside = core[pairs.geometry, pairs.point_index] > 1e-12  # inside a box: d = -depth < 0
        np.testing.assert_allclose(pairs.distance[outside], signed[pairs.geometry, pairs.point_index][outside], atol=1e-12)
        assert np.all(pairs.distance[~outside] < 0.0)
        np.testing.assert_allclose(pairs.obstacle_point, pts[pairs.point_index], atol=0)
        np.testing.assert_allclose(np.linalg.norm(pairs.normal, axis=1), 1.0, atol=1e-9)
        np.testing.assert_allclose(pairs.robot_point - pairs.obstacle_point,
                                   pairs.distance[:, None] * pairs.normal, atol=1e-9)
        assert pairs.offset is None


def test_cloud_pairs_of_points_on_the_core():
    """A point inside a box leaves through the nearest face (d = -depth); a point on a
    capsule's axis gets d = -r and a unit normal: no NaN from a zero direction."""
    model, gmodel = toy_humanoid()
    geo = ProtectedGeometry(model, gmodel)
    geo.update(neutral_arms(model), jacobians=False)
    for g in range(geo.size):
        R, c, H = geo.rotations[g], geo.positions[g], geo.local_half_extents[g]
        local = np.where(H > 0, 0.5 * H, 0.0)
        pairs = compute_distances(geo, None, PointCloudObstacles((c + R @ local)[None]), 0.5,
                                  geometry_mask=np.arange(geo.size) == g)
        assert len(pairs) == 1 and np.all(np.isfinite(pairs.normal))
        np.testing.assert_allclose(np.linalg.norm(pairs.normal), 1.0, atol=1e-12)
        expected = -np.min(np.where(H > 0, H - np.abs(local), np.inf)) if np.all(H > 0) else -geo.radii[g]
        assert abs(pairs.distance[0] - expected) < 1e-12, geo.names[g]


def test_primitive_pairs_keep_their_own_witnesses():
    """Several primitive pairs in one call: each pair's normal, witnesses and distance agree
    (``p - o = d n``, ``n`` unit), and each matches a Coal call on that pair alone."""
    model, gmodel = planar_arm(3, link_length=0.25, radius=0.04, spatial=True)
    geo = ProtectedGeometry(model, gmodel)
    rng = np.random.default_rng(5)
    for _ in range(30):
        geo.update(rng.uniform(-2.0, 2.0, model.nq), jacobians=False)
        shapes, places = [], []
        for _ in range(4):
            T = np.eye(4)
            T[:3, :3] = random_rotation(rng)
            T[:3, 3] = rng.uniform(-0.6, 0.6, 3)
            shapes.append(coal.Box(*rng.uniform(0.05, 0.3, 3)) if rng.random() < 0.5 else coal.Sphere(rng.uniform(0.03, 0.2)))
            places.append(T)
        obstacles = PrimitiveObstacles(shapes, places)
        pairs = compute_distances(geo, obstacles, None, detection_range=2.0)
        assert len(pairs) >= 2 and np.all(pairs.obstacle != CLOUD)
        np.testing.assert_allclose(np.linalg.norm(pairs.normal, axis=1), 1.0, atol=1e-9)
        gap = pairs.robot_point - pairs.obstacle_point
        # witnesses 1e-6 apart or more: p - o is along n; touching pairs have no direction
        far = np.abs(pairs.distance) > 1e-6
        np.testing.assert_allclose(gap[far], pairs.distance[far][:, None] * pairs.normal[far], atol=1e-6)
        for k in range(len(pairs)):
            g, o = int(pairs.geometry[k]), int(pairs.obstacle[k])
            res = coal.DistanceResult()
            d = coal.distance(geo.shapes[g], geo.transforms[g], obstacles.shapes[o], obstacles.transforms[o],
                              coal.DistanceRequest(), res)
            assert abs(d - pairs.distance[k]) < 1e-12
            np.testing.assert_allclose(-np.asarray(res.normal), pairs.normal[k], atol=1e-9)


def test_vertices_of_a_subset_of_primitives_equal_the_full_pass():
    model, gmodel = toy_humanoid()
    geo = ProtectedGeometry(model, gmodel)
    data = model.createData()
    q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    full = geo.poses_at(q, data, 0.05)[2]
    subset = np.arange(geo.size)[1::2]
    np.testing.assert_array_equal(geo.vertices_at(q, data, 0.05, subset)[subset], full[subset])
    np.testing.assert_array_equal(geo.vertices_at(q, data, 0.05), full)


def test_obstacle_bounds_of_moved_obstacles_match_bounds_built_in_the_new_frame():
    """The cull's bounds carried through ``transformed`` equal those built from scratch, and
    never exceed a Coal distance (a lower bound)."""
    rng = np.random.default_rng(3)
    shapes = [coal.Box(0.2, 0.4, 0.6), coal.Sphere(0.1), coal.Capsule(0.05, 0.3), coal.Cylinder(0.1, 0.2)]
    places = []
    for _ in shapes:
        R = pin.rpy.rpyToMatrix(*rng.uniform(-np.pi, np.pi, 3))
        places.append(pin.SE3(R, rng.uniform(-1, 1, 3)))
    world = PrimitiveObstacles(shapes, places)
    R = pin.rpy.rpyToMatrix(0.3, -0.2, 1.1)
    t = np.array([0.4, -0.3, 0.2])
    moved = world.transformed(R, t)
    fresh = PrimitiveObstacles(shapes, [pin.SE3(R, t) * p for p in places])
    points = rng.uniform(-2, 2, (50, 3))
    np.testing.assert_allclose(moved.bounds.lower_bounds(points), fresh.bounds.lower_bounds(points), atol=1e-12)
    sphere = coal.Sphere(1e-9)
    for p in points[:10]:
        for k, (s, tf) in enumerate(zip(moved.shapes, moved.transforms)):
            d = coal.distance(sphere, coal.Transform3s(np.eye(3), p), s, tf, coal.DistanceRequest(), coal.DistanceResult())
            assert moved.bounds.lower_bounds(p[None])[0, k] <= d + 1e-8  # the probe sphere: 1e-9
    gi, oi = moved.bounds.near_pairs(points, np.full(len(points), 0.3))
    expect = np.argwhere(moved.bounds.lower_bounds(points) <= 0.3)
    np.testing.assert_array_equal(np.stack([gi, oi], 1), expect)
