"""The learned legged blind WBC on the full Digit V3: checkpoint, observation, walking, mismatch.

The checkpoint and MJCF are third-party data (never committed): these tests use
``$RECAL_LEGGED_ASSETS`` or ``../shared/reference/roadrunner`` and skip when neither exists.
Reference numbers are those of ``reference/legged_wbc_facts.md``.
"""

import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from recal.digit import HeldBox, HeldObjects, RobotState, Scene, WBCCommand
from recal.digit.legged import (
    ARM_MOTORS,
    MOTOR_QPOS,
    MOTOR_QVEL,
    NQ,
    NV,
    PASSIVE_QPOS,
    PASSIVE_QVEL,
    RESET_QPOS,
    STANDING_OFFSET,
    LeggedState,
    LeggedWBC,
    LeggedWBCConfig,
    load_actor,
    resolve_assets,
    standing_command,
)

_SHARED = Path(__file__).resolve().parents[3] / "shared" / "reference" / "roadrunner"
ASSETS = os.environ.get("RECAL_LEGGED_ASSETS") or (str(_SHARED) if _SHARED.is_dir() else None)
needs_assets = pytest.mark.skipif(
    ASSETS is None or not Path(ASSETS).is_dir(),
    reason="legged assets absent: set RECAL_LEGGED_ASSETS to a folder with locomotion_actor.pt and digit-v3-fast.xml",
)

FACTS_FORWARD_AT_0_5 = 0.4835  # measured 0.483 to 0.484 m/s
FACTS_TURN_AT_0_5 = 0.505  # measured 0.50 to 0.51 rad/s


@pytest.fixture(scope="module")
def sim():
    from recal.digit.legged_sim import LeggedSimulator

    return LeggedSimulator(assets=ASSETS)


def _random_state(rng) -> LeggedState:
    qpos = RESET_QPOS + 0.05 * rng.standard_normal(NQ)
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    qvel = rng.standard_normal(NV)
    return LeggedState(np.zeros(4), np.zeros(4), np.zeros(20), np.zeros(20), qpos=qpos, qvel=qvel)


def _reset_at_random_state(seed: int, config: LeggedWBCConfig = LeggedWBCConfig()) -> tuple[LeggedWBC, LeggedState]:
    """A fresh LeggedWBC reset at ``_random_state`` of ``seed``."""
    wbc = LeggedWBC(ASSETS, config)
    s = _random_state(np.random.default_rng(seed))
    wbc.reset(s)
    return wbc, s


def test_missing_asset_folder_raises_an_error_naming_it(tmp_path, monkeypatch):
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        resolve_assets(missing)
    monkeypatch.delenv("RECAL_LEGGED_ASSETS", raising=False)
    with pytest.raises(FileNotFoundError, match="RECAL_LEGGED_ASSETS"):
        resolve_assets()
    monkeypatch.setenv("RECAL_LEGGED_ASSETS", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="locomotion_actor.pt"):
        resolve_assets()


@needs_assets
def test_checkpoint_loads_with_the_facts_shapes():
    actor = load_actor(Path(ASSETS) / "locomotion_actor.pt")
    lstm = actor.lstm
    assert (lstm.input_size, lstm.hidden_size, lstm.num_layers) == (70, 64, 2)
    assert tuple(lstm.weight_ih_l0.shape) == (256, 70) and tuple(lstm.weight_hh_l0.shape) == (256, 64)
    assert tuple(lstm.weight_ih_l1.shape) == (256, 64) and tuple(lstm.weight_hh_l1.shape) == (256, 64)
    assert tuple(actor.means.weight.shape) == (20, 64) and tuple(actor.means.bias.shape) == (20,)
    out, (h, c) = actor(torch.zeros(1, 1, 70))
    assert out.shape == (1, 1, 20) and h.shape == (2, 1, 64) and c.shape == (2, 1, 64)


@needs_assets
def test_observation_has_70_values_in_the_facts_order():
    wbc, s = _reset_at_random_state(0, LeggedWBCConfig(mask_arm_observation=False))
    wbc.heading = 0.3
    obs = wbc.observation(s, np.array([0.4, -0.1]), 0.2)
    assert obs.shape == (70,) and obs.dtype == np.float32
    # 1. torso quaternion with the heading removed: q_obs = q_heading^-1 * q_torso.
    h = 0.3
    qh = np.array([np.cos(h / 2), 0, 0, np.sin(h / 2)])
    from recal.digit.legged import quat_multiply

    np.testing.assert_allclose(quat_multiply(qh, obs[:4].astype(float)), s.qpos[3:7], atol=1e-6)
    # 2. (w_z, w_y, -w_x) of the body-frame angular velocity.
    w = s.qvel[3:6]
    np.testing.assert_allclose(obs[4:7], (w[2], w[1], -w[0]), rtol=1e-6)
    # 3. motor positions then velocities; 4. passive positions then velocities; 5. the command.
    np.testing.assert_allclose(obs[7:27], s.qpos[MOTOR_QPOS], rtol=1e-6)
    np.testing.assert_allclose(obs[27:47], s.qvel[MOTOR_QVEL], rtol=1e-6)
    np.testing.assert_allclose(obs[47:57], s.qpos[PASSIVE_QPOS], rtol=1e-6)
    np.testing.assert_allclose(obs[57:67], s.qvel[PASSIVE_QVEL], rtol=1e-6)
    np.testing.assert_allclose(obs[67:70], (0.4, -0.1, 0.2), rtol=1e-6)


@needs_assets
def test_masked_arm_observation_shows_the_policys_own_setpoints_and_zero_velocity():
    wbc, s = _reset_at_random_state(1)
    obs0 = wbc.observation(s, np.zeros(2), 0.0)
    np.testing.assert_allclose(obs0[7:27][ARM_MOTORS], s.qpos[MOTOR_QPOS][ARM_MOTORS], rtol=1e-6)
    u = np.full(8, 0.2)
    action = wbc.act(s, standing_command(arms=u))
    np.testing.assert_allclose(action.joint_targets[ARM_MOTORS], u)  # arms overridden by the command
    own = wbc._last_targets[ARM_MOTORS]
    assert not np.allclose(own, u)
    obs = wbc.observation(s, np.zeros(2), 0.0)
    np.testing.assert_allclose(obs[7:27][ARM_MOTORS], own, rtol=1e-6)
    np.testing.assert_array_equal(obs[27:47][ARM_MOTORS], 0.0)
    legs = np.setdiff1d(np.arange(20), ARM_MOTORS)
    np.testing.assert_allclose(obs[7:27][legs], s.qpos[MOTOR_QPOS][legs], rtol=1e-6)


@needs_assets
def test_targets_are_action_plus_standing_offset_and_heading_integrates_the_turn_command():
    wbc, s = _reset_at_random_state(2)
    h0 = wbc.heading
    command = standing_command((0.3, 0.0), 0.5)
    wbc.heading = h0 + 0.5 * 0.02  # the observation act will build: heading advanced first
    obs = torch.from_numpy(wbc.observation(s, np.array([0.3, 0.0]), 0.5)).view(1, 1, 70)
    wbc.heading = h0
    action = wbc.act(s, command)
    assert wbc.heading == pytest.approx(h0 + 0.5 * 0.02)
    expected = load_actor(Path(ASSETS) / "locomotion_actor.pt")(obs)[0]
    legs = np.setdiff1d(np.arange(20), ARM_MOTORS)
    np.testing.assert_allclose(action.joint_targets[legs], expected.view(20).numpy()[legs] + STANDING_OFFSET[legs],
                               atol=1e-5)
    assert action.base_servo is None


@needs_assets
def test_a_plain_robot_state_is_refused_with_a_clear_error():
    wbc = LeggedWBC(ASSETS)
    with pytest.raises(TypeError, match="LeggedState"):
        wbc.reset(RobotState(np.zeros(4), np.zeros(4), np.zeros(20), np.zeros(20)))


@needs_assets
def test_height_command_is_ignored_with_one_warning():
    rng = np.random.default_rng(3)
    s = _random_state(rng)
    a, b = LeggedWBC(ASSETS), LeggedWBC(ASSETS)
    a.reset(s)
    b.reset(s)
    low = WBCCommand((0.2, 0.0), 0.0, 0.8, standing_command().u)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ta = [a.act(s, low).joint_targets for _ in range(5)]
    assert len([w for w in caught if "height" in str(w.message)]) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tb = [b.act(s, standing_command((0.2, 0.0))).joint_targets for _ in range(5)]
    np.testing.assert_allclose(ta, tb)


@needs_assets
def test_walking_at_0_5_m_per_s_for_10_s_does_not_fall_and_matches_the_facts_speed(sim):
    from recal.digit.bench import measure_tracking
    from recal.digit.legged_sim import MISMATCH_BOUND

    r = measure_tracking((0.5, 0.0), 0.0, "standing", duration=10.0, warmup=3.0, sim=sim)
    assert not r["fell"] and r["min_height"] > 0.9
    assert abs(r["forward"] - FACTS_FORWARD_AT_0_5) < 0.05
    assert r["unintended_contacts"] == 0
    assert r["mismatch_max"] < MISMATCH_BOUND


@needs_assets
def test_turn_rate_of_0_5_rad_per_s_is_tracked(sim):
    from recal.digit.bench import measure_tracking
    from recal.digit.legged_sim import MISMATCH_BOUND

    r = measure_tracking((0.0, 0.0), 0.5, "standing", duration=8.0, warmup=3.0, sim=sim)
    assert not r["fell"]
    assert abs(r["turn_rate"] - 0.5) < 0.05
    assert r["mismatch_max"] < MISMATCH_BOUND


@needs_assets
def test_query_mismatch_is_zero_for_torso_and_arms_and_small_for_feet_at_reset(sim):
    from recal.digit.legged_sim import query_mismatch
    from recal.digit.queries import BODY_KEYPOINTS

    sim.reset()
    err = query_mismatch(sim)
    assert err.shape == (37,)
    arms_torso = [BODY_KEYPOINTS.index(n) for n in BODY_KEYPOINTS if "foot" not in n]
    assert np.max(err[arms_torso]) < 1e-3
    assert np.max(err) < 0.005


@needs_assets
def test_obstacle_contact_is_reported_by_region_and_feet_floor_contacts_are_intended():
    from recal.digit.legged_sim import LeggedSimConfig, LeggedSimulator
    from recal.digit.sensors import SensorConfig

    scene = Scene()
    scene.add_box("block", (0.05, 0.6, 0.3), (0.45, 0.0, 1.2))  # chest-high, 0.45 m ahead
    config = LeggedSimConfig(sensors=SensorConfig(width=16, height=12, n_points=128))
    sim = LeggedSimulator(scene, assets=ASSETS, config=config)
    obs = sim.observation()
    assert obs.points_mask.any()  # the cameras on "torso/base" see the block
    regions, feet = set(), 0
    for _ in range(100):
        r = sim.step(standing_command((0.5, 0.0)))
        regions |= {c.region for c in r.collisions}
        feet += len(r.foot_contacts)
        assert all(c.obstacle == "floor" and c.intended for c in r.foot_contacts)
        if r.fallen:
            break
    assert feet > 0
    assert regions and regions <= {"torso", "arms", "hands", "hips"}
    assert all(c.obstacle == "block" for c in r.collisions)


@needs_assets
def test_held_box_attaches_and_its_queries_match_the_full_model(sim):
    from recal.digit.legged_sim import query_mismatch

    sim.set_held(HeldObjects().attach("right", HeldBox((0.05, 0.05, 0.05), mass=0.5)))
    try:
        sim.reset()
        obs = sim.observation()
        assert obs.query_mask.sum() == 13 + 8
        assert np.max(query_mismatch(sim)) < 0.005
    finally:
        sim.set_held(HeldObjects())


@needs_assets
def test_bench_legged_reports_control_steps_per_second():
    from recal.digit.bench import bench_legged

    r = bench_legged(20, assets=ASSETS)
    assert r["control_steps_per_s"] > 0 and r["physics_ms"] > 0 and r["policy_ms"] > 0
