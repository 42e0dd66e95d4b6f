"""The batched end-effector filter: every robot of a batch gets its single-filter result (the
single filter with its exact QP solver and the full band), over one step and over a closed
loop in which each keeps its own previous step, and the batch keeps every point beyond d_min."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recal.safety import EndEffectorFilter, EndEffectorFilterConfig, PointCloudObstacles
from recal.safety.batched_ee_filter import BatchedEndEffectorFilter, world_jacobian
from recal.safety.toy_models import neutral_arms, toy_humanoid_arm_joints

from safety_scenes import cloud_scene, humanoid_geometry

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
ROBOTS = 8
HANDS = ["left_hand", "right_hand"]


def _config(rng) -> EndEffectorFilterConfig:
    return EndEffectorFilterConfig(
        dt=float(rng.choice([0.01, 0.02])), detection_range=0.4, d_min=float(rng.choice([0.02, 0.04])),
        cluster_size=[None, 0.1][int(rng.integers(2))], max_points_per_geometry=[None, 6][int(rng.integers(2))],
        remainder_growth=[None, 1.25][int(rng.integers(2))], lazy_band=None, solver="quadprog")


def _filters(geo, cfg, height_joint):
    single = EndEffectorFilter(geo, toy_humanoid_arm_joints(), HANDS, height_joint=height_joint, config=cfg)
    return single, BatchedEndEffectorFilter(geo, toy_humanoid_arm_joints(), HANDS, height_joint=height_joint,
                                            config=cfg)


def _inputs(rng, model, n):
    """Per robot: q, hand targets (some far: full-speed steps), cloud (some empty, some with NaN
    rows, some inside the robot: no safe step), height command."""
    qs = np.tile(neutral_arms(model), (n, 1))
    qs[:, 1:] += rng.normal(scale=0.2, size=(n, model.nq - 1))
    targets = np.stack([np.array([[0.35, 0.25, 0.1], [0.35, -0.25, 0.1]]) + rng.normal(scale=0.25, size=(2, 3))
                        for _ in range(n)])
    clouds = []
    for _ in range(n):
        kind = rng.integers(5)
        if kind == 0:
            clouds.append(np.zeros((0, 3)))
            continue
        pts = cloud_scene(rng, np.array([0.3, 0.0, 0.1]), 0.3 if kind == 1 else 0.7)
        if kind == 2:
            pts[rng.random(len(pts)) < 0.1] = np.nan
        clouds.append(pts)
    height = rng.uniform(-0.05, 0.05, n)
    return qs, targets, clouds, height


def _compare(batch, i, one, atol=1e-9):
    np.testing.assert_allclose(batch.command[i], one.command, rtol=0, atol=atol, err_msg=f"robot {i}")
    assert batch.feasible[i] == one.feasible, i
    assert batch.n_rows[i] == one.n_rows and batch.n_ignored_points[i] == one.n_ignored_points, i
    assert batch.min_barrier[i] == pytest.approx(one.min_barrier, abs=1e-12), i
    assert batch.slack[i] == pytest.approx(one.slack, abs=1e-9), i
    np.testing.assert_allclose(batch.arm_joint_targets[i], one.arm_joint_targets, rtol=0, atol=atol)


def test_the_compiled_world_jacobian_is_pinocchios():
    model, geo = humanoid_geometry(held_box=False)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = neutral_arms(model) + rng.normal(scale=0.5, size=model.nq)
        geo.update(q, jacobians=True)
        ch = geo.chain
        v_index = np.array([model.joints[j].idx_v if j > 0 else -1 for j in range(model.njoints)])
        J = world_jacobian(ch.poses(q), ch.kind, ch.axis, v_index, model.nv)
        np.testing.assert_allclose(J, geo.world_jacobian(), atol=1e-12)


@SETTINGS
@given(st.integers(0, 2**32 - 1))
def test_every_robot_of_a_batch_gets_its_single_filter_result(seed):
    rng = np.random.default_rng(seed)
    cfg = _config(rng)
    model, geo = humanoid_geometry(held_box=True)
    _, geo_empty = humanoid_geometry(held_box=False)
    height_joint = "base_height" if rng.random() < 0.5 else None
    qs, targets, clouds, height = _inputs(rng, model, ROBOTS)
    held = rng.random(ROBOTS) < 0.5
    primitive_mask = np.ones((ROBOTS, geo.size), dtype=bool)
    primitive_mask[~held, geo.index("box")] = False
    batched = _filters(geo, cfg, height_joint)[1]
    singles = {True: _filters(geo, cfg, height_joint)[0], False: _filters(geo_empty, cfg, height_joint)[0]}
    heights = None if height_joint is None else height
    batch = batched.filter(qs, targets, clouds, height=heights, primitive_mask=primitive_mask)
    for i in range(ROBOTS):
        one = singles[bool(held[i])]
        one._last_step = None  # each robot's first step
        r = one.filter(qs[i], None if heights is None else heights[i], targets[i], PointCloudObstacles(clouds[i]))
        _compare(batch, i, r)


@pytest.mark.parametrize("growth,dt", [(None, 0.02), (1.25, 0.02), (1.25, 0.05)])
def test_a_closed_loop_batch_follows_each_robots_single_filter_and_stays_beyond_d_min(growth, dt):
    """Steps toward targets behind a wall of points, the hands at full speed: each robot's
    batched step, fed its own previous step, stays the single filter's (which keeps it
    itself), and every robot's protected primitives stay beyond d_min of every point (the
    smallest barrier is exact per primitive) while the rows bind."""
    rng = np.random.default_rng(7)
    model, geo = humanoid_geometry(held_box=False)
    cfg = EndEffectorFilterConfig(dt=dt, d_min=0.03, remainder_growth=growth, lazy_band=None, solver="quadprog")
    n = 6
    singles = [_filters(geo, cfg, "base_height")[0] for _ in range(n)]
    batched = _filters(geo, cfg, "base_height")[1]
    qs = np.tile(neutral_arms(model), (n, 1))
    walls = []
    for _ in range(n):
        x = rng.uniform(0.55, 0.65)
        y, z = np.meshgrid(np.linspace(-0.6, 0.6, 30), np.linspace(-0.4, 0.5, 25))
        walls.append(np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()]))
    targets = np.tile([[0.95, 0.25, 0.1], [0.95, -0.25, 0.1]], (n, 1, 1))
    previous = np.full((n, batched.nx), np.nan)
    binding = 0
    height_q = model.joints[model.getJointId("base_height")].idx_q
    for _ in range(int(0.8 / dt)):
        batch = batched.filter(qs, targets, walls, previous_step=previous)
        assert (batch.min_barrier >= -1e-9).all()
        for i in range(n):
            one = singles[i].filter(qs[i], None, targets[i], PointCloudObstacles(walls[i]))
            _compare(batch, i, one, atol=1e-8)
            binding += int(one.active_pairs != [])
        previous = np.asarray(batch.command)
        qs = qs.copy()
        qs[:, singles[0].arm_q] = batch.arm_joint_targets
        qs[:, height_q] = batch.height_target
    assert binding > 0  # the wall was reached


def test_a_batch_covers_infeasible_empty_and_halved_members():
    """The property test's generator does reach the cases it claims: clouds inside the robot
    (feasible False), empty clouds, and steps the exact check halves."""
    rng = np.random.default_rng(3)
    model, geo = humanoid_geometry(held_box=True)
    qs, targets, clouds, _ = _inputs(rng, model, 60)
    res = _filters(geo, _config(rng), None)[1].filter(qs, targets, clouds)
    assert (~res.feasible).sum() >= 3 and res.feasible.sum() >= 20
    assert (res.n_rows == 0).sum() >= 3 and (res.n_ignored_points > 0).sum() >= 3
    assert (res.halvings > 0).sum() >= 3
    assert np.isfinite(res.command).all()


def test_torch_targets_come_back_as_tensors_and_bad_input_names_its_field():
    model, geo = humanoid_geometry(held_box=False)
    batched = _filters(geo, EndEffectorFilterConfig(), None)[1]
    q = np.tile(neutral_arms(model), (2, 1))
    targets = torch.tensor([[[0.4, 0.2, 0.1], [0.4, -0.2, 0.1]]] * 2, dtype=torch.float32)
    res = batched.filter(q, targets, [np.zeros((0, 3)), np.array([[0.5, 0.0, 0.1]])])
    assert isinstance(res.command, torch.Tensor) and res.command.dtype == torch.float32
    assert res.command.shape == (2, batched.nx) and res.n_rows[0] == 0
    with pytest.raises(ValueError, match="hand_targets"):
        batched.filter(q, np.zeros((2, 1, 3)), [np.zeros((0, 3))] * 2)
    bad = q.copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"q: NaN .* \[1\]"):
        batched.filter(bad, targets, [np.zeros((0, 3))] * 2)
    with pytest.raises(ValueError, match="previous_step"):
        batched.filter(q, targets, [np.zeros((0, 3))] * 2, previous_step=np.array([[np.nan] + [0.0] * 8] * 2))


def test_an_arm_with_a_prismatic_joint_is_refused_by_name():
    """No remainder bound for a prismatic arm joint: the batched path refuses it."""
    _, geo = humanoid_geometry(held_box=False)
    with pytest.raises(ValueError, match="arm_joint_names"):
        BatchedEndEffectorFilter(geo, ["base_height"] + toy_humanoid_arm_joints(), HANDS)
