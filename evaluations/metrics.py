"""Episode metrics: collision-free success (CF), tracking deviation (Dev), contact forces.

Definitions (also in the README):

- **CF** (collision-free success): 1 if the episode had no unintended contact from start to
  end, else 0. Unintended = any MuJoCo contact between a robot part or held object and the
  environment, except the feet on the floor (intended).
- **Dev** (tracking deviation), averaged over *safe* control steps only: no contact at that
  step and the smallest robot/held-object to obstacle distance above ``SAFE_CLEARANCE``
  (5 cm in locomotion; 2 cm in reach, where the task itself brings the arm within
  centimetres of the shelf boards).
  Locomotion: the planar base velocity error |v - v_cmd| [m/s] between the measured base
  velocity and the upstream command, in the base frame. Reach: the mean hand-to-target
  distance [m] over both hands, to the upstream targets. None if no step was safe.
- **Progress** (locomotion): the fraction of the reference path covered when the episode
  ends (1.0 = reached the end); a filter that stalls in front of an obstacle scores low.
- **Success** (the task done, not only no contact): locomotion - collision-free and the path
  completed (progress at least ``STALL_PROGRESS``), or, in a scene where nothing can pass
  (``passable`` False: no collision-free track exists for the body at its start pose),
  stopped short without contact (a *correct stop*) or, arms tucked in, through without
  contact after all; a stall on a passable path is a failure. Reach - collision-free and every
  hand within the goal tolerance of its goal at the end (``final_hand_error_m``: the larger
  of the two hands' distances to their goals). The tolerance is ``REACH_GOAL_TOLERANCE``
  (5 cm), or, where the goal is tight (the analytic reach teacher, keeping its clearance,
  ends farther than that), the teacher's own final error plus ``REACH_TEACHER_SLACK``: what
  can be reached with the clearance kept. ``goal_tolerance_m`` in the record says which.
- **Contact force by region**: the summed contact force [N] of each body region, averaged over
  the steps in which that region touches something; also its peak and the time in contact.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from recal.digit.sim_base import REGIONS, StepResult

SAFE_CLEARANCE = {"locomotion": 0.05, "reach": 0.02}  # [m]: closer is "near contact"
#: a locomotion episode that ends short of this fraction of its reference path stopped making
#: progress (stalled in front of an obstacle, or boxed in): finished runs end above 0.98
STALL_PROGRESS = 0.95
#: [m]: a reaching hand this close to its goal at the end has reached it
REACH_GOAL_TOLERANCE = 0.05
#: [m]: where the teacher ends farther than the tolerance (a goal it cannot reach with its
#: clearance kept), a method may end this much farther than the teacher
REACH_TEACHER_SLACK = 0.01
#: Regions of the paper's force figure (hands count with arms, feet with legs).
FORCE_REGIONS = {"torso": "torso", "hips": "hips", "arms": "arms", "hands": "arms", "legs": "legs",
                 "feet": "legs", "held_object": "held_object"}


@dataclass
class EpisodeMetrics:
    """Accumulates one episode's metrics step by step."""

    control_dt: float
    safe_clearance: float = SAFE_CLEARANCE["locomotion"]
    collided: bool = False
    steps: int = 0
    dev_sum: float = 0.0
    dev_steps: int = 0
    min_distance: float = np.inf
    contact_steps: int = 0
    force_sum: dict = field(default_factory=lambda: defaultdict(float))
    force_peak: dict = field(default_factory=lambda: defaultdict(float))
    region_steps: dict = field(default_factory=lambda: defaultdict(int))

    def add(self, result: StepResult, min_distance: float, deviation: float) -> None:
        self.steps += 1
        self.min_distance = min(self.min_distance, min_distance)
        if result.collisions:
            self.collided = True
            self.contact_steps += 1
            per_region: dict[str, float] = defaultdict(float)
            for c in result.collisions:
                per_region[FORCE_REGIONS[c.region]] += c.force
            for region, force in per_region.items():
                self.force_sum[region] += force
                self.force_peak[region] = max(self.force_peak[region], force)
                self.region_steps[region] += 1
        elif min_distance > self.safe_clearance:
            self.dev_sum += deviation
            self.dev_steps += 1

    def record(self) -> dict:
        return {
            "cf": int(not self.collided),
            "dev": self.dev_sum / self.dev_steps if self.dev_steps else None,
            "safe_fraction": self.dev_steps / max(self.steps, 1),
            "min_distance": float(self.min_distance),
            "time_in_contact_s": self.contact_steps * self.control_dt,
            "force_mean_by_region": {r: self.force_sum[r] / self.region_steps[r] for r in self.force_sum},
            "force_peak_by_region": dict(self.force_peak),
            "time_in_contact_s_by_region": {r: n * self.control_dt for r, n in self.region_steps.items()},
            "steps": self.steps,
        }


def locomotion_deviation(v_base: np.ndarray, v_command: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(v_base) - np.asarray(v_command)))


def reach_deviation(hands: np.ndarray, targets: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(np.asarray(hands) - np.asarray(targets), axis=1)))


assert set(FORCE_REGIONS) == set(REGIONS)


def final_hand_error(hands: np.ndarray, goals: np.ndarray) -> float:
    """The larger distance [m] of the two hands (2, 3) to their goals (2, 3) (base frame)."""
    return float(np.max(np.linalg.norm(np.asarray(hands) - np.asarray(goals), axis=1)))


def goal_tolerance(teacher_final_error: float | None) -> float:
    """The reach goal tolerance [m] of an episode whose analytic teacher ended
    ``teacher_final_error`` [m] from the goal (None: unknown, the plain tolerance)."""
    if teacher_final_error is None:
        return REACH_GOAL_TOLERANCE
    return max(REACH_GOAL_TOLERANCE, float(teacher_final_error) + REACH_TEACHER_SLACK)


def reach_success(record: dict, tolerance: float = REACH_GOAL_TOLERANCE) -> bool:
    """Collision-free and every hand within ``tolerance`` [m] of its goal at the end."""
    return bool(record["cf"]) and record["final_hand_error_m"] <= tolerance


def correct_stop(record: dict) -> bool:
    """A locomotion episode in a scene nothing can pass that stopped short without contact."""
    return not record.get("passable", True) and bool(record["cf"]) and stalled(record)


def locomotion_success(record: dict) -> bool:
    """Collision-free and the path completed, or, in front of an impassable scene, a correct
    stop (or the path completed without contact after all: the label judges the body at its
    start pose, and arms that tuck in can make a gap passable)."""
    return bool(record["cf"]) and (not record.get("passable", True) or not stalled(record))


def recorded_success(record: dict) -> int | None:
    """A record's success: as recorded, or, for a locomotion record written before success
    was (it has CF and progress, and every generated scene is passable), derived from those;
    None for an older reach record (its final hand error was not recorded)."""
    if record.get("success") is not None:
        return int(record["success"])
    if record.get("progress") is not None:
        return int(locomotion_success(record))
    return None


#: Control steps at the end of an episode that say whether it ended blocked (1 s at 50 Hz).
BLOCKED_WINDOW = 50


def blocked_outcome(blocked_by: list[str | None], record: dict) -> dict:
    """``blocked_steps``: the steps whose adapter reported the command blocked (its base filter
    held the commanded motion back with a barrier row binding); ``blocked``: a stalled episode
    whose adapter said so on at least half of its last ``BLOCKED_WINDOW`` steps (it stopped
    because it could not go on, and said why, rather than slowly); ``blocked_by``: the obstacle
    it named most often there."""
    tail = [b.partition("[")[0] for b in blocked_by[-BLOCKED_WINDOW:] if b is not None]  # cloud[i]: the cloud
    is_blocked = stalled(record) and 2 * len(tail) >= min(BLOCKED_WINDOW, len(blocked_by))
    return {"blocked_steps": sum(b is not None for b in blocked_by), "blocked": bool(is_blocked),
            "blocked_by": max(set(tail), key=tail.count) if is_blocked else None}


def stalled(record: dict) -> bool:
    """Whether a locomotion episode record ended with progress below ``STALL_PROGRESS`` (False
    for reach episodes, which have no path)."""
    progress = record.get("progress")
    return progress is not None and progress < STALL_PROGRESS
