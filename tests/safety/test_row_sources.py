"""The row-source contract (recal.safety.rows): a constraint a user writes as a small class is
respected by both one-step filters, and each built-in source emits exactly the rows and
bounds the filter solves with."""

from __future__ import annotations

import coal
import numpy as np
import pytest

from recal.safety import (
    BaseFilterConfig,
    BaseVelocityFilter,
    EndEffectorFilter,
    EndEffectorFilterConfig,
    PointCloudObstacles,
    PrimitiveObstacles,
    ProtectedGeometry,
)
from recal.safety.bench import bench_cloud
from recal.safety.base_filter import AccelerationLimit, BaseBarrierRows, BaseStep, VelocityBox
from recal.safety.ee_filter import ArmBarrierRows, ArmStep, JointPositionLimits, JointVelocityLimits
from recal.safety.rows import BoundSource, Bounds, Constraint, RowSource
from recal.safety.toy_models import neutral_arms, single_primitive, toy_humanoid, toy_humanoid_arm_joints

TARGETS = np.array([[0.7, 0.25, 0.1], [0.7, -0.25, 0.1]])


class ForwardSpeedCap:
    """A user's constraint on the base: v_x <= cap [m/s] (one row)."""

    def __init__(self, cap: float) -> None:
        self.cap = cap
        self.seen = []

    def compute_qp_inequalities(self, step) -> Constraint:
        self.seen.append(step)
        return Constraint(np.array([[1.0, 0.0, 0.0]]), np.array([self.cap]), "forward speed cap")


class NoSideStep:
    """A user's bound on the base: v_y = 0."""

    def compute_qp_bounds(self, step) -> Bounds:
        return Bounds(np.array([-np.inf, 0.0, -np.inf]), np.array([np.inf, 0.0, np.inf]), "no side step")


class FrozenJoint:
    """A user's bound on the end-effector step: joint k does not move."""

    def __init__(self, k: int, nx: int) -> None:
        self.lower, self.upper = np.full(nx, -np.inf), np.full(nx, np.inf)
        self.lower[k] = self.upper[k] = 0.0

    def compute_qp_bounds(self, step) -> Bounds:
        return Bounds(self.lower, self.upper, "frozen joint")


class HeightFloor:
    """A user's row on the end-effector step: dz >= -drop [m] (the base may sink at most drop)."""

    def __init__(self, nx: int, drop: float) -> None:
        self.G = np.zeros((1, nx))
        self.G[0, -1] = -1.0
        self.h = np.array([drop])

    def compute_qp_inequalities(self, step) -> Constraint:
        return Constraint(self.G, self.h, "height floor")


def _wall(x: float) -> PrimitiveObstacles:
    return PrimitiveObstacles([coal.Box(0.2, 4.0, 4.0)], [np.array([x + 0.1, 0.0, 0.0])], ["wall"])


def _sphere_filter(sources=(), **config) -> BaseVelocityFilter:
    model, gmodel = single_primitive("sphere", (0.1,))
    return BaseVelocityFilter(ProtectedGeometry(model, gmodel), BaseFilterConfig(**config), sources=sources)


def _arm_filter(sources=(), config=None) -> tuple[EndEffectorFilter, np.ndarray]:
    model, gmodel = toy_humanoid(height_joint=True)
    geo = ProtectedGeometry(model, gmodel)
    flt = EndEffectorFilter(geo, toy_humanoid_arm_joints(), ["left_hand", "right_hand"], "base_height",
                            config or EndEffectorFilterConfig(), sources=sources)
    return flt, neutral_arms(model)


def test_built_in_sources_implement_the_contract():
    base = _sphere_filter()
    assert isinstance(base.barrier, RowSource) and not isinstance(base.barrier, BoundSource)
    assert isinstance(base.velocity_box, BoundSource) and isinstance(base.acceleration, BoundSource)
    flt, _ = _arm_filter()
    k = flt.constants()
    assert isinstance(k.barrier, RowSource)
    assert isinstance(k.position_limits, JointPositionLimits) and isinstance(k.velocity_limits, JointVelocityLimits)
    assert isinstance(k.position_limits, BoundSource) and isinstance(k.velocity_limits, BoundSource)


def test_a_user_row_source_on_the_base_filter_is_respected_where_the_nominal_would_break_it():
    free = _sphere_filter().filter(np.zeros(0), [0.8, 0.1, 0.0])
    assert free.command[0] == pytest.approx(0.8)  # no obstacle: the nominal passes
    cap = ForwardSpeedCap(0.3)
    flt = _sphere_filter([cap])
    res = flt.filter(np.zeros(0), [0.8, 0.1, 0.0])
    assert res.command[0] == pytest.approx(0.3, abs=1e-9) and res.command[1] == pytest.approx(0.1, abs=1e-9)
    assert res.feasible and res.n_rows == 1
    assert isinstance(cap.seen[-1], BaseStep) and cap.seen[-1].previous_command is None
    # with a wall in range too: both the barrier rows and the user's row hold
    res = flt.filter(np.zeros(0), [0.8, 0.0, 0.0], _wall(0.3), previous_command=[0.3, 0.0, 0.0])
    assert res.command[0] <= 0.3 + 1e-9 and res.n_rows == len(res.rows.h) + 1
    assert np.all(res.rows.G @ res.command <= res.rows.h + 1e-9)


def test_a_user_bound_source_on_the_base_filter_is_respected():
    res = _sphere_filter([NoSideStep()]).filter(np.zeros(0), [0.5, 0.4, 0.2], _wall(0.5))
    assert abs(res.command[1]) <= 1e-12 and res.command[0] > 0.1


def test_user_sources_on_the_end_effector_filter_are_respected():
    plain, q = _arm_filter()
    ref = plain.filter(q, q[plain.height_q] - 0.3, TARGETS)  # ask the base to sink 0.3 m
    assert abs(ref.command[0]) > 1e-4 and ref.command[-1] < -0.005
    flt, _ = _arm_filter([FrozenJoint(0, plain.nx), HeightFloor(plain.nx, 0.001)])
    res = flt.filter(q, q[flt.height_q] - 0.3, TARGETS)
    assert abs(res.command[0]) <= 1e-12  # DAQP meets lb = ub = 0 to rounding
    assert res.command[-1] >= -0.001 - 1e-9
    assert res.n_rows == len(res.rows.h) + 1


def test_a_source_that_is_neither_rows_nor_bounds_is_refused_naming_sources():
    with pytest.raises(ValueError, match="sources"):
        _sphere_filter([object()])


def test_a_row_source_with_mismatched_rows_is_refused_naming_it():
    class Broken:
        def compute_qp_inequalities(self, step):
            return Constraint(np.zeros((2, 3)), np.zeros(1))

    with pytest.raises(ValueError, match="Broken"):
        _sphere_filter([Broken()]).filter(np.zeros(0), [0.5, 0.0, 0.0])


def test_base_sources_emit_the_rows_and_bounds_the_filter_solves_with():
    model, gmodel = toy_humanoid()
    geo = ProtectedGeometry(model, gmodel)
    cfg = BaseFilterConfig(tracking_lag=0.2)
    flt = BaseVelocityFilter(geo, cfg)
    q = neutral_arms(model)
    geo.update(q, jacobians=False)
    cloud = PointCloudObstacles(bench_cloud(np.random.default_rng(0), 1024, geometry=geo, clearance=0.2))
    prev, vel = np.array([0.4, 0.1, -0.3]), np.array([0.5, 0.0, -0.2])
    res = flt.filter(q, [0.9, 0.2, 0.5], cloud, prev, vel)
    assert res.feasible
    pairs, _, _ = flt.distances(q, cloud)
    step = BaseStep(q, pairs, prev, vel)
    rows = BaseBarrierRows(geo, cfg).compute_qp_inequalities(step)
    assert len(rows.h) > 10
    np.testing.assert_array_equal(rows.G, res.rows.G)
    np.testing.assert_array_equal(rows.h, res.rows.h)
    box = VelocityBox(cfg.v_max).compute_qp_bounds(step)
    np.testing.assert_array_equal(box.upper, cfg.v_max)
    np.testing.assert_array_equal(box.lower, -np.asarray(cfg.v_max))
    accel = AccelerationLimit(cfg.a_max, cfg.dt).compute_qp_bounds(step)
    np.testing.assert_allclose(accel.upper - prev, np.asarray(cfg.a_max) * cfg.dt, rtol=0, atol=1e-15)
    assert AccelerationLimit(cfg.a_max, cfg.dt).compute_qp_bounds(step._replace(previous_command=None)) is None
    assert AccelerationLimit(None, cfg.dt).compute_qp_bounds(step) is None
    # the filtered command meets the rows and lies in the box (the acceleration limits give way
    # first: moving at 0.5 m/s toward the wall with a lagging controller, they do here)
    assert np.all(res.rows.G @ res.command <= res.rows.h + 1e-9)
    assert np.all(np.abs(res.command) <= np.asarray(cfg.v_max) + 1e-12)


def test_end_effector_sources_emit_the_rows_and_step_box_the_filter_solves_with():
    flt, q = _arm_filter(config=EndEffectorFilterConfig(lazy_band=None, remainder_growth=None))
    model = flt.model
    q = q.copy()
    q[flt.arm_q[0]] = model.upperPositionLimit[flt.arm_q[0]] + 0.3  # outside a limit: moving back in
    q[flt.arm_q[1]] = model.lowerPositionLimit[flt.arm_q[1]] + 1e-3  # just inside another
    obstacles = PrimitiveObstacles([coal.Box(0.1, 0.4, 0.3)], [np.array([0.62, 0.25, 0.1])])
    res = flt.filter(q, None, TARGETS, obstacles)
    k = flt.constants()
    z = float(q[flt.height_q])
    step = ArmStep(q, z)
    v = k.velocity_limits.compute_qp_bounds(step)
    p = k.position_limits.compute_qp_bounds(step)
    c = flt.config
    vstep = np.append(model.velocityLimit[flt.arm_v] * c.dt, c.height_velocity * c.dt)
    np.testing.assert_array_equal(v.upper, vstep)
    pos = np.append(q[flt.arm_q], z)
    lo_lim = np.append(model.lowerPositionLimit[flt.arm_q], model.lowerPositionLimit[flt.height_q])
    np.testing.assert_array_equal(p.lower, lo_lim - pos)
    lb, ub, umax = flt._bounds(k, step)
    assert ub[0] == p.upper[0] < -v.upper[0] and lb[0] == ub[0]  # beyond the limit: all the way back in one step
    assert lb[1] == p.lower[1] and ub[1] == v.upper[1]
    np.testing.assert_array_equal(umax, np.maximum(np.abs(lb), np.abs(ub)))
    assert np.all(lb <= res.command + 1e-12) and np.all(res.command <= ub + 1e-12)
    # the barrier source gives the result's rows at the step's vertex maps
    geo = flt.geometry
    geo.update(q, jacobians=True)
    e_max = flt._remainder(umax)
    A, smax = flt._vertex_maps(k, umax, e_max)
    from recal.safety import compute_distances

    pairs = compute_distances(geo, obstacles, None, c.detection_range, c.cluster_size, None, k.protected,
                              smax.max(axis=1) + 1e-6)
    rows = ArmBarrierRows(geo, c, flt.point_map()).compute_qp_inequalities(
        step._replace(pairs=pairs, vertex_maps=A, max_displacement=smax))
    assert len(rows.h) > 0
    np.testing.assert_array_equal(rows.G, res.rows.G)
    np.testing.assert_array_equal(rows.h, res.rows.h)


def test_end_effector_constants_are_rebuilt_when_the_primitive_set_or_the_config_changes():
    flt, q = _arm_filter()
    flt.filter(q, None, TARGETS)
    first = flt.constants()
    assert flt.constants() is first  # nothing changed: the same object
    flt.geometry.attach_box("held", "left_hand", (0.1, 0.1, 0.1))
    attached = flt.constants()
    assert attached is not first and attached.protected.sum() == first.protected.sum() + 1
    flt.config = EndEffectorFilterConfig(height_velocity=0.1)
    slower = flt.constants()
    assert slower is not attached and slower.velocity_limits.bounds.upper[-1] == pytest.approx(0.1 * 0.02)
    res = flt.filter(q, q[flt.height_q] - 0.3, TARGETS)
    assert res.command[-1] >= -0.1 * 0.02 - 1e-12
