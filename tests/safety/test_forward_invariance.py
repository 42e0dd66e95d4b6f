"""From any safe start, the filtered closed loop (exact kinematics) keeps h >= 0.

Property-based: 1000 randomised scenes per control period, for the base filter (exact SE(2)
motion of the base) and the end-effector filter (exact forward kinematics of the arm).
"""

from __future__ import annotations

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
    PrimitiveObstacles,
    ProtectedGeometry,
    compute_distances,
)
from recal.safety.toy_models import planar_arm, single_primitive

from safety_scenes import random_obstacles, random_rotation, random_shape, se2_step, world_to_base, safe_start

PERIODS = [0.002, 0.01, 0.02, 0.05]
TOL = 1e-4
SETTINGS = settings(
    max_examples=1000, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck)
)


def _min_h(geo, q, obstacles, d_min, mask=None):
    geo.update(q, jacobians=False)
    pairs = compute_distances(geo, obstacles, None, 5.0, None, None, mask)
    return np.inf if len(pairs) == 0 else float(pairs.distance.min() - d_min)


def _base_scene(seed: int, dt: float, steps: int):
    rng = np.random.default_rng(seed)
    kind = str(rng.choice(["sphere", "capsule", "box"]))
    size = {"sphere": (rng.uniform(0.05, 0.3),), "capsule": (rng.uniform(0.04, 0.15), rng.uniform(0.1, 0.8)),
            "box": tuple(rng.uniform(0.1, 0.6, 3))}[kind]
    model, gmodel = single_primitive(kind, size)
    offset = np.append(rng.uniform(-0.3, 0.3, 2), 0.0)
    gmodel.geometryObjects[0].placement = pin.SE3(random_rotation(rng), offset)
    geo = ProtectedGeometry(model, gmodel)
    obstacles = random_obstacles(rng, int(rng.integers(1, 4)), centre_radius=(0.5, 1.5))
    speed = rng.uniform(0.2, 1.0)
    heading = rng.uniform(-np.pi, np.pi)
    nominal = np.array([speed * np.cos(heading), speed * np.sin(heading), rng.uniform(-1.0, 1.0)])
    # start on the line of approach so the robot reaches the obstacles within the simulation
    d_min = 0.05
    target = rng.uniform(0.0, 0.8 * speed * steps * dt)
    direction = np.array([np.cos(heading), np.sin(heading)])
    q = np.zeros(0)

    def h_at(s):
        pose = np.array([-s * direction[0], -s * direction[1], 0.0])
        return _min_h(geo, q, world_to_base(obstacles, pose), d_min), pose

    lo, hi = 0.0, 3.0
    h0, pose0 = h_at(lo)
    if h0 >= target:
        pose0 = np.zeros(3)
    else:
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if h_at(mid)[0] < target:
                lo = mid
            else:
                hi = mid
        h0, pose0 = h_at(hi)
    return geo, obstacles, nominal, pose0, h0


@pytest.mark.parametrize("dt", PERIODS)
def test_base_filter_keeps_every_barrier_nonnegative(dt):
    steps = 40
    flt_cache = {}

    @SETTINGS
    @given(st.integers(0, 2**32 - 1))
    def run(seed):
        geo, obstacles, nominal, pose, h0 = _base_scene(seed, dt, steps)
        if not h0 >= 0.0:
            return  # not a safe start
        flt = BaseVelocityFilter(geo, BaseFilterConfig(dt=dt, v_max=(1.0, 1.0, 1.0), detection_range=1.0))
        prev = None
        q = np.zeros(0)
        for _ in range(steps):
            res = flt.filter(q, nominal, world_to_base(obstacles, pose), prev)
            assert np.all(np.isfinite(res.command))
            pose = se2_step(pose, res.command, dt)
            prev = res.command
            h = _min_h(geo, q, world_to_base(obstacles, pose), flt.config.d_min)
            assert h >= -TOL, (seed, h)

    run()


def _arm_scene(seed: int):
    rng = np.random.default_rng(seed)
    model, gmodel = planar_arm(3, link_length=0.25, radius=0.04)
    geo = ProtectedGeometry(model, gmodel)
    shapes, placements = [], []
    for _ in range(int(rng.integers(1, 3))):
        r, a = rng.uniform(0.2, 0.8), rng.uniform(-np.pi, np.pi)
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [r * np.cos(a), r * np.sin(a), 0.5 + rng.uniform(-0.1, 0.1)]
        shapes.append(random_shape(rng))
        placements.append(T)
    obstacles = PrimitiveObstacles(shapes, placements)
    r, a = rng.uniform(0.2, 0.75), rng.uniform(-np.pi, np.pi)
    target = np.array([[r * np.cos(a), r * np.sin(a), 0.5]])
    return rng, model, geo, obstacles, target


@pytest.mark.parametrize("dt", PERIODS)
def test_end_effector_filter_keeps_every_barrier_nonnegative(dt):
    steps = 20

    @SETTINGS
    @given(st.integers(0, 2**32 - 1))
    def run(seed):
        rng, model, geo, obstacles, target = _arm_scene(seed)
        # same per-step motion at every period: the linearisation error is as large at 2 ms
        cfg = EndEffectorFilterConfig(dt=dt, joint_velocity_scale=max(1.0, 0.02 / dt), posture_weight=0.0)
        flt = EndEffectorFilter(geo, ["joint1", "joint2", "joint3"], ["hand"], config=cfg, use_height=False,
                                protected_names=geo.names)
        q = safe_start(rng, model.nq, lambda q: _min_h(geo, q, obstacles, cfg.d_min) >= 0.0)
        if q is None:
            return  # no safe start found
        for _ in range(steps):
            res = flt.filter(q, None, target, obstacles)
            assert np.all(np.isfinite(res.arm_joint_targets))
            q = res.arm_joint_targets.copy()
            h = _min_h(geo, q, obstacles, cfg.d_min)
            assert h >= -TOL, (seed, h)

    run()
