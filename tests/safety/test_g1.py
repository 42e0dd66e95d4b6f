"""The Unitree G1 (example-robot-data's URDF, meshes enclosed in primitives) as the second robot:
forward invariance of both filters over 1000 random scenes per control period, braking at
1 m/s, and a hand target inside the torso stopped at the self-collision clearance."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

from recal.safety import (BaseFilterConfig, BaseVelocityFilter, EndEffectorFilter, EndEffectorFilterConfig,
                          PrimitiveObstacles, compute_distances)
from recal.safety.enclosing import _inside, mesh_vertices
from recal.safety.robots import G1_ARM_JOINTS, G1_HANDS, _g1_models, g1_arms_forward, g1_geometry
from recal.safety.self_collision import SelfCollisionPairs

from safety_scenes import random_rotation, se2_step, world_to_base


PERIODS = [0.002, 0.01, 0.02, 0.05]
SCENES = int(__import__("os").environ.get("RECAL_G1_SCENES", 1000))
TOL = 1e-4


@pytest.fixture(scope="module")
def g1():
    geo = g1_geometry()
    return geo, g1_arms_forward(geo.model)


def _min_h(geo, q, obstacles, d_min, mask=None) -> float:
    geo.update(q, jacobians=False)
    pairs = compute_distances(geo, obstacles, None, 1.0, geometry_mask=mask)  # nothing nearer: h > 0.9
    return np.inf if not len(pairs) else float(pairs.distance.min() - d_min)


def _obstacle(rng, scale: float = 1.0):
    """A box, sphere, capsule or cylinder; sizes [m] times ``scale``."""
    kind = rng.integers(4)
    if kind == 0:
        return coal.Box(*(scale * rng.uniform(0.05, 0.8, 3)))
    if kind == 1:
        return coal.Sphere(scale * rng.uniform(0.05, 0.3))
    if kind == 2:
        return coal.Capsule(scale * rng.uniform(0.03, 0.2), scale * rng.uniform(0.1, 1.0))
    return coal.Cylinder(scale * rng.uniform(0.03, 0.3), scale * rng.uniform(0.1, 1.5))


def test_every_collision_object_is_enclosed_with_its_overhead_reported(g1):
    geo, _ = g1
    model, source = _g1_models()
    fitted = {r.name: r for r in geo.fit_report}
    assert len(fitted) == len(source.geometryObjects) == geo.size
    for g in source.geometryObjects:
        spec = geo.specs[geo.index(g.name)]
        shape = geo.shapes[geo.index(g.name)]
        placement = pin.SE3(spec.placement_joint)
        if fitted[g.name].source == "mesh":
            pts = mesh_vertices(g.geometry) @ g.placement.rotation.T + g.placement.translation  # joint frame
            assert _inside(pts, shape, placement)
        assert fitted[g.name].overhead >= -1e-9
    assert {r.source for r in geo.fit_report} == {"mesh", "cylinder", "sphere"}


@pytest.mark.parametrize("dt", PERIODS)
def test_g1_base_filter_keeps_every_barrier_nonnegative(g1, dt):
    """1000 scenes: an obstacle on the line of a random base command (0.2 to 1 m/s, with yaw
    rate), the robot started 0 to 10 cm outside the margin; 8 filtered steps of exact SE(2)."""
    geo, q = g1
    flt = BaseVelocityFilter(geo, BaseFilterConfig(dt=dt, v_max=(1.0, 1.0, 1.0), detection_range=1.0))
    worst, ran = np.inf, 0
    for seed in range(2 * SCENES):  # until SCENES of them started safe
        if ran == SCENES:
            break
        rng = np.random.default_rng(seed)
        heading = rng.uniform(-np.pi, np.pi)
        direction = np.array([np.cos(heading), np.sin(heading)])
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [*(0.6 * direction), rng.uniform(-0.6, 0.4)]
        obstacles = PrimitiveObstacles([_obstacle(rng)], [T])
        h0 = _min_h(geo, q, obstacles, flt.config.d_min)
        if h0 < 0.0:
            continue
        ran += 1
        pose = np.zeros(3)
        shift = max(0.0, h0 - rng.uniform(0.0, 0.1))
        pose[:2] = direction * shift  # closer along the approach (a lower bound on the gap)
        if _min_h(geo, q, world_to_base(obstacles, pose), flt.config.d_min) < 0.0:
            pose[:2] = 0.0
        speed = rng.uniform(0.2, 1.0)
        nominal = np.array([*(speed * direction), rng.uniform(-1.0, 1.0)])
        prev = None
        for _ in range(8):
            res = flt.filter(q, nominal, world_to_base(obstacles, pose), prev)
            assert np.all(np.isfinite(res.command))
            pose, prev = se2_step(pose, res.command, dt), res.command
            h = _min_h(geo, q, world_to_base(obstacles, pose), flt.config.d_min)
            assert h >= -TOL, (seed, h)
            worst = min(worst, h)
    assert ran == SCENES, ran
    print(f"G1 base dt={dt}: {ran} scenes, min h {worst:.2e}")


@pytest.mark.parametrize("dt", PERIODS)
def test_g1_end_effector_filter_keeps_every_barrier_nonnegative(g1, dt):
    """1000 scenes: an obstacle between the left hand and a random target; 5 filtered steps of
    the left arm (7 joints) at the same per-step motion at every period, exact kinematics."""
    geo, q0 = g1
    joints = list(G1_ARM_JOINTS[:7])
    cfg = EndEffectorFilterConfig(dt=dt, joint_velocity_scale=0.15 * 0.02 / dt, posture_weight=0.0)
    flt = EndEffectorFilter(geo, joints, [G1_HANDS[0]], config=cfg, use_height=False)
    mask = flt.constants().protected
    model = geo.model
    data = model.createData()
    arm_q = flt.arm_q
    worst, ran = np.inf, 0
    for seed in range(2 * SCENES):  # until SCENES of them started safe
        if ran == SCENES:
            break
        rng = np.random.default_rng(seed)
        q = q0.copy()
        q[arm_q] += rng.uniform(-0.3, 0.3, len(arm_q))
        pin.framesForwardKinematics(model, data, q)
        hand = data.oMf[model.getFrameId(G1_HANDS[0])].translation.copy()
        target = hand + rng.uniform(-0.3, 0.3, 3)
        for _ in range(50):  # an obstacle on the way that leaves the start safe
            T = np.eye(4)
            T[:3, :3] = random_rotation(rng)
            T[:3, 3] = hand + rng.uniform(0.3, 0.7) * (target - hand) + rng.normal(0.0, 0.03, 3)
            obstacles = PrimitiveObstacles([_obstacle(rng, 0.3)], [T])
            if _min_h(geo, q, obstacles, cfg.d_min, mask) >= 0.0:
                break
        else:
            continue
        ran += 1
        for _ in range(5):
            res = flt.filter(q, None, target[None], obstacles)
            assert np.all(np.isfinite(res.arm_joint_targets))
            q = q.copy()
            q[arm_q] = res.arm_joint_targets
            h = _min_h(geo, q, obstacles, cfg.d_min, mask)
            assert h >= -TOL, (seed, h)
            worst = min(worst, h)
    assert ran == SCENES, ran
    print(f"G1 arm dt={dt}: {ran} scenes, min h {worst:.2e}")


def test_g1_brakes_smoothly_toward_a_wall_at_1_m_per_s(g1):
    """Driven at 1 m/s at a wall 1 m ahead, the base slows down and never crosses d_min."""
    geo, q = g1
    dt = 0.02
    flt = BaseVelocityFilter(geo, BaseFilterConfig(dt=dt, v_max=(1.0, 1.0, 1.0), detection_range=1.5))
    wall = PrimitiveObstacles([coal.Box(0.1, 4.0, 4.0)], [np.array([1.3, 0.0, 0.0])])
    pose, prev, speeds, hs = np.zeros(3), None, [], []
    for _ in range(200):
        res = flt.filter(q, np.array([1.0, 0.0, 0.0]), world_to_base(wall, pose), prev)
        pose, prev = se2_step(pose, res.command, dt), res.command
        speeds.append(res.command[0])
        hs.append(_min_h(geo, q, world_to_base(wall, pose), flt.config.d_min))
    assert min(hs) >= -TOL and hs[-1] < 0.01
    assert np.all(np.diff(speeds) <= 1e-6)  # never speeds up again: a smooth stop


def test_g1_hand_target_inside_the_torso_stops_at_the_clearance(g1):
    geo, q0 = g1
    model = geo.model
    pairs = SelfCollisionPairs(q0, d_min=0.02)
    cfg = EndEffectorFilterConfig(dt=0.02, joint_velocity_scale=0.1)
    posture = q0[[model.joints[model.getJointId(n)].idx_q for n in G1_ARM_JOINTS]]
    flt = EndEffectorFilter(geo, list(G1_ARM_JOINTS), list(G1_HANDS), config=cfg, use_height=False,
                            posture=posture, self_collision=pairs)
    names = pairs.names(geo, flt.constants().self_rows.moving)
    assert ("left_wrist_yaw_link_0", "torso_link_0") in names and ("left_elbow_link_0", "right_elbow_link_0") in names
    data = model.createData()
    pin.framesForwardKinematics(model, data, q0)
    targets = np.array([data.oMf[model.getFrameId(h)].translation for h in G1_HANDS])
    targets[0] = (0.0, 0.0, 0.25)  # inside the torso
    q, worst = q0.copy(), np.inf
    for _ in range(100):
        res = flt.filter(q, None, targets)
        q[flt.arm_q] = res.arm_joint_targets
        worst = min(worst, flt.constants().self_rows.min_barrier())
    assert worst >= -1e-4
    assert worst < 0.005  # it got there: stopped at the clearance, not short of it


def test_g1_arm_benchmark_twin_for_mujoco_has_the_same_kinematics_and_primitives():
    """The mink side of ``recal bench safety`` runs on a MuJoCo model written from ours: every
    primitive's pose and the hand site must match Pinocchio's at any arm configuration, or the
    side-by-side compares two different problems."""
    mujoco = pytest.importorskip("mujoco")
    from recal.safety.bench import _g1_arm_mjcf, g1_arm_problem

    geometry, joints, hand, q, _ = g1_arm_problem()
    model = geometry.model
    arm_q = [model.joints[model.getJointId(n)].idx_q for n in joints]
    mj = mujoco.MjModel.from_xml_string(_g1_arm_mjcf(geometry, joints, hand, q))
    data, pdata = mujoco.MjData(mj), model.createData()
    rng = np.random.default_rng(3)
    for _ in range(5):
        qq = q.copy()
        qq[arm_q] += rng.uniform(-0.6, 0.6, len(arm_q))
        data.qpos[:] = qq[arm_q]
        mujoco.mj_kinematics(mj, data)
        geometry.update(qq, jacobians=False)
        for i, name in enumerate(geometry.names):
            gid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, name)
            np.testing.assert_allclose(data.geom_xpos[gid], geometry.positions[i], atol=1e-12)
            np.testing.assert_allclose(data.geom_xmat[gid].reshape(3, 3), geometry.rotations[i], atol=1e-12)
        pin.framesForwardKinematics(model, pdata, qq)
        np.testing.assert_allclose(data.site_xpos[0], pdata.oMf[model.getFrameId(hand)].translation, atol=1e-12)


def test_g1_arm_benchmark_problem_keeps_the_margin_and_reaches_the_free_target():
    """Ours on the benchmark's G1 arm problem: no step below d_min (Coal, exact), and the target
    beside the board (free of it) reached, so the margin is not kept by standing still."""
    from recal.safety.bench import _G1_ARM_TARGETS, g1_arm_problem

    geometry, joints, hand, q, obstacles = g1_arm_problem()
    model = geometry.model
    arm_q = [model.joints[model.getJointId(n)].idx_q for n in joints]
    flt = EndEffectorFilter(geometry, joints, [hand], use_height=False, posture=q[arm_q],
                            config=EndEffectorFilterConfig(d_min=0.02, detection_range=0.3, joint_velocity_scale=0.1))
    errors = []
    for k in range(150):
        target = _G1_ARM_TARGETS[k // 50]
        res = flt.filter(q, None, target[None, :], obstacles)
        q = q.copy()
        q[arm_q] = res.arm_joint_targets
        assert _min_h(geometry, q, obstacles, 0.02) >= -TOL
        errors.append(float(np.linalg.norm(res.hand_positions[0] - target)))
    assert errors[49] > 0.2  # through the board: held at the clearance
    assert errors[149] < 0.01  # beside it: reached
