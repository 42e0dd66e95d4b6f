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


def stalled(record: dict) -> bool:
    """Whether a locomotion episode record ended with progress below ``STALL_PROGRESS`` (False
    for reach episodes, which have no path)."""
    progress = record.get("progress")
    return progress is not None and progress < STALL_PROGRESS
