"""recal.teachers: privileged teachers behind the ``CommandAdapter`` protocol.

- :class:`Blind`: the identity adapter (IK of the command's hand targets, nothing else).
- :class:`LocomotionTeacher`: the base-velocity CBF filter on privileged obstacle geometry,
  hand targets pushed away from obstacles and converted by the end-effector filter.
- :class:`AnalyticReachTeacher`: the end-effector filter with height on privileged furniture.
"""

from .blind import Blind
from .locomotion import LocomotionTeacher, LocomotionTeacherConfig
from .reach import AnalyticReachTeacher, ReachTeacherConfig

__all__ = ["AnalyticReachTeacher", "Blind", "LocomotionTeacher", "LocomotionTeacherConfig", "ReachTeacherConfig"]
