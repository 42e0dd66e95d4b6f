"""Point clouds: the filters keep every point beyond d_min in closed loop, and brake smoothly.

Forward invariance is checked with exact distances to *every* point of the cloud (no band, no
clusters), so a row reduction that dropped or under-covered a point would show up here.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recal.safety import (
    BaseFilterConfig,
    BaseVelocityFilter,
    EndEffectorFilter,
    EndEffectorFilterConfig,
    PointCloudObstacles,
    PrimitiveObstacles,
    ProtectedGeometry,
    compute_distances,
)
from recal.safety.toy_models import planar_arm, single_primitive

from safety_scenes import cloud_scene, points_to_base, random_rotation, se2_step, safe_start

PERIODS = [0.002, 0.01, 0.02, 0.05]
SETTINGS = settings(max_examples=1000, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))


def _cloud_min_h(geo, q, points, d_min, mask=None, z_offset=0.0):
    geo.update(q, jacobians=False, z_offset=z_offset)
    pairs = compute_distances(geo, None, PointCloudObstacles(points), 10.0, None, None, mask)
    return np.inf if len(pairs) == 0 else float(pairs.distance.min() - d_min)


@pytest.mark.parametrize("cluster_size", [None, 0.1])
def test_base_filter_keeps_every_point_beyond_d_min(cluster_size):
    dt, steps = 0.02, 12
    cfg = BaseFilterConfig(dt=dt, v_max=(1.0, 1.0, 1.0), detection_range=0.5, cluster_size=cluster_size)

    @SETTINGS
    @given(st.integers(0, 2**32 - 1))
    def run(seed):
        rng = np.random.default_rng(seed)
        kind = str(rng.choice(["sphere", "capsule", "box"]))
        size = {"sphere": (rng.uniform(0.05, 0.3),), "capsule": (rng.uniform(0.04, 0.15), rng.uniform(0.1, 0.8)),
                "box": tuple(rng.uniform(0.1, 0.6, 3))}[kind]
        model, gmodel = single_primitive(kind, size)
        gmodel.geometryObjects[0].placement = pin.SE3(random_rotation(rng), np.append(rng.uniform(-0.2, 0.2, 2), 0.0))
        geo = ProtectedGeometry(model, gmodel)
        cloud = cloud_scene(rng, np.zeros(3), 0.9)
        q = np.zeros(0)
        pose = np.zeros(3)
        h = _cloud_min_h(geo, q, cloud, cfg.d_min)
        if not h >= 0.0:
            return  # not a safe start
        heading = rng.uniform(-np.pi, np.pi)
        nominal = np.array([np.cos(heading), np.sin(heading), rng.uniform(-1.0, 1.0)])
        flt = BaseVelocityFilter(geo, cfg)
        prev = None
        for _ in range(steps):
            res = flt.filter(q, nominal, PointCloudObstacles(points_to_base(cloud, pose)), prev)
            assert np.all(np.isfinite(res.command))
            pose = se2_step(pose, res.command, dt)
            prev = res.command
            h_next = _cloud_min_h(geo, q, points_to_base(cloud, pose), cfg.d_min)
            assert h_next >= -1e-9, (seed, h_next)
            # the discrete barrier condition on the cloud's minimum (the nearest points may
            # change between steps; their minimum still decays at most geometrically)
            assert h_next >= (1.0 - cfg.gamma) * min(h, cfg.detection_range - cfg.d_min - 0.1) - 1e-9, (seed, h, h_next)
            h = h_next

    run()


def test_end_effector_filter_keeps_every_point_beyond_d_min():
    dt, steps = 0.02, 8

    @SETTINGS
    @given(st.integers(0, 2**32 - 1))
    def run(seed):
        rng = np.random.default_rng(seed)
        model, gmodel = planar_arm(3, link_length=0.25, radius=0.04, spatial=bool(rng.integers(2)))
        geo = ProtectedGeometry(model, gmodel)
        cfg = EndEffectorFilterConfig(dt=dt, posture_weight=0.0, detection_range=0.4,
                                      cluster_size=[None, 0.1][int(rng.integers(2))])
        flt = EndEffectorFilter(geo, ["joint1", "joint2", "joint3"], ["hand"], config=cfg, use_height=True,
                                protected_names=geo.names)
        cloud = cloud_scene(rng, np.array([0.0, 0.0, 0.5]), 0.8)
        q = safe_start(rng, model.nq, lambda q: _cloud_min_h(geo, q, cloud, cfg.d_min) >= 0.0)
        if q is None:
            return  # no safe start found
        target = cloud[int(rng.integers(len(cloud)))][None, :]  # reach into the cloud
        z = 0.0
        for _ in range(steps):
            res = flt.filter(q, z + rng.uniform(-0.1, 0.1), target, PointCloudObstacles(cloud - [0.0, 0.0, z]),
                             current_height=z)
            q = q.copy()
            q[:] = res.arm_joint_targets
            z = res.height_target
            h = _cloud_min_h(geo, q, cloud - [0.0, 0.0, z], cfg.d_min)
            assert h >= -1e-9, (seed, h)

    run()


def _slider_hand():
    """A sphere hand (r 0.05) on a prismatic x joint, 1 m/s limit: a hand driven along x."""
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slide")
    model.lowerPositionLimit[0], model.upperPositionLimit[0], model.velocityLimit[0] = -5.0, 5.0, 1.0
    model.appendBodyToJoint(j, pin.Inertia.FromSphere(1.0, 0.05), pin.SE3.Identity())
    model.addFrame(pin.Frame("hand", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    gmodel = pin.GeometryModel()
    gmodel.addGeometryObject(pin.GeometryObject("hand", j, pin.SE3.Identity(), coal.Sphere(0.05)))
    return model, gmodel


@pytest.mark.parametrize("obstacle", ["box", "cloud"])
@pytest.mark.parametrize("dt", PERIODS)
def test_end_effector_braking_toward_a_wall_never_crosses_d_min(dt, obstacle):
    model, gmodel = _slider_hand()
    geo = ProtectedGeometry(model, gmodel)
    cfg = EndEffectorFilterConfig(dt=dt, d_min=0.03, detection_range=0.4, posture_weight=0.0, damping=1e-9)
    flt = EndEffectorFilter(geo, ["slide"], ["hand"], config=cfg, use_height=False)
    face = 1.0
    if obstacle == "box":
        wall = PrimitiveObstacles([coal.Box(0.2, 4.0, 4.0)], [np.array([face + 0.1, 0.0, 0.0])])
    else:
        yz = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 41)), -1).reshape(-1, 2)
        wall = PointCloudObstacles(np.column_stack([np.full(len(yz), face), yz]))
    q = np.zeros(1)
    hs, vs = [], []
    for _ in range(int(round(2.5 / dt))):
        res = flt.filter(q, None, np.array([[q[0] + 1.0, 0.0, 0.0]]), wall)  # pulled at 1 m/s
        vs.append(res.command[0] / dt)
        q = res.arm_joint_targets.copy()
        hs.append(face - q[0] - 0.05 - cfg.d_min)
    hs, vs = np.array(hs), np.array(vs)
    assert hs.min() >= -1e-12  # never crosses d_min
    assert np.all(np.diff(vs) <= 1e-9)  # slows monotonically, no bang-bang
    assert vs[np.argmax(hs < 0.05)] < 0.5  # brakes before the margin
    assert hs[-1] < 0.01  # and does approach it


def test_cloud_clusters_cover_every_point():
    """Each cluster's pair, shifted by its offset, lower-bounds every point it stands for,
    under random rigid motions (the supporting-plane bound of the module docstring)."""
    rng = np.random.default_rng(5)
    for trial in range(200):
        kind = ["sphere", "capsule", "box"][trial % 3]
        size = {"sphere": (0.15,), "capsule": (0.08, 0.5), "box": (0.3, 0.2, 0.4)}[kind]
        model, gmodel = single_primitive(kind, size)
        gmodel.geometryObjects[0].placement = pin.SE3(random_rotation(rng), np.zeros(3))
        geo = ProtectedGeometry(model, gmodel)
        geo.update(np.zeros(0))
        cloud = PointCloudObstacles(cloud_scene(rng, np.zeros(3), 0.7))
        exact = compute_distances(geo, None, cloud, 0.6, None, None)
        clustered = compute_distances(geo, None, cloud, 0.6, 0.1, None)
        if len(exact) == 0:
            continue
        assert clustered.distance.min() == exact.distance.min()  # the minimum stays exact
        # a random small rigid motion of the primitive: every point keeps the bound
        R = random_rotation(rng) if rng.uniform() < 0.5 else np.eye(3)
        angle_scale = 0.05
        R = np.eye(3) + angle_scale * (R - np.eye(3))
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
        t = rng.normal(0, 0.03, 3)
        V = geo.vertices[0][geo.vertex_mask[0]] @ R.T + t
        bound = np.min((V[None] - clustered.core_point[:, None, :]) @ clustered.normal[:, :, None], axis=1)[:, 0]
        bound += clustered.distance - clustered.offsets
        # every point is covered by a pair of its own cell (the cluster's, or its own if split)
        cell = np.floor(cloud.valid_points * (1.0 / 0.1)).astype(np.int64)
        pair_cell = cell[clustered.point_index]
        in_range = exact.point_index
        moved = PointCloudObstacles((cloud.valid_points[in_range] - t) @ R)  # seen from the moved primitive
        d_moved = compute_distances(geo, None, moved, 10.0, None, None)
        for j, dj in zip(d_moved.point_index, d_moved.distance):
            x_cell = cell[in_range[j]]
            own = np.all(pair_cell == x_cell, axis=1)
            assert np.any(own), (trial, j)
            assert dj >= bound[own].min() - 1e-9, (trial, j, dj, bound[own].min())


def test_cloud_clusters_are_per_primitive():
    """With many primitives, every in-range point of every primitive is covered by a cluster
    pair of that same primitive and cell (clusters of different primitives sharing a cell must
    never merge), and the cluster offset bounds it: ``n*^T (x - p*) <= tau``."""
    from recal.safety.toy_models import neutral_arms, toy_humanoid

    rng = np.random.default_rng(11)
    model, gmodel = toy_humanoid(height_joint=False)
    geo = ProtectedGeometry(model, gmodel)
    q = neutral_arms(model)
    geo.update(q, jacobians=False)
    cell_size = 0.1
    checked = 0
    for trial in range(6):
        centre = geo.positions[rng.integers(geo.size)]
        cloud = PointCloudObstacles(cloud_scene(rng, centre, 0.6))
        for band in (None, 0.05):
            exact = compute_distances(geo, None, cloud, 0.5, None, None)
            clustered = compute_distances(geo, None, cloud, 0.5, cell_size, None, band=band)
            cell = np.floor(cloud.valid_points * (1.0 / cell_size)).astype(np.int64)
            pair_cell = cell[clustered.point_index]
            low = {}
            for g, d in zip(exact.geometry.tolist(), exact.distance.tolist()):
                low[g] = min(low.get(g, np.inf), d)
            for g, k, d in zip(exact.geometry.tolist(), exact.point_index.tolist(), exact.distance.tolist()):
                if band is not None and d > low[g] + band:
                    continue
                own = np.flatnonzero((clustered.geometry == g) & np.all(pair_cell == cell[k], axis=1))
                assert len(own), (trial, g, k)
                x = cloud.valid_points[k]
                slack = np.einsum("pi,pi->p", clustered.normal[own], x - clustered.obstacle_point[own])
                assert np.any(slack <= clustered.offsets[own] + 1e-9), (trial, g, k)
                checked += 1
            for g, d in low.items():  # the minimum per primitive stays exact
                assert clustered.distance[clustered.geometry == g].min() == d
    assert checked > 100


def test_end_effector_lazy_band_keeps_the_barrier_and_without_clusters_the_full_step():
    """Rows first from the points near each primitive's nearest one (1.5 x the last step's
    motion + ``lazy_band``), the full band only when the step moves farther. Without clusters
    the step is the full band's exactly; with clusters (their offsets depend on which points
    are in the band) it may differ, and every step keeps ``h_next >= (1 - gamma) h`` over the
    whole cloud. Both branches occur (fewer rows when the thin band covers the step)."""
    rng = np.random.default_rng(11)
    thin = wide = 0
    for trial in range(40):
        model, gmodel = planar_arm(3, link_length=0.25, radius=0.04, spatial=True)
        model.velocityLimit[:] = 8.0  # a wide band (0.1 to 0.2 m per step), most of it unused
        geo = ProtectedGeometry(model, gmodel)
        cloud = cloud_scene(rng, np.array([0.0, 0.0, 0.5]), 0.8)
        cluster = None if trial % 4 < 2 else 0.1
        base = dict(dt=0.02, posture_weight=1e-3, detection_range=0.4, cluster_size=cluster)
        filters = [EndEffectorFilter(geo, ["joint1", "joint2", "joint3"], ["hand"], use_height=False,
                                     config=EndEffectorFilterConfig(lazy_band=lazy, **base), protected_names=geo.names)
                   for lazy in (0.005, None)]
        gamma, d_min = filters[0].config.gamma, filters[0].config.d_min
        q = safe_start(rng, model.nq, lambda q: _cloud_min_h(geo, q, cloud, d_min) >= 0.0)
        if q is None:
            continue
        near = filters[1]._hand_positions(q) + rng.normal(0.0, 0.02, (1, 3))  # a small correction: slow steps
        far = cloud[int(rng.integers(len(cloud)))][None, :]  # then a reach into the cloud: fast steps
        for k in range(12):
            target = near if k < 6 else far
            lazy_res, full_res = (f.filter(q, None, target, PointCloudObstacles(cloud)) for f in filters)
            if cluster is None:
                np.testing.assert_allclose(lazy_res.command, full_res.command, atol=1e-9, rtol=0)
            h = _cloud_min_h(geo, q, cloud, d_min)
            q = lazy_res.arm_joint_targets.copy()
            if h + d_min < 0.2:  # well inside the detection range (0.4 m) even after a fast step
                assert _cloud_min_h(geo, q, cloud, d_min) >= (1.0 - gamma) * h - 1e-9, trial
            thin += lazy_res.n_rows < full_res.n_rows
            wide += lazy_res.n_rows == full_res.n_rows
    assert thin >= 20 and wide >= 20, (thin, wide)
