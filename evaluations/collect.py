"""``recal collect``: distillation data, DAgger-style, over tasks x levels x episodes.

Each episode is played in the simulator with the egocentric depth sensors on
(``SimConfig(sensors=SensorConfig())``). Every control step

    label  = the task's teacher (``methods.make_teacher(task, kin)``) on the privileged scene;
             for reach tasks ``reach_teacher="teacher-rl"`` labels with the RL reach teacher instead
             (as the paper does; each episode's manifest entry names its teacher), and for
             locomotion tasks ``loco_teacher="teacher-mpc"`` with the predictive locomotion teacher
    blind  = ``teachers.blind.Blind``: IK of the hand targets, what the blind pipeline would send
    act    = the teacher's label (no student, or with probability beta) or the student's command

and ``learning.DAggerCollector`` writes (observation, command, label, ``label_weight(blind,
label)``, blind) through a ``learning.ShardWriter``: one writer per worker process, named
``w<worker index>``, so workers never share a file.

Remembered clouds (``memory=True``, ``recal collect --memory``): every recorded observation
carries the current cloud plus a ``CloudMemory`` of the last seconds (``digit.cloud_memory.
RememberedCloud``, default ``CloudMemoryConfig``), packed into the same N points, for students
that must keep in view what the forward cameras saw before. The config goes into the manifests
(``cloud_memory``); a student distilled on the data rebuilds it. With a ``student`` trained
on remembered clouds, the data is recorded with its memory (``memory`` may be left False).

Cameras (``chest_pitch``, ``recal collect --chest-pitch DEG``): the default ``SensorConfig`` with
the chest camera tilted DEG down. Every writer's manifest holds its ``sensors``
(``SensorConfig.to_dict``); a student distilled on the data carries them in its checkpoint and
``recal eval`` gives it the same cameras. A student that acts brings its own cameras (another
``chest_pitch`` is refused), and a folder is resumed only with the cameras it was recorded with.

Seeds: episode k of a run with ``--seed S`` plays the scene of seed
``TRAINING_SEED_OFFSET + S * 10000 + k``. ``recal eval`` plays ``S * 10000 + k``, so for any
S below 1000 training scenes never repeat evaluation scenes. The rule is written into every
writer's manifest (``seed_rule``) and into the merged ``manifest.json``.

Resuming: an episode is done once a shard holding it is in a writer's manifest. A restarted
``recal collect`` (any number of workers) reads every writer's manifest, skips the done
episodes and hands the rest out again; episodes that were still buffered when a run stopped
are collected again from scratch. Each invocation is appended to ``collect_runs.jsonl``; the
merged ``manifest.json`` lists, under ``collection``, those that added episodes.
"""

from __future__ import annotations

import functools
import glob
import json
import multiprocessing as mp
import os
import queue
import sys
import time
import traceback
from dataclasses import asdict
from pathlib import Path

import numpy as np

#: Offset of training-episode seeds above every evaluation seed (``recal eval``: seed * 10000 + k).
TRAINING_SEED_OFFSET = 10_000_000
SEED_RULE = (f"episode seed = {TRAINING_SEED_OFFSET} + seed * 10000 + k for k = 0..episodes-1 "
             "(recal eval plays seed * 10000 + k: disjoint for seed < 1000)")
#: Shards: few episodes each, so a stopped run loses little (a locomotion episode is up to
#: 1500 steps of about 14 kB with 1024 points).
SHARD_EPISODES = 4
MAX_SHARD_STEPS = 4096
#: [m]: the largest ``label_margin`` taken. Probed up to 0.08 (12 Hard episodes per task: CF 1.00,
#: Hard carrying then stalls in 2 of 12 where the default teacher stalls in none).
MAX_LABEL_MARGIN = 0.1
#: Teacher barrier rows recorded per step (``ShardWriter.barrier_rows``; a Hard held-box reach
#: has some 45 within 0.05 of binding).
DEFAULT_BARRIER_ROWS = 48


def training_seed(seed: int, k: int) -> int:
    """Scene seed of training episode k of a run with ``seed`` (see ``SEED_RULE``)."""
    if not 0 <= k < 10000:
        raise ValueError(f"episodes: at most 10000 per task and level, got index {k}")
    return TRAINING_SEED_OFFSET + int(seed) * 10000 + int(k)


def episode_id(task: str, level: str, seed: int) -> str:
    return f"{task}/{level}/{seed}"


def done_episodes(out: Path) -> set[str]:
    """Ids of the episodes any writer in ``out`` has on disk."""
    done: set[str] = set()
    for path in glob.glob(os.path.join(out, "manifest-*.json")):
        with open(path) as fh:
            done.update(e["id"] for e in json.load(fh)["episodes"])
    return done


def collect_episode(collector, task: str, level: str, seed: int, kin, sensors) -> int:
    """Play one episode with ``collector`` (a ``DAggerCollector``, the adapter of the control
    loop); returns the steps recorded (0 if it was already done)."""
    from recal.digit import DigitSimulator, SimConfig

    from .runner import play
    from .tasks import make_episode

    episode = make_episode(task, level, seed, kin)
    sim = DigitSimulator(episode.scene, episode.held, config=SimConfig(sensors=sensors), seed=seed)
    sim.reset(episode.start_pose, episode.start_q)
    if not collector.open_episode(episode_id(task, level, seed), task, level, seed):
        return 0
    steps = 0
    try:
        for step in play(episode, sim, collector):
            steps = step.index + 1
    except BaseException:
        collector.writer.discard_episode()
        raise
    collector.end_episode()
    return steps


def _collect_jobs(index: int, jobs: list, out: str, student: str | None, beta: float, report,
                  reach_teacher: str = "teacher", loco_teacher: str = "teacher", memory: dict | None = None,
                  sensors: dict | None = None, label_margin: float = 0.0, barrier_rows: int = 0,
                  config=None) -> None:
    """One worker: its own ``ShardWriter`` (``w<index>``), teacher per episode, one student;
    ``config``: the ``EvalConfig`` the teachers are built with (the RL teacher's checkpoint)."""
    from recal.digit import DigitKinematics
    from recal.digit.cloud_memory import CloudMemoryConfig, RememberedCloud
    from recal.digit.sensors import SensorConfig
    from recal.digit.threads import use_threads
    from recal.learning import DAggerCollector, ShardWriter, StudentAdapter
    from recal.safety.coal_state import forget_first_box_query
    from recal.teachers.blind import Blind

    from .methods import EvalConfig, make_adapter, make_teacher
    from .tasks import get_task

    config = config or EvalConfig()

    use_threads(config.threads)  # batch-1 inference; workers are the parallelism
    kin = DigitKinematics()
    sensors = SensorConfig.from_dict(sensors)
    writer = ShardWriter(out, shard_episodes=SHARD_EPISODES, max_shard_steps=MAX_SHARD_STEPS,
                         writer_id=f"w{index}", teacher="teacher", barrier_rows=barrier_rows)
    writer.manifest["seed_rule"] = SEED_RULE
    writer.manifest["sensors"] = sensors.to_dict()
    if label_margin:
        writer.manifest["label_margin"] = label_margin
    if memory is not None:
        writer.manifest["cloud_memory"] = memory
    # the collector remembers for the student (it knows which command was executed)
    student_adapter = StudentAdapter.load(student, remember=False, return_attention=False) if student else None
    blind = Blind(kin)
    try:
        for task, level, seed in jobs:
            forget_first_box_query()  # as in a process of its own: Coal's one carried state (issue 42)
            spec = get_task(task)
            name = reach_teacher if spec.kind == "reach" else loco_teacher
            teacher = (make_teacher(spec, kin, label_margin) if name == "teacher"
                       else make_adapter(name, spec, kin, config))
            writer.teacher = type(teacher).__name__ + (f"+{label_margin:g}m" if label_margin and name == "teacher" else "")
            collector = DAggerCollector(teacher, writer, student_adapter, beta=beta,
                                        blind=blind,
                                        rng=np.random.default_rng([seed, 17]),
                                        remember=None if memory is None else RememberedCloud(CloudMemoryConfig(**memory)))
            try:
                n = collect_episode(collector, task, level, seed, kin, sensors)
                report(("done", (task, level, seed), n))
            except Exception:
                report(("failed", (task, level, seed), traceback.format_exc()))
    finally:
        writer.close()
    report(("exit", index, None))


def _process_main(index, jobs, out, student, beta, q, reach_teacher, loco_teacher="teacher", memory=None,
                  sensors=None, label_margin=0.0, barrier_rows=0, config=None, parent=None) -> None:
    from .backends import die_with
    from .runner import ignore_interrupts

    ignore_interrupts()  # the parent answers Ctrl-C and terminates the workers
    if parent is not None:
        die_with(parent)  # and a killed parent (SIGKILL) takes them with it: no orphan writes its shards
    try:
        _collect_jobs(index, jobs, out, student, beta, q.put, reach_teacher, loco_teacher, memory, sensors,
                      label_margin, barrier_rows, config)
    except BaseException:
        q.put(("exit", index, traceback.format_exc()))


def _collect_share(item, **kwargs) -> list[tuple]:
    """One worker's share as a Ray task: ``item`` = (index, jobs); its reports, returned at the
    end (the shards are in ``out`` already)."""
    index, jobs = item
    messages: list[tuple] = []
    try:
        _collect_jobs(index, jobs, report=messages.append, **kwargs)
    except BaseException:
        messages.append(("exit", index, traceback.format_exc()))
    return messages


def _gather(q, procs, report, failures: list) -> None:
    """Pass the workers' reports on until every worker has exited (or died: its exit code is
    then a failure)."""
    running = set(range(len(procs)))
    while running:
        try:
            msg = q.get(timeout=5.0)
        except queue.Empty:
            dead = {i for i in running if not procs[i].is_alive()}
            if dead and q.empty():
                for i in dead:
                    failures.append((("worker", i), f"worker {i} exited with code {procs[i].exitcode}"))
                running -= dead
            continue
        if msg[0] == "exit":
            running.discard(msg[1])
            if msg[2]:
                failures.append((("worker", msg[1]), msg[2]))
                print(f"collect: worker {msg[1]} crashed:\n{msg[2]}", file=sys.stderr)
        else:
            report(msg)


def _memory_for(student: str | None, memory: bool) -> dict | None:
    """The cloud memory to record with (as a manifest dict): the student's if it has one, the
    default ``CloudMemoryConfig`` with ``memory``, else None. A ``memory`` request with a
    student trained on current clouds is refused (its data would not be its inputs)."""
    from recal.digit.cloud_memory import CloudMemoryConfig

    config = None
    if student is not None:
        from recal.learning.student import memory_config

        config = memory_config(student)
        if memory and config is None:
            raise ValueError(f"memory: the student {student} was trained on current clouds only; collect its "
                             "DAgger data without --memory")
    elif memory:
        config = CloudMemoryConfig()
    return None if config is None else asdict(config)


def _sensors_for(student: str | None, chest_pitch: float | None) -> dict:
    """The depth sensors to record with (as ``SensorConfig.to_dict``): the student's if one
    acts (its inputs must be its training clouds), else the default ``SensorConfig`` with the
    chest camera at ``chest_pitch`` degrees down if given. A ``chest_pitch`` other than the
    student's is refused."""
    from recal.digit.sensors import SensorConfig
    from recal.learning.student import sensor_config

    config = sensor_config(student, chest_pitch) if student is not None else SensorConfig().with_chest_pitch(chest_pitch)
    return config.to_dict()


def run_collect(tasks: str = "all", levels: str = "all", episodes: int = 2, seed: int = 0, workers: int = 1,
                out: str | Path = "runs/data", student: str | None = None, beta: float = 0.0,
                progress: bool = True, argv: list[str] | None = None, reach_teacher: str = "teacher",
                loco_teacher: str = "teacher", memory: bool = False, chest_pitch: float | None = None,
                label_margin: float = 0.0, barrier_rows: int = DEFAULT_BARRIER_ROWS, config=None,
                backend: str = "local", address: str | None = None) -> dict:
    """Collect (or resume collecting) the grid into ``out``; returns the merged manifest
    (also written to ``out/manifest.json`` with a ``collection`` record). ``chest_pitch``
    [deg down]: another tilt of the chest camera (recorded in the manifests' ``sensors``).
    ``label_margin`` [m]: the analytic teachers label keeping that much more clearance
    (recorded in the manifests and the teacher names, e.g. ``LocomotionTeacher+0.03m``).
    ``barrier_rows``: how many of the teacher's barrier rows (base and arm filters,
    ``teacher_rows``) each step records, the least slack first (``recal distill
    --unsafe-step-weight`` reads them; 0: none). ``config``: the ``EvalConfig`` the teachers
    are built with (the RL teacher's checkpoint, the planner's budget). ``backend``: "local"
    processes or "ray" (each worker's share a Ray task on the cluster at ``address``, writing
    its shards into ``out``, which every node must see; :mod:`.backends`): the same shards
    for the same ``workers`` either way."""
    from recal.learning import load_manifest
    from tqdm import tqdm

    from .tasks import TASK_NAMES, expand_levels, plays
    from .runner import _expand

    task_list = _expand(tasks, TASK_NAMES, "tasks")
    level_list = expand_levels(levels)
    from .runner import check_grid, output_folder

    check_grid(episodes, seed, workers)
    if student is not None and not os.path.isfile(student):
        raise ValueError(f"student: no checkpoint at {student!r}")
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta: expected a probability in [0, 1], got {beta}")
    if reach_teacher not in ("teacher", "teacher-rl"):
        raise ValueError(f"reach_teacher: expected 'teacher' or 'teacher-rl', got {reach_teacher!r}")
    if loco_teacher not in ("teacher", "teacher-mpc"):
        raise ValueError(f"loco_teacher: expected 'teacher' or 'teacher-mpc', got {loco_teacher!r}")
    if not (np.isfinite(label_margin) and 0.0 <= label_margin <= MAX_LABEL_MARGIN):
        raise ValueError(f"label_margin: expected a clearance in [0, {MAX_LABEL_MARGIN}] m, got {label_margin}")
    if not isinstance(barrier_rows, (int, np.integer)) or not 0 <= barrier_rows <= 256:
        raise ValueError(f"barrier_rows: expected an integer in [0, 256], got {barrier_rows!r}")
    if label_margin and "teacher" not in (reach_teacher, loco_teacher):
        raise ValueError("label_margin: only the analytic teachers take a margin (reach_teacher or loco_teacher "
                         "must be 'teacher')")
    from .methods import EvalConfig, check_available

    config = config or EvalConfig()
    check_available(reach_teacher, config)
    memory_dict = _memory_for(student, memory)
    sensors_dict = _sensors_for(student, chest_pitch)
    out = output_folder(Path(out))
    from recal.learning.dataset import remove_orphan_temporaries

    remove_orphan_temporaries(str(out))  # a killed run's half-written files; no writer of ours runs yet
    jobs = [(t, l, training_seed(seed, k)) for t in task_list for l in level_list for k in range(episodes)
            if plays(t, l)]
    done = done_episodes(out)
    from recal.digit.sensors import SensorConfig

    for path in glob.glob(os.path.join(out, "manifest-*.json")):
        with open(path) as fh:
            written = json.load(fh)
        recorded = written.get("cloud_memory")
        if recorded != memory_dict:
            raise ValueError(f"memory: {out} holds data recorded with cloud_memory={recorded}, this run would record "
                             f"cloud_memory={memory_dict}; use another --out")
        if written.get("label_margin", 0.0) != label_margin:
            raise ValueError(f"label_margin: {out} holds data labelled with label_margin="
                             f"{written.get('label_margin', 0.0)}, this run would label with {label_margin}; use another --out")
        if int(written.get("barrier_rows", 0)) != barrier_rows:
            raise ValueError(f"barrier_rows: {out} holds data with {written.get('barrier_rows', 0)} barrier rows per "
                             f"step, this run would record {barrier_rows}; use another --out")
        cameras = SensorConfig.from_dict(written.get("sensors"))
        if cameras.to_dict() != sensors_dict:
            raise ValueError(f"chest_pitch: {out} holds data recorded with other sensors (chest camera at "
                             f"{cameras.chest_pitch:g} deg) than this run's "
                             f"({SensorConfig.from_dict(sensors_dict).chest_pitch:g} deg); use another --out")
    todo = [j for j in jobs if episode_id(*j) not in done]
    workers = min(workers, max(len(todo), 1))
    shares = [todo[i::workers] for i in range(workers)]
    failures: list[tuple] = []
    steps = 0
    t0 = time.perf_counter()
    with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="collect", disable=not progress) as bar:
        def report(msg):
            nonlocal steps
            kind, job, detail = msg
            if kind == "done":
                steps += detail
                bar.update()
            elif kind == "failed":
                failures.append((job, detail))
                bar.update()
                print(f"collect: episode {episode_id(*job)} failed:\n{detail}", file=sys.stderr)

        if todo and backend == "ray":
            from .backends import Backend

            share = functools.partial(_collect_share, out=str(out), student=student, beta=beta,
                                      reach_teacher=reach_teacher, loco_teacher=loco_teacher, memory=memory_dict,
                                      sensors=sensors_dict, label_margin=label_margin, barrier_rows=barrier_rows,
                                      config=config)
            for messages in Backend("ray", workers, address).map_unordered(share, list(enumerate(shares))):
                for msg in messages:
                    if msg[0] == "exit":
                        if msg[2]:
                            failures.append((("worker", msg[1]), msg[2]))
                    else:
                        report(msg)
        elif todo and workers == 1:
            _collect_jobs(0, shares[0], str(out), student, beta, report, reach_teacher, loco_teacher, memory_dict,
                          sensors_dict, label_margin, barrier_rows, config)
        elif todo:
            q = mp.get_context("fork").Queue()
            procs = [mp.get_context("fork").Process(target=_process_main,
                                                    args=(i, share, str(out), student, beta, q, reach_teacher, loco_teacher,
                                                          memory_dict, sensors_dict, label_margin, barrier_rows, config,
                                                          os.getpid()))
                     for i, share in enumerate(shares)]
            for p in procs:
                p.start()
            try:
                _gather(q, procs, report, failures)
            except BaseException:  # Ctrl-C (the workers ignore it) or a crash here: stop them too
                for p in procs:
                    p.terminate()
                raise
            finally:
                for p in procs:
                    p.join()
    manifest = load_manifest(str(out)) if glob.glob(str(out / "manifest-*.json")) else {"episodes": []}
    record = {"command": "recal collect", "tasks": task_list, "levels": level_list, "episodes": episodes,
              "seed": seed, "workers": workers, "student": student, "beta": beta if student else 1.0,
              "acting": "student" if student else "teacher", "reach_teacher": reach_teacher,
              "loco_teacher": loco_teacher, "cloud_memory": memory_dict, "chest_pitch": chest_pitch,
              "label_margin": label_margin, "barrier_rows": barrier_rows, "seed_rule": SEED_RULE,
              "collected_episodes": len(todo) - len(failures), "collected_steps": steps,
              "failed": [episode_id(*j) if j[0] != "worker" else f"worker {j[1]}" for j, _ in failures],
              "wall_s": time.perf_counter() - t0,
              "argv": list(argv) if argv is not None else None}
    log = out / "collect_runs.jsonl"
    with open(log, "a") as fh:
        fh.write(json.dumps(record) + "\n")
    if manifest["episodes"]:
        from recal.learning.dataset import _write_json

        # Every invocation that added episodes: together, the commands that made this data.
        runs = [r for r in map(json.loads, log.read_text().splitlines()) if r["collected_episodes"] > 0]
        manifest = dict(manifest, seed_rule=SEED_RULE, collection=runs)
        _write_json(str(out / "manifest.json"), manifest)
    manifest["failed"] = record["failed"]
    return manifest
