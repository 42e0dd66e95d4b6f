"""The five tasks as objects: what kind of motion, what the command source asks, what counts.

Locomotion (``adaptive-arm``, ``frozen-arm``, ``carrying``): a path follower steers the base
through a cluttered area; Dev is the planar velocity error; the record says how much of the
path was covered (``progress``). Reach (``reach``, ``reach-held``): the base is asked to stand
still while the hands go to goals in furniture; Dev is the hand-to-target distance; the record
says how far the base drifted (the targets are in the base frame, so the hand error alone would
not show a base that walked away).

A task makes its episodes (:meth:`Task.episode`, a deterministic function of level and seed)
and scores one step (:meth:`Task.deviation`); everything that differs between the kinds lives
here, so nothing else tests a task's name.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import numpy as np

from recal.digit import Command, DigitKinematics, HandIK, HeldObjects, Observation, Scene, standing_configuration
from recal.digit.queries import hand_poses
from recal.digit.wbc import RobotState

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
from .metrics import (REACH_GOAL_TOLERANCE, SAFE_CLEARANCE, final_hand_error, locomotion_deviation, locomotion_success,
                      reach_deviation, reach_success)
from .reach_scenes import generate_reach_scene
from .scene_families import FAMILIES, HELD_OUT, PATIENCE, SCENE_FAMILIES, BodyExtent, generate_family_scene

#: every level an episode can be played at: the generator's three and the scene families
PLAYABLE_LEVELS = LEVELS + SCENE_FAMILIES
#: Half-extents of the carried box [m]; its width (y) is set by the hands.
CARRY_BOX = (0.14, None, 0.12)
#: Query rows of the two hands (``recal.digit.QUERY_NAMES``): left, right.
HAND_QUERIES = [5, 8]


@dataclass
class Episode:
    """One episode: its scene, held objects, start state and upstream command. It is the
    control loop's ``CommandSource`` (``command(t, base_pose)``, ``done()``)."""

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
    spec: "Task"
    progress: Callable[[], float] = lambda: 1.0  # fraction of the reference path covered
    goals: np.ndarray | None = None  # reach: (2, 3) left, right hand goals in the base frame
    passable: bool = True  # locomotion: a collision-free track exists (the generator's check)
    operator_speed: float | None = None  # locomotion: the path follower's speed [m/s]


def level_index(level: str) -> int:
    """A level's or scene family's place in the seeds of its episodes' draws."""
    return LEVELS.index(level) if level in LEVELS else 10 + SCENE_FAMILIES.index(level)


def body_extent(kin: DigitKinematics, q: np.ndarray, held: HeldObjects) -> BodyExtent:
    """The floor-plane extent of the protected primitives (held boxes included) at ``q``."""
    from recal.digit.collision import protected_geometry

    geometry = protected_geometry(held, model_and_geometry=(kin.model, kin.geometry))
    geometry.update(kin.to_pinocchio(q), jacobians=False)
    lo, hi = geometry.extent()
    return BodyExtent(depth=float(hi[0] - lo[0]), width=float(hi[1] - lo[1]))


def arms_at_targets(kin: DigitKinematics, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The standing configuration with the arms where the IK puts the hands at the targets."""
    ik = HandIK(kin)
    for _ in range(5):
        u = ik.solve(np.stack([left, right]))
    q = standing_configuration()
    q[12:] = u
    return q


@dataclass(frozen=True)
class Task(ABC):
    """One task of the evaluation. ``index`` is its place in the seed of its episodes' draws
    (so adding a task never changes another's episodes)."""

    name: str
    index: int

    kind = ""  # "locomotion" or "reach"

    @property
    def safe_clearance(self) -> float:
        """Closer than this [m] to an obstacle, a step is "near contact" and has no Dev."""
        return SAFE_CLEARANCE[self.kind]

    def _rng(self, level: str, seed: int) -> np.random.Generator:
        return np.random.default_rng([seed, self.index, level_index(level), 5])

    def plays(self, level: str) -> bool:
        """Whether this task has episodes at ``level`` (a scene family is locomotion's)."""
        return level in LEVELS or self.kind == "locomotion"

    @abstractmethod
    def episode(self, level: str, seed: int, kin: DigitKinematics) -> Episode:
        """The episode of ``level`` and ``seed`` (deterministic)."""

    @abstractmethod
    def deviation(self, state: RobotState, observation, command: Command) -> float:
        """Dev of one step: ``state`` and ``observation`` after it, the upstream ``command``."""

    @abstractmethod
    def outcome(self, episode: Episode, final: Observation, base_drift: float) -> dict:
        """Record fields of the task beside CF and Dev, from the episode and its last
        observation: ``progress``, ``passable`` (locomotion), ``final_hand_error_m`` and
        ``base_drift_m`` (reach)."""

    @abstractmethod
    def success(self, record: dict, goal_tolerance: float | None = None) -> bool:
        """Whether the episode of ``record`` did its task (see :mod:`.metrics`)."""


@dataclass(frozen=True)
class LocomotionTask(Task):
    """Walk a reference path through clutter. ``hands``: "swaying" (adaptive-arm: the hand
    targets move, the collision layer may move the arms), "fixed" (frozen arms at a random
    pose) or "carrying" (frozen around a bimanual box)."""

    hands: str = "swaying"

    kind = "locomotion"

    @property
    def frozen_arms(self) -> bool:
        """Whether the upstream command keeps the arms where they are."""
        return self.hands != "swaying"

    def episode(self, level: str, seed: int, kin: DigitKinematics) -> Episode:
        rng = self._rng(level, seed)
        if level in LEVELS:
            loco, speed = generate_locomotion_scene(level, seed, self.name), (0.5, 0.8)
        else:
            loco = None  # the family's scene needs the arms' pose first (its gaps fit the body)
        speed_draw = rng.uniform(0.0, 1.0)  # kept in the levels' order of draws
        if self.hands == "swaying":
            hands = SwayingHands(amplitude=rng.uniform([0.03, 0.02, 0.03], [0.1, 0.08, 0.1]),
                                 frequency=float(rng.uniform(0.15, 0.4)), phase=float(rng.uniform(0, 2 * np.pi)))
        elif self.hands == "fixed":
            spread = rng.uniform(-0.03, 0.05)
            lift = rng.uniform(-0.02, 0.1)
            hands = FixedHands(NOMINAL_LEFT + (0.0, spread, lift), NOMINAL_RIGHT + (0.0, -spread, lift))
        else:
            hands = FixedHands(CARRY_LEFT, CARRY_RIGHT)
        left, right = hands(0.0)
        q0 = arms_at_targets(kin, left, right)
        held = HeldObjects()
        if self.hands == "carrying":
            kin.update(q0)
            poses = hand_poses(kin)
            held = held.attach_bimanual((poses["left_hand"], poses["right_hand"]), CARRY_BOX, mass=2.0)
        if loco is None:
            loco, speed = generate_family_scene(level, seed, self.name, body_extent(kin, q0, held))
        follower = PathFollower(loco.path, speed=float(speed[0] + (speed[1] - speed[0]) * speed_draw))
        frozen = self.frozen_arms
        d = loco.path[1] - loco.path[0]
        start = np.array([loco.path[0, 0], loco.path[0, 1], 1.0, np.arctan2(d[1], d[0])])
        duration = min(30.0, follower.length / follower.speed + 4.0 + PATIENCE.get(level, 0.0))
        return Episode(self.name, level, seed, loco.scene, held, start, q0, duration,
                       lambda t, pose: locomotion_command(follower, hands, pose, t, frozen),
                       lambda: follower.done, self, lambda: follower.progress / follower.length,
                       passable=loco.passable, operator_speed=follower.speed)

    def deviation(self, state: RobotState, observation, command) -> float:
        """|v - v_cmd| [m/s]: the measured planar base velocity, in the base frame, against the
        upstream command."""
        c, s = np.cos(state.base_pose[3]), np.sin(state.base_pose[3])
        vx, vy = state.base_vel[:2]
        return locomotion_deviation((c * vx + s * vy, -s * vx + c * vy), command.v)

    def outcome(self, episode: Episode, final: Observation, base_drift: float) -> dict:
        return {"progress": float(episode.progress()), "passable": bool(episode.passable), "base_drift_m": None}

    def success(self, record: dict, goal_tolerance: float | None = None) -> bool:
        return locomotion_success(record)


@dataclass(frozen=True)
class ReachTask(Task):
    """Stand still and reach goals in a cabinet or shelf; ``held_box``: a box in each hand."""

    held_box: bool = False

    kind = "reach"

    def episode(self, level: str, seed: int, kin: DigitKinematics) -> Episode:
        rng = self._rng(level, seed)
        reach = generate_reach_scene(level, seed, held_object=self.held_box, kin=kin)
        start_targets = np.stack([REACH_START_LEFT, REACH_START_RIGHT])
        trajectory = ReachTrajectory(start_targets, reach.goals, delay=0.5, duration=float(rng.uniform(2.0, 3.0)))
        q0 = arms_at_targets(kin, REACH_START_LEFT, REACH_START_RIGHT)
        duration = trajectory.delay + trajectory.duration + 1.5
        return Episode(self.name, level, seed, reach.scene, reach.held, np.array([0.0, 0.0, 1.0, 0.0]), q0, duration,
                       lambda t, pose: reach_command(trajectory, t), lambda: False, self,
                       goals=np.asarray(reach.goals, dtype=float))

    def deviation(self, state: RobotState, observation, command) -> float:
        """The mean hand-to-target distance [m] of both hands."""
        return reach_deviation(observation.queries[HAND_QUERIES], np.stack([command.hand_left, command.hand_right]))

    def outcome(self, episode: Episode, final: Observation, base_drift: float) -> dict:
        return {"progress": None, "base_drift_m": base_drift,
                "final_hand_error_m": final_hand_error(final.queries[HAND_QUERIES], episode.goals)}

    def success(self, record: dict, goal_tolerance: float | None = None) -> bool:
        return reach_success(record, REACH_GOAL_TOLERANCE if goal_tolerance is None else goal_tolerance)


#: Every task by name, in the order of the tables (and of their seeds' draws).
TASKS: dict[str, Task] = {t.name: t for t in (
    LocomotionTask("adaptive-arm", 0, hands="swaying"),
    LocomotionTask("frozen-arm", 1, hands="fixed"),
    LocomotionTask("carrying", 2, hands="carrying"),
    ReachTask("reach", 3),
    ReachTask("reach-held", 4, held_box=True),
)}
TASK_NAMES = tuple(TASKS)
LOCOMOTION_TASKS = tuple(n for n, t in TASKS.items() if t.kind == "locomotion")
REACH_TASKS = tuple(n for n, t in TASKS.items() if t.kind == "reach")


def get_task(name: str) -> Task:
    """The task called ``name``; a ValueError naming the field otherwise."""
    if name not in TASKS:
        raise ValueError(f"task: expected one of {TASK_NAMES}, got {name!r}")
    return TASKS[name]


def expand_levels(levels: str) -> list[str]:
    """A ``--levels`` value: a comma list of levels, scene families, ``all`` (the three levels),
    ``families`` (every scene family a recipe may train on) and ``held-out`` (the families none
    may), e.g. ``all,families``; a ValueError names the field otherwise."""
    groups = {"all": LEVELS, "families": FAMILIES, "held-out": HELD_OUT}
    out: list[str] = []
    for n in (n.strip() for n in levels.split(",")):
        if not n:
            continue
        if n not in PLAYABLE_LEVELS and n not in groups:
            raise ValueError(f"levels: unknown {n!r} (expected one of {', '.join(PLAYABLE_LEVELS)}, all, "
                             "families or held-out)")
        out += [m for m in groups.get(n, (n,)) if m not in out]
    return out


def plays(task: str, level: str) -> bool:
    """Whether ``task`` has episodes at ``level`` (a grid skips the cells it has none of)."""
    return get_task(task).plays(level)


def make_episode(task: str, level: str, seed: int, kin: DigitKinematics | None = None) -> Episode:
    """The episode of ``task`` at ``level`` (or a locomotion scene family,
    :mod:`.scene_families`) and scene ``seed``: a deterministic function of the three."""
    spec = get_task(task)
    if level not in PLAYABLE_LEVELS:
        raise ValueError(f"level: expected one of {PLAYABLE_LEVELS}, got {level!r}")
    if not spec.plays(level):
        raise ValueError(f"level: {level!r} is a locomotion scene family; {task} is a reach task")
    return spec.episode(level, seed, kin or DigitKinematics())
