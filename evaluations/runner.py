"""The episode runner and ``recal eval``: methods x tasks x levels x episodes, across processes.

Each episode runs through the one control loop (``recal.digit.run_control_loop``: observation
-> upstream command -> adapter -> blind WBC -> physics), then its task's metrics. Results are appended to ``results.jsonl`` as episodes finish (so an interrupted run
resumes where it stopped), then written as ``results.json`` and ``table.md``.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from tqdm import tqdm

from recal.digit import (CollisionAwareWBC, CommandAdapter, ControlStep, DigitKinematics, DigitSimulator, SimConfig,
                         run_control_loop)
from recal.digit.collision import WorldObstacles, protected_geometry
from recal.digit.threads import use_threads
from recal.safety.coal_state import forget_first_box_query
from recal.safety.distances import compute_distances

from .backends import Backend
from .methods import (METHOD_NAMES, EvalConfig, applies, check_available, check_wbc, is_student, make_adapter,
                      parse_method, sensors_for, student_provenance)
from .metrics import EpisodeMetrics, blocked_outcome, correct_stop, goal_tolerance
from .results_file import ResultsFile
from .tasks import TASK_NAMES, Episode, expand_levels, make_episode, plays

MONITOR_RANGE = 0.3  # distances beyond this are reported as this [m]


class ClearanceMonitor:
    """Smallest distance from the robot (and held objects) to the scene's obstacles."""

    def __init__(self, sim: DigitSimulator):
        self.sim = sim
        self.geometry = protected_geometry(sim.held, model_and_geometry=(sim.kin.model, sim.kin.geometry))
        self.world = WorldObstacles(sim.scene.obstacles)

    def __call__(self) -> float:
        if not self.world.source:
            return MONITOR_RANGE
        obstacles = self.world.in_base(self.sim.state().base_pose)
        self.geometry.update(self.sim.kin.to_pinocchio(self.sim.joint_positions()), jacobians=False)
        pairs = compute_distances(self.geometry, obstacles, None, MONITOR_RANGE)
        return float(min(MONITOR_RANGE, pairs.distance.min())) if len(pairs) else MONITOR_RANGE


def make_simulator(episode: Episode, method: str, seed: int, config: EvalConfig = EvalConfig(), sensors=None):
    """The simulator for an episode: the servoed stand-in (``config.wbc`` "servo") or the
    learned legged WBC on the full Digit model ("legged", assets from ``config.legged_assets``).
    Depth sensing only for methods that read the cloud (students, the shield): about 1 ms per
    step, with the cameras of ``methods.sensors_for`` (a student's own; ``config.chest_pitch``
    for the others), or ``sensors`` (a ``SensorConfig``) when given."""
    sensors = sensors if sensors is not None else sensors_for(method, config)
    if config.wbc == "servo":
        sim = DigitSimulator(episode.scene, episode.held, config=SimConfig(sensors=sensors), seed=seed)
        sim.reset(episode.start_pose, episode.start_q)
        return sim
    from recal.digit.legged_sim import LeggedSimConfig, LeggedSimulator

    sim = LeggedSimulator(episode.scene, episode.held, config=LeggedSimConfig(sensors=sensors), seed=seed,
                          assets=config.legged_assets)
    sim.reset(episode.start_pose)  # the closed-chain model starts from its own standing pose
    return sim


def play(episode: Episode, sim, adapter: CommandAdapter) -> Iterator[ControlStep]:
    """Run ``adapter`` in front of the simulator's blind WBC over ``episode`` (the one control
    loop, ``recal.digit.run_control_loop``): yields each ``ControlStep``. Stops at the end of
    the episode, when its upstream command is done, or after a fall (legged WBC)."""
    steps = int(round(episode.duration / sim.config.control_dt))
    return run_control_loop(sim, CollisionAwareWBC(adapter, sim.wbc), episode, steps)


def run_episode(task: str, level: str, seed: int, method: str, kin: DigitKinematics | None = None,
                config: EvalConfig = EvalConfig(), on_step: Callable[[ControlStep, object], None] | None = None,
                fault=None) -> dict:
    """Play one episode and return its record (see ``metrics``). A fall (legged WBC) ends the
    episode and counts as not collision-free. ``on_step(step, sim)`` is called after every
    control step (a trace, a figure). ``fault``: a :class:`recal.evaluations.faults.Fault`
    injected into the episode (``recal stress``); the record then names it and counts the
    upstream commands the loop refused (``command_faults``) and the steps a filter found no
    command meeting its rows (``infeasible_steps``). The episode plays as in a process of its
    own, whatever the process played before (``recal.safety.coal_state``)."""
    forget_first_box_query()
    kin = kin or DigitKinematics()
    episode = make_episode(task, level, seed, kin)
    spec = episode.spec
    if fault is None:
        sim = make_simulator(episode, method, seed, config)
    else:
        episode = fault.episode(episode)
        sim = fault.simulator(make_simulator(episode, method, seed, config,
                                             sensors=fault.sensors(sensors_for(method, config))), seed)
    refused = infeasible = 0
    adapter = make_adapter(method, spec, kin, config)
    monitor = ClearanceMonitor(sim)
    metrics = EpisodeMetrics(sim.config.control_dt, spec.safe_clearance)
    fell = False
    start = sim.state().base_pose[:2].copy()
    drift = 0.0
    t0 = time.perf_counter()
    last = None
    fallbacks: dict[str, int] = {}
    blocked: list[str | None] = []
    for step in play(episode, sim, adapter):
        last = step
        refused += step.command_fault is not None
        infeasible += not step.info.feasible
        blocked.append(step.info.blocked_by)
        if step.info.fallback_reason:
            kind = step.info.fallback_reason.partition(":")[0]
            fallbacks[kind] = fallbacks.get(kind, 0) + 1
        state = sim.state()
        drift = max(drift, float(np.hypot(*(state.base_pose[:2] - start))))
        metrics.add(step.result, monitor(), spec.deviation(state, step.next_observation, step.command))
        fell = step.result.fallen
        if fell:
            metrics.collided = True
        if on_step is not None:
            on_step(step, sim)
    record = {"task": task, "level": level, "method": method, "seed": seed, "wbc": config.wbc}
    if config.chest_pitch is not None:
        record["chest_pitch"] = config.chest_pitch
    record.update(metrics.record())
    record["fell"] = fell
    record["fallbacks"] = fallbacks  # steps whose command came from a fallback path, by reason
    record.update(spec.outcome(episode, sim.observation() if last is None else last.next_observation, drift))
    tolerance = None
    if spec.kind == "reach":
        own = method == "teacher" and config.wbc == "servo"  # the reference is this very run
        tolerance = goal_tolerance(record["final_hand_error_m"] if own else teacher_final_error(task, level, seed))
        record["goal_tolerance_m"] = tolerance
    record["success"] = int(spec.success(record, tolerance))
    record["correct_stop"] = correct_stop(record) if spec.kind == "locomotion" else None
    record.update(blocked_outcome(blocked, record))
    if fault is not None:
        record.update(fault=fault.name, command_faults=refused, infeasible_steps=infeasible)
    record["wall_s"] = time.perf_counter() - t0
    if is_student(method):
        record["student"] = student_provenance(method, config)
    return record


@functools.lru_cache(maxsize=256)
def teacher_final_error(task: str, level: str, seed: int) -> float:
    """How close [m] the analytic reach teacher's hands end to their goals in this episode
    (servo WBC): what can be reached with its clearance kept, the reference of the reach goal
    tolerance (``metrics.goal_tolerance``). Played once per episode and process."""
    return run_episode(task, level, seed, "teacher")["final_hand_error_m"]


def _job_key(job, config: EvalConfig) -> str:
    """task/level/method/seed/wbc, and the chest camera's tilt when one was asked for."""
    return _key(*job, config.wbc, config.chest_pitch)


def _key(task, level, method, seed, wbc, chest_pitch) -> str:
    key = f"{task}/{level}/{method}/{seed}/{wbc}"
    return key if chest_pitch is None else f"{key}/chest{chest_pitch:g}"


def record_key(r: dict) -> str:
    """The episode a record is of (the resume key of ``recal eval``, the merge key of ``recal table``)."""
    return _key(r["task"], r["level"], r["method"], r["seed"], r.get("wbc", "servo"), r.get("chest_pitch"))


def _worker(job, config: EvalConfig):
    # the workers are the parallelism: each control loop on config.threads (default 1)
    use_threads(config.threads)
    task, level, method, seed = job
    return run_episode(task, level, seed, method, config=config)


def ignore_interrupts() -> None:
    """A worker's initializer: Ctrl-C reaches the whole process group, and the parent alone
    answers it (it terminates the workers), so one line is printed, not one traceback each."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def check_grid(episodes: int, seed: int, workers: int) -> None:
    """Refuse a bad ``episodes``, ``seed`` or ``workers`` before anything runs, naming it."""
    for name, value, least in (("episodes", episodes, 1), ("seed", seed, 0), ("workers", workers, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise ValueError(f"{name}: must be an integer of at least {least}, got {value!r}")


def output_folder(out: Path) -> Path:
    """``out`` made a folder one can write into; ValueError naming it otherwise (a file there,
    no permission), before any episode runs."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"out: cannot create {out} ({exc.strerror or exc})") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"out: {out} is not writable")
    return out


def _expand(names: str, allowed: tuple[str, ...], field: str, check=None) -> list[str]:
    """A comma list (or ``all``) checked against ``allowed``, or by ``check`` when given."""
    items = list(allowed) if names == "all" else [n.strip() for n in names.split(",") if n.strip()]
    for n in items:
        if check is not None:
            check(n)
        elif n not in allowed:
            raise ValueError(f"{field}: unknown {n!r} (expected one of {', '.join(allowed)} or all)")
    return items


def check_methods(methods: list[str], config: EvalConfig) -> None:
    """Refuse, before any episode runs, what every worker would raise at each episode: the
    WBC's missing assets, a method's missing checkpoint, a student asked for a chest camera
    it was not trained with."""
    check_wbc(config)
    for m in methods:
        check_available(m, config)
        sensors_for(m, config)


def run_eval(methods: str, tasks: str, levels: str, episodes: int, seed: int, workers: int, out: Path,
             config: EvalConfig = EvalConfig(), backend: str = "local", address: str | None = None) -> list[dict]:
    """Run the grid, resuming from ``out/results.jsonl``; write results.json. Every episode is
    built with ``config`` (a student with cameras other than ``config.chest_pitch`` is
    refused before any episode runs). ``backend``: "local" (``workers`` processes) or "ray"
    (``workers`` tasks at a time on the Ray cluster at ``address``, or on a local instance;
    :mod:`.backends`): the records and the resume are the same either way."""
    check_grid(episodes, seed, workers)
    where = Backend(backend, workers, address)
    method_list = _expand(methods, METHOD_NAMES, "methods", check=parse_method)
    check_methods(method_list, config)
    task_list = _expand(tasks, TASK_NAMES, "tasks")
    level_list = expand_levels(levels)
    jobs = [(t, l, m, seed * 10000 + k) for m in method_list for t in task_list for l in level_list
            for k in range(episodes) if applies(m, t) and plays(t, l)]
    if not jobs:
        raise ValueError(f"methods: none of {method_list} applies to the tasks {task_list}")
    return play_jobs(jobs, functools.partial(_worker, config=config), output_folder(out), where,
                     functools.partial(_job_key, config=config), record_key)


def play_jobs(jobs: list, worker: Callable[[object], dict], out: Path, where: Backend,
              job_key: Callable[[object], str], key: Callable[[dict], str], desc: str = "episodes") -> list[dict]:
    """Every job's record, in the jobs' order: those already in ``out/results.jsonl`` (the
    same ``key``) kept, the others played by ``worker`` on ``where`` and appended as they
    finish; then all written to ``out/results.json``."""
    with ResultsFile(out / "results.jsonl") as results:
        done = {key(r): r for r in results.records}
        todo = [j for j in jobs if job_key(j) not in done]
        with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc) as bar:
            for record in where.map_unordered(worker, todo, initializer=ignore_interrupts):
                done[key(record)] = record
                results.append(record)
                bar.update()
    records = [done[job_key(j)] for j in jobs]
    (out / "results.json").write_text(json.dumps(records, indent=1))
    return records
