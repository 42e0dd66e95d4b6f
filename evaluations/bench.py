"""``recal bench ...``: speed measured by benchmarks, printed as JSON (never by timed tests)."""

from __future__ import annotations

import time

import numpy as np

from recal.digit import Command, DigitSimulator, HandIK
from recal.evaluations.demo import NOMINAL_HANDS, demo_scene


def _percentile_ms(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples) * 1e3, q))


def bench_sim(control_steps: int = 2000, sense_calls: int = 500, seed: int = 0) -> dict:
    """Simulated 50 Hz control steps per wall-clock second (servo WBC + physics, one process,
    sensing excluded) in the demo scene, with and without the blind hand IK; and the time of
    one egocentric sensing call (both cameras, point cloud out)."""
    from recal.digit.sensors import SensorConfig
    from recal.digit.simulator import SimConfig

    sim = DigitSimulator(demo_scene(), config=SimConfig(sensors=SensorConfig()), seed=seed)
    ik = HandIK(sim.kin)
    command = Command((0.5, 0.0), 0.2, 1.0, NOMINAL_HANDS["right"], NOMINAL_HANDS["left"])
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
