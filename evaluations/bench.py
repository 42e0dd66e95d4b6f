"""``recal bench ...``: speed measured by benchmarks, printed as JSON (never by timed tests)."""

from __future__ import annotations

import time

import numpy as np

from recal.digit import Command, DigitSimulator, HandIK
from recal.evaluations.commands import NOMINAL_LEFT, NOMINAL_RIGHT
from recal.evaluations.locomotion_scenes import generate_locomotion_scene


def _percentile_ms(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples) * 1e3, q))


def bench_sim(control_steps: int = 2000, sense_calls: int = 500, seed: int = 0) -> dict:
    """Simulated 50 Hz control steps per wall-clock second (servo WBC + physics, one process,
    sensing excluded) in a Medium locomotion scene, with and without the blind hand IK; and the
    time of one egocentric sensing call (both cameras, point cloud out)."""
    from recal.digit.sensors import SensorConfig
    from recal.digit.simulator import SimConfig

    sim = DigitSimulator(generate_locomotion_scene("medium", seed).scene, config=SimConfig(sensors=SensorConfig()), seed=seed)
    ik = HandIK(sim.kin)
    command = Command((0.5, 0.0), 0.2, 1.0, NOMINAL_RIGHT, NOMINAL_LEFT)
    wbc_command = ik(command)
    for _ in range(50):  # warm up (gait tables, caches)
        sim.step(wbc_command)
    sim.reset()
    t0 = time.perf_counter()
    for _ in range(control_steps):
        sim.step(wbc_command)
    t_wbc = time.perf_counter() - t0
    sim.reset()
    t0 = time.perf_counter()
    for k in range(control_steps):
        sim.step(ik(command))
    t_ik = time.perf_counter() - t0
    sim.reset()
    sense = []
    for k in range(sense_calls):
        if k % 10 == 0:
            sim.step(wbc_command)
        t0 = time.perf_counter()
        sim.sensors.sense(sim.data, sim.rng)
        sense.append(time.perf_counter() - t0)
    return {
        "control_steps_per_s": control_steps / t_wbc,
        "control_steps_per_s_with_ik": control_steps / t_ik,
        "physics_steps_per_control_step": sim.n_substeps,
        "sense_ms_p50": _percentile_ms(sense, 50),
        "sense_ms_p99": _percentile_ms(sense, 99),
        "points_per_cloud": int(sim.config.sensors.n_points),
    }


def bench_eval(episodes: int = 3, seed: int = 0) -> dict:
    """Episodes and control steps per wall-clock second of the runner (one process), for the
    blind and the teacher methods, over one episode of every task at the Hard level."""
    from recal.digit import DigitKinematics
    from recal.evaluations.episodes import TASKS
    from recal.evaluations.runner import run_episode

    kin = DigitKinematics()
    out = {}
    total_wall, total_episodes = 0.0, 0
    for method in ("blind", "teacher"):
        steps, wall, n = 0, 0.0, 0
        for task in TASKS:
            for k in range(episodes):
                t0 = time.perf_counter()
                r = run_episode(task, "hard", seed * 10000 + k, method, kin)
                wall += time.perf_counter() - t0
                steps += r["steps"]
                n += 1
        out[f"{method}_episodes_per_s"] = n / wall
        out[f"{method}_control_steps_per_s"] = steps / wall
        total_wall += wall
        total_episodes += n
    out["episodes_per_s"] = total_episodes / total_wall
    return out


def bench_safety() -> dict:
    """The safety benchmark (``recal.safety.bench``) on the Digit collision set."""
    from recal.digit import ARM_JOINT_NAMES, DigitKinematics, load_pinocchio, standing_configuration
    from recal.safety.bench import run_benchmark

    kin = DigitKinematics()
    return run_benchmark(robot=load_pinocchio(), arm_joint_names=list(ARM_JOINT_NAMES),
                         hand_frames=["left_hand", "right_hand"], height_joint=None, held_box_frame="left_hand",
                         q=kin.to_pinocchio(standing_configuration()))
