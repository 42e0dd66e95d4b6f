"""The control loop: a ``CollisionAwareWBC`` driving a simulator at the control rate.

One step (DESIGN.md section 3)::

    observation o_t, contacts of the last step
    c_t   = commands.command(t, base pose)              the upstream command (teleop, planner, skill)
    c^_t  = controller.step(o_t, c_t, privileged)        the adapter: blind, teacher, student, shield
    sim.step(c^_t)                                       the blind WBC and the physics
    o_t+1 = sim.observation()

An upstream command the types refuse (NaN or infinite values: ``Command`` raises
``ValueError``) is never passed on: the step holds instead (the last valid command with zero
velocity and turn rate: stand where you are, hands and height as last asked), and
``ControlStep.command_fault`` says why. A source that never gave a valid command raises.

Evaluation, data collection, the demo, the figures and the benchmarks all run their episodes
through :func:`run_control_loop`; what they do with a step (metrics, a recorded trace, a
timing) is theirs. The observation of step t is read once, after step t-1: the sensors draw
their noise and dropout from the simulator's generator, so a second read would change the
episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from .adapters import AdapterInfo, CollisionAwareWBC
from .sim_base import Simulator, StepResult
from .types import Command, Observation, WBCCommand


@runtime_checkable
class CommandSource(Protocol):
    """The upstream command over an episode: ``command(t, base_pose)`` at time t [s] with the
    measured pelvis pose (x, y, z, yaw) in the world (a path follower steers by it), and
    ``done()`` once the source has nothing more to ask (the end of its path)."""

    def command(self, t: float, base_pose: np.ndarray) -> Command: ...

    def done(self) -> bool: ...


@dataclass(frozen=True)
class ControlStep:
    """One control step as the loop ran it.

    observation: what the adapter saw; command: the upstream c_t; wbc_command: the c^_t the
    WBC tracked; info: the adapter's report; result: the contacts at the end of the step (and
    whether the robot fell); next_observation: o_t+1; command_fault: why the upstream command
    was refused and held (None: it was passed on)."""

    index: int
    t: float
    observation: Observation
    command: Command
    wbc_command: WBCCommand
    info: AdapterInfo
    result: StepResult
    next_observation: Observation
    command_fault: str | None = None


def hold(command: Command) -> Command:
    """``command`` with zero base velocity and turn rate: what the loop passes on in place of
    a refused upstream command."""
    return Command(np.zeros(2), 0.0, command.eta, command.hand_right, command.hand_left, command.frozen)


def run_control_loop(sim: Simulator, controller: CollisionAwareWBC, commands: CommandSource,
                     steps: int) -> Iterator[ControlStep]:
    """Run up to ``steps`` control steps (of the controller's WBC period), yielding each one.

    ``controller.wbc`` must be the simulator's WBC (the simulator calls it in ``step``). The
    controller's adapter is reset with the first observation. The loop stops early when
    ``commands.done()`` after a step, or when the robot fell (``result.fallen``).
    """
    observation = sim.observation()
    controller.reset(observation)
    result = sim.contacts()
    valid = None
    for k in range(steps):
        t = k * controller.control_dt
        fault = None
        try:
            command = valid = commands.command(t, sim.state().base_pose)
        except ValueError as exc:
            if valid is None:
                raise
            command, fault = hold(valid), " ".join(str(exc).split())
        wbc_command = controller.step(observation, command, sim.privileged(result))
        result = sim.step(wbc_command)
        seen, observation = observation, sim.observation()
        yield ControlStep(k, t, seen, command, wbc_command, controller.last_info, result, observation, fault)
        if commands.done() or result.fallen:
            return
