"""``CommandOdometry``: the base's motion estimated from the commands sent to the blind WBC.

The observation carries no base linear velocity and no pelvis height, so whoever needs the
robot's motion over the last control step (the shield's lag margin, a cloud memory) runs the
reference WBC's own tracking model on the commands it sent:

- planar velocity and turn rate: first-order lag ``tau`` with acceleration limits, the command
  clipped to the WBC's envelope first (``ServoWBCConfig``);
- pelvis height: the WBC's height reference moves toward the commanded height (clipped to its
  range) by at most ``height_rate`` per second;
- yaw: the change of the IMU quaternion when one is given (drift-free), else the estimated
  turn rate times dt.

The estimate is exact for the servoed reference WBC (its tracking model is this one) and an
approximation for any other controller; it starts at rest at ``start_height``, so an
estimator swapped in while the robot moves is off until the lag has decayed (a few tau).
"""

from __future__ import annotations

import numpy as np

from .legged import quat_yaw
from .spec import STANDING_HEIGHT
from .wbc import ServoWBCConfig


class CommandOdometry:
    """velocity: estimated executed (v_x, v_y, omega) in the base frame; height: estimated
    height reference [m]; ``motion`` reads the last step's displacement, ``executed`` advances
    the estimate by one step of a sent command."""

    def __init__(self, wbc: ServoWBCConfig = ServoWBCConfig(), dt: float | None = None,
                 start_height: float = STANDING_HEIGHT):
        self.wbc = wbc
        self.dt = float(wbc.control_dt if dt is None else dt)
        if not (np.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"dt: expected a positive finite period, got {dt}")
        self.start_height = float(start_height)
        self.reset()

    def reset(self, start_height: float | None = None) -> None:
        self.velocity = np.zeros(3)
        self.height = self.start_height if start_height is None else float(start_height)
        self.last_dz = 0.0
        self._yaw: float | None = None

    def planned_dz(self, eta: float) -> float:
        """The height change [m] the WBC makes this step for a commanded height ``eta``."""
        w = self.wbc
        step = w.height_rate * self.dt
        return float(np.clip(np.clip(eta, w.min_height, w.max_height) - self.height, -step, step))

    def clip(self, v, omega: float) -> np.ndarray:
        """(v_x, v_y, omega) clipped to the WBC's envelope (what it executes)."""
        w = self.wbc
        return np.array([np.clip(v[0], -w.max_backward, w.max_forward), np.clip(v[1], -w.max_lateral, w.max_lateral),
                         np.clip(omega, -w.max_turn, w.max_turn)])

    def executed(self, v, omega: float, eta: float) -> None:
        """Advance by one control step in which the WBC received (v, omega, eta)."""
        w, dt = self.wbc, self.dt
        dz = self.planned_dz(eta)
        self.last_dz = dz
        self.height += dz
        step = dt / w.tau * (self.clip(v, omega) - self.velocity)
        lim = np.array([w.accel, w.accel, w.yaw_accel]) * dt
        self.velocity = self.velocity + np.clip(step, -lim, lim)

    def motion(self, base_quat: np.ndarray | None = None) -> np.ndarray:
        """(dx, dy, dyaw, dz): the base's displacement over the last step in the previous base
        frame. Call once per control step, before ``executed``; ``base_quat`` (w, x, y, z) is
        the IMU orientation now (None: the turn-rate estimate gives the yaw change)."""
        dt = self.dt
        yaw = None if base_quat is None else quat_yaw(np.asarray(base_quat, dtype=float))
        if yaw is None or self._yaw is None:
            dyaw = self.velocity[2] * dt
        else:
            dyaw = float(np.angle(np.exp(1j * (yaw - self._yaw))))
        self._yaw = yaw
        return np.array([self.velocity[0] * dt, self.velocity[1] * dt, dyaw, self.last_dz])
