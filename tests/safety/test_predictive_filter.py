"""The receding-horizon base filter: it turns a wide body through a narrow gap and goes around
a wall where the one-step filter stalls, keeps every barrier in closed loop, passes a free
command through, linearises the distances correctly, and falls back (saying so) when the plan
fails or is late."""

from __future__ import annotations

import coal
import numpy as np
import pytest

from recal.safety import (
    BaseFilterConfig,
    BaseVelocityFilter,
    PointCloudObstacles,
    PredictiveBaseFilter,
    PredictiveFilterConfig,
    PrimitiveObstacles,
    ProtectedGeometry,
    compute_distances,
)
from recal.safety.obstacles import ObstacleBounds
from recal.safety.predictive import HorizonAnswer, horizon_distances
from recal.safety.toy_models import single_primitive

from safety_scenes import se2_step, world_to_base

DT = 0.02
D_MIN = 0.05
#: a body wider (y, 0.8 m) than deep (x, 0.3 m), like a humanoid with its arms out
BODY = (0.3, 0.8, 1.0)
CONFIG = PredictiveFilterConfig(control_dt=DT, d_min=D_MIN, v_max=(1.0, 0.5, 1.0), a_max=(2.0, 2.0, 4.0),
                                budget_ms=1e6)  # timing is not what these tests check


def _body():
    model, gmodel = single_primitive("box", BODY)
    return ProtectedGeometry(model, gmodel)


def _doorway(gap: float, x: float = 1.5) -> PrimitiveObstacles:
    """A wall across the path at x with an opening of ``gap`` [m] centred on y = 0."""
    jamb = coal.Box(0.1, 3.0, 1.0)
    return PrimitiveObstacles([jamb, jamb], [np.array([x, s * (gap / 2 + 1.5), 0.0]) for s in (1.0, -1.0)],
                              ["jamb_left", "jamb_right"])


def _wall(width: float, x: float = 1.5) -> PrimitiveObstacles:
    return PrimitiveObstacles([coal.Box(0.2, width, 1.0)], [np.array([x, 0.0, 0.0])], ["wall"])


def _go_to(goal: np.ndarray, pose: np.ndarray, speed: float = 0.5) -> np.ndarray:
    """The upstream command: straight at the goal, facing the way it started (no turn)."""
    d = goal - pose[:2]
    v = speed * d / max(np.linalg.norm(d), speed)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], 0.0])


def _closed_loop(flt, world: PrimitiveObstacles, goal, steps=600):
    """Exact SE(2) kinematics under the filter; returns (final pose, smallest distance, largest |yaw|)."""
    geo = flt.geometry
    pose, prev = np.zeros(3), np.zeros(3)
    worst, turned = np.inf, 0.0
    for _ in range(steps):
        obstacles = world_to_base(world, pose)
        u = flt.filter(np.zeros(0), _go_to(goal, pose), obstacles, prev).command
        pose, prev = se2_step(pose, u, DT), u
        geo.update(np.zeros(0), jacobians=False)
        pairs = compute_distances(geo, world_to_base(world, pose), None, 1.0)
        worst = min(worst, float(pairs.distance.min()) if len(pairs) else np.inf)
        turned = max(turned, abs(pose[2]))
        if np.linalg.norm(goal - pose[:2]) < 0.05:
            break
    return pose, worst, turned


def test_predictive_filter_turns_a_wide_body_through_a_gap_the_one_step_filter_stalls_at():
    gap = 0.6  # narrower than the body's width (0.8 m), wider than its depth plus margins (0.4 m)
    assert BODY[0] + 2 * D_MIN < gap < BODY[1]
    world, goal = _doorway(gap), np.array([3.0, 0.0])
    one_step = BaseVelocityFilter(_body(), BaseFilterConfig(dt=DT, d_min=D_MIN, v_max=CONFIG.v_max, a_max=CONFIG.a_max))
    pose, worst, _ = _closed_loop(one_step, world, goal)
    assert pose[0] < 1.5 - 0.1 - BODY[0] / 2 + 0.01  # stalled in front of the wall
    assert worst >= D_MIN - 1e-4
    pose, worst, turned = _closed_loop(PredictiveBaseFilter(_body(), CONFIG), world, goal)
    assert np.linalg.norm(goal - pose[:2]) < 0.05  # through the gap to the goal
    assert turned > 1.2  # by turning the body sideways
    assert worst >= D_MIN - 1e-4  # never inside the margin


def test_predictive_filter_goes_around_a_wide_wall_instead_of_stalling():
    world, goal = _wall(1.6), np.array([3.0, 0.0])
    pose, worst, _ = _closed_loop(PredictiveBaseFilter(_body(), CONFIG), world, goal, steps=800)
    assert np.linalg.norm(goal - pose[:2]) < 0.05
    assert worst >= D_MIN - 1e-4


def test_predictive_filter_passes_a_free_command_through_unchanged():
    flt = PredictiveBaseFilter(_body(), CONFIG)
    far = _wall(1.0, x=8.0)
    for obstacles in (None, far):
        res = flt.filter(np.zeros(0), [0.4, 0.1, 0.2], obstacles, previous_command=[0.4, 0.1, 0.2])
        assert not res.fallback and res.reason == ""
        np.testing.assert_array_equal(res.command, [0.4, 0.1, 0.2])
        assert res.route == "free"


def test_predictive_filter_bad_inputs_raise_value_error_naming_the_argument():
    flt = PredictiveBaseFilter(_body(), CONFIG)
    for kwargs, name in [({"nominal": [0.1, 0.2]}, "nominal"),
                         ({"previous_command": [0.0] * 4}, "previous_command"),
                         ({"current_velocity": [np.nan, 0.0, 0.0]}, "current_velocity"),
                         ({"fallback_nominal": np.zeros((3, 1))}, "fallback_nominal"),
                         ({"obstacles": PointCloudObstacles(np.zeros((4, 3)))}, "obstacles")]:
        args = {"nominal": [0.3, 0.0, 0.0], **kwargs}
        with pytest.raises(ValueError, match=name):
            flt.filter(np.zeros(0), **args)


def test_predictive_filter_falls_back_to_the_one_step_filter_when_the_qp_fails(monkeypatch):
    flt = PredictiveBaseFilter(_body(), CONFIG)
    monkeypatch.setattr(flt.qp, "solve", lambda *a, **k: HorizonAnswer.failed("forced failure"))
    obstacles = _wall(1.6, x=0.6)
    res = flt.filter(np.zeros(0), [0.5, 0.0, 0.0], obstacles, previous_command=[0.5, 0.0, 0.0],
                     fallback_nominal=[0.5, 0.2, 0.0])
    assert res.fallback and res.reason.startswith("qp: forced failure")
    assert res.route == "fallback" and res.plan is None
    one_step = flt.base_filter.filter(np.zeros(0), [0.5, 0.2, 0.0], obstacles, [0.5, 0.0, 0.0])
    np.testing.assert_allclose(res.command, one_step.command)


def test_predictive_filter_falls_back_when_late():
    flt = PredictiveBaseFilter(_body(), PredictiveFilterConfig(control_dt=DT, d_min=D_MIN, budget_ms=0.0))
    res = flt.filter(np.zeros(0), [0.5, 0.0, 0.0], _wall(1.6, x=0.6), previous_command=[0.5, 0.0, 0.0])
    assert res.fallback and res.reason.startswith("late:")
    assert np.all(np.isfinite(res.command))


def test_predictive_filter_first_command_keeps_the_one_step_barrier_rows():
    """The applied command is the one-step filter's output for the planned first command, so
    the one-step barrier condition h_next >= (1 - gamma) h holds exactly (here: exact motion)."""
    rng = np.random.default_rng(3)
    flt = PredictiveBaseFilter(_body(), CONFIG)
    geo, gamma = flt.geometry, flt.base_filter.config.gamma
    for _ in range(30):
        world = _wall(rng.uniform(0.5, 2.0), x=rng.uniform(0.4, 0.8))
        pose = np.array([0.0, rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)])
        u = flt.filter(np.zeros(0), rng.uniform([-0.2, -0.5, -1.0], [1.0, 0.5, 1.0]), world_to_base(world, pose)).command
        geo.update(np.zeros(0), jacobians=False)
        h = compute_distances(geo, world_to_base(world, pose), None, 5.0).distance.min() - D_MIN
        if h < 0:
            continue
        h_next = compute_distances(geo, world_to_base(world, se2_step(pose, u, DT)), None, 5.0).distance.min() - D_MIN
        assert h_next >= (1.0 - gamma) * h - 1e-6


def test_horizon_distance_gradient_matches_finite_differences():
    """d distance / d (x, y, yaw) of a node pose, from the witness point's lever arm."""
    geo = _body()
    geo.update(np.zeros(0), jacobians=False)
    obstacles = PrimitiveObstacles([coal.Box(0.2, 0.4, 1.0), coal.Sphere(0.15)],
                                   [np.array([0.7, 0.3, 0.0]), np.array([-0.2, -0.8, 0.0])])
    bounds = ObstacleBounds(obstacles)
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-0.1, 0.1, 8), rng.uniform(-0.1, 0.1, 8), rng.uniform(-0.6, 0.6, 8)])
    pairs = horizon_distances(geo, bounds, poses, 2.0)
    assert pairs.size == 2 * len(poses)
    eps = 1e-6
    for i in range(pairs.size):
        for j in range(3):
            plus, minus = poses[pairs.node[i]].copy(), poses[pairs.node[i]].copy()
            plus[j] += eps
            minus[j] -= eps
            d = [horizon_distances(geo, bounds, p[None], 2.0) for p in (plus, minus)]
            dp, dm = (x.distance[x.obstacle == pairs.obstacle[i]][0] for x in d)
            assert abs((dp - dm) / (2 * eps) - pairs.gradient[i, j]) < 1e-4
