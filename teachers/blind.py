"""``Blind``: the identity adapter. IK of the command's hand targets, nothing else."""

from __future__ import annotations

from recal.digit import Command, HandIK, Observation, PrivilegedScene, WBCCommand
from recal.digit.adapters import AdapterInfo
from recal.digit.kinematics import DigitKinematics


class Blind:
    """The blind pipeline as a ``CommandAdapter``: what the WBC does with no collision layer."""

    name = "blind"

    def __init__(self, kin: DigitKinematics | None = None):
        self.ik = HandIK(kin)

    def reset(self, observation: Observation) -> None:
        self.ik.reset(observation.joint_pos)

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None = None) -> tuple[WBCCommand, AdapterInfo]:
        return self.ik(command), AdapterInfo()
