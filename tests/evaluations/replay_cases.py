"""The fixed episodes of the replay test, and how their reference was recorded.

Every method of ``recal eval`` on every task it applies to, at Easy and Hard, scene seed 0,
servo WBC: 84 episodes. Per episode the reference keeps the record ``recal eval`` writes
(timing fields dropped) and a trace of every 10th control step: the pelvis pose (x, y, z,
yaw) and the 20 joint positions after the step. A refactor that changes behaviour changes
the trace long before it changes a CF.

The reference (``data/replay_reference.json.gz``) was recorded at commit 2536daf, before the
architecture redesign of issue 37, by ``python tests/evaluations/replay_cases.py OUT`` with
that commit's code on the path (``_record_old``: its ``runner.play`` wrapped to record the
trace), with the predictive teacher's wall-clock budget lifted (``budget_ms`` = inf) so that
the planner never hands over to its fallback because the machine was busy.

Re-recorded for issue 38 (self-collision rows on by default for Digit's arm filter, arm-torso
overlaps reported by the servo simulator, certified cylinder distances) with the current code
by ``python tests/evaluations/replay_cases.py --current`` (:func:`rerecord`), then once more
with every case in a fresh process (:func:`replay_all`), as the test replays them: an episode
replayed after others in one process differed in its last digits (1e-11 m), and one of them
(teacher, Hard adaptive-arm) by 0.3 mm/s of Dev.

Re-recorded on 2026-12-23 for a change of the libraries, not of the code: on a fresh install
(numpy 2.4.6, mujoco 4.2.0, coal 3.0.3, pin 4.1.0, daqp 0.11.0: ``tests/constraints.txt``)
five Hard teacher cases (teacher: adaptive-arm, frozen-arm, carrying; teacher-mpc: frozen-arm,
carrying) moved by up to 0.8 mm of min_distance and 18 control steps, with the code of the
previous recording (d365dcd) as with the current one; CF and success unchanged, every other
case equal to 1e-9. The README's test command installs those versions.

Re-recorded on 2026-12-24 for a change of behaviour: the shield filters the arms too while
walking with swaying arms (``methods.shielded``), which moves the recal+shield and
blind+shield adaptive-arm cases (the lines :func:`rerecord` printed are in that commit's
message); passages on by default moved no case.
"""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).parent / "data" / "replay_reference.json.gz"
LEVELS = ("easy", "hard")
SEED = 0
TRACE_EVERY = 10
#: Record fields that measure the machine, not the episode.
TIMING_FIELDS = ("wall_s",)
METHODS = ("blind", "teacher", "teacher-mpc", "teacher-rl", "recal", "pointnet", "voxel", "recal+shield",
           "blind+shield")
TASKS = ("adaptive-arm", "frozen-arm", "carrying", "reach", "reach-held")


def cases() -> list[tuple[str, str, str]]:
    """(method, task, level) of every replayed episode (teacher-rl is a reach teacher)."""
    return [(m, t, lv) for m in METHODS for t in TASKS for lv in LEVELS
            if m != "teacher-rl" or t.startswith("reach")]


def case_key(method: str, task: str, level: str) -> str:
    return f"{method}/{task}/{level}"


def clean_record(record: dict) -> dict:
    """The record without its timing fields, json round-tripped (as the reference is stored)."""
    return json.loads(json.dumps({k: v for k, v in record.items() if k not in TIMING_FIELDS}))


def load_reference() -> dict:
    with gzip.open(REFERENCE, "rt") as fh:
        return json.load(fh)


def _record_old(method: str, task: str, level: str) -> dict:
    """One case with the pre-redesign runner (``run_episode`` + its ``play`` generator)."""
    import recal.evaluations.runner as runner

    trace: list[list[float]] = []
    original = runner.play

    def play(episode, sim, adapter):
        for k, item in enumerate(original(episode, sim, adapter)):
            if k % TRACE_EVERY == 0:
                trace.append([float(x) for x in np.concatenate([sim.state().base_pose, sim.joint_positions()])])
            yield item

    runner.play = play
    try:
        record = runner.run_episode(task, level, SEED, method)
    finally:
        runner.play = original
    return {"record": clean_record(record), "trace": trace}


def replay(method: str, task: str, level: str) -> dict:
    """One case with the current code: the record ``recal eval`` writes and the trace. The
    predictive teacher plans without its wall-clock budget (as when the reference was
    recorded), so the replay does not depend on the machine's load."""
    import recal.evaluations.runner as runner
    from recal.evaluations.methods import EvalConfig

    trace: list[list[float]] = []

    def on_step(step, sim):
        if step.index % TRACE_EVERY == 0:
            trace.append([float(x) for x in np.concatenate([sim.state().base_pose, sim.joint_positions()])])

    record = runner.run_episode(task, level, SEED, method, config=EvalConfig(realtime=False), on_step=on_step)
    return {"record": clean_record(record), "trace": trace}


def _replay_case(case: tuple[str, str, str]) -> tuple[str, dict]:
    import torch

    torch.set_num_threads(1)
    return case_key(*case), replay(*case)


def replay_all(workers: int = 2) -> dict[str, dict]:
    """Every case with the current code, each in a fresh process forked from a clean server.

    Each case runs alone, as the reference was recorded. Episodes no longer carry state
    within a process (the one Coal kept is reset before each, ``recal.safety.coal_state``;
    tests/evaluations/test_collect_isolation.py checks it bit for bit); the fresh processes
    keep this test independent of that."""
    import multiprocessing as mp

    context = mp.get_context("forkserver")
    context.set_forkserver_preload(["recal.evaluations.runner", "torch"])
    with context.Pool(workers, maxtasksperchild=1) as pool:
        return dict(pool.imap_unordered(_replay_case, cases(), chunksize=1))


def main(out: str) -> None:
    import torch

    torch.set_num_threads(1)
    reference = {}
    for method, task, level in cases():
        reference[case_key(method, task, level)] = _record_old(method, task, level)
        print(case_key(method, task, level), reference[case_key(method, task, level)]["record"]["cf"], flush=True)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(out, "wt") as fh:
        json.dump(reference, fh)


def rerecord(out: Path = REFERENCE) -> list[str]:
    """Record the reference again with the current code (:func:`replay` per case), for a change
    meant to alter behaviour; returns (and prints) the cases whose CF or min_distance moved,
    with both values."""
    import torch

    torch.set_num_threads(1)
    old = load_reference() if Path(out).exists() else {}
    replayed, reference, changed = replay_all(), {}, []
    for method, task, level in cases():
        key = case_key(method, task, level)
        reference[key] = replayed[key]
        new, was = reference[key]["record"], old.get(key, {}).get("record", {})
        if (new.get("cf"), new.get("min_distance")) != (was.get("cf"), was.get("min_distance")):
            changed.append(f"{key}: cf {was.get('cf')} -> {new.get('cf')}, "
                           f"min_distance {was.get('min_distance')} -> {new.get('min_distance')}")
            print(changed[-1], flush=True)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(out, "wt") as fh:
        json.dump(reference, fh)
    return changed


if __name__ == "__main__":
    if sys.argv[1:] == ["--current"]:
        rerecord()
    else:
        main(sys.argv[1])
