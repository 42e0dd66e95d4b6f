"""``recal demo``: one Hard locomotion scene, run blind and with the teacher, side by side."""

from __future__ import annotations

from recal.digit import DigitKinematics

from .runner import run_episode


def run_demo(task: str = "adaptive-arm", level: str = "hard", seed: int = 0) -> dict:
    """CF, Dev and contacts of the blind WBC and of the teacher on the same scene."""
    kin = DigitKinematics()
    return {method: run_episode(task, level, seed, method, kin) for method in ("blind", "teacher")}


def print_demo(report: dict) -> None:
    first = next(iter(report.values()))
    print(f"RECAL demo: {first['task']} locomotion, {first['level']} scene (seed {first['seed']}), "
          "the servoed stand-in WBC with and without the collision-aware layer.")
    for method, r in report.items():
        dev = "-" if r["dev"] is None else f"{r['dev']:.3f} m/s"
        print(f"\n  {method:8s} collision-free: {'yes' if r['cf'] else 'no '}   Dev: {dev}   "
              f"min clearance: {r['min_distance'] + 0.0:.3f} m   time in contact: {r['time_in_contact_s']:.2f} s")
        if r["force_mean_by_region"]:
            for region, force in sorted(r["force_mean_by_region"].items()):
                print(f"    {region:12s} mean {force:7.1f} N   peak {r['force_peak_by_region'][region]:7.1f} N   "
                      f"{r['time_in_contact_s_by_region'][region]:5.2f} s in contact")
