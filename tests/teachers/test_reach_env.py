"""The RL reach teacher's environment: shapes, seeded resets, the contact penalty."""

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest
import torch

from recal.digit import Command, HeldObjects, Scene, standing_configuration
from recal.evaluations.tasks import make_episode
from recal.teachers.reach_env import (
    ACTION_DIM,
    OBS_DIM,
    OBS_LAYOUT,
    ReachEnv,
    ReachEnvConfig,
    RewardConfig,
    reward_terms,
)


def test_observation_and_action_shapes():
    env = ReachEnv(make_episode, num_envs=2, seed=0)
    obs, info = env.reset(seed=3)
    assert OBS_DIM == sum(n for _, n in OBS_LAYOUT) == env.num_obs
    assert env.num_actions == ACTION_DIM == 9  # height residual + two 4-d arm residuals
    assert obs["policy"].shape == (2, OBS_DIM) and obs["policy"].dtype == torch.float32
    assert len(info["episodes"]) == 2
    obs, rewards, dones, extras = env.step(torch.zeros(2, ACTION_DIM))
    assert obs["policy"].shape == (2, OBS_DIM) and torch.isfinite(obs["policy"]).all()
    assert rewards.shape == (2,) and dones.shape == (2,) and dones.dtype == torch.bool
    assert extras["time_outs"].shape == (2,)
    # A zero residual is the blind pipeline: the command the WBC got is the blind IK's.
    io = env.slots[0].io
    command = io.act(np.zeros(ACTION_DIM))
    np.testing.assert_array_equal(command.u, io.blind.u)
    assert command.eta == io.blind.eta
    with pytest.raises(ValueError, match="actions"):
        env.step(torch.zeros(2, ACTION_DIM + 1))


def test_a_reset_is_deterministic_for_a_seed():
    rng = np.random.default_rng(0)
    actions = [torch.from_numpy(rng.normal(0, 0.5, (3, ACTION_DIM)).astype(np.float32)) for _ in range(5)]

    def rollout(seed):
        env = ReachEnv(make_episode, num_envs=3, seed=seed)
        obs, info = env.reset(seed=seed)
        out = [obs["policy"].clone()]
        for a in actions:
            obs, rewards, _, _ = env.step(a)
            out += [obs["policy"].clone(), rewards.clone()]
        return info["episodes"], out

    episodes_a, a = rollout(7)
    episodes_b, b = rollout(7)
    assert episodes_a == episodes_b
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    episodes_c, _ = rollout(8)
    assert episodes_c != episodes_a


@dataclass
class _StillEpisode:
    """Hands held where they start, optionally with a box around the left hand."""

    scene: Scene
    held: HeldObjects
    start_pose: np.ndarray
    start_q: np.ndarray
    duration: float
    command: Callable


def _still(box: bool):
    def episodes(task, level, seed, kin):
        q = standing_configuration()
        hands = kin.hand_positions(q)
        scene = Scene()
        if box:  # a board through the left hand (base at 1 m): in contact from the first step
            scene.add_box("board", (0.1, 0.1, 0.02), hands[0] + (0.0, 0.0, 1.0))
        command = Command((0.0, 0.0), 0.0, 1.0, hands[1], hands[0])
        return _StillEpisode(scene, HeldObjects(), np.array([0.0, 0.0, 1.0, 0.0]), q, 1.0, lambda t, pose: command)

    return episodes


def test_a_contact_is_penalised():
    config = ReachEnvConfig(max_contact_steps=5)
    free = ReachEnv(_still(False), num_envs=1, config=config, seed=0)
    hit = ReachEnv(_still(True), num_envs=1, config=config, seed=0)
    zero = torch.zeros(1, ACTION_DIM)
    _, r_free, _, _ = free.step(zero)
    _, r_hit, done, _ = hit.step(zero)
    assert not done[0]  # not at the first contact: the policy gets to see it
    assert r_hit[0] < r_free[0] - config.reward.contact_first
    contacts = hit.step(zero)[0]["policy"][0]  # the contact flags are observed
    start = sum(n for name, n in OBS_LAYOUT[: [k for k, _ in OBS_LAYOUT].index("contacts")])
    assert contacts[start: start + 5].sum() >= 1
    for _ in range(config.max_contact_steps):
        _, _, done, extras = hit.step(zero)
        if done[0]:
            break
    assert done[0] and not extras["time_outs"][0]  # ended by contact, not by time
    assert hit.finished[-1]["cf"] is False and free.summary()["episodes"] == 0

    c = RewardConfig()
    hands = np.zeros((2, 3))
    a = np.zeros((2, ACTION_DIM))
    touching = reward_terms(c, hands, hands, 0.0, True, True, a, a[0])
    clear = reward_terms(c, hands, hands, 0.1, False, False, a, a[0])
    assert touching["contact"] == -(c.contact_first + c.contact_step) and clear["contact"] == 0.0
    assert touching["clearance"] == -c.w_clearance and clear["clearance"] == 0.0
    near = reward_terms(c, hands, hands, 0.5 * c.clearance_margin, False, False, a, a[0])["clearance"]
    assert -c.w_clearance < near < 0.0  # grows toward contact
