"""The ``CommandAdapter`` protocol and ``CollisionAwareWBC``: an adapter in front of a blind WBC.

An adapter turns the upstream ``Command`` into the ``WBCCommand`` the blind WBC tracks: the
blind pipeline (IK only), a privileged teacher, or a learned student. Teachers read the
``PrivilegedScene``; students must not (they get None). Adapters keep their own recurrent
state, so one can be swapped for another between two control steps.

This module imports no teacher and no student: anything with ``reset`` and ``adapt`` is an
adapter (``CommandAdapter`` is a structural protocol). What an adapter says about a step beside
its command is an :class:`AdapterInfo` (a teacher's filter results, a shield's inner proposal, a
student's attention), typed so that a reader names the field it reads.

A wrapper that changes another adapter's command (the shield) tells the inner adapter what was
actually sent to the WBC through :class:`TracksExecutedCommand` (``executed(command)``): a
student whose cloud memory follows odometry, or whose input is its previous command, must
integrate the command the robot executed, not the one it proposed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from .types import Command, Observation, PrivilegedScene, WBCCommand
from .wbc import BlindWBC, RobotState, WBCAction

if TYPE_CHECKING:
    from recal.safety import EndEffectorResult, FilterResult


#: Where a DAgger teacher's plan restarts after another policy's step (the teachers' ``sync``):
#: the measured state, or the executed command as if the teacher had sent it.
PLAN_FROM = ("measured", "executed")


def check_plan_from(plan_from: str) -> str:
    """``plan_from`` if it is one of ``PLAN_FROM``; a ValueError naming the field otherwise."""
    if plan_from not in PLAN_FROM:
        raise ValueError(f"plan_from: expected one of {PLAN_FROM}, got {plan_from!r}")
    return plan_from


@dataclass
class AdapterInfo:
    """What an adapter reports about one control step, beside its command.

    base_result: the base-velocity filter's answer (a :class:`recal.safety.FilterResult`), when
    a base filter ran this step; arm_result: the end-effector filter's
    (:class:`recal.safety.EndEffectorResult`). Both carry the barrier rows that DAgger records
    and the feasibility flag. Adapters add their own fields by subclassing (``ShieldInfo``,
    ``StudentInfo``, ``PredictiveInfo``), so every field a reader uses is declared somewhere.
    """

    base_result: FilterResult | None = None
    arm_result: EndEffectorResult | None = None
    #: why this step's command came from a fallback path rather than the adapter's own answer
    #: (``"late: ..."``, ``"qp: ..."`` for a horizon plan; a non-finite network output), None
    #: when it did not; the evaluation counts them by the word before the colon
    fallback_reason: str | None = None
    #: the obstacle that keeps the upstream base command from being followed this step
    #: (:func:`blocking_obstacle`), None when the command is followed
    blocked_by: str | None = None

    @property
    def feasible(self) -> bool:
        """False when a filter found no command meeting every barrier row this step (its command
        is then the safest one: brake and back off); True when every filter that ran met them,
        or none ran."""
        return all(r is None or r.feasible for r in (self.base_result, self.arm_result))


#: A commanded planar motion of which less than this fraction is executed is held back.
HELD_BACK = 0.1
#: [m/s]: slower commands ask for no motion to be held back from.
STILL_SPEED = 0.05


def blocking_obstacle(upstream: np.ndarray, result: FilterResult | None) -> str | None:
    """The obstacle that stops the upstream base command ``upstream`` (v_x, v_y, ...) this step:
    the base filter's ``result`` let less than ``HELD_BACK`` of the commanded planar motion
    through (measured along it) with a barrier row of that obstacle binding. None when the
    command is followed, asks for no motion, or no barrier row holds it back (an acceleration
    limit braking is not a block). This is what tells an upstream planner "blocked" from
    "slow": the command cannot be followed further without breaking a barrier."""
    v = np.asarray(upstream, dtype=float)[:2]
    speed = float(np.hypot(*v))
    if result is None or speed < STILL_SPEED:
        return None
    along = float(np.dot(np.asarray(result.command, dtype=float)[:2], v)) / speed
    if along >= HELD_BACK * speed:
        return None
    pairs = result.active_pairs
    return str(pairs[0][1]) if pairs else None


@runtime_checkable
class CommandAdapter(Protocol):
    """reset at the start of an episode (or when swapped in); adapt once per control step."""

    def reset(self, observation: Observation) -> None: ...

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None) -> tuple[WBCCommand, AdapterInfo]: ...


@runtime_checkable
class TracksExecutedCommand(Protocol):
    """An adapter that wants to know the command the WBC actually received when a wrapper (a
    shield) changed the one it proposed: ``executed`` is called after ``adapt`` in the same step."""

    def executed(self, command: WBCCommand) -> None: ...


@runtime_checkable
class ReplansFromExecuted(Protocol):
    """A teacher that integrates its own plan (arm joints, height, a rate limit) and can re-plan
    from the state another policy drove the robot to: DAgger calls ``sync`` before labelling a
    step that follows one where the student's command was executed. ``plan_from`` is one of
    ``PLAN_FROM``."""

    def sync(self, observation: Observation, executed: WBCCommand, privileged: PrivilegedScene | None = None,
             plan_from: str = "measured") -> None: ...


class CollisionAwareWBC:
    """A ``CommandAdapter`` in front of a ``BlindWBC`` (DESIGN.md section 3).

    ``step`` maps the upstream command to the corrected ``WBCCommand`` c^_t (the adapter's
    work); ``act`` hands it to the blind WBC, which turns it into joint targets. The simulator
    calls the WBC itself, so an episode runs as::

        aware = CollisionAwareWBC(adapter, ServoWBC())
        sim = DigitSimulator(scene, wbc=aware.wbc)
        aware.reset(sim.observation())
        for t ...:
            sim.step(aware.step(sim.observation(), command, sim.privileged()))

    Swapping: ``set_adapter(new)`` replaces the adapter between two control steps without
    touching the episode (simulator, WBC state, time). The new adapter is reset with the
    *current* observation, the one of the first step it acts on: the next ``step`` call
    resets it, then adapts (pass ``observation`` to reset it at once instead). Its recurrent
    state (an LSTM's, an IK warm start, a teacher's integrated arm plan) therefore starts
    fresh; nothing carries over from the adapter it replaces. The old adapter is returned
    and left as it was, so swapping back means resetting it again.

    ``last_info`` keeps the :class:`AdapterInfo` of the last ``step``, and ``last_swap`` the
    index of the swap whose adapter produced it (0 before any swap).
    """

    def __init__(self, adapter: CommandAdapter, wbc: BlindWBC):
        for name, obj, proto in (("adapter", adapter, CommandAdapter), ("wbc", wbc, BlindWBC)):
            if not isinstance(obj, proto):
                raise TypeError(f"{name}: {type(obj).__name__} does not satisfy the {proto.__name__} protocol")
        self.adapter = adapter
        self.wbc = wbc
        self.swaps = 0
        self.last_info: AdapterInfo = AdapterInfo()
        self.last_swap = 0
        self._needs_reset = True

    @property
    def control_dt(self) -> float:
        return self.wbc.control_dt

    def reset(self, observation: Observation, state: RobotState | None = None) -> None:
        """Start an episode: reset the adapter (and the WBC, given the robot ``state``)."""
        self.adapter.reset(observation)
        self._needs_reset = False
        if state is not None:
            self.wbc.reset(state)

    def set_adapter(self, adapter: CommandAdapter, observation: Observation | None = None) -> CommandAdapter:
        """Swap in ``adapter`` from the next control step on; returns the previous one."""
        if not isinstance(adapter, CommandAdapter):
            raise TypeError(f"adapter: {type(adapter).__name__} does not satisfy the CommandAdapter protocol")
        old, self.adapter = self.adapter, adapter
        self.swaps += 1
        self._needs_reset = observation is None
        if observation is not None:
            adapter.reset(observation)
        return old

    def step(self, observation: Observation, command: Command,
             privileged: PrivilegedScene | None = None) -> WBCCommand:
        """c^_t for this control step (the adapter's ``adapt``)."""
        if self._needs_reset:
            self.adapter.reset(observation)
            self._needs_reset = False
        out, info = self.adapter.adapt(observation, command, privileged)
        self.last_info, self.last_swap = info, self.swaps
        return out

    def act(self, state: RobotState, command: WBCCommand) -> WBCAction:
        """The blind WBC's action for c^_t (what ``DigitSimulator.step`` does with ``wbc``)."""
        return self.wbc.act(state, command)
