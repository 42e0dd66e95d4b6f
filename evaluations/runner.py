"""The episode runner and ``recal eval``: methods x tasks x levels x episodes, across processes.

One control step: observation -> upstream command -> adapter -> blind WBC -> physics, then
metrics. Results are appended to ``results.jsonl`` as episodes finish (so an interrupted run
resumes where it stopped), then written as ``results.json`` and ``table.md``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from recal.digit import DigitKinematics, DigitSimulator, SimConfig
from recal.digit.collision import WorldObstacles, protected_geometry
from recal.safety.distances import compute_distances

from .episodes import LOCOMOTION_TASKS, TASKS, make_episode
from .locomotion_scenes import LEVELS
from .methods import is_student, make_adapter, sensors_for, student_provenance
from .metrics import SAFE_CLEARANCE, EpisodeMetrics, locomotion_deviation, reach_deviation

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


WBCS = ("servo", "legged")


def make_simulator(episode, method: str, seed: int, wbc: str = "servo", chest_pitch: float | None = None,
                   sensors=None):
    """The simulator for an episode: the servoed stand-in (``servo``) or the learned legged
    WBC on the full Digit model (``legged``, assets from ``$RECAL_LEGGED_ASSETS``). Depth
    sensing only for methods that read the cloud (students, the shield): about 1 ms per step,
    with the cameras of ``methods.sensors_for`` (a student's own; ``chest_pitch`` for the
    others), or ``sensors`` (a ``SensorConfig``) when given."""
    sensors = sensors if sensors is not None else sensors_for(method, chest_pitch)
    if wbc == "servo":
        sim = DigitSimulator(episode.scene, episode.held, config=SimConfig(sensors=sensors), seed=seed)
        sim.reset(episode.start_pose, episode.start_q)
        return sim
    if wbc == "legged":
        from recal.digit.legged_sim import LeggedSimConfig, LeggedSimulator

        sim = LeggedSimulator(episode.scene, episode.held, config=LeggedSimConfig(sensors=sensors), seed=seed)
        sim.reset(episode.start_pose)  # the closed-chain model starts from its own standing pose
        return sim
    raise ValueError(f"wbc: expected one of {WBCS}, got {wbc!r}")


def play(episode, sim, adapter):
    """Run ``adapter`` in front of the simulator's blind WBC over ``episode``: yields, per control
    step, ``(t, observation the adapter saw, command, adapter info, step result, next observation)``.
    Stops at the end of the episode, when its upstream command is done, or after a fall (legged
    WBC)."""
    obs = sim.observation()
    adapter.reset(obs)
    result = sim.contacts()
    for k in range(int(round(episode.duration / sim.config.control_dt))):
        t = k * sim.config.control_dt
        command = episode.command(t, sim.state().base_pose)
        wbc_command, info = adapter.adapt(obs, command, sim.privileged(result))
        result = sim.step(wbc_command)
        seen, obs = obs, sim.observation()
        yield t, seen, command, info, result, obs
        if episode.done() or getattr(result, "fallen", False):
            return


def run_episode(task: str, level: str, seed: int, method: str, kin: DigitKinematics | None = None,
                wbc: str = "servo", chest_pitch: float | None = None) -> dict:
    """Play one episode and return its record (see ``metrics``). A fall (legged WBC) ends the
    episode and counts as not collision-free. ``chest_pitch``: the chest camera's tilt [deg
    down] for a perceiving method without a checkpoint (``methods.sensors_for``)."""
    kin = kin or DigitKinematics()
    episode = make_episode(task, level, seed, kin)
    sim = make_simulator(episode, method, seed, wbc, chest_pitch)
    adapter = make_adapter(method, task, kin)
    monitor = ClearanceMonitor(sim)
    metrics = EpisodeMetrics(sim.config.control_dt, SAFE_CLEARANCE[episode.kind])
    fell = False
    start = sim.state().base_pose[:2].copy()
    drift = 0.0
    t0 = time.perf_counter()
    for _, _, command, _, result, obs in play(episode, sim, adapter):
        state = sim.state()
        drift = max(drift, float(np.hypot(*(state.base_pose[:2] - start))))
        if episode.kind == "locomotion":
            c, s = np.cos(state.base_pose[3]), np.sin(state.base_pose[3])
            vx, vy = state.base_vel[:2]
            dev = locomotion_deviation((c * vx + s * vy, -s * vx + c * vy), command.v)
        else:
            dev = reach_deviation(obs.queries[[5, 8]], np.stack([command.hand_left, command.hand_right]))
        metrics.add(result, monitor(), dev)
        fell = bool(getattr(result, "fallen", False))
        if fell:
            metrics.collided = True
    record = {"task": task, "level": level, "method": method, "seed": seed, "wbc": wbc}
    if chest_pitch is not None:
        record["chest_pitch"] = chest_pitch
    record.update(metrics.record())
    record["fell"] = fell
    record["progress"] = float(episode.progress()) if episode.kind == "locomotion" else None
    # reach: the base is asked to stand still (targets are in the base frame, so the hand
    # deviation alone would not show a base that walks away from the shelf)
    record["base_drift_m"] = drift if episode.kind != "locomotion" else None
    record["wall_s"] = time.perf_counter() - t0
    if is_student(method):
        record["student"] = student_provenance(method)
    return record


def _job_key(job) -> str:
    """task/level/method/seed/wbc, and the chest camera's tilt when one was asked for."""
    key = "/".join(str(x) for x in job[:5])
    return key if len(job) < 6 or job[5] is None else f"{key}/chest{job[5]:g}"


def record_key(r: dict) -> str:
    """The episode a record is of (the resume key of ``recal eval``, the merge key of ``recal table``)."""
    return _job_key((r["task"], r["level"], r["method"], r["seed"], r.get("wbc", "servo"), r.get("chest_pitch")))


def _worker(job):
    import torch

    # One intra-op thread per episode: the workers are the parallelism, and the batch-1
    # networks (legged WBC, students) gain nothing from more; on shared cores a second,
    # spinning OpenMP thread slowed legged episodes about tenfold.
    torch.set_num_threads(1)
    task, level, method, seed, wbc, chest_pitch = job
    return run_episode(task, level, seed, method, wbc=wbc, chest_pitch=chest_pitch)


def _expand(names: str, allowed: tuple[str, ...], field: str, check=None) -> list[str]:
    """A comma list (or ``all``) checked against ``allowed``, or by ``check`` when given."""
    items = list(allowed) if names == "all" else [n.strip() for n in names.split(",") if n.strip()]
    for n in items:
        if check is not None:
            check(n)
        elif n not in allowed:
            raise ValueError(f"{field}: unknown {n!r} (expected one of {', '.join(allowed)} or all)")
    return items


def run_eval(methods: str, tasks: str, levels: str, episodes: int, seed: int, workers: int, out: Path,
             wbc: str = "servo", chest_pitch: float | None = None) -> list[dict]:
    """Run the grid, resuming from ``out/results.jsonl``; write results.json and table.md.
    ``chest_pitch`` [deg down]: the chest camera of the perceiving methods without a
    checkpoint (a student with other cameras is refused before any episode runs)."""
    from .methods import METHODS, applies, check_available, parse_method

    method_list = _expand(methods, METHODS, "methods", check=parse_method)
    for m in method_list:
        check_available(m)
        sensors_for(m, chest_pitch)  # a chest_pitch a student was not trained with: refused now
    task_list = _expand(tasks, TASKS, "tasks")
    level_list = _expand(levels, LEVELS, "levels")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "results.jsonl"
    done = {}
    if log.exists():
        for line in log.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done[record_key(r)] = r
    if wbc not in WBCS:
        raise ValueError(f"wbc: expected one of {WBCS}, got {wbc!r}")
    jobs = [(t, l, m, seed * 10000 + k, wbc, chest_pitch) for m in method_list for t in task_list for l in level_list
            for k in range(episodes) if applies(m, t)]
    if not jobs:
        raise ValueError(f"methods: none of {method_list} applies to the tasks {task_list}")
    todo = [j for j in jobs if _job_key(j) not in done]
    with open(log, "a") as fh, tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="episodes") as bar:
        if workers > 1 and todo:
            with mp.get_context("fork").Pool(workers) as pool:
                for record in pool.imap_unordered(_worker, todo, chunksize=1):
                    done[record_key(record)] = record
                    fh.write(json.dumps(record) + "\n")
                    fh.flush()
                    bar.update()
        else:
            for job in todo:
                record = _worker(job)
                done[_job_key(job)] = record
                fh.write(json.dumps(record) + "\n")
                fh.flush()
                bar.update()
    records = [done[_job_key(j)] for j in jobs]
    (out / "results.json").write_text(json.dumps(records, indent=1))
    return records
