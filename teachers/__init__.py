"""recal.teachers: privileged teachers behind the ``CommandAdapter`` protocol.

- :class:`Blind`: the identity adapter (IK of the command's hand targets, nothing else).
- :class:`LocomotionTeacher`: the base-velocity CBF filter on privileged obstacle geometry,
  hand targets pushed away from obstacles and converted by the end-effector filter.
- :class:`PredictiveLocomotionTeacher`: the same arms, with the receding-horizon base filter
  (turns sideways through doorways, goes around walls; the one-step filter as fallback).
- :class:`AnalyticReachTeacher`: the end-effector filter with height on privileged furniture.
- :class:`ShieldedAdapter`: the runtime fallback. Any adapter (a student, the blind command, a
  teacher) behind the base filter (and optionally the end-effector filter) on the *perceived*
  point cloud: the analytic filters without privileged geometry, deployable (:mod:`.shield`).
- :class:`RLReachTeacher`: the recurrent PPO reach teacher (rsl-rl), trained on
  :class:`ReachEnv` by ``recal train reach-teacher`` (:mod:`.train_reach`). These two import
  torch and rsl-rl, so they load on first use.
"""

from .blind import Blind
from .locomotion import LocomotionTeacher, LocomotionTeacherConfig
from .predictive import PredictiveLocomotionTeacher, PredictiveTeacherConfig
from .reach import AnalyticReachTeacher, ReachTeacherConfig
from .shield import FloorColumns, ShieldConfig, ShieldedAdapter, ShieldInfo

_LAZY = {"RLReachTeacher": "rl_reach", "ReachEnv": "reach_env", "ReachEnvConfig": "reach_env",
         "ResidualReach": "reach_env"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["AnalyticReachTeacher", "Blind", "FloorColumns", "LocomotionTeacher", "LocomotionTeacherConfig",
           "PredictiveLocomotionTeacher", "PredictiveTeacherConfig", "RLReachTeacher", "ReachEnv", "ReachEnvConfig",
           "ReachTeacherConfig", "ResidualReach", "ShieldConfig", "ShieldInfo", "ShieldedAdapter"]
