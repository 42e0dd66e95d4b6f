"""Braking, minimal intervention, infeasibility, input validation and solver agreement."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

from recal.safety import (
    BaseFilterConfig,
    BaseVelocityFilter,
    EndEffectorFilter,
    EndEffectorFilterConfig,
    PointCloudObstacles,
    PrimitiveObstacles,
    ProtectedGeometry,
    check_barrier_trajectory,
    compute_distances,
)
from recal.safety.toy_models import neutral_arms, planar_arm, single_primitive, toy_humanoid, toy_humanoid_arm_joints

from safety_scenes import random_obstacles, se2_step, world_to_base

PERIODS = [0.002, 0.01, 0.02, 0.05]


def _wall(x_face: float):
    """A wall whose face is the plane x = x_face (base frame)."""
    return PrimitiveObstacles([coal.Box(0.2, 4.0, 4.0)], [np.array([x_face + 0.1, 0.0, 0.0])], ["wall"])


@pytest.mark.parametrize("dt", PERIODS)
def test_braking_toward_a_wall_is_smooth_and_never_crosses_d_min(dt):
    model, gmodel = single_primitive("sphere", (0.1,))
    geo = ProtectedGeometry(model, gmodel)
    cfg = BaseFilterConfig(dt=dt, v_max=(1.0, 1.0, 1.0), a_max=None, d_min=0.05)
    flt = BaseVelocityFilter(geo, cfg)
    x, face = 0.0, 1.0
    hs, vs = [], []
    for _ in range(int(round(2.5 / dt))):
        res = flt.filter(np.zeros(0), [1.0, 0.0, 0.0], _wall(face - x))
        x += res.command[0] * dt
        hs.append(face - x - 0.1 - cfg.d_min)
        vs.append(res.command[0])
    hs, vs = np.array(hs), np.array(vs)
    assert hs.min() >= 0.0  # never crosses d_min
    assert np.all(np.diff(vs) <= 1e-12)  # slows monotonically, no bang-bang
    assert np.all(np.diff(hs) <= 1e-12)
    # it brakes before the margin: once within 5 cm of it, the speed is well below 1 m/s ...
    assert vs[np.argmax(hs < 0.05)] < 0.5
    # ... and it does approach it (no freezing far away): within 1 cm at the end
    assert hs[-1] < 0.01


def test_minimal_intervention_without_obstacles_in_range():
    model, gmodel = toy_humanoid()
    geo = ProtectedGeometry(model, gmodel)
    flt = BaseVelocityFilter(geo, BaseFilterConfig(detection_range=0.5))
    q = neutral_arms(model)
    far = PrimitiveObstacles([coal.Box(0.5, 0.5, 0.5)], [np.array([5.0, 0.0, 0.0])])
    cloud = PointCloudObstacles(np.random.default_rng(0).uniform(4.0, 6.0, (500, 3)))
    nominal = np.array([0.7, -0.2, 0.4])
    for obstacles in (None, far, cloud, [far, cloud]):
        res = flt.filter(q, nominal, obstacles, previous_command=nominal)
        assert np.array_equal(res.command, nominal)
        assert res.feasible and res.active_pairs == [] and res.min_barrier == np.inf
    # end-effector filter: the step with far obstacles is exactly the step without any
    ee = EndEffectorFilter(geo, toy_humanoid_arm_joints(), ["left_hand", "right_hand"], "base_height")
    targets = np.array([[0.5, 0.3, 0.2], [0.5, -0.3, 0.1]])
    free = ee.filter(q, -0.05, targets, None)
    far_res = ee.filter(q, -0.05, targets, [far, cloud])
    assert np.array_equal(free.command, far_res.command)
    assert np.array_equal(free.arm_joint_targets, far_res.arm_joint_targets)


def test_results_named_and_reached_on_access_describe_their_own_step():
    """active_pairs and hand_positions are computed when first read: a result read after
    later steps still describes its own step (the binding wall, the hands at its targets)."""
    model, gmodel = planar_arm(3, link_length=0.25, radius=0.04)
    ee = EndEffectorFilter(ProtectedGeometry(model, gmodel), ["joint1", "joint2", "joint3"], ["hand"], use_height=False,
                           config=EndEffectorFilterConfig(d_min=0.02, detection_range=0.3))
    wall = PrimitiveObstacles([coal.Box(0.1, 2.0, 2.0)], [np.array([0.62, 0.0, 0.0])], ["wall"])
    q = np.array([0.3, -0.2, 0.1])
    first = ee.filter(q, None, np.array([[1.0, 0.0, 0.0]]), wall)  # pulled into the wall: it binds
    for k in range(5):  # later steps elsewhere, away from the wall
        ee.filter(np.array([2.0, 1.0, 0.5]) - 0.1 * k, None, np.array([[-0.3, 0.4, 0.0]]), None)
    assert first.active_pairs and all(obstacle == "wall" for _, obstacle in first.active_pairs)
    data = model.createData()
    pin.framesForwardKinematics(model, data, first.arm_joint_targets)
    np.testing.assert_allclose(first.hand_positions[0], data.oMf[model.getFrameId("hand")].translation, atol=1e-12)


def test_obstacles_that_do_not_bind_leave_the_command_unchanged():
    model, gmodel = single_primitive("sphere", (0.1,))
    geo = ProtectedGeometry(model, gmodel)
    flt = BaseVelocityFilter(geo, BaseFilterConfig(detection_range=1.0))
    nominal = np.array([-0.5, 0.1, 0.2])  # moving away from a wall 0.3 m ahead
    res = flt.filter(np.zeros(0), nominal, _wall(0.45))
    assert np.array_equal(res.command, nominal)


def test_penetrating_or_boxed_in_gives_infeasible_finite_command():
    model, gmodel = single_primitive("box", (0.6, 0.6, 0.4))
    geo = ProtectedGeometry(model, gmodel)
    flt = BaseVelocityFilter(geo, BaseFilterConfig(dt=0.02, a_max=None))
    # boxed in: walls 1 cm from both faces, closer than d_min, and the filter must push out of both
    walls = PrimitiveObstacles(
        [coal.Box(0.2, 4, 4), coal.Box(0.2, 4, 4)], [np.array([0.41, 0, 0]), np.array([-0.41, 0, 0])], ["front", "back"]
    )
    res = flt.filter(np.zeros(0), [1.0, 0.0, 0.0], walls)
    assert not res.feasible and np.all(np.isfinite(res.command)) and res.slack > 0
    assert abs(res.command[0]) < 1e-6  # brakes: no motion into either wall
    # penetrating a box deeply from the front: backs off (negative x), finite
    deep = PrimitiveObstacles([coal.Box(0.4, 4, 4)], [np.array([0.35, 0, 0])], ["block"])
    res = BaseVelocityFilter(geo, BaseFilterConfig(dt=0.02, v_max=(0.05, 0.05, 0.1), a_max=None)).filter(
        np.zeros(0), [1.0, 0, 0], deep
    )
    assert not res.feasible and np.all(np.isfinite(res.command))
    assert res.command[0] < 0.0 and res.min_barrier < 0
    # the end-effector filter in a penetrating configuration
    model, gmodel = planar_arm(3)
    geo = ProtectedGeometry(model, gmodel)
    ee = EndEffectorFilter(geo, ["joint1", "joint2", "joint3"], ["hand"], use_height=False)
    q = np.zeros(3)
    inside = PrimitiveObstacles([coal.Sphere(0.3)], [np.array([0.4, 0.0, 0.5])])
    res = ee.filter(q, None, np.array([[0.75, 0.0, 0.5]]), inside)
    assert np.all(np.isfinite(res.command)) and np.all(np.isfinite(res.arm_joint_targets))
    assert res.min_barrier < 0


def test_non_finite_points_are_ignored_and_counted():
    model, gmodel = single_primitive("sphere", (0.1,))
    geo = ProtectedGeometry(model, gmodel)
    flt = BaseVelocityFilter(geo, BaseFilterConfig(detection_range=1.0))
    pts = np.random.default_rng(1).uniform([0.3, -0.5, -0.5], [0.8, 0.5, 0.5], (200, 3))
    pts[[3, 17, 50]] = np.nan
    pts[99, 1] = np.inf
    mask = np.ones(200, dtype=bool)
    mask[150:] = False  # masked rows are not "ignored", just invalid
    pts[160] = np.nan
    res = flt.filter(np.zeros(0), [1.0, 0, 0], PointCloudObstacles(pts, mask))
    assert res.n_ignored_points == 4
    assert np.all(np.isfinite(res.command))


def test_wrong_shapes_raise_value_error_naming_the_argument():
    model, gmodel = single_primitive("sphere", (0.1,))
    geo = ProtectedGeometry(model, gmodel)
    flt = BaseVelocityFilter(geo)
    with pytest.raises(ValueError, match="points"):
        PointCloudObstacles(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="mask"):
        PointCloudObstacles(np.zeros((10, 3)), np.ones(9, dtype=bool))
    with pytest.raises(ValueError, match="nominal"):
        flt.filter(np.zeros(0), [1.0, 0.0], None)
    with pytest.raises(ValueError, match="nominal"):
        flt.filter(np.zeros(0), [np.nan, 0.0, 0.0], None)
    with pytest.raises(ValueError, match="q"):
        flt.filter(np.zeros(2), [0.0, 0.0, 0.0], None)
    arm_model, arm_g = planar_arm(2)
    ee = EndEffectorFilter(ProtectedGeometry(arm_model, arm_g), ["joint1", "joint2"], ["hand"])
    with pytest.raises(ValueError, match="hand_targets"):
        ee.filter(np.zeros(2), None, np.zeros(3), None)
    with pytest.raises(ValueError, match="arm_joint_names"):
        EndEffectorFilter(ProtectedGeometry(arm_model, arm_g), ["nope"], ["hand"])
    gm = pin.GeometryModel()
    gm.addGeometryObject(pin.GeometryObject("cyl", 0, pin.SE3.Identity(), coal.Cylinder(0.1, 0.2)))
    with pytest.raises(ValueError, match="cyl"):
        ProtectedGeometry(pin.Model(), gm)


def test_daqp_and_quadprog_agree():
    rng = np.random.default_rng(3)
    model, gmodel = toy_humanoid()
    geo_d, geo_q = ProtectedGeometry(model, gmodel), ProtectedGeometry(model, gmodel)
    q = neutral_arms(model)
    n_binding = 0
    for trial in range(30):
        obstacles = random_obstacles(rng, 3, centre_radius=(0.35, 0.7), z=(-0.5, 0.5))
        cloud = PointCloudObstacles(rng.uniform([0.3, -0.6, -0.8], [0.9, 0.6, 0.8], (300, 3)))
        nominal = rng.uniform(-1, 1, 3)
        a = BaseVelocityFilter(geo_d, BaseFilterConfig(solver="daqp")).filter(q, nominal, [obstacles, cloud])
        b = BaseVelocityFilter(geo_q, BaseFilterConfig(solver="quadprog")).filter(q, nominal, [obstacles, cloud])
        assert a.feasible == b.feasible
        np.testing.assert_allclose(a.command, b.command, atol=1e-6)
        n_binding += bool(a.active_pairs)
        targets = rng.uniform([0.2, -0.5, -0.2], [0.7, 0.5, 0.4], (2, 3))
        cfg = dict(solver="daqp", backtracking_steps=0)
        ea = EndEffectorFilter(geo_d, toy_humanoid_arm_joints(), ["left_hand", "right_hand"], "base_height",
                               EndEffectorFilterConfig(**cfg)).filter(q, -0.1, targets, [obstacles, cloud])
        cfg["solver"] = "quadprog"
        eb = EndEffectorFilter(geo_q, toy_humanoid_arm_joints(), ["left_hand", "right_hand"], "base_height",
                               EndEffectorFilterConfig(**cfg)).filter(q, -0.1, targets, [obstacles, cloud])
        assert ea.feasible == eb.feasible
        np.testing.assert_allclose(ea.command, eb.command, atol=1e-6)
    assert n_binding >= 5  # the comparison covered binding barrier rows


def test_verification_reports_the_worst_violation():
    model, gmodel = single_primitive("sphere", (0.1,))
    geo = ProtectedGeometry(model, gmodel)
    wall = _wall(1.0)
    # a trajectory that drives through the wall unfiltered: reported with its step
    poses = [np.array([x, 0.0, 0.0]) for x in np.linspace(0.0, 0.95, 20)]
    rep = check_barrier_trajectory(geo, [np.zeros(0)] * 20, wall, gamma=0.1, d_min=0.05, base_poses=poses)
    assert not rep.ok() and rep.min_barrier < 0 and rep.min_barrier_pair == ("sphere", "wall")
    assert rep.min_barrier_step == 19 and rep.worst_invariance_violation > 0
    # the filtered one satisfies both conditions
    cfg = BaseFilterConfig(dt=0.02, a_max=None)
    flt = BaseVelocityFilter(geo, cfg)
    pose, poses = np.zeros(3), []
    for _ in range(150):
        poses.append(pose)
        res = flt.filter(np.zeros(0), [1.0, 0.3, 0.5], world_to_base(wall, pose))
        pose = se2_step(pose, res.command, cfg.dt)
    rep = check_barrier_trajectory(geo, [np.zeros(0)] * 150, wall, cfg.gamma, cfg.d_min, base_poses=poses)
    assert rep.ok(), rep


def test_remainder_tightened_rows_spare_the_exact_check_and_keep_the_barrier():
    """An arm sliding along obstacles (rows binding): with rows tightened by the remainder
    bound of the last step the forward-kinematics check is rarely needed; untightened, it runs
    on most steps. Both keep every barrier at or above zero (exact distances)."""
    from recal.safety import bench

    obstacles = bench._arm_obstacles()
    checks, worst = {}, {}
    for growth in (None, 1.25):
        model, gmodel = planar_arm(3, link_length=0.25, radius=0.04)
        geo = ProtectedGeometry(model, gmodel)
        cfg = EndEffectorFilterConfig(dt=0.02, d_min=0.02, detection_range=0.3, remainder_growth=growth)
        flt = EndEffectorFilter(geo, ["joint1", "joint2", "joint3"], ["hand"], use_height=False, config=cfg)
        calls = []
        exact = flt._exact_step
        flt._exact_step = lambda *a, **k: calls.append(1) or exact(*a, **k)
        q, h_min, binding = bench._ARM_START.copy(), np.inf, 0
        for k in range(200):
            res = flt.filter(q, None, bench._ARM_TARGETS[(k // 50) % 4][None, :], obstacles)
            binding += bool(res.active_pairs)
            q = res.arm_joint_targets
            geo.update(q, jacobians=False)
            h_min = min(h_min, compute_distances(geo, obstacles, None, 1.0).distance.min() - 0.02)
        assert binding > 60, binding  # the scene makes rows bind
        checks[growth], worst[growth] = len(calls), h_min
    assert checks[None] > 120 and checks[1.25] < checks[None] / 2, checks
    assert min(worst.values()) >= -1e-9, worst


@pytest.mark.parametrize("limit,turn", [(None, 0.3), (0.0, 0.3), (0.1, -0.3), (0.1, 0.0)])
def test_the_safest_command_turns_at_most_the_limit_faster_than_the_base_turns(monkeypatch, limit, turn):
    """Where no command meets every row (points inside d_min at both ends of a box), the safest
    command's turn rate is bounded by |omega_now| + safest_turn (the whole box without it)."""
    from dataclasses import replace

    import recal.safety.base_filter as base_filter
    from recal.safety import BatchedBaseFilter

    model, gmodel = single_primitive("box", (0.5, 0.15, 0.3))
    geo = ProtectedGeometry(model, gmodel)
    geo.update(np.zeros(0), jacobians=False)
    lo, hi = geo.extent()
    wedge = PointCloudObstacles(np.array([[hi[0] + 0.02, hi[1] - 0.01, 0.0], [lo[0] - 0.02, lo[1] + 0.01, 0.0]]))
    cfg = BaseFilterConfig(dt=0.02, d_min=0.06, v_max=(1.0, 0.5, 0.8), tracking_lag=0.25, safest_turn=limit)
    boxes = []
    real = base_filter.safest_command
    monkeypatch.setattr(base_filter, "safest_command", lambda rows, W, lb, ub, solver: (
        boxes.append((lb.copy(), ub.copy())), real(rows, W, lb, ub, solver))[1])
    res = BaseVelocityFilter(geo, cfg).filter(np.zeros(0), [0.3, 0.0, 0.0], wedge, None,
                                              current_velocity=np.array([0.0, 0.0, turn]))
    assert not res.feasible and len(boxes) == 1
    lb, ub = boxes[0]
    bound = 0.8 if limit is None else abs(turn) + limit
    assert lb[2] == pytest.approx(-bound) and ub[2] == pytest.approx(bound)
    assert abs(res.command[2]) <= bound + 1e-9
    np.testing.assert_allclose([lb[:2], ub[:2]], [[-1.0, -0.5], [1.0, 0.5]])  # the translation box as it was
    if limit is not None:
        with pytest.raises(ValueError, match="config.safest_turn"):
            BatchedBaseFilter(geo, cfg)
