"""``recal demo``: one Hard locomotion scene, run blind, with the teacher, with the shipped
RECAL student and with the student behind the safety shield (when its checkpoint is there),
side by side."""

from __future__ import annotations

from recal.digit import DigitKinematics

from .runner import run_episode


def run_demo(task: str = "adaptive-arm", level: str = "hard", seed: int = 0) -> dict:
    """CF, Dev and contacts of the blind WBC, the teacher and the (shielded) RECAL student on one scene."""
    from .methods import checkpoint_path

    kin = DigitKinematics()
    methods = ["blind", "teacher"] + (["recal", "recal+shield"] if checkpoint_path("recal").is_file() else [])
    return {method: run_episode(task, level, seed, method, kin) for method in methods}


def print_demo(report: dict) -> None:
    first = next(iter(report.values()))
    print(f"RECAL demo: {first['task']} locomotion, {first['level']} scene (seed {first['seed']}), "
          "the servoed stand-in WBC with and without the collision-aware layer.")
    if "recal" in report:
        print("  (recal: the shipped student, distilled from the teachers and refined by DAgger rounds (its commands in "
              "learning/checkpoints/recal.json); recal+shield: the same "
              "student behind the base CBF filter on the perceived cloud. Measured over 50 episodes per cell in "
              "evaluations/results/students/)")
    for method, r in report.items():
        dev = "-" if r["dev"] is None else f"{r['dev']:.3f} m/s"
        print(f"\n  {method:12s} collision-free: {'yes' if r['cf'] else 'no '}   Dev: {dev}   "
              f"min clearance: {max(0.0, r['min_distance']):.3f} m   time in contact: {r['time_in_contact_s']:.2f} s")
        if r["force_mean_by_region"]:
            for region, force in sorted(r["force_mean_by_region"].items()):
                print(f"    {region:12s} mean {force:7.1f} N   peak {r['force_peak_by_region'][region]:7.1f} N   "
                      f"{r['time_in_contact_s_by_region'][region]:5.2f} s in contact")
