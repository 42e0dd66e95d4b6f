"""Upstream commands that are good in free space and unsafe in clutter.

- ``PathFollower``: a teleoperator stand-in that drives the base along the reference path
  (pure pursuit in position, heading along the path), blind to the obstacles beside it.
- Hand-target schedules: moving nominal targets (adaptive-arm), fixed targets with frozen arms
  (frozen-arm, carrying), and straight-line reach trajectories to goals in or around furniture
  with the base stationary (reach, reach-held).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recal.digit import Command

from .locomotion_scenes import resample

STANDING_HEIGHT = 1.0
#: Nominal hand targets in the base frame (hands forward of the hips; the elbows then stand
#: out to about 0.39 m from the centre line, Digit's natural arm posture).
NOMINAL_LEFT = np.array([0.28, 0.22, 0.0])
NOMINAL_RIGHT = np.array([0.28, -0.22, 0.0])
#: Where reaching starts: hands relaxed low in front of the hips.
REACH_START_LEFT = np.array([0.25, 0.22, -0.12])
REACH_START_RIGHT = np.array([0.25, -0.22, -0.12])
#: Hand targets for a bimanually carried box (the box sits between them).
CARRY_LEFT = np.array([0.34, 0.21, 0.12])
CARRY_RIGHT = np.array([0.34, -0.21, 0.12])


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class PathFollower:
    """Planar velocity and turn rate that follow ``path`` (K, 2) in the world at ``speed`` [m/s].

    Pure pursuit: head for the point ``lookahead`` [m] ahead of the closest point on the path;
    turn toward the path tangent there with gain ``heading_gain`` [1/s]. Slows to a stop over
    the last ``stop_distance`` [m]. ``done`` once the end is reached.
    """

    path: np.ndarray
    speed: float = 0.6
    lookahead: float = 1.0
    heading_gain: float = 2.0
    max_turn: float = 1.0
    stop_distance: float = 0.4

    def __post_init__(self):
        self.points, self.tangents, self.arclength = resample(np.asarray(self.path, dtype=float), 0.05)
        self.length = float(self.arclength[-1])
        self.progress = 0.0

    def closest(self, position: np.ndarray) -> int:
        return int(np.argmin(np.sum((self.points - position[:2]) ** 2, axis=1)))

    @property
    def done(self) -> bool:
        return self.progress >= self.length - 0.05

    def __call__(self, base_pose: np.ndarray) -> tuple[np.ndarray, float]:
        """(v (2,) in the base frame, omega) for the pelvis pose (x, y, z, yaw)."""
        p, yaw = np.asarray(base_pose[:2]), float(base_pose[3])
        i = self.closest(p)
        self.progress = max(self.progress, float(self.arclength[i]))
        remaining = self.length - self.arclength[i]
        j = min(len(self.points) - 1, i + int(round(self.lookahead / 0.05)))
        to_target = self.points[j] - p
        dist = float(np.linalg.norm(to_target))
        speed = self.speed * min(1.0, remaining / self.stop_distance)
        v_world = np.zeros(2) if dist < 1e-6 else speed * to_target / max(dist, 1e-6)
        c, s = np.cos(yaw), np.sin(yaw)
        v = np.array([c * v_world[0] + s * v_world[1], -s * v_world[0] + c * v_world[1]])
        heading = float(np.arctan2(self.tangents[j, 1], self.tangents[j, 0]))
        omega = float(np.clip(self.heading_gain * _wrap(heading - yaw), -self.max_turn, self.max_turn))
        return v, omega


@dataclass(frozen=True)
class SwayingHands:
    """Adaptive-arm hand targets: the nominal pose plus a slow sway in all three axes."""

    amplitude: np.ndarray
    frequency: float
    phase: float
    left: np.ndarray = field(default_factory=NOMINAL_LEFT.copy)
    right: np.ndarray = field(default_factory=NOMINAL_RIGHT.copy)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        w = 2 * np.pi * self.frequency * t + self.phase
        sway = self.amplitude * np.array([np.sin(w), 0.5 * (1 - np.cos(w)), np.sin(0.7 * w)])
        left = self.left + sway * np.array([1.0, 1.0, 1.0])
        right = self.right + sway * np.array([1.0, -1.0, 1.0])
        return left, right


@dataclass(frozen=True)
class FixedHands:
    """Frozen-arm and carrying targets: constant (the WBC holds the arms where they are)."""

    left: np.ndarray
    right: np.ndarray

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.left, self.right


@dataclass(frozen=True)
class ReachTrajectory:
    """Straight-line hand targets from ``start`` to ``goal`` (each (2, 3): left, right) over
    ``duration`` [s] after ``delay`` [s], then held. A hand that does not reach has goal = start."""

    start: np.ndarray
    goal: np.ndarray
    delay: float
    duration: float

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        a = float(np.clip((t - self.delay) / self.duration, 0.0, 1.0))
        a = a * a * (3 - 2 * a)  # smooth start and stop
        targets = (1 - a) * self.start + a * self.goal
        return targets[0], targets[1]


def locomotion_command(follower: PathFollower, hands, base_pose: np.ndarray, t: float, frozen: bool) -> Command:
    v, omega = follower(base_pose)
    left, right = hands(t)
    return Command(v, omega, STANDING_HEIGHT, right, left, frozen)


def reach_command(trajectory: ReachTrajectory, t: float, eta: float = STANDING_HEIGHT) -> Command:
    left, right = trajectory(t)
    return Command((0.0, 0.0), 0.0, eta, right, left, False)
