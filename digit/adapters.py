"""The ``CommandAdapter`` protocol and ``CollisionAwareWBC``: an adapter in front of a blind WBC.

An adapter turns the upstream ``Command`` into the ``WBCCommand`` the blind WBC tracks: the
blind pipeline (IK only), a privileged teacher, or a learned student. Teachers read the
``PrivilegedScene``; students must not (they get None). Adapters keep their own recurrent
state, so one can be swapped for another between two control steps.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from .types import Command, Observation, PrivilegedScene, WBCCommand


@runtime_checkable
class CommandAdapter(Protocol):
    """reset at the start of an episode (or when swapped in); adapt once per control step."""

    def reset(self, observation: Observation) -> None: ...

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None) -> tuple[WBCCommand, dict[str, Any]]: ...
