"""The blind whole-body controller: its protocol and the reference servoed stand-in.

``BlindWBC`` maps the robot state and a ``WBCCommand`` to joint PD targets; it sees no
geometry. ``ServoWBC`` is this project's reference implementation (DESIGN.md section 5): the
pelvis is carried by servoed planar joints that track the commanded base motion through the
lag, acceleration limits and force limits of a locomotion controller, the legs follow a gait
generator, and the arms are PD servos at Digit's gains. It reproduces the command-tracking
interface of a learned WBC, not legged balance: it cannot fall.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .gait import GaitConfig, GaitGenerator
from .types import WBCCommand


@dataclass(frozen=True)
class RobotState:
    """Measured state: base_pose (x, y, z, yaw) and base_vel (vx, vy, vz, yaw rate) in the world,
    joints q, qd (20,) in LLAPI order."""

    base_pose: np.ndarray
    base_vel: np.ndarray
    q: np.ndarray
    qd: np.ndarray


@dataclass(frozen=True)
class WBCAction:
    """What a WBC sends to the robot each control step.

    joint_targets (20,) PD set-points [rad]. base_servo (4,) is the stand-in's pelvis servo
    reference (world vx, vy [m/s], height z [m], yaw rate [rad/s]); None for a legged WBC.
    """

    joint_targets: np.ndarray
    base_servo: np.ndarray | None = None


@runtime_checkable
class BlindWBC(Protocol):
    """A whole-body controller that tracks a ``WBCCommand`` without seeing geometry."""

    control_dt: float

    def reset(self, state: RobotState) -> None: ...

    def act(self, state: RobotState, command: WBCCommand) -> WBCAction: ...


@dataclass(frozen=True)
class ServoWBCConfig:
    """Tracking model of the stand-in locomotion controller.

    tau: first-order lag of the base velocity and turn rate [s] (learned walking controllers
    track velocity steps in roughly 0.2-0.4 s); accel / yaw_accel: acceleration limits
    [m/s^2], [rad/s^2]; velocity limits [m/s], [rad/s]; height range [m] and rate [m/s].
    Commands outside the limits are clipped (the documented safe result).
    """

    control_dt: float = 0.02
    tau: float = 0.25
    accel: float = 1.5
    yaw_accel: float = 3.0
    max_forward: float = 1.2
    max_backward: float = 0.6
    max_lateral: float = 0.5
    max_turn: float = 1.2
    min_height: float = 0.80
    max_height: float = 1.05
    height_rate: float = 0.25
    gait: GaitConfig = GaitConfig()


class ServoWBC:
    """The reference blind WBC (see module docstring)."""

    def __init__(self, config: ServoWBCConfig = ServoWBCConfig()):
        self.config = config
        self.control_dt = config.control_dt
        self.gait = GaitGenerator(config.gait)
        self.v_ref = np.zeros(2)
        self.omega_ref = 0.0
        self.height_ref = 1.0

    def reset(self, state: RobotState) -> None:
        self.gait.reset()
        yaw = state.base_pose[3]
        c, s = np.cos(yaw), np.sin(yaw)
        vx, vy = state.base_vel[0], state.base_vel[1]
        self.v_ref = np.array([c * vx + s * vy, -s * vx + c * vy])
        self.omega_ref = float(state.base_vel[3])
        self.height_ref = float(state.base_pose[2])

    def clip_command(self, command: WBCCommand) -> tuple[np.ndarray, float, float]:
        """The command clipped to the tracking envelope: (v, omega, eta)."""
        c = self.config
        v = np.array([np.clip(command.v[0], -c.max_backward, c.max_forward),
                      np.clip(command.v[1], -c.max_lateral, c.max_lateral)])
        return v, float(np.clip(command.omega, -c.max_turn, c.max_turn)), float(np.clip(command.eta, c.min_height, c.max_height))

    def act(self, state: RobotState, command: WBCCommand) -> WBCAction:
        c = self.config
        dt = c.control_dt
        v_cmd, omega_cmd, eta = self.clip_command(command)
        # First-order lag with acceleration limits.
        alpha = dt / c.tau
        dv = np.clip(alpha * (v_cmd - self.v_ref), -c.accel * dt, c.accel * dt)
        self.v_ref = self.v_ref + dv
        self.omega_ref += float(np.clip(alpha * (omega_cmd - self.omega_ref), -c.yaw_accel * dt, c.yaw_accel * dt))
        self.height_ref += float(np.clip(eta - self.height_ref, -c.height_rate * dt, c.height_rate * dt))
        yaw = state.base_pose[3]
        cy, sy = np.cos(yaw), np.sin(yaw)
        v_world = np.array([cy * self.v_ref[0] - sy * self.v_ref[1], sy * self.v_ref[0] + cy * self.v_ref[1]])
        # Legs sweep with the measured base velocity (in the base frame), so a stalled robot
        # stops stepping, as a real controller's feet would stop making progress.
        vx, vy = state.base_vel[0], state.base_vel[1]
        v_base = np.array([cy * vx + sy * vy, -sy * vx + cy * vy])
        legs = self.gait.step(v_base, float(state.base_vel[3]), float(state.base_pose[2]), dt)
        targets = np.concatenate([legs, command.u])
        servo = np.array([v_world[0], v_world[1], self.height_ref, self.omega_ref])
        return WBCAction(targets, servo)
