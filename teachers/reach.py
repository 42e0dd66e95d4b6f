"""``AnalyticReachTeacher``: the end-effector filter with height on privileged furniture geometry.

The base stays put (v = 0, omega = 0); each step the filter moves the arm joints and the
pelvis height toward the upstream hand targets as far as the barrier rows of every arm link,
hand and held box against the furniture allow.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from recal.digit import Command, Observation, PrivilegedScene, WBCCommand
from recal.digit.adapters import AdapterInfo, check_plan_from
from recal.digit.filters import end_effector_filter
from recal.digit.kinematics import DigitKinematics
from recal.safety import EndEffectorFilterConfig

from .privileged import PrivilegedCache, grown_clearance


@dataclass(frozen=True)
class ReachTeacherConfig:
    """filter: the end-effector filter's config (height range = the WBC's); held_inflation [m];
    resync [rad]."""

    filter: EndEffectorFilterConfig = field(default_factory=lambda: EndEffectorFilterConfig(
        dt=0.02, alpha=5.0, d_min=0.03, detection_range=0.35, hand_weight=1.0, posture_weight=2e-3,
        height_weight=1.0, height_velocity=0.2, height_range=(0.82, 1.04)))
    held_inflation: float = 0.01
    resync: float = 0.35  # [rad]: re-plan from the measured arm when it lags the plan by more

    def with_margin(self, margin: float) -> ReachTeacherConfig:
        """The same teacher keeping ``margin`` [m] more clearance (its d_min and detection range
        grow by it); see ``LocomotionTeacherConfig.with_margin``."""
        return replace(self, filter=grown_clearance(self.filter, margin))


class AnalyticReachTeacher:
    """The analytic reach teacher as a ``CommandAdapter``."""

    name = "teacher"

    def __init__(self, kin: DigitKinematics | None = None, config: ReachTeacherConfig = ReachTeacherConfig()):
        self.kin = kin or DigitKinematics()
        self.config = config
        self.cache = PrivilegedCache()
        self.height = 1.0

    def _build(self, held: np.ndarray) -> None:
        self.filter = end_effector_filter(self.kin, held, self.config.filter, use_height=True,
                                          held_inflation=self.config.held_inflation)
        self.cache.reset(held)

    def reset(self, observation: Observation) -> None:
        self._build(observation.held_objects)
        self.height = None
        self.plan = observation.joint_pos.copy()

    def sync(self, observation: Observation, executed: WBCCommand, privileged: PrivilegedScene | None = None,
             plan_from: str = "measured") -> None:
        """Plan the next label from the state another policy drove to (DAgger). plan_from
        "measured": the arm plan restarts at the measured joints and the height at the measured
        pelvis height (the executed height command without the privileged pose); "executed":
        at the executed command's arm targets and height, as if this teacher had sent it (the
        label is then that command plus one safe step; an arm lagging it by more than ``resync``
        is still re-planned from where it is)."""
        self.plan = observation.joint_pos.copy()
        if check_plan_from(plan_from) == "executed":
            self.plan[12:] = executed.u
            self.height = float(executed.eta)
        else:
            self.height = float(privileged.base_pose[2]) if privileged is not None else float(executed.eta)

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None) -> tuple[WBCCommand, AdapterInfo]:
        if self.cache.check(privileged):
            self._build(privileged.held_objects)
        world = self.cache.world(privileged)
        if self.height is None:
            self.height = float(privileged.base_pose[2])
        # The filter integrates its own plan (arm joints and height), as a differential-IK
        # controller on a position-servoed robot does: each target is one safe step from the
        # last one, and the servo follows the plan. Obstacles are expressed in the base frame at
        # the planned height (the base stands still in x, y, yaw).
        self.plan[:12] = observation.joint_pos[:12]
        if np.max(np.abs(self.plan[12:] - observation.joint_pos[12:])) > self.config.resync:
            self.plan[12:] = observation.joint_pos[12:]  # the arm was held back: plan from where it is
        pose = privileged.base_pose.copy()
        pose[2] = self.height
        obstacles = world.in_base(pose)
        result = self.filter.filter(self.kin.to_pinocchio(self.plan), command.eta,
                                    np.stack([command.hand_left, command.hand_right]), obstacles,
                                    current_height=self.height)
        self.height = float(result.height_target)
        self.plan[12:] = result.arm_joint_targets
        return WBCCommand((0.0, 0.0), 0.0, self.height, result.arm_joint_targets), AdapterInfo(arm_result=result)
