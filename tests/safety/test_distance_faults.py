"""The distance engine's four faults of issue 38 stay fixed: far cloud points, capsule / box vs
a Cylinder overestimated, a sphere penetrating a Cylinder with a wrong normal, and
``point_index`` naming rows of the caller's array."""

from __future__ import annotations

import subprocess
import sys

import coal
import numpy as np
import pinocchio as pin
import pytest
from scipy.optimize import minimize

from recal.safety import (BaseFilterConfig, BaseVelocityFilter, PointCloudObstacles, PrimitiveObstacles,
                          ProtectedGeometry, compute_distances)
from recal.safety.cloud_kernel import sort_cells
from recal.safety.toy_models import neutral_arms, single_primitive, toy_humanoid

FAR_CLOUD = """
import numpy as np
from recal.safety import PointCloudObstacles, ProtectedGeometry, compute_distances
from recal.safety.toy_models import toy_humanoid, neutral_arms
m, g = toy_humanoid(); geo = ProtectedGeometry(m, g); geo.update(neutral_arms(m), jacobians=False)
for far in (4.3e8, 1e9, 3.4028235e38):
    cloud = PointCloudObstacles(np.array([[0.5, 0.0, 0.0], [far, 0.0, 0.0]]))
    pairs = compute_distances(geo, None, cloud, 0.5)
    assert cloud.n_ignored == 1 and len(pairs) > 0 and set(pairs.point_index.tolist()) == {0}
print("ok")
"""


def test_a_cloud_with_huge_finite_coordinates_neither_crashes_nor_raises():
    """4.3e8 m used to wrap the cell key in int64 (segfault); 1e9 m and FLT_MAX raised
    'negative dimensions'. In a child process, so a crash fails the test instead of pytest."""
    out = subprocess.run([sys.executable, "-c", FAR_CLOUD], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_far_points_are_dropped_and_counted_by_the_base_filter():
    model, gmodel = toy_humanoid()
    geo = ProtectedGeometry(model, gmodel)
    filt = BaseVelocityFilter(geo, BaseFilterConfig())
    pts = np.array([[0.6, 0.0, 0.5], [1e9, 0.0, 0.0], [np.finfo(np.float32).max, 1.0, 1.0]])
    res = filt.filter(neutral_arms(model), np.array([0.5, 0.0, 0.0]), PointCloudObstacles(pts))
    assert res.n_ignored_points == 2 and np.all(np.isfinite(res.command))


def test_sort_cells_orders_a_lattice_too_large_for_one_int64_key():
    """Cells of 1 mm over a 1000 km span: 1e27 cells, sorted lexicographically instead."""
    pts = np.array([[0.5, 0.0, 0.0], [9e5, -9e5, 3e5], [0.5004, 0.0002, 0.0009], [-9e5, 9e5, -3e5]])
    order, _, start, _, _ = sort_cells(pts, 0.001)
    assert sorted(order.tolist()) == [0, 1, 2, 3]
    assert len(start) == 4  # three occupied cells: points 0 and 2 share one
    assert abs(order.tolist().index(0) - order.tolist().index(2)) == 1


def test_point_index_names_the_row_of_the_callers_array():
    model, gmodel = toy_humanoid()
    geo = ProtectedGeometry(model, gmodel)
    geo.update(neutral_arms(model), jacobians=False)
    pts = np.array([[np.nan, 0.0, 0.0], [5.0, 5.0, 5.0], [0.3, 0.0, 0.2], [0.31, 0.0, 0.2]])
    mask = np.array([True, True, False, True])
    for cloud, rows in ((PointCloudObstacles(pts), {2, 3}), (PointCloudObstacles(pts, mask), {3})):
        pairs = compute_distances(geo, None, cloud, 0.5)
        assert set(pairs.point_index.tolist()) == rows
        np.testing.assert_array_equal(pairs.obstacle_point, pts[pairs.point_index])
        moved = cloud.transformed(np.eye(3), np.zeros(3))
        assert set(compute_distances(geo, None, moved, 0.5).point_index.tolist()) == rows


def _upper_bound(geo, tf, radius, half_length, start_robot, start_obstacle):
    """min |a - b| - r over points a of the primitive's core and b of the cylinder (a convex
    problem, solved by SLSQP from the returned witnesses), evaluated at points projected into
    the two sets: a pair of real points, so it bounds the exact distance from above."""
    R, c = tf.getRotation(), tf.getTranslation()
    Rg, cg, H, r = geo.rotations[0], geo.positions[0], geo.local_half_extents[0], geo.radii[0]

    def real_pair(z):  # z = (core point, cylinder point) in their local frames, projected
        a = np.clip(z[:3], -H, H)
        b = z[3:].copy()
        rho = np.hypot(b[0], b[1])
        if rho > radius:
            b[:2] *= radius / rho
        b[2] = np.clip(b[2], -half_length, half_length)
        return cg + Rg @ a, c + R @ b

    def gap2(z):
        a, b = cg + Rg @ z[:3], c + R @ z[3:]
        return float((a - b) @ (a - b))

    n = start_robot - start_obstacle
    z0 = np.concatenate([Rg.T @ (start_robot + r * n / np.linalg.norm(n) - cg), R.T @ (start_obstacle - c)])
    cons = [{"type": "ineq", "fun": lambda z: radius ** 2 - z[3] ** 2 - z[4] ** 2}]
    bounds = [(-h, h) for h in H] + [(-radius, radius)] * 2 + [(-half_length, half_length)]
    res = minimize(gap2, z0, method="SLSQP", bounds=bounds, constraints=cons, options=dict(ftol=1e-16, maxiter=500))
    return min(float(np.linalg.norm(np.subtract(*real_pair(z)))) - r for z in (z0, res.x))


@pytest.mark.parametrize("kind,size", [("capsule", (0.05, 0.3)), ("box", (0.1, 0.2, 0.3)), ("sphere", (0.1,))])
def test_distances_to_a_cylinder_never_exceed_a_pair_of_real_points(kind, size):
    """Coal's GJK overestimated capsule / box vs Cylinder by up to ~2e-6 m; the certified
    distance is at most the distance of real point pairs (+1e-9), and conservative by at most 1e-6."""
    model, gmodel = single_primitive(kind, size)
    geo = ProtectedGeometry(model, gmodel)
    geo.update(np.zeros(0), jacobians=False)
    rng = np.random.default_rng(7)
    radius, half_length = 0.1, 0.2
    checked = 0
    for _ in range(60):
        T = pin.SE3.Random()
        T.translation = rng.uniform(-0.6, 0.6, 3)
        obs = PrimitiveObstacles([coal.Cylinder(radius, 2 * half_length)], [T])
        pairs = compute_distances(geo, obs, None, 2.0)
        if not len(pairs) or pairs.distance[0] < 1e-3:
            continue
        np.testing.assert_allclose(pairs.robot_point[0] - pairs.obstacle_point[0],
                                   pairs.distance[0] * pairs.normal[0], atol=1e-12)
        ub = _upper_bound(geo, obs.transforms[0], radius, half_length, pairs.robot_point[0], pairs.obstacle_point[0])
        assert pairs.distance[0] <= ub + 1e-9
        assert pairs.distance[0] >= ub - 1e-6
        checked += 1
    assert checked >= 20


def test_a_sphere_penetrating_a_cylinder_gets_the_exact_depth_and_a_normal_that_reduces_it():
    """The exact signed distance of a ball inside a solid cylinder is -(r + the centre's depth
    to the nearest face); moving the ball along the normal by e raises it by e."""
    r, radius, half_length = 0.05, 0.2, 0.15
    model, gmodel = single_primitive("sphere", (r,))
    geo = ProtectedGeometry(model, gmodel)
    geo.update(np.zeros(0), jacobians=False)
    rng = np.random.default_rng(11)
    for _ in range(253):
        R = pin.SE3.Random().rotation
        local = np.array([*rng.uniform(-0.7, 0.7, 2) * radius, rng.uniform(-0.9, 0.9) * half_length])
        if np.hypot(*local[:2]) >= radius:
            continue
        # the ball's centre at the origin: the cylinder placed so that the centre is at `local`
        tf = pin.SE3(R, -R @ local)
        obs = PrimitiveObstacles([coal.Cylinder(radius, 2 * half_length)], [tf])
        depth = min(radius - np.hypot(*local[:2]), half_length - abs(local[2]))
        pairs = compute_distances(geo, obs, None, 1.0)
        assert len(pairs) == 1
        assert abs(pairs.distance[0] - (-depth - r)) < 1e-12
        n = pairs.normal[0]
        e = 1e-4
        moved = PrimitiveObstacles([coal.Cylinder(radius, 2 * half_length)], [pin.SE3(R, -R @ local - e * n)])
        assert abs(compute_distances(geo, moved, None, 1.0).distance[0] - (pairs.distance[0] + e)) < 1e-9
