"""Episodes of the five tasks: scene, held objects, start state and the upstream command.

Tasks: ``adaptive-arm`` (locomotion, hand targets moving), ``frozen-arm`` (locomotion, arms
frozen), ``carrying`` (locomotion, arms frozen around a bimanual box), ``reach`` (stationary,
hand targets to goals in furniture) and ``reach-held`` (the same with a box in each hand).
Everything is a deterministic function of (task, level, seed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from recal.digit import Command, DigitKinematics, HandIK, HeldObjects, Scene, standing_configuration
from recal.digit.queries import hand_poses

from .commands import (
    CARRY_LEFT,
    CARRY_RIGHT,
    NOMINAL_LEFT,
    NOMINAL_RIGHT,
    REACH_START_LEFT,
    REACH_START_RIGHT,
    FixedHands,
    PathFollower,
    ReachTrajectory,
    SwayingHands,
    locomotion_command,
    reach_command,
)
from .locomotion_scenes import LEVELS, generate_locomotion_scene
from .reach_scenes import generate_reach_scene

LOCOMOTION_TASKS = ("adaptive-arm", "frozen-arm", "carrying")
REACH_TASKS = ("reach", "reach-held")
TASKS = LOCOMOTION_TASKS + REACH_TASKS
#: Half-extents of the carried box [m]; its width (y) is set by the hands.
CARRY_BOX = (0.14, None, 0.12)


@dataclass
class Episode:
    """What the runner needs to play one episode."""

    task: str
    level: str
    seed: int
    scene: Scene
    held: HeldObjects
    start_pose: np.ndarray  # (x, y, z, yaw)
    start_q: np.ndarray  # (20,)
    duration: float  # [s]
    command: Callable[[float, np.ndarray], Command]  # (t, base_pose) -> Command
    done: Callable[[], bool]
    kind: str  # "locomotion" or "reach"
    progress: Callable[[], float] = lambda: 1.0  # fraction of the reference path covered


def _arms_at(kin: DigitKinematics, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    ik = HandIK(kin)
    for _ in range(5):
        u = ik.solve(np.stack([left, right]))
    q = standing_configuration()
    q[12:] = u
    return q


def make_episode(task: str, level: str, seed: int, kin: DigitKinematics | None = None) -> Episode:
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    if level not in LEVELS:
        raise ValueError(f"level: expected one of {LEVELS}, got {level!r}")
    kin = kin or DigitKinematics()
    rng = np.random.default_rng([seed, TASKS.index(task), LEVELS.index(level), 5])
    if task in LOCOMOTION_TASKS:
        loco = generate_locomotion_scene(level, seed, task)
        follower = PathFollower(loco.path, speed=float(rng.uniform(0.5, 0.8)))
        if task == "adaptive-arm":
            hands = SwayingHands(amplitude=rng.uniform([0.03, 0.02, 0.03], [0.1, 0.08, 0.1]),
                                 frequency=float(rng.uniform(0.15, 0.4)), phase=float(rng.uniform(0, 2 * np.pi)))
        elif task == "frozen-arm":
            spread = rng.uniform(-0.03, 0.05)
            lift = rng.uniform(-0.02, 0.1)
            hands = FixedHands(NOMINAL_LEFT + (0.0, spread, lift), NOMINAL_RIGHT + (0.0, -spread, lift))
        else:
            hands = FixedHands(CARRY_LEFT, CARRY_RIGHT)
        left, right = hands(0.0)
        q0 = _arms_at(kin, left, right)
        held = HeldObjects()
        if task == "carrying":
            kin.update(q0)
            poses = hand_poses(kin)
            held = held.attach_bimanual((poses["left_hand"], poses["right_hand"]), CARRY_BOX, mass=2.0)
        frozen = task != "adaptive-arm"
        d = loco.path[1] - loco.path[0]
        start = np.array([loco.path[0, 0], loco.path[0, 1], 1.0, np.arctan2(d[1], d[0])])
        duration = min(30.0, follower.length / follower.speed + 4.0)
        return Episode(task, level, seed, loco.scene, held, start, q0, duration,
                       lambda t, pose: locomotion_command(follower, hands, pose, t, frozen),
                       lambda: follower.done, "locomotion", lambda: follower.progress / follower.length)
    reach = generate_reach_scene(level, seed, held_object=(task == "reach-held"), kin=kin)
    start_targets = np.stack([REACH_START_LEFT, REACH_START_RIGHT])
    trajectory = ReachTrajectory(start_targets, reach.goals, delay=0.5, duration=float(rng.uniform(2.0, 3.0)))
    q0 = _arms_at(kin, REACH_START_LEFT, REACH_START_RIGHT)
    duration = trajectory.delay + trajectory.duration + 1.5
    return Episode(task, level, seed, reach.scene, reach.held, np.array([0.0, 0.0, 1.0, 0.0]), q0, duration,
                   lambda t, pose: reach_command(trajectory, t), lambda: False, "reach")
