"""Plain-data results of a filter step."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class FilterResult:
    """What a safety filter returns.

    command: the filtered command (base filter: (v_x, v_y, omega) [m/s, m/s, rad/s]; end-effector
        filter: the decision displacement (dq_arm, dz) [rad, m]).
    feasible: False when no command satisfied every barrier row; ``command`` is then the safest
        one found (brake, back off along the barrier gradients), always finite.
    active_pairs: (geometry name, obstacle name) of the barrier rows binding at the solution
        (named on first access, by ``name_active_pairs``: the control loop never pays for it).
    min_barrier: smallest h = d - d_min over the pairs in range [m] (+inf if none).
    slack: uniform relaxation of the barrier rows needed [m] (0 when feasible).
    n_ignored_points: cloud points dropped as NaN / inf.
    distance_ms, qp_ms, total_ms: timings of the step.
    rows: the barrier rows ``G x <= h`` the step was filtered against (a ``BarrierRows``;
        None where the filter does not expose them), e.g. to label a student with the
        constraints its command should meet.
    """

    command: np.ndarray
    feasible: bool
    min_barrier: float
    slack: float
    n_ignored_points: int
    distance_ms: float
    qp_ms: float
    total_ms: float
    n_rows: int = 0
    rows: object | None = field(default=None, repr=False, compare=False)
    name_active_pairs: Callable[[], list] = field(default=list, repr=False, compare=False)

    @cached_property
    def active_pairs(self) -> list:
        return self.name_active_pairs()


@dataclass(frozen=True)
class EndEffectorResult(FilterResult):
    """FilterResult of the end-effector filter, plus the targets to send to the controller.

    arm_joint_targets: arm joint positions q_arm + dq [rad], in the filter's joint order.
    height_target: base height after the step [m] (None if the filter has no height).
    hand_positions: hand positions reached by the targets (H, 3), base frame [m] (forward
        kinematics on first access, by ``reach_hands``).
    """

    arm_joint_targets: np.ndarray = None
    height_target: float | None = None
    reach_hands: Callable[[], np.ndarray] | None = field(default=None, repr=False, compare=False)

    @cached_property
    def hand_positions(self) -> np.ndarray | None:
        return None if self.reach_hands is None else self.reach_hands()
