"""The batched base filter: every robot of a batch gets its single-filter result, and the
batch keeps every robot's clearance in closed loop and brakes before a wall."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recal.safety import (
    BaseFilterConfig,
    BaseVelocityFilter,
    BatchedBaseFilter,
    PointCloudObstacles,
    ProtectedGeometry,
    compute_distances,
)
from recal.safety.toy_models import neutral_arms, single_primitive

from safety_scenes import cloud_scene, humanoid_geometry, points_to_base, random_rotation, se2_step

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
ROBOTS = 10


def _random_config(rng) -> BaseFilterConfig:
    return BaseFilterConfig(
        dt=float(rng.choice([0.01, 0.02, 0.05])), detection_range=0.5,
        cluster_size=[None, 0.1, 0.05][int(rng.integers(3))],
        max_points_per_geometry=[None, 4][int(rng.integers(2))],
        a_max=[None, (2.0, 2.0, 4.0)][int(rng.integers(2))],
        tracking_lag=float(rng.choice([0.0, 0.2])), tracking_accel=[None, 1.5][int(rng.integers(2))],
        solver="quadprog")


def _robot_inputs(rng, model, geo, n):
    """Per robot: q, nominal, cloud (some empty, some with NaN rows, some penetrating),
    previous command (NaN rows: first step), held box or not."""
    q0 = neutral_arms(model)
    qs = np.tile(q0, (n, 1))
    qs[:, 1:] += rng.normal(scale=0.15, size=(n, model.nq - 1))
    nominal = rng.uniform(-1.2, 1.2, (n, 3)) * [1.0, 0.5, 1.0]
    previous = rng.uniform(-0.6, 0.6, (n, 3))
    previous[rng.random(n) < 0.3] = np.nan
    clouds = []
    for i in range(n):
        kind = rng.integers(5)
        if kind == 0:
            clouds.append(np.zeros((0, 3)))  # nothing seen
            continue
        reach = 0.35 if kind == 1 else 0.9  # 1: points inside the robot, no command is safe
        pts = cloud_scene(rng, np.array([0.0, 0.0, 0.6]), reach)
        if kind == 2:
            pts[rng.random(len(pts)) < 0.1] = np.nan
        clouds.append(pts)
    held = rng.random(n) < 0.5
    return qs, nominal, previous, clouds, held


@SETTINGS
@given(st.integers(0, 2**32 - 1))
def test_every_robot_of_a_batch_gets_its_single_filter_result(seed):
    rng = np.random.default_rng(seed)
    cfg = _random_config(rng)
    model, geo = humanoid_geometry(held_box=True)
    _, geo_empty_hands = humanoid_geometry(held_box=False)
    qs, nominal, previous, clouds, held = _robot_inputs(rng, model, geo, ROBOTS)
    masks = [None if rng.random() < 0.5 else rng.random(len(c)) < 0.8 for c in clouds]
    size = max(len(c) for c in clouds)
    point_mask = np.zeros((ROBOTS, size), dtype=bool)
    for i, (c, m) in enumerate(zip(clouds, masks)):
        point_mask[i, :len(c)] = True if m is None else m
    primitive_mask = np.ones((ROBOTS, geo.size), dtype=bool)
    primitive_mask[~held, geo.index("box")] = False
    batch = BatchedBaseFilter(geo, cfg).filter(qs, nominal, clouds, mask=point_mask, previous_command=previous,
                                               primitive_mask=primitive_mask)
    singles = {True: BaseVelocityFilter(geo, cfg), False: BaseVelocityFilter(geo_empty_hands, cfg)}
    daqp = {k: BaseVelocityFilter(f.geometry, BaseFilterConfig(**{**cfg.__dict__, "solver": "daqp"}))
            for k, f in singles.items()}
    for i in range(ROBOTS):
        prev = None if np.isnan(previous[i]).all() else previous[i]
        cloud = PointCloudObstacles(clouds[i], masks[i])
        one = singles[bool(held[i])].filter(qs[i], nominal[i], cloud, prev)
        np.testing.assert_allclose(batch.command[i], one.command, rtol=0, atol=1e-9, err_msg=f"robot {i}")
        assert batch.feasible[i] == one.feasible, i
        assert batch.n_rows[i] == one.n_rows and batch.n_ignored_points[i] == one.n_ignored_points, i
        assert batch.min_barrier[i] == pytest.approx(one.min_barrier, abs=1e-12), i
        assert batch.slack[i] == pytest.approx(one.slack, abs=1e-9), i
        assert batch.active_pairs(i) == one.active_pairs, i
        # DAQP (the single filter's default) stops within its primal tolerance: a row may be
        # violated by up to 1e-6 m, which where rows are nearly parallel moves the answer by up to
        # 5e-3 (measured) at a cost within 1e-5 of the exact minimiser's
        by_daqp = daqp[bool(held[i])].filter(qs[i], nominal[i], cloud, prev)
        assert by_daqp.feasible == one.feasible, i
        if one.feasible and by_daqp.qp_ms > 0.0:
            assert (by_daqp.rows.G @ by_daqp.command - by_daqp.rows.h).max() <= 1e-6, i
            W = np.diag(cfg.weights)
            cost = [0.5 * (u - nominal[i]) @ W @ (u - nominal[i]) for u in (batch.command[i], by_daqp.command)]
            assert cost[0] == pytest.approx(cost[1], abs=1e-4), i
        elif not one.feasible:
            assert batch.slack[i] == pytest.approx(by_daqp.slack, abs=1e-5), i


def test_a_batch_covers_infeasible_and_empty_members():
    """The property test's generator does reach the cases it claims: penetrating clouds
    (feasible False), empty clouds and NaN rows."""
    rng = np.random.default_rng(3)
    model, geo = humanoid_geometry(held_box=False)
    qs, nominal, previous, clouds, _ = _robot_inputs(rng, model, geo, 60)
    res = BatchedBaseFilter(geo, BaseFilterConfig()).filter(qs, nominal, clouds, previous_command=previous)
    assert (~res.feasible).sum() >= 3 and res.feasible.sum() >= 20
    assert (res.n_rows == 0).sum() >= 3 and (res.n_ignored_points > 0).sum() >= 3
    assert np.isfinite(res.command).all()


def _cloud_min_h(geo, points, d_min):
    geo.update(np.zeros(0), jacobians=False)
    pairs = compute_distances(geo, None, PointCloudObstacles(points), 10.0)
    return np.inf if len(pairs) == 0 else float(pairs.distance.min() - d_min)


@pytest.mark.parametrize("kind", ["sphere", "capsule", "box"])
def test_the_batched_path_keeps_every_point_beyond_d_min(kind):
    """Forward invariance on the batched path: 200 robots, each its own cloud scene and
    heading, 12 closed-loop steps, checked against every point exactly."""
    dt, steps, n = 0.02, 12, 200
    rng = np.random.default_rng({"sphere": 0, "capsule": 1, "box": 2}[kind])
    size = {"sphere": (0.2,), "capsule": (0.1, 0.4), "box": (0.3, 0.2, 0.4)}[kind]
    model, gmodel = single_primitive(kind, size)
    gmodel.geometryObjects[0].placement = pin.SE3(random_rotation(rng), np.array([0.1, -0.05, 0.0]))
    geo = ProtectedGeometry(model, gmodel)
    cfg = BaseFilterConfig(dt=dt, v_max=(1.0, 1.0, 1.0), detection_range=0.5, cluster_size=0.1)
    clouds = [cloud_scene(rng, np.zeros(3), 0.9) for _ in range(n)]
    h = np.array([_cloud_min_h(geo, c, cfg.d_min) for c in clouds])
    safe = h >= 0.0
    clouds, h = [c for c, s in zip(clouds, safe) if s], h[safe]
    n = len(clouds)
    heading = rng.uniform(-np.pi, np.pi, n)
    nominal = np.column_stack([np.cos(heading), np.sin(heading), rng.uniform(-1.0, 1.0, n)])
    poses, prev = np.zeros((n, 3)), None
    batched = BatchedBaseFilter(geo, cfg)
    approached = 0
    for _ in range(steps):
        res = batched.filter(np.zeros((n, 0)), nominal, [points_to_base(c, p) for c, p in zip(clouds, poses)],
                             previous_command=prev)
        assert np.isfinite(res.command).all()
        poses = np.array([se2_step(p, u, dt) for p, u in zip(poses, res.command)])
        prev = res.command
        h_next = np.array([_cloud_min_h(geo, points_to_base(c, p), cfg.d_min) for c, p in zip(clouds, poses)])
        assert h_next.min() >= -1e-9
        bound = (1.0 - cfg.gamma) * np.minimum(h, cfg.detection_range - cfg.d_min - 0.1) - 1e-9
        assert (h_next >= bound).all()
        approached += int((h_next < 0.05).sum())
        h = h_next
    assert approached > 0  # some robots did come close: the filter was tested, not idle


@pytest.mark.parametrize("dt", [0.002, 0.01, 0.02, 0.05])
def test_the_batched_path_brakes_before_a_wall(dt):
    """Spheres commanded at 0.25 to 1 m/s toward a wall of points: none crosses d_min,
    each slows monotonically and ends within 1 cm of the margin."""
    model, gmodel = single_primitive("sphere", (0.1,))
    geo = ProtectedGeometry(model, gmodel)
    cfg = BaseFilterConfig(dt=dt, v_max=(1.0, 1.0, 1.0), a_max=None, d_min=0.05)
    speeds = np.linspace(0.25, 1.0, 8)
    yz = np.stack(np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-1, 1, 41)), -1).reshape(-1, 2)
    x, face = np.zeros(len(speeds)), 1.0
    batched = BatchedBaseFilter(geo, cfg)
    hs, vs = [], []
    nominal = np.column_stack([speeds, np.zeros((len(speeds), 2))])
    for _ in range(int(round(6.0 / dt))):  # 0.85 m to go: long enough for the slowest, braking included
        clouds = np.stack([np.column_stack([np.full(len(yz), face - xi), yz]) for xi in x])
        res = batched.filter(np.zeros((len(speeds), 0)), nominal, clouds)
        x = x + res.command[:, 0] * dt
        hs.append(face - x - 0.1 - cfg.d_min)
        vs.append(res.command[:, 0].copy())
    hs, vs = np.array(hs), np.array(vs)
    assert hs.min() >= 0.0
    assert (np.diff(vs, axis=0) <= 1e-12).all()
    assert (hs[-1] < 0.01).all()


def test_batched_inputs_are_checked_by_name_and_torch_comes_back_as_torch():
    model, geo = humanoid_geometry(held_box=False)
    flt = BatchedBaseFilter(geo, BaseFilterConfig())
    q = np.tile(neutral_arms(model), (2, 1))
    cloud = np.random.default_rng(0).uniform(-1.0, 1.0, (2, 50, 3))
    with pytest.raises(ValueError, match="q: expected shape"):
        flt.filter(q[:, :-1], np.zeros((2, 3)), cloud)
    with pytest.raises(ValueError, match="points: expected shape"):
        flt.filter(q, np.zeros((2, 3)), cloud[:1])
    with pytest.raises(ValueError, match=r"nominal: NaN or infinite values for robots \[1\]"):
        flt.filter(q, np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]), cloud)
    with pytest.raises(ValueError, match="counts"):
        flt.filter(q, np.zeros((2, 3)), cloud, counts=[10, 60])
    with pytest.raises(ValueError, match="previous_command"):
        flt.filter(q, np.zeros((2, 3)), cloud, previous_command=[[np.nan, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out = flt.filter(torch.as_tensor(q), torch.tensor([[0.3, 0.0, 0.1], [0.2, 0.1, 0.0]], dtype=torch.float32),
                     torch.as_tensor(cloud))
    assert isinstance(out.command, torch.Tensor) and out.command.dtype == torch.float32
    ref = flt.filter(q, np.array([[0.3, 0.0, 0.1], [0.2, 0.1, 0.0]], dtype=np.float32).astype(float), cloud)
    np.testing.assert_allclose(out.command.numpy(), ref.command, atol=1e-7)
    counted = flt.filter(q, np.zeros((2, 3)), cloud, counts=[0, 50])
    assert counted.n_rows[0] == 0 and np.isinf(counted.min_barrier[0])


def test_the_stacked_osqp_path_agrees_with_the_dense_one_or_falls_back_with_a_reason():
    """solver="osqp": the QPs of a batch as one sparse QP; each robot's answer within the row
    tolerance of its rows, and within OSQP's tolerance of the exact (dense) answer."""
    rng = np.random.default_rng(11)
    model, geo = humanoid_geometry(held_box=False)
    qs, nominal, previous, clouds, _ = _robot_inputs(rng, model, geo, 40)
    keep = [i for i, c in enumerate(clouds) if len(c)]
    dense = BatchedBaseFilter(geo, BaseFilterConfig()).filter(qs, nominal, clouds, previous_command=previous)
    stacked = BatchedBaseFilter(geo, BaseFilterConfig(), solver="osqp").filter(qs, nominal, clouds,
                                                                               previous_command=previous)
    assert keep and stacked.qp_ms > 0.0
    np.testing.assert_array_equal(stacked.feasible, dense.feasible)
    np.testing.assert_allclose(stacked.command, dense.command, atol=1e-3)
    fell_back = {r for r, _ in stacked.qp_fallbacks}
    assert all(reason.startswith("osqp: ") for _, reason in stacked.qp_fallbacks)
    # an infeasible robot (penetrated, or boxed in by its acceleration limits) is named by
    # OSQP's certificate and solved densely; the others keep OSQP's answers
    assert {r for r in range(40) if not dense.feasible[r]} <= fell_back
    kept = np.array([r not in fell_back and stacked.n_rows[r] > 0 for r in range(40)])
    assert kept.sum() >= 10
    np.testing.assert_allclose(stacked.command[kept], dense.command[kept], atol=1e-4)
    with pytest.raises(ValueError, match="solver"):
        BatchedBaseFilter(geo, BaseFilterConfig(), solver="daqp")


def test_two_threads_give_every_robot_the_one_thread_result():
    """The compiled threads only split the robots: the same outputs bit for bit."""
    rng = np.random.default_rng(5)
    model, geo = humanoid_geometry(held_box=False)
    qs, nominal, previous, clouds, _ = _robot_inputs(rng, model, geo, 24)
    flt = BatchedBaseFilter(geo, BaseFilterConfig(tracking_lag=0.2, tracking_accel=1.5))
    one = flt.filter(qs, nominal, clouds, previous_command=previous, threads=1)
    two = flt.filter(qs, nominal, clouds, previous_command=previous, threads=2)
    for field in ("command", "feasible", "slack", "min_barrier", "n_rows", "n_active", "active_geometry", "active_point"):
        np.testing.assert_array_equal(getattr(one, field), getattr(two, field), err_msg=field)
