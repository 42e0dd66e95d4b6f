"""Where nothing can pass, the teachers and the shield stop short without contact and say so:
``AdapterInfo.blocked_by`` names the obstacle, and the evaluation counts the episode blocked."""

import numpy as np
import pytest

from recal.digit import Command, DigitKinematics, DigitSimulator, Scene
from recal.digit.adapters import blocking_obstacle
from recal.evaluations.commands import NOMINAL_LEFT, NOMINAL_RIGHT, PathFollower
from recal.evaluations.metrics import blocked_outcome
from recal.evaluations.tasks import arms_at_targets
from recal.safety import FilterResult
from recal.teachers import LocomotionTeacher, PredictiveLocomotionTeacher, ShieldedAdapter
from recal.teachers.blind import Blind


@pytest.fixture(scope="module")
def kin():
    return DigitKinematics()


def _wall_across(x: float = 1.5) -> Scene:
    """A 2 m high wall 4 m wide across the path: nothing passes within the horizon."""
    scene = Scene()
    scene.add_box("wall", (0.1, 2.0, 1.0), (x, 0.0, 1.0))
    return scene


def _walk(adapter, kin, scene, steps=300, perceive=False):
    from recal.digit.sensors import SensorConfig
    from recal.digit.sim_base import SimConfig

    sim = DigitSimulator(scene, config=SimConfig(sensors=SensorConfig() if perceive else None))
    sim.reset((0.0, 0.0, 1.0, 0.0), arms_at_targets(kin, NOMINAL_LEFT, NOMINAL_RIGHT))
    follower = PathFollower(np.array([[0.0, 0.0], [4.0, 0.0]]), speed=0.5)
    obs = sim.observation()
    adapter.reset(obs)
    result = sim.contacts()
    blocked, collided = [], False
    for _ in range(steps):
        v, omega = follower(sim.state().base_pose)
        command = Command(v, omega, 1.0, NOMINAL_RIGHT, NOMINAL_LEFT, frozen=True)
        wbc, info = adapter.adapt(obs, command, sim.privileged(result))
        result = sim.step(wbc)
        obs = sim.observation()
        collided |= bool(result.collisions)
        blocked.append(info.blocked_by)
    return sim.state().base_pose, collided, blocked


@pytest.mark.parametrize("make", [lambda kin: LocomotionTeacher(kin, frozen_arms=True),
                                  lambda kin: PredictiveLocomotionTeacher(kin, frozen_arms=True),
                                  lambda kin: ShieldedAdapter(Blind(kin), kin=kin)],
                         ids=["one-step", "predictive", "shield"])
def test_a_wall_across_the_path_is_reported_blocked_by_name(kin, make):
    pose, collided, blocked = _walk(make(kin), kin, _wall_across(), perceive=True)
    assert not collided and pose[0] < 1.5
    assert blocked[:20] == [None] * 20                          # free space first: not blocked
    tail = blocked[-50:]
    assert 2 * sum(b is not None for b in tail) >= len(tail)    # in front of it: blocked (sliding along it aside)
    # the wall by name; the shield sees it as points of its cloud, ``cloud[i]``
    assert {b.partition("[")[0] for b in tail if b} <= {"wall", "cloud"}
    outcome = blocked_outcome(blocked, {"progress": 0.3})
    assert outcome["blocked"] and outcome["blocked_by"] in ("wall", "cloud")


def test_a_slow_command_or_an_unfiltered_one_is_not_blocked():
    free = FilterResult(np.array([0.5, 0.0, 0.0]), True, np.inf, 0.0, 0, 0.0, 0.0, 0.0)
    braked = FilterResult(np.array([0.01, 0.0, 0.0]), True, 0.0, 0.0, 0, 0.0, 0.0, 0.0,
                          name_active_pairs=lambda: [("torso", "crate")])
    assert blocking_obstacle(np.array([0.5, 0.0]), free) is None
    assert blocking_obstacle(np.array([0.02, 0.0]), braked) is None   # it asked for (almost) no motion
    assert blocking_obstacle(np.array([0.5, 0.0]), braked) == "crate"
    assert blocking_obstacle(np.array([0.5, 0.0]), None) is None
    # a robot that went on, or stopped without saying why, is not a blocked episode
    assert not blocked_outcome(["crate"] * 60, {"progress": 1.0})["blocked"]
    assert not blocked_outcome([None] * 60, {"progress": 0.3})["blocked"]
