"""CollisionAwareWBC: an adapter in front of the blind WBC, swappable mid-episode."""

from dataclasses import dataclass

import numpy as np
import pytest

from recal.digit import Command, DigitSimulator, HandIK, Scene, ServoWBC, WBCCommand
from recal.digit.adapters import AdapterInfo, CollisionAwareWBC, CommandAdapter


@dataclass
class GainInfo(AdapterInfo):
    """A user's adapter reports its own fields by subclassing ``AdapterInfo``."""

    gain: float = 1.0


class ForwardAdapter:
    """Walks at the commanded velocity scaled by ``gain``; counts resets and calls."""

    def __init__(self, gain=1.0):
        self.gain, self.resets, self.calls, self.reset_obs = gain, 0, 0, None
        self.ik = HandIK()

    def reset(self, observation):
        self.resets += 1
        self.calls = 0
        self.reset_obs = observation
        self.ik.reset(observation.joint_pos)

    def adapt(self, observation, command, privileged):
        self.calls += 1
        blind = self.ik(command)
        return WBCCommand(self.gain * blind.v, blind.omega, blind.eta, blind.u), GainInfo(gain=self.gain)


COMMAND = Command((0.5, 0.0), 0.0, 1.0, (0.3, 0.25, 0.0), (0.3, -0.25, 0.0))


def _episode():
    aware = CollisionAwareWBC(ForwardAdapter(1.0), ServoWBC())
    sim = DigitSimulator(Scene(), wbc=aware.wbc)
    aware.reset(sim.observation())
    return aware, sim


def test_protocols_are_checked():
    with pytest.raises(TypeError, match="adapter"):
        CollisionAwareWBC(object(), ServoWBC())
    with pytest.raises(TypeError, match="wbc"):
        CollisionAwareWBC(ForwardAdapter(), object())
    assert isinstance(ForwardAdapter(), CommandAdapter)


def test_swap_mid_episode_keeps_the_simulator_state_and_continues():
    aware, sim = _episode()
    first = aware.adapter
    for _ in range(50):
        sim.step(aware.step(sim.observation(), COMMAND, None))
    t, pose, v = sim.time, sim.state().base_pose.copy(), sim.state().base_vel.copy()
    assert pose[0] > 0.1 and v[0] > 0.3                        # walking forward
    stopper = ForwardAdapter(0.0)
    old = aware.set_adapter(stopper)
    assert old is first and stopper.resets == 0                 # reset deferred to the next step
    # Nothing about the episode changed by swapping.
    assert sim.time == t
    np.testing.assert_array_equal(sim.state().base_pose, pose)
    obs = sim.observation()
    sim.step(aware.step(obs, COMMAND, None))
    assert stopper.resets == 1 and stopper.reset_obs is obs     # reset with the current observation
    assert stopper.calls == 1 and first.calls == 50             # the swapped-in adapter acts from this step
    assert aware.last_info == GainInfo(gain=0.0) and aware.last_swap == 1
    assert aware.last_info.feasible                             # no filter ran: nothing was infeasible
    assert sim.time == pytest.approx(t + sim.config.control_dt)
    # The base keeps its velocity through the swap (no reset), then the new command brakes it.
    assert sim.state().base_vel[0] > 0.25
    for _ in range(100):
        sim.step(aware.step(sim.observation(), COMMAND, None))
    assert abs(sim.state().base_vel[0]) < 0.05
    assert sim.state().base_pose[0] > pose[0]                   # it went on from where it was


def test_swap_with_an_observation_resets_at_once():
    aware, sim = _episode()
    new = ForwardAdapter(0.5)
    obs = sim.observation()
    aware.set_adapter(new, obs)
    assert new.resets == 1 and new.reset_obs is obs
    aware.step(obs, COMMAND, None)
    assert new.resets == 1 and new.calls == 1


def test_step_before_reset_resets_the_adapter_with_the_first_observation():
    adapter = ForwardAdapter()
    aware = CollisionAwareWBC(adapter, ServoWBC())
    sim = DigitSimulator(Scene(), wbc=aware.wbc)
    out = aware.step(sim.observation(), COMMAND, None)
    assert adapter.resets == 1 and isinstance(out, WBCCommand)
    action = aware.act(sim.state(), out)
    assert action.joint_targets.shape == (20,)
