"""``recal demo``: one Hard locomotion scene, run blind, with the teacher, with the shipped
RECAL student and with the student behind the safety shield (when its checkpoint is there),
side by side."""

from __future__ import annotations

from pathlib import Path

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
              "the repository's evaluations/results/students/)")
    for method, r in report.items():
        dev = "-" if r["dev"] is None else f"{r['dev']:.3f} m/s"
        print(f"\n  {method:12s} success: {'yes' if r.get('success') else 'no '}   "
              f"collision-free: {'yes' if r['cf'] else 'no '}   Dev: {dev}   "
              f"min clearance: {max(0.0, r['min_distance']):.3f} m   time in contact: {r['time_in_contact_s']:.2f} s")
        if r["force_mean_by_region"]:
            for region, force in sorted(r["force_mean_by_region"].items()):
                print(f"    {region:12s} mean {force:7.1f} N   peak {r['force_peak_by_region'][region]:7.1f} N   "
                      f"{r['time_in_contact_s_by_region'][region]:5.2f} s in contact")
    print(f"\n  Watch it: recal demo --video DIR (blind and RECAL side by side), or recal render --task {first['task']} "
          f"--level {first['level']} --seed {first['seed']} --method recal+shield --out episode.mp4")


def write_demo_video(folder: Path, task: str = "adaptive-arm", level: str = "hard", seed: int = 0) -> Path:
    """The demo scene with the blind WBC and with RECAL (the shipped student behind the shield;
    the teacher where no student is installed) side by side: ``folder/demo.mp4``, or
    ``demo.gif`` where imageio-ffmpeg (``recal[render]``) is missing."""
    from .methods import checkpoint_path
    from .render import RenderConfig, render_side_by_side

    try:
        import imageio_ffmpeg  # noqa: F401
        out = Path(folder) / "demo.mp4"
    except ImportError:
        out = Path(folder) / "demo.gif"
    method = "recal+shield" if checkpoint_path("recal").is_file() else "teacher"
    # half-size frames: two of them side by side make one 640 px wide video
    config = RenderConfig(width=320, height=240, stride=2 if out.suffix == ".mp4" else 4)
    render_side_by_side(task, level, seed, ["blind", method], out, config)
    return out
