"""``PredictiveLocomotionTeacher``: the locomotion teacher with a receding-horizon base filter.

Each control step:

1. Arms: exactly as :class:`~recal.teachers.locomotion.LocomotionTeacher` (hand targets
   pushed away from obstacles, then the end-effector filter; frozen arms stay where they are).
2. Base: :class:`recal.safety.PredictiveBaseFilter` plans (v_x, v_y, omega) over 1.5 s for the
   whole body with the arms at their new targets (held boxes enlarged by ``held_inflation``),
   tracking the upstream command, and may turn the body (a doorway narrower than the
   shoulders) or go around (a wide wall) where the one-step filter stalls. Its first command
   goes through the one-step base filter. When the plan fails or is late, the one-step
   teacher's base step takes over unchanged (the command plus the repulsive push, filtered by
   the one-step filter); ``info.predictive_result.fallback`` (a :class:`PredictiveInfo`) says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recal.digit import Command, DigitKinematics, Observation, PrivilegedScene
from recal.digit.adapters import AdapterInfo
from recal.safety import PredictiveBaseFilter, PredictiveFilterConfig, PredictiveResult

from .locomotion import LocomotionTeacher, LocomotionTeacherConfig


def _planner_config(base) -> PredictiveFilterConfig:
    """The planner's limits, clearance and lag are the one-step base filter's."""
    return PredictiveFilterConfig(control_dt=base.dt, d_min=base.d_min, v_max=base.v_max,
                                  a_max=base.a_max, tracking_lag=base.tracking_lag)


@dataclass(frozen=True)
class PredictiveTeacherConfig:
    """teacher: the one-step teacher's configuration (arms, base filter, push); planner: the
    horizon filter's (None: :func:`_planner_config` of ``teacher.base``)."""

    teacher: LocomotionTeacherConfig = field(default_factory=LocomotionTeacherConfig)
    planner: PredictiveFilterConfig | None = None

    def planner_config(self) -> PredictiveFilterConfig:
        return self.planner or _planner_config(self.teacher.base)


@dataclass
class PredictiveInfo(AdapterInfo):
    """The locomotion teacher's report plus the horizon plan of this step (its first command,
    whether it fell back to the one-step filter and why, its timings)."""

    predictive_result: PredictiveResult | None = None


class PredictiveLocomotionTeacher(LocomotionTeacher):
    """The privileged locomotion teacher with a predictive base filter, as a ``CommandAdapter``."""

    name = "teacher-mpc"

    def __init__(self, kin: DigitKinematics | None = None, frozen_arms: bool = False,
                 config: PredictiveTeacherConfig = PredictiveTeacherConfig()):
        self.predictive_config = config
        super().__init__(kin, frozen_arms, config.teacher)

    def _build(self, held: np.ndarray) -> None:
        super()._build(held)
        self.predictive = PredictiveBaseFilter(self.base_geometry, self.predictive_config.planner_config(),
                                               base_filter=self.base_filter)

    def reset(self, observation: Observation) -> None:
        super().reset(observation)
        self.predictive.reset()

    def _new_info(self) -> PredictiveInfo:
        return PredictiveInfo()

    def _base_step(self, q_pin: np.ndarray, command: Command, obstacles, privileged: PrivilegedScene,
                   info: PredictiveInfo) -> np.ndarray:
        """The predictive filter on the command; its fallback is the one-step teacher's base
        step (command plus the repulsive push through the one-step filter)."""
        nominal = np.array([command.v[0], command.v[1], command.omega])
        fallback = nominal + self._base_push(q_pin, obstacles)
        result = self.predictive.filter(q_pin, nominal, obstacles, previous_command=self.previous,
                                        current_velocity=privileged.base_velocity_in_base(),
                                        fallback_nominal=fallback)
        info.base_result = result.base
        info.predictive_result = result
        info.fallback_reason = result.reason if result.fallback else None
        return result.command
