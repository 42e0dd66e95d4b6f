"""Benchmarks and measurements of the Digit simulators and sensing (``recal bench``, tests).

Kept out of the library modules: they time or measure the pieces, the pieces do not need them.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from .legged import STANDING_ARMS, standing_command
from .legged_sim import LeggedSimulator, query_mismatch
from .queries import BODY_KEYPOINTS
from .sensors import EgocentricSensors, SensorConfig


# ---------------------------------------------------------------------- sensing


def _sensing_room() -> str:
    """A small room: floor, a pelvis at 1 m with torso and arm geoms, a wall, boxes and a shelf."""
    boxes = [
        ("wall", (3.0, 0.0, 1.0), (0.05, 2.0, 1.0)),
        ("crate", (1.2, 0.4, 0.25), (0.25, 0.25, 0.25)),
        ("pillar", (1.6, -0.6, 0.9), (0.1, 0.1, 0.9)),
        ("table", (0.9, -0.2, 0.72), (0.3, 0.5, 0.02)),
        ("shelf_board", (1.0, 0.9, 1.2), (0.2, 0.4, 0.015)),
        ("low_step", (0.7, 0.0, 0.05), (0.1, 0.6, 0.05)),
    ]
    obstacles = "\n".join(
        f'    <geom name="{n}" type="box" group="0" pos="{p[0]} {p[1]} {p[2]}" size="{s[0]} {s[1]} {s[2]}"/>'
        for n, p, s in boxes
    )
    return f"""<mujoco model="sensor_benchmark">
  <worldbody>
    <geom name="floor" type="plane" group="2" size="10 10 0.1"/>
{obstacles}
    <body name="base" pos="0 0 1.0">
      <joint name="base_free" type="free"/>
      <geom name="torso" type="box" group="1" pos="0.008 0 0.21" size="0.0975 0.087 0.245"/>
      <geom name="left_arm" type="capsule" group="1" fromto="0.05 0.2 0.35 0.35 0.15 0.15" size="0.04"/>
      <geom name="right_arm" type="capsule" group="1" fromto="0.05 -0.2 0.35 0.35 -0.15 0.15" size="0.04"/>
      <geom name="left_thigh" type="capsule" group="1" fromto="0.05 0.1 -0.05 0.15 0.1 -0.5" size="0.06"/>
      <geom name="right_thigh" type="capsule" group="1" fromto="0.05 -0.1 -0.05 0.15 -0.1 -0.5" size="0.06"/>
      <geom name="held_box" type="box" group="3" pos="0.45 0 0.15" size="0.1 0.15 0.1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


def benchmark_sensing(n_calls: int = 500, config: SensorConfig | None = None, seed: int = 0) -> dict[str, float]:
    """Time :meth:`EgocentricSensors.sense` (all cameras, cloud out) on a small room scene.

    Single-threaded (``mj_multiRay`` and the numpy work both run on the calling core).
    Returns ``sense_ms_p50`` and ``sense_ms_p99`` [ms] plus the ray count and mean hit count.
    """
    if not isinstance(n_calls, int) or n_calls < 1:
        raise ValueError(f"n_calls must be an integer >= 1, got {n_calls!r}")
    model = mujoco.MjModel.from_xml_string(_sensing_room())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    sensors = EgocentricSensors(model, config)
    rng = np.random.default_rng(seed)
    for _ in range(min(20, n_calls)):  # warm caches and allocator
        sensors.sense(data, rng)
    times = np.empty(n_calls)
    n_valid = np.empty(n_calls)
    for i in range(n_calls):
        t0 = time.perf_counter()
        cloud = sensors.sense(data, rng)
        times[i] = time.perf_counter() - t0
        n_valid[i] = cloud.n_valid
    times_ms = 1e3 * times
    return {
        "sense_ms_p50": float(np.percentile(times_ms, 50)),
        "sense_ms_p99": float(np.percentile(times_ms, 99)),
        "n_rays": float(sensors.n_rays),
        "n_valid_mean": float(n_valid.mean()),
    }


# ---------------------------------------------------------------------- the legged simulator

#: Arm poses (``WBCCommand.u`` order: left roll, pitch, yaw, elbow, then right) for tracking runs.
ARM_POSES: dict[str, np.ndarray] = {
    "standing": STANDING_ARMS.copy(),
    # forearms folded up to the chest: hands at about (0.24, +-0.22, 0.25) m in the base frame
    "tucked": np.array([-0.10, 0.90, 0.0, -1.00, 0.10, -0.90, 0.0, 1.00]),
    # forearms forward at pelvis height, hands (0.37, +-0.13, -0.19) m: a carried box's pose
    "box_carry": np.array([0.20, 0.30, 0.0, 0.90, -0.20, -0.30, 0.0, -0.90]),
    # arms stretched forward at chest height, hands (0.57, +-0.23, 0.21) m
    "far_reach": np.array([-0.10, 0.0, 0.0, 0.30, 0.10, 0.0, 0.0, -0.30]),
    # arms raised overhead, hands (0.43, +-0.10, 0.83) m
    "high_reach": np.array([-0.10, -1.00, 0.0, 0.20, 0.10, 1.00, 0.0, -0.20]),
}


def measure_tracking(v=(0.5, 0.0), omega: float = 0.0, arm_pose: str | np.ndarray = "standing", duration: float = 30.0,
                     warmup: float = 3.0, assets=None, sim: LeggedSimulator | None = None, seed: int = 0) -> dict:
    """Walk in free space under a constant command and measure the tracking.

    Means over ``[warmup, duration]`` [s]: ``forward`` and ``lateral`` speed in the base frame
    [m/s], ``turn_rate`` [rad/s]; over the whole run: ``fell``, ``fall_time`` [s] (or None),
    ``min_height`` [m], ``max_tilt`` [rad], ``unintended_contacts`` (control steps with any),
    and the query-point mismatch ``mismatch_max`` / ``mismatch_mean`` [m] (over steps and
    body keypoints).
    """
    sim = sim or LeggedSimulator(assets=assets, seed=seed)
    sim.reset(seed=seed)
    arms = ARM_POSES[arm_pose] if isinstance(arm_pose, str) else np.asarray(arm_pose, dtype=float)
    command = standing_command(v, omega, arms)
    n = int(round(duration / sim.config.control_dt))
    n0 = int(round(warmup / sim.config.control_dt))
    vel, turn, heights, tilts, mism = [], [], [], [], []
    fall_time, unintended = None, 0
    for k in range(n):
        res = sim.step(command)
        s = sim.state()
        c, sn = np.cos(s.base_pose[3]), np.sin(s.base_pose[3])
        if k >= n0:
            vel.append((c * s.base_vel[0] + sn * s.base_vel[1], -sn * s.base_vel[0] + c * s.base_vel[1]))
            turn.append(s.base_vel[3])
        heights.append(s.base_pose[2])
        tilts.append(sim.tilt())
        unintended += bool(res.collisions)
        if k % 5 == 0:
            mism.append(query_mismatch(sim)[: len(BODY_KEYPOINTS)])
        if res.fallen and fall_time is None:
            fall_time = sim.time
            break
    vel = np.array(vel) if vel else np.zeros((1, 2))
    mism = np.array(mism)
    return {
        "forward": float(vel[:, 0].mean()), "lateral": float(vel[:, 1].mean()),
        "turn_rate": float(np.mean(turn)) if turn else 0.0,
        "fell": fall_time is not None, "fall_time": fall_time,
        "min_height": float(np.min(heights)), "max_tilt": float(np.max(tilts)),
        "unintended_contacts": int(unintended),
        "mismatch_max": float(mism.max()), "mismatch_mean": float(mism.mean()),
    }


def leg_motion(sim, command, steps: int = 200, stop_steps: int = 0, arms: np.ndarray | None = None) -> dict:
    """How far a WBC moves the legs relative to the pelvis, per control period: walk ``steps``
    periods under ``command`` (v_x, v_y, omega) from rest, then ``stop_steps`` under a zero
    command, and for each period record the executed base velocity at its start and the
    largest motion of any leg primitive's core vertex in the base frame (legs as in
    :func:`recal.digit.gait.leg_primitives`). The servo WBC's gait bound is checked against
    it (tests/digit/test_gait.py); on the legged policy it gave the measured figures of
    docs/experiments.md (fifth section).

    Returns ``legs`` (L,) the leg primitives' indices, ``velocity`` (T, 3), per period and leg
    primitive ``horizontal``, ``vertical``, ``x``, ``y`` (T, L) [m] (its core vertices' largest
    motion horizontally, vertically, along the base x and y), and ``envelope`` (3,) [m], the
    legs' largest offset from where they stood at the start (x, y, z).
    """
    from .collision import protected_geometry
    from .gait import leg_primitives
    from .kinematics import DigitKinematics
    from .types import WBCCommand

    kin, geometry = DigitKinematics(), protected_geometry()
    legs = np.flatnonzero(leg_primitives(geometry)[0])
    obs, result = sim.observation(), sim.contacts()
    arm_targets = obs.joint_pos[12:].copy() if arms is None else np.asarray(arms, float)

    mask = geometry.vertex_mask[legs]  # (L, 8)

    def leg_vertices(q):
        geometry.update(kin.to_pinocchio(q), jacobians=False)
        return geometry.vertices[legs].copy()  # (L, 8, 3)

    start = before = leg_vertices(obs.joint_pos)
    out = {k: [] for k in ("velocity", "horizontal", "vertical", "x", "y")}
    envelope = np.zeros(3)
    for k in range(steps + stop_steps):
        c = command if k < steps else (0.0, 0.0, 0.0)
        out["velocity"].append(sim.privileged(result).base_velocity_in_base())
        result = sim.step(WBCCommand(np.array(c[:2], float), float(c[2]), 1.0, arm_targets))
        after = leg_vertices(sim.observation().joint_pos)
        moved = np.where(mask[..., None], after - before, 0.0)
        out["horizontal"].append(np.hypot(moved[..., 0], moved[..., 1]).max(axis=1))
        out["vertical"].append(np.abs(moved[..., 2]).max(axis=1))
        out["x"].append(np.abs(moved[..., 0]).max(axis=1))
        out["y"].append(np.abs(moved[..., 1]).max(axis=1))
        offset = np.where(mask[..., None], after - start, 0.0)
        envelope = np.maximum(envelope, np.abs(offset).max(axis=(0, 1)))
        before = after
    summary = {k: np.asarray(v) for k, v in out.items()}
    summary["legs"], summary["envelope"] = legs, envelope
    return summary


def bench_legged(n_steps: int = 250, assets=None, seed: int = 0) -> dict:
    """Time the legged control step (WBC inference + 40 physics substeps with the actuation model).

    Walks at 0.5 m/s in free space. Returns ``control_steps_per_s``, ``step_ms`` (mean),
    ``policy_ms`` and ``physics_ms`` (mean per control step) and ``real_time_factor``.
    """
    if not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    sim = LeggedSimulator(assets=assets, seed=seed)
    command = standing_command((0.5, 0.0))
    for _ in range(10):
        sim.step(command)
    t_policy = t_physics = 0.0
    for _ in range(n_steps):
        t0 = time.perf_counter()
        action = sim.wbc.act(sim.state(), command)
        t1 = time.perf_counter()
        sim.apply(action)
        sim.advance()
        sim.contacts()
        t2 = time.perf_counter()
        t_policy += t1 - t0
        t_physics += t2 - t1
    step = (t_policy + t_physics) / n_steps
    return {
        "control_steps_per_s": 1.0 / step, "step_ms": 1e3 * step, "policy_ms": 1e3 * t_policy / n_steps,
        "physics_ms": 1e3 * t_physics / n_steps, "real_time_factor": sim.config.control_dt / step,
    }
