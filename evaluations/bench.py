"""``recal bench ...``: speed measured by benchmarks, printed as JSON (never by timed tests)."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time

import numpy as np

from recal.digit import Command, DigitSimulator, HandIK
from recal.evaluations.commands import NOMINAL_LEFT, NOMINAL_RIGHT
from recal.evaluations.locomotion_scenes import generate_locomotion_scene


@contextlib.contextmanager
def busy_processes(k: int):
    """``k`` processes that spin on a core each while the block runs (``recal bench --busy``):
    the benchmark as it runs on a robot's shared computer. Yields their ``Popen`` handles;
    stopped (killed) on the way out."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise ValueError(f"busy: expected a count >= 0, got {k!r}")
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(k)]
    try:
        yield spinners
    finally:
        for p in spinners:
            p.kill()
            p.wait()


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
    from recal.evaluations.tasks import TASKS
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


def bench_reach_env(num_envs: int = 16, steps: int = 100, seed: int = 0) -> dict:
    """Environment steps per wall-clock second of the RL reach teacher's ``ReachEnv`` (one
    process, zero residual actions, episode resets included; the policy update left out): what
    bounds ``recal train reach-teacher``."""
    import torch

    from recal.evaluations.tasks import make_episode
    from recal.teachers.reach_env import ReachEnv

    torch.set_num_threads(1)
    env = ReachEnv(make_episode, num_envs, seed=seed)
    actions = torch.zeros(num_envs, env.num_actions)
    for _ in range(5):
        env.step(actions)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(actions)
    wall = time.perf_counter() - t0
    return {"env_steps_per_s": num_envs * steps / wall, "num_envs": num_envs, "obs_dim": env.num_obs,
            "num_actions": env.num_actions, "episodes_finished": len(env.finished)}


def bench_safety() -> dict:
    """The safety benchmark (``recal.safety.bench``) on the Digit collision set, plus the
    predictive base filter on Hard locomotion episodes (:func:`bench_mpc`)."""
    from recal.digit import ARM_JOINT_NAMES, DigitKinematics, load_pinocchio, standing_configuration
    from recal.safety.bench import run_benchmark

    kin = DigitKinematics()
    out = run_benchmark(robot=load_pinocchio(), arm_joint_names=list(ARM_JOINT_NAMES),
                        hand_frames=["left_hand", "right_hand"], height_joint=None, held_box_frame="left_hand",
                        q=kin.to_pinocchio(standing_configuration()))
    out.update(bench_mpc())
    return out


def bench_mpc(tasks: tuple[str, ...] = ("adaptive-arm", "frozen-arm", "carrying"), seed: int = 0) -> dict:
    """Time per call [ms] of ``PredictiveBaseFilter.filter`` (plan + one-step check, or the
    fallback) inside ``PredictiveLocomotionTeacher``, over one Hard episode of each locomotion
    task in the simulator (whole episodes: approach, clutter, free stretches).

    ``mpc_ms_p50/p99``: every call; ``mpc_planning_ms_p50/p99``: the calls that solved a QP
    (an obstacle in the way of the command); ``mpc_fallback_rate``: share of calls that fell
    back to the one-step filter (late or failed).

    ``mpc_backends``: the horizon QPs those episodes solved, recorded, then solved again by
    each backend (``recal.safety.predictive.HORIZON_QP_BACKENDS``) with the same warm starts:
    per backend ``mpc_ms_p50/p99`` per QP solve, ``iterations_p50/max``, ``max_violation`` of
    a row or bound, ``failures`` and ``max_command_difference`` of the first command step
    against DAQP's; ``mpc_default_backend``: the fastest whose answers violate no row by more
    than ``ROW_TOLERANCE`` (1e-6)."""
    from recal.safety.predictive.horizon_bench import compare_backends

    # timed without the recorder (copying every QP inside the timed calls would count as
    # planning time), then played again to record the QPs the backends are compared on
    total, planning, fallbacks, _ = _play_predictive(tasks, seed, record=False)
    recorder = _play_predictive(tasks, seed)[3]
    planning = planning or [float("nan")]
    out = {"mpc_ms_p50": float(np.percentile(total, 50)), "mpc_ms_p99": float(np.percentile(total, 99)),
           "mpc_planning_ms_p50": float(np.percentile(planning, 50)),
           "mpc_planning_ms_p99": float(np.percentile(planning, 99)),
           "mpc_fallback_rate": fallbacks / len(total), "mpc_calls": len(total)}
    if recorder.problems:
        comparison = compare_backends(recorder.config, recorder.problems, recorder.warm_starts)
        out.update(mpc_backends=comparison["backends"], mpc_default_backend=comparison["default"],
                   mpc_backend_problems=comparison["problems"])
    return out


def record_horizon_problems(tasks: tuple[str, ...] = ("adaptive-arm", "frozen-arm", "carrying"), seed: int = 0):
    """The horizon QPs (and warm starts) the predictive teacher solves over one Hard episode of
    each task: a :class:`~recal.safety.predictive.RecordingHorizonQP` whose ``problems``,
    ``warm_starts`` and ``config`` hold them (how tests/safety/data/horizon_qps.npz was made)."""
    return _play_predictive(tasks, seed)[3]


def _play_predictive(tasks: tuple[str, ...], seed: int, record: bool = True):
    """Play one Hard episode per task with the predictive teacher, its horizon QPs recorded
    when ``record``: (filter-call times [ms], those that planned or fell back, fallbacks, the
    recorder or None)."""
    from recal.digit import DigitKinematics
    from recal.evaluations.tasks import make_episode
    from recal.evaluations.runner import make_simulator, play
    from recal.safety.predictive import RecordingHorizonQP
    from recal.teachers.predictive import PredictiveLocomotionTeacher

    recorder: RecordingHorizonQP | None = None

    class RecordingTeacher(PredictiveLocomotionTeacher):
        """The teacher with every predictive filter it builds solving through ``recorder``."""

        def _build(self, held: np.ndarray) -> None:
            nonlocal recorder
            super()._build(held)
            if not record:
                return
            if recorder is None:
                recorder = RecordingHorizonQP(self.predictive.qp)
            recorder.inner = self.predictive.qp
            self.predictive.qp = recorder

    kin = DigitKinematics()
    total, planning, fallbacks = [], [], 0
    for task in tasks:
        episode = make_episode(task, "hard", seed, kin)
        sim = make_simulator(episode, "teacher-mpc", seed)
        teacher = RecordingTeacher(kin, frozen_arms=episode.spec.frozen_arms)
        for step in play(episode, sim, teacher):
            res = step.info.predictive_result
            total.append(res.total_ms)
            if res.iterations or res.fallback:
                planning.append(res.total_ms)
            fallbacks += res.fallback
    return total, planning, fallbacks, recorder


def bench_shield(tasks: tuple[str, ...] = ("adaptive-arm", "frozen-arm", "reach", "reach-held"), seed: int = 0) -> dict:
    """Time per step [ms] of ``ShieldedAdapter.shield`` (the ``*+shield`` methods' runtime
    fallback: memory, floor columns, base filter; on the reaches the arm filter too) in front
    of the blind command, over one Hard episode of each task in the simulator, on the sensors'
    1024-point cloud.

    ``shield_base_ms_p50/p99``: the locomotion tasks (base filter only);
    ``shield_arms_ms_p50/p99``: the reach tasks (both filters); ``shield_points_mean/max``:
    the cloud the filters saw (current + remembered + columns)."""
    from recal.digit import DigitKinematics
    from recal.evaluations.methods import make_adapter
    from recal.evaluations.tasks import make_episode
    from recal.evaluations.runner import make_simulator, play

    kin = DigitKinematics()
    times: dict[str, list[float]] = {"base": [], "arms": []}
    points = []
    for task in tasks:
        episode = make_episode(task, "hard", seed, kin)
        sim = make_simulator(episode, "blind+shield", seed)
        adapter = make_adapter("blind+shield", task, kin)
        for step in play(episode, sim, adapter):
            times["base" if episode.spec.kind == "locomotion" else "arms"].append(step.info.shield_ms)
            points.append(step.info.n_points)
    out = {}
    for kind, samples in times.items():
        if samples:
            out[f"shield_{kind}_ms_p50"] = float(np.percentile(samples, 50))
            out[f"shield_{kind}_ms_p99"] = float(np.percentile(samples, 99))
    out.update(shield_points_mean=float(np.mean(points)), shield_points_max=int(np.max(points)),
               shield_steps=len(points))
    return out


def bench_student(n_points: int = 1024, train_points: int = 256) -> dict:
    """``recal bench student``: batch-1 inference of each student (one thread, the deployed
    point count, one process) and distillation throughput (default-size student, batch 16
    lanes of 64-step chunks, all torch threads), with the full cloud and with ``train_points``
    points per step; then the shipped student in episodes (:func:`bench_shipped_student`).
    Top-level ``infer_ms_p50``: the shipped student on its deployment runtime (ONNX, one thread,
    Hard episodes); ``train_samples_per_s``: the RECAL student's (full cloud)."""
    import torch

    from recal.learning.bench import benchmark_inference, benchmark_training

    out: dict = {"n_points": n_points, "torch_threads_train": torch.get_num_threads()}
    for encoder in ("recal", "pointnet", "voxel"):
        for runtime, suffix in (("eager", ""), ("onnx", "_onnx")):  # the baselines on the deployment runtime too
            inf = benchmark_inference(encoder, n_points=n_points, runtime=runtime)
            out[f"{encoder}{suffix}_infer_ms_p50"], out[f"{encoder}{suffix}_infer_ms_p99"] = inf["p50_ms"], inf["p99_ms"]
    from recal.digit.cloud_memory import CloudMemoryConfig

    # a RECAL student with the cloud memory, on a walking view of a static scene
    mem = benchmark_inference("recal", n_points=n_points, memory=CloudMemoryConfig())
    out["recal_memory_infer_ms_p50"], out["recal_memory_infer_ms_p99"] = mem["p50_ms"], mem["p99_ms"]
    out["recal_memory_mean_remembered"] = mem["mean_remembered"]
    # the RECAL students as frozen TorchScript graphs, and the memory one in ONNX Runtime too
    for runtime, memory, key in (("torchscript", None, "recal_traced"), ("torchscript", CloudMemoryConfig(), "recal_memory_traced"),
                                 ("onnx", CloudMemoryConfig(), "recal_memory_onnx")):
        timed = benchmark_inference("recal", n_points=n_points, memory=memory, runtime=runtime)
        out[f"{key}_infer_ms_p50"], out[f"{key}_infer_ms_p99"] = timed["p50_ms"], timed["p99_ms"]
    # the RECAL student reading train_points of the cloud per step, as it was distilled
    # (StudentAdapter(points=...), a checkpoint's deploy_points)
    sub = benchmark_inference("recal", n_points=n_points, points=train_points)
    out[f"recal_{train_points}pts_infer_ms_p50"] = sub["p50_ms"]
    out[f"recal_{train_points}pts_infer_ms_p99"] = sub["p99_ms"]
    for encoder in ("recal", "pointnet", "voxel"):
        for pts in (None, train_points):
            tr = benchmark_training(encoder, n_points=n_points, train_points=pts)
            key = f"{encoder}_train_samples_per_s" + ("" if pts is None else f"_{pts}pts")
            out[key] = tr["train_samples_per_s"]
    out["train_samples_per_s"] = out["recal_train_samples_per_s"]
    out["peak_rss_mb"] = tr["peak_rss_mb"]
    out.update(bench_shipped_student())
    out["infer_ms_p50"] = out["shipped_onnx_infer_ms_p50"]
    return out


def bench_shipped_student(tasks: tuple[str, ...] = ("carrying", "reach-held"), seed: int = 0) -> dict:
    """Time per control step [ms] of the shipped RECAL student's ``adapt`` (its remembered
    cloud, features, network, clipping) while it drives one Hard episode of each of ``tasks`` in
    the simulator, on the cameras' clouds, by ``StudentAdapter`` runtime on one intra-op thread:
    eager (``recal eval``'s path), traced (TorchScript) and onnx (ONNX Runtime, the deployment
    path); and onnx on two threads (``shipped_onnx_2threads``: a deployment with a core to
    spare). One student per runtime plays both episodes (``play`` resets it), its first step,
    which builds the graph, left out. Hard carrying has 21 active queries and part of its cloud
    invalid; Hard held-box reach 29 and a full cloud. Also the valid points and active queries
    the network saw per step (means)."""
    import torch

    from recal.digit import DigitKinematics
    from recal.evaluations.tasks import make_episode
    from recal.evaluations.methods import student_checkpoint
    from recal.evaluations.runner import make_simulator, play
    from recal.learning import StudentAdapter

    kin = DigitKinematics()
    previous = torch.get_num_threads()
    out: dict = {}
    try:
        for runtime, threads, key in (("eager", 1, "shipped_eager"), ("torchscript", 1, "shipped_traced"),
                                      ("onnx", 1, "shipped_onnx"), ("onnx", 2, "shipped_onnx_2threads")):
            torch.set_num_threads(threads)
            timed = _TimedAdapter(StudentAdapter.load(str(student_checkpoint("recal")), kin=kin, runtime=runtime))
            valid, active = [], []
            for task in tasks:
                episode = make_episode(task, "hard", seed, kin)
                sim = make_simulator(episode, "recal", seed)
                for step in play(episode, sim, timed):
                    seen, info = step.observation, step.info
                    mask = seen.points_mask if info.points_mask is None else info.points_mask
                    valid.append(int(np.sum(mask)))
                    active.append(int(np.sum(seen.query_mask)))
            times = timed.times[1:]  # the first step builds the graph
            out[f"{key}_infer_ms_p50"] = _percentile_ms(times, 50)
            out[f"{key}_infer_ms_p99"] = _percentile_ms(times, 99)
        out.update(shipped_steps=len(valid), shipped_valid_points_mean=float(np.mean(valid)),
                   shipped_active_queries_mean=float(np.mean(active)))
    finally:
        torch.set_num_threads(previous)
    return out


class _TimedAdapter:
    """An adapter that records the wall time [s] of each ``adapt`` of the one it wraps."""

    def __init__(self, inner):
        self.inner = inner
        self.times: list[float] = []

    def reset(self, observation=None) -> None:
        self.inner.reset(observation)

    def adapt(self, observation, command, privileged=None):
        t0 = time.perf_counter()
        result = self.inner.adapt(observation, command, privileged)
        self.times.append(time.perf_counter() - t0)
        return result


def bench_backends(episodes: int = 6, seed: int = 0) -> dict:
    """Episodes per wall-clock second of ``recal eval`` (the analytic teacher, Easy reach: short
    episodes, so the backend's own cost shows; the teacher is its own reach reference, so no
    reference episode is played beside it) with the local backend at 1 and 2 workers and the Ray backend
    at 1 and 2, each from an empty results folder, Ray's start-up excluded (a local instance is
    started first); ``ray_overhead_ms_per_episode``: Ray at 1 worker against local at 1, per
    episode. None for Ray without the ray extra."""
    import tempfile
    from pathlib import Path

    from recal.evaluations.runner import run_eval

    def rate(backend: str, workers: int) -> float:
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            run_eval("teacher", "reach", "easy", episodes, seed, workers, Path(out), backend=backend)
            return episodes / (time.perf_counter() - t0)

    out: dict = {"episodes": episodes}
    rate("local", 1)  # warm up: imports, kernels
    for workers in (1, 2):
        out[f"local_{workers}_episodes_per_s"] = rate("local", workers)
    try:
        import ray
    except ImportError:
        ray = None
    if ray is None:
        out.update(ray_1_episodes_per_s=None, ray_2_episodes_per_s=None, ray_overhead_ms_per_episode=None)
        return out
    from recal.evaluations.backends import connect_ray

    started = not ray.is_initialized()
    connect_ray(2, None)
    try:
        rate("ray", 2)  # warm up the Ray workers (their imports)
        for workers in (1, 2):
            out[f"ray_{workers}_episodes_per_s"] = rate("ray", workers)
    finally:
        if started:
            ray.shutdown()
    out["ray_overhead_ms_per_episode"] = 1e3 * (1.0 / out["ray_1_episodes_per_s"] - 1.0 / out["local_1_episodes_per_s"])
    return out
