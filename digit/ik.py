"""The blind pipeline's Command -> WBCCommand map: damped least-squares IK of the hand targets.

Each arm has 4 joints for a 3-d hand target; the redundancy is resolved by a small pull
toward a posture. Warm-started from the previous solution, so at 50 Hz one or two Newton
steps usually suffice. Joint limits are respected by clipping each step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import DigitKinematics, joint_limits, standing_configuration
from .types import Command, WBCCommand


@dataclass(frozen=True)
class IKConfig:
    """damping: Levenberg-Marquardt damping [m^2]; posture_gain: null-space pull toward the posture;
    tolerance [m]; max_iterations per call; max_step [rad] per iteration."""

    damping: float = 1e-4
    posture_gain: float = 0.1
    tolerance: float = 5e-4
    max_iterations: int = 12
    max_step: float = 0.3


class HandIK:
    """Arm joint targets (8) that place both hand points at base-frame targets."""

    def __init__(self, kin: DigitKinematics | None = None, config: IKConfig = IKConfig()):
        self.kin = kin or DigitKinematics()
        self.config = config
        lo, hi = joint_limits()
        self.lower, self.upper = lo[12:], hi[12:]
        self.q = standing_configuration()
        self.posture = self.q[12:].copy()

    def reset(self, q: np.ndarray | None = None) -> None:
        """Restart the warm start from joints ``q`` (20,) or the standing pose."""
        self.q = standing_configuration() if q is None else np.array(q, dtype=float)

    def solve(self, targets: np.ndarray) -> np.ndarray:
        """Arm joints (8,) for hand targets (2, 3): rows left, right, base frame [m]."""
        c = self.config
        q = self.q
        for _ in range(c.max_iterations):
            hands = self.kin.hand_positions(q)
            err = targets - hands
            if np.max(np.abs(err)) < c.tolerance:
                break
            jac = self.kin.hand_jacobians()
            for k in range(2):
                j = jac[k]
                arm = slice(12 + 4 * k, 16 + 4 * k)
                posture_err = self.posture[4 * k : 4 * k + 4] - q[arm]
                # Damped pseudo-inverse for the hand, posture pull in its null space, so the
                # posture never biases the hand position.
                j_pinv = j.T @ np.linalg.inv(j @ j.T + c.damping * np.eye(3))
                step = j_pinv @ err[k] + (np.eye(4) - j_pinv @ j) @ (c.posture_gain * posture_err)
                q[arm] = np.clip(q[arm] + np.clip(step, -c.max_step, c.max_step),
                                 self.lower[4 * k : 4 * k + 4], self.upper[4 * k : 4 * k + 4])
        self.q = q
        return q[12:].copy()

    def __call__(self, command: Command, arms_now: np.ndarray | None = None) -> WBCCommand:
        """The blind WBC command for ``command``.

        With ``command.frozen`` the arms stay at ``arms_now`` (8,) (or the last solution):
        frozen-arm locomotion and carrying ignore the hand targets.
        """
        if command.frozen:
            u = self.q[12:].copy() if arms_now is None else np.array(arms_now, dtype=float)
        else:
            u = self.solve(np.stack([command.hand_left, command.hand_right]))
        return WBCCommand(command.v, command.omega, command.eta, u)
