"""``recal demo``: the blind WBC walks a small cluttered scene and reports what it hit."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from recal.digit import Command, DigitSimulator, HandIK, Scene


def demo_scene() -> Scene:
    """A short corridor with a pillar, a box at hip height and a bar at chest height in the way."""
    scene = Scene()
    scene.add_wall("left_wall", (0.5, 0.9), (6.0, 0.9), height=1.6, thickness=0.1)
    scene.add_wall("right_wall", (0.5, -0.9), (6.0, -0.9), height=1.6, thickness=0.1)
    scene.add_cylinder("pillar", 0.12, 0.9, (2.0, 0.35, 0.9))
    scene.add_box("crate", (0.25, 0.2, 0.45), (3.3, -0.45, 0.45))
    scene.add_box("shelf_edge", (0.15, 0.2, 0.03), (4.6, 0.3, 1.25))
    return scene


NOMINAL_HANDS = {"left": (0.25, 0.28, 0.05), "right": (0.25, -0.28, 0.05)}


def run_demo(seconds: float = 10.0, speed: float = 0.6, seed: int = 0) -> dict:
    """Walk straight down the corridor at ``speed`` [m/s], tracking the command blindly."""
    sim = DigitSimulator(demo_scene(), seed=seed)
    ik = HandIK(sim.kin)
    command = Command((speed, 0.0), 0.0, 1.0, NOMINAL_HANDS["right"], NOMINAL_HANDS["left"])
    steps = int(round(seconds / sim.config.control_dt))
    force_by_region: dict[str, float] = defaultdict(float)
    steps_in_contact: dict[str, int] = defaultdict(int)
    obstacles_hit: set[str] = set()
    start = sim.state().base_pose[:2].copy()
    for _ in range(steps):
        result = sim.step(ik(command))
        for region in {c.region for c in result.collisions}:
            steps_in_contact[region] += 1
        for c in result.collisions:
            force_by_region[c.region] = max(force_by_region[c.region], c.force)
            obstacles_hit.add(c.obstacle)
    end = sim.state().base_pose[:2]
    return {
        "seconds": seconds,
        "commanded_distance_m": speed * seconds,
        "distance_m": float(np.linalg.norm(end - start)),
        "obstacles_hit": sorted(obstacles_hit),
        "peak_force_n_by_region": {k: round(v, 1) for k, v in sorted(force_by_region.items())},
        "time_in_contact_s_by_region": {k: round(v * sim.config.control_dt, 2) for k, v in sorted(steps_in_contact.items())},
    }


def print_demo(report: dict) -> None:
    print("RECAL demo: the blind WBC (servoed stand-in) walks a cluttered corridor at a constant command.")
    print(f"  commanded {report['commanded_distance_m']:.2f} m in {report['seconds']:.0f} s, travelled {report['distance_m']:.2f} m")
    if not report["obstacles_hit"]:
        print("  no collisions")
        return
    print(f"  obstacles hit: {', '.join(report['obstacles_hit'])}")
    print("  contacts by body region (peak force, time in contact):")
    for region, force in report["peak_force_n_by_region"].items():
        print(f"    {region:12s} {force:8.1f} N  {report['time_in_contact_s_by_region'][region]:6.2f} s")
