"""The servoed stand-in WBC in the MuJoCo simulator: tracking, contacts, determinism."""

import numpy as np
import pytest

from recal.digit import Command, DigitSimulator, HandIK, Scene, WBCCommand, standing_configuration

ARMS = standing_configuration()[12:]


def _run(sim, command, steps):
    result = None
    for _ in range(steps):
        result = sim.step(command)
    return result


def _base_velocity(sim):
    s = sim.state()
    yaw = s.base_pose[3]
    c, si = np.cos(yaw), np.sin(yaw)
    vx, vy = s.base_vel[:2]
    return np.array([c * vx + si * vy, -si * vx + c * vy]), s.base_vel[3]


def test_steady_forward_command_is_tracked_within_5_cm_per_s_after_2_s():
    sim = DigitSimulator(Scene())
    _run(sim, WBCCommand((0.5, 0.0), 0.0, 1.0, ARMS), 100)
    v, omega = _base_velocity(sim)
    assert np.linalg.norm(v - (0.5, 0.0)) < 0.05
    assert abs(omega) < 0.05


def test_lateral_command_is_tracked():
    sim = DigitSimulator(Scene())
    _run(sim, WBCCommand((0.0, 0.3), 0.0, 1.0, ARMS), 100)
    v, _ = _base_velocity(sim)
    assert np.linalg.norm(v - (0.0, 0.3)) < 0.05


def test_turn_rate_command_is_tracked_within_0_05_rad_per_s_after_2_s():
    sim = DigitSimulator(Scene())
    _run(sim, WBCCommand((0.3, 0.0), 0.6, 1.0, ARMS), 100)
    v, omega = _base_velocity(sim)
    assert abs(omega - 0.6) < 0.05
    assert np.linalg.norm(v - (0.3, 0.0)) < 0.05


def test_velocity_response_lags_like_a_locomotion_controller():
    """Neither instantaneous nor sluggish: 63 % of a step after 0.15 to 0.5 s."""
    sim = DigitSimulator(Scene())
    times = []
    for k in range(60):
        sim.step(WBCCommand((0.5, 0.0), 0.0, 1.0, ARMS))
        v, _ = _base_velocity(sim)
        times.append((0.02 * (k + 1), v[0]))
    t63 = next(t for t, v in times if v >= 0.63 * 0.5)
    assert 0.15 <= t63 <= 0.5


def test_arm_joints_reach_their_targets_within_0_05_rad():
    sim = DigitSimulator(Scene())
    target = np.array([-0.3, 0.4, 0.5, -0.6, 0.35, -0.2, -0.4, 0.8])
    _run(sim, WBCCommand((0.0, 0.0), 0.0, 1.0, target), 75)
    assert np.max(np.abs(sim.joint_positions()[12:] - target)) < 0.05


def test_height_command_lowers_the_pelvis_with_feet_on_the_floor():
    sim = DigitSimulator(Scene())
    result = _run(sim, WBCCommand((0.0, 0.0), 0.0, 0.9, ARMS), 100)
    assert sim.state().base_pose[2] == pytest.approx(0.9, abs=0.01)
    assert {c.robot_geom for c in result.foot_contacts} == {"left_foot", "right_foot"}


def test_walking_into_a_wall_stops_at_the_wall_with_torso_contact_and_no_tunnelling():
    scene = Scene()
    scene.add_wall("wall", (1.5, -1.5), (1.5, 1.5), height=2.0, thickness=0.2)  # face at x = 1.4
    sim = DigitSimulator(scene)
    xs, regions, peak = [], set(), 0.0
    for _ in range(250):
        result = sim.step(WBCCommand((1.0, 0.0), 0.0, 1.0, ARMS))
        xs.append(sim.state().base_pose[0])
        regions |= {c.region for c in result.collisions}
        peak = max([peak] + [c.force for c in result.collisions])
        assert all(c.obstacle == "wall" for c in result.collisions)
    torso_front = 0.106  # front of the torso box in the base frame
    assert max(xs) + torso_front < 1.4 + 0.02  # never through the wall face (2 cm of soft contact)
    assert abs(xs[-1] - xs[-50]) < 0.005  # stalled
    assert xs[-1] + torso_front > 1.4 - 0.02  # stopped at the wall, not short of it
    assert "torso" in regions
    assert peak > 10.0


def test_same_seed_gives_the_same_trajectory():
    def rollout():
        scene = Scene()
        scene.add_box("box", (0.2, 0.2, 0.5), (1.0, 0.3, 0.5))
        sim = DigitSimulator(scene, seed=3)
        ik = HandIK(sim.kin)
        traj = []
        for k in range(80):
            cmd = Command((0.6, 0.1 * np.sin(k / 10)), 0.2, 1.0, (0.3, -0.25, 0.1 + 0.001 * k), (0.3, 0.25, 0.1))
            sim.step(ik(cmd))
            traj.append(sim.data.qpos.copy())
        return np.array(traj)

    np.testing.assert_array_equal(rollout(), rollout())


def test_hand_ik_reaches_reachable_targets():
    sim = DigitSimulator(Scene())
    ik = HandIK(sim.kin)
    targets = np.array([[0.35, 0.25, 0.15], [0.3, -0.3, 0.25]])
    for _ in range(5):
        u = ik.solve(targets)
    q = standing_configuration()
    q[12:] = u
    np.testing.assert_allclose(sim.kin.hand_positions(q), targets, atol=1e-3)


def test_frozen_command_keeps_the_arms():
    ik = HandIK()
    held = np.array([0.1, 0.2, 0.3, 0.4, -0.1, -0.2, -0.3, -0.4])
    out = ik(Command((0.5, 0), 0.0, 1.0, (0.5, -0.2, 0.3), (0.5, 0.2, 0.3), frozen=True), arms_now=held)
    np.testing.assert_array_equal(out.u, held)


def test_out_of_range_command_is_clipped_not_rejected():
    sim = DigitSimulator(Scene())
    _run(sim, WBCCommand((5.0, 0.0), 0.0, 3.0, ARMS), 100)
    v, _ = _base_velocity(sim)
    assert v[0] == pytest.approx(sim.wbc.config.max_forward, abs=0.06)
    assert sim.state().base_pose[2] <= sim.wbc.config.max_height + 0.01


def test_one_mujoco_call_for_all_substeps_matches_the_base_loop_bitwise():
    """``DigitSimulator.advance`` runs its plain substeps in one call; ``Simulator.advance`` loops."""
    from recal.digit.sim_base import Simulator

    one_call, loop = DigitSimulator(Scene()), DigitSimulator(Scene())
    command = WBCCommand((0.5, 0.1), 0.3, 0.95, ARMS)
    for _ in range(30):
        one_call.step(command)
        loop.apply(loop.wbc.act(loop.state(), command))
        Simulator.advance(loop)
    np.testing.assert_array_equal(one_call.data.qpos, loop.data.qpos)
    np.testing.assert_array_equal(one_call.data.qvel, loop.data.qvel)
