"""run_control_loop: one loop for every episode; it resets the adapter, steps, and stops."""

import pytest

from recal.digit import (AdapterInfo, CollisionAwareWBC, Command, CommandSource, DigitSimulator, HandIK, Scene,
                         WBCCommand, run_control_loop)

COMMAND = Command((0.4, 0.0), 0.0, 1.0, (0.3, 0.25, 0.0), (0.3, -0.25, 0.0))


class Recorder:
    """IK of the command; remembers what it was reset with and what it saw."""

    def __init__(self):
        self.ik = HandIK()
        self.reset_with, self.seen = None, []

    def reset(self, observation):
        self.reset_with = observation
        self.ik.reset(observation.joint_pos)

    def adapt(self, observation, command, privileged):
        self.seen.append((observation, privileged))
        return self.ik(command), AdapterInfo()


class Path:
    """Walks forward until the pelvis passes ``x_end`` [m]."""

    def __init__(self, x_end):
        self.x_end, self.x = x_end, 0.0

    def command(self, t, base_pose):
        self.x = float(base_pose[0])
        return COMMAND

    def done(self):
        return self.x > self.x_end


def test_the_loop_resets_the_adapter_and_hands_each_observation_on():
    sim = DigitSimulator(Scene())
    adapter = Recorder()
    steps = list(run_control_loop(sim, CollisionAwareWBC(adapter, sim.wbc), Path(10.0), 20))
    assert len(steps) == 20 and [s.index for s in steps] == list(range(20))
    assert adapter.reset_with is steps[0].observation               # reset with the first observation
    for before, after in zip(steps, steps[1:]):
        assert after.observation is before.next_observation          # read once per step, handed on
        assert after.t - before.t == pytest.approx(sim.config.control_dt)
    assert all(seen is s.observation for (seen, _), s in zip(adapter.seen, steps))
    assert all(p is not None for _, p in adapter.seen)                 # the privileged scene reaches the adapter
    assert all(isinstance(s.wbc_command, WBCCommand) for s in steps)


def test_the_loop_stops_when_the_command_source_is_done():
    sim = DigitSimulator(Scene())
    path = Path(0.05)
    assert isinstance(path, CommandSource)
    xs = [float(sim.state().base_pose[0]) for _ in run_control_loop(sim, CollisionAwareWBC(Recorder(), sim.wbc),
                                                                      path, 500)]
    assert 5 < len(xs) < 500
    # done() is asked after each step; the source saw the pose at the step's start, so the loop
    # ran exactly one step past the first pose beyond 5 cm
    assert xs[-2] > 0.05 >= xs[-3]


class Broken:
    """COMMAND, but the velocity is NaN on the steps in ``bad`` (Command refuses it)."""

    def __init__(self, bad):
        self.bad, self.k = set(bad), -1

    def command(self, t, base_pose):
        self.k += 1
        if self.k in self.bad:
            return Command((float("nan"), 0.0), 0.0, 1.0, COMMAND.hand_right, COMMAND.hand_left)
        return COMMAND

    def done(self):
        return False


def test_a_refused_command_is_held_standing_and_named():
    sim = DigitSimulator(Scene())
    adapter = Recorder()
    steps = list(run_control_loop(sim, CollisionAwareWBC(adapter, sim.wbc), Broken({5, 6, 12}), 20))
    assert len(steps) == 20                                           # no exception, the loop went on
    faults = [s.index for s in steps if s.command_fault is not None]
    assert faults == [5, 6, 12]
    assert "v" in steps[5].command_fault                              # says which field was refused
    for k in faults:                                                  # held: stand, hands as last asked
        held = steps[k].command
        assert held.v.tolist() == [0.0, 0.0] and held.omega == 0.0
        assert held.hand_right.tolist() == list(COMMAND.hand_right) and held.eta == COMMAND.eta
    assert steps[7].command is COMMAND and steps[7].command_fault is None


def test_a_source_that_never_gave_a_valid_command_raises():
    sim = DigitSimulator(Scene())
    with pytest.raises(ValueError, match="v"):
        list(run_control_loop(sim, CollisionAwareWBC(Recorder(), sim.wbc), Broken({0}), 5))
