"""The compiled barrier rows and vertex maps equal a direct evaluation of their formulas."""

from __future__ import annotations

import coal
import numpy as np
import pytest

from recal.safety import (
    EndEffectorFilter,
    PointCloudObstacles,
    PrimitiveObstacles,
    ProtectedGeometry,
    barrier_rows,
    base_velocity_map,
    compute_distances,
)
from recal.safety.toy_models import neutral_arms, toy_humanoid, toy_humanoid_arm_joints

D_MIN, GAMMA = 0.03, 0.1


def _scene(rng):
    model, gmodel = toy_humanoid(height_joint=True)
    geo = ProtectedGeometry(model, gmodel)
    q = neutral_arms(model)
    geo.update(q)
    cloud = PointCloudObstacles(rng.uniform([0.2, -0.6, -0.6], [0.9, 0.6, 0.5], (600, 3)))
    prims = PrimitiveObstacles([coal.Box(0.2, 0.4, 0.3), coal.Sphere(0.1)],
                               [np.array([0.7, 0.3, 0.0]), np.array([0.5, -0.4, 0.2])])
    pairs = compute_distances(geo, prims, cloud, 0.5, 0.1, None)
    assert (pairs.obstacle == -1).sum() > 20 and (pairs.obstacle >= 0).sum() > 2
    return model, geo, q, pairs


def _reference_rows(geo, pairs, maps, margin, E, smax):
    """Row by row from the formulas of recal.safety.barriers: (G, rhs, pair, vertex id)."""
    h = pairs.distance - D_MIN - margin
    out = []
    for p in range(len(pairs)):
        g = int(pairs.geometry[p])
        same = (pairs.geometry == g) & (pairs.obstacle == -1)
        level = h[same].min() if pairs.obstacle[p] == -1 else h[p]
        n = pairs.normal[p]
        for k in np.flatnonzero(geo.vertex_mask[g]):
            v = geo.vertices[g, k]
            rhs = max(n @ (v - pairs.core_point[p]), 0.0) + h[p] - (1 - GAMMA) * level - pairs.offsets[p] - E[g, k]
            if rhs < smax[g, k]:
                out.append((-n @ maps(g, k, v), rhs, p, g * 8 + k))
    G, rhs, pair, vertex = zip(*out)
    return np.array(G), np.array(rhs), np.array(pair), np.array(vertex)


@pytest.mark.parametrize("map_kind", ["base", "joints"])
def test_compiled_rows_equal_the_row_formulas(map_kind):
    rng = np.random.default_rng(3)
    model, geo, q, pairs = _scene(rng)
    E = rng.uniform(0.0, 0.01, (geo.size, 8))
    smax = rng.uniform(0.02, 0.3, (geo.size, 8))  # drops some rows, keeps others
    margin = rng.uniform(0.0, 0.02, len(pairs))
    dt = 0.02
    if map_kind == "base":
        rows = barrier_rows(geo, pairs, base_velocity_map(dt), GAMMA, D_MIN, margin, E, smax)

        def maps(g, k, v):
            return dt * np.array([[1.0, 0.0, -v[1]], [0.0, 1.0, v[0]], [0.0, 0.0, 0.0]])
    else:
        A = rng.normal(size=(geo.size, 8, 3, 5))
        rows = barrier_rows(geo, pairs, None, GAMMA, D_MIN, margin, E, smax, vertex_maps=A)

        def maps(g, k, v):
            return A[g, k]
    G, rhs, pair, vertex = _reference_rows(geo, pairs, maps, margin, E, smax)
    assert 0 < len(rhs) < 8 * len(pairs)  # some rows dropped by smax, some kept
    np.testing.assert_array_equal(rows.pair, pair)
    np.testing.assert_array_equal(rows.vertex, vertex)
    np.testing.assert_allclose(rows.h, rhs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rows.G, G, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rows.point, geo.vertices.reshape(-1, 3)[vertex], rtol=0, atol=0)


def test_compiled_vertex_maps_equal_point_jacobians():
    rng = np.random.default_rng(4)
    model, geo, q, pairs = _scene(rng)
    q = q + rng.uniform(-0.3, 0.3, model.nq)  # away from the symmetric neutral pose
    geo.update(q)
    for height in ("base_height", None):
        flt = EndEffectorFilter(geo, toy_humanoid_arm_joints(), ["left_hand", "right_hand"], height)
        constants = flt.constants()
        idx = constants.protected_index
        umax = rng.uniform(0.01, 0.05, flt.nx)
        e_max = rng.uniform(0.0, 0.01, geo.size)
        A, smax = flt._vertex_maps(constants, umax, e_max)
        cols = flt._columns
        J = geo.point_jacobians(idx.repeat(8), geo.vertices[idx].reshape(-1, 3), cols).reshape(len(idx), 8, 3, -1)
        np.testing.assert_allclose(A[idx, :, :, : len(cols)], J, rtol=0, atol=1e-12)
        if height is None:  # the virtual height lifts every protected part
            np.testing.assert_array_equal(A[idx, :, :, -1], np.broadcast_to([0.0, 0.0, 1.0], (len(idx), 8, 3)))
        others = np.setdiff1d(np.arange(geo.size), idx)
        assert len(others) and not A[others].any()
        bound = np.linalg.norm(A, axis=2) @ umax + e_max[:, None]
        np.testing.assert_allclose(smax, bound, rtol=1e-12, atol=1e-15)
        # smax bounds the displacement of every vertex over random steps in the box
        x = rng.uniform(-1, 1, (50, flt.nx)) * umax
        moved = np.linalg.norm(np.einsum("gkij,sj->sgki", A, x), axis=-1)
        assert (moved <= smax - e_max[:, None] + 1e-12).all()
