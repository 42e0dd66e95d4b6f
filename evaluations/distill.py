"""``recal distill``: train a student (RECAL, PointNet or Voxel encoder) on collected data.

Builds ``RecurrentPolicy(encoder)``, ``ChunkDataset(data)`` and a ``DistillationTrainer``
(``learning.distill``: weighted Huber loss, truncated BPTT over 64-step chunks, cosine
learning rate), trains to ``iterations`` and writes into ``out``:

    checkpoint.pt     the trainer's latest checkpoint (model, normaliser, optimiser, iteration and the
                      trainer's generators and lanes), written every ``checkpoint_every`` iterations,
                      on Ctrl-C or SIGTERM and at the end: --resume continues it exactly (the
                      resumed run's loss curve and weights are the uninterrupted run's, bit for bit)
    distill.json      the command line, the data manifest hash and summary, the final loss
    metrics.csv       per-iteration loss, learning rate, gradient norm (the trainer's log)

``export``: also write a deployable copy without the optimiser state (a third of the size;
``StudentAdapter.load`` reads it, a trainer cannot resume it) and, beside it, a json with the
commands that produced it (collection and distillation) and the data summary.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path


def _data_summary(manifest: dict) -> dict:
    by_task: dict[str, int] = {}
    for e in manifest["episodes"]:
        key = f"{e['task']}/{e['level']}"
        by_task[key] = by_task.get(key, 0) + 1
    return {"counts": manifest["counts"], "n_points": manifest.get("n_points"), "teachers": manifest["teachers"],
            "episodes_by_task_level": by_task, "seed_min": min(manifest["seeds"]), "seed_max": max(manifest["seeds"]),
            "cloud_memory": manifest.get("cloud_memory"), "sensors": manifest.get("sensors")}


def _append_new(commands: list[str], lines) -> list[str]:
    """``commands`` with each of ``lines`` appended that it does not hold yet (order kept)."""
    for line in lines:
        if line not in commands:
            commands.append(line)
    return commands


def run_distill(encoder: str, seed: int, data: str, out: str, iterations: int, resume: bool = False,
                batch_size: int = 16, lr: float = 1e-4, lr_min: float = 1e-5, threads: int = 1,
                checkpoint_every: int = 1000, export: str | None = None, progress: bool = True,
                argv: list[str] | None = None, train_points: int | None = None, init: str | None = None,
                unsafe_step_weight: float = 1.0, device: str = "auto") -> dict:
    """Train (or continue training) to ``iterations``; returns the distill.json record.

    init: a student checkpoint whose weights and normaliser start a new run (its architecture
    is used); unsafe_step_weight: ``DistillConfig.unsafe_step_weight``. device: where the
    training runs ("auto": the GPU when torch sees one, else the CPU; "cpu", "cuda", "cuda:N");
    a resumed run continues on this device.
    """
    import torch

    from recal.learning import ChunkDataset, DistillConfig, DistillationTrainer, RecurrentPolicy, load_checkpoint
    from recal.learning.checkpoint import checkpoint_encoder, export_checkpoint
    from recal.learning.distill import LATEST_CHECKPOINT
    from recal.learning.policy import ENCODERS

    if encoder not in ENCODERS:
        raise ValueError(f"encoder: expected one of {sorted(ENCODERS)}, got {encoder!r}")
    if iterations < 1:
        raise ValueError(f"iterations: must be at least 1, got {iterations}")
    for name, value, least in (("batch_size", batch_size, 1), ("threads", threads, 1),
                               ("checkpoint_every", checkpoint_every, 0), ("seed", seed, 0)):
        if value < least:
            raise ValueError(f"{name}: must be at least {least}, got {value}")
    if train_points is not None and train_points < 1:
        raise ValueError(f"train_points: must be at least 1, got {train_points}")
    if not math.isfinite(unsafe_step_weight) or unsafe_step_weight < 1:
        raise ValueError(f"unsafe_step_weight: must be finite and >= 1, got {unsafe_step_weight}")

    device = training_device(device)
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"out: {out_dir} is a file, not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LATEST_CHECKPOINT
    dataset = ChunkDataset(data.split(","))
    t0 = time.perf_counter()
    if path.exists():
        if not resume:
            raise ValueError(f"out: {path} exists; pass --resume to continue it or choose another --out")
        trainer = DistillationTrainer.resume(str(path), dataset, log_dir=str(out_dir), total_iterations=iterations,
                                             progress=progress, device=device)
        if trainer.policy.spec()["encoder"] != encoder:
            raise ValueError(f"encoder: {path} holds a {trainer.policy.spec()['encoder']!r} student, not {encoder!r}")
    else:
        config = DistillConfig(batch_size=batch_size, lr=lr, lr_min=lr_min, total_iterations=iterations, seed=seed,
                               log_every=1, checkpoint_every=checkpoint_every, progress=progress,
                               train_points=train_points, unsafe_step_weight=unsafe_step_weight, device=device)
        if init:
            ckpt = load_checkpoint(init)
            spec, state = ckpt["policy_spec"], ckpt["model"]
            if checkpoint_encoder(ckpt) != encoder:
                raise ValueError(f"init: {init} holds a {checkpoint_encoder(ckpt)!r} student, not {encoder!r}")
            policy = RecurrentPolicy.from_spec(spec, where=init)
            try:
                policy.load_state_dict(state)
            except RuntimeError as exc:
                raise ValueError(f"init: {init} holds weights that do not fit its policy_spec "
                                 f"({str(exc).splitlines()[0]})") from exc
        else:
            policy = RecurrentPolicy(encoder)
        trainer = DistillationTrainer(policy, dataset, config, log_dir=str(out_dir))
    start = trainer.iteration
    metrics = trainer.learn(iterations - start) if iterations > start else {}
    trainer.save(str(path))
    losses = _logged_losses(out_dir / "metrics.csv")
    tail = losses[-max(1, len(losses) // 10):]
    command = "recal " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    record = {
        "command": command,
        "encoder": encoder,
        "seed": seed,
        "data": str(data),
        "data_manifest_hash": dataset.manifest_hash(),
        "data_summary": _data_summary(dataset.manifest),
        "iterations": trainer.iteration,
        "resumed_from_iteration": start if start else None,
        "init": init,
        "config": asdict(trainer.config),
        "final_loss": metrics.get("loss", losses[-1] if losses else None),
        "mean_loss_last_10pct": sum(tail) / len(tail) if tail else None,
        "first_loss": losses[0] if losses else None,
        "parameters": sum(p.numel() for p in trainer.policy.parameters()),
        "wall_s_this_run": time.perf_counter() - t0,
        "threads": threads,
        "device": device,
        "checkpoint": str(path),
    }
    (out_dir / "distill.json").write_text(json.dumps(record, indent=1) + "\n")
    if export:
        collection = _collection_runs(data)
        commands = _append_new(_init_commands(init), ("recal " + " ".join(shlex.quote(a) for a in r["argv"])
                                                      for r in collection if r.get("argv")))
        commands.append(command)
        export_checkpoint(str(path), export, {"commands": commands, "distill": record, "collection": collection,
                                              "seed_rule": collection[0].get("seed_rule") if collection else None})
        record["export"] = export
    return record


def training_device(device: str) -> str:
    """``device`` resolved: "auto" is "cuda" where torch sees a GPU, else "cpu"; anything but
    cpu, cuda or cuda:N is refused by name, and a GPU asked for where there is none too."""
    import re

    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        return device
    if re.fullmatch(r"cuda(:\d+)?", device or ""):
        if not torch.cuda.is_available():
            raise ValueError(f"device: {device!r} asked for, but torch sees no GPU here (use auto or cpu)")
        return device
    raise ValueError(f"device: expected auto, cpu, cuda or cuda:N, got {device!r}")


def run_average(checkpoints: list[str], export: str, argv: list[str] | None = None,
                deflection_gain: float | None = None) -> dict:
    """Write the weight average of ``checkpoints`` (``recal.learning.average_checkpoints``) to
    ``export``, with a json beside it listing the commands of every input's chain and this one.
    deflection_gain: the deployment gain the average is loaded with (``StudentAdapter``'s; None:
    the last checkpoint's, if any), checked as the adapter checks it."""
    import numpy as np

    from recal.learning import RecurrentPolicy, StudentAdapter, average_checkpoints
    from recal.learning.checkpoint import load_record, save_checkpoint

    averaged = average_checkpoints(checkpoints)
    gains = {} if deflection_gain is None else {"deflection_gain": deflection_gain}
    StudentAdapter(RecurrentPolicy.from_spec(averaged["policy_spec"]), **gains)  # refuses a bad gain, naming it
    averaged.update(gains)
    commands: list[str] = []
    for path in checkpoints:
        _append_new(commands, _init_commands(path))
    command = "recal " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    commands.append(command)
    record = load_record(checkpoints[-1])   # the last one's distill record: its data, teachers
    record.update(commands=commands, averaged_from=list(checkpoints), command=command)
    if "deflection_gain" in averaged:  # given here or the last checkpoint's: plain floats
        gain = averaged["deflection_gain"]
        averaged["deflection_gain"] = record["deflection_gain"] = (float(gain) if np.ndim(gain) == 0
                                                                   else [float(g) for g in gain])
    save_checkpoint(averaged, export, record)
    return {"export": export, **record}


def _init_commands(init: str | None) -> list[str]:
    """The commands that produced an ``--init`` student (from the json beside it), so an
    exported fine-tuned student lists its whole chain."""
    from recal.learning.checkpoint import load_record

    return list(load_record(init).get("commands", [])) if init else []


def _collection_runs(data: str) -> list[dict]:
    """The ``recal collect`` runs that made the data (each folder's merged manifest's
    ``collection``; ``data`` may list several folders, comma-separated)."""
    runs: list[dict] = []
    for folder in data.split(","):
        path = Path(folder) / "manifest.json"
        found = json.loads(path.read_text()).get("collection") if path.exists() else None
        runs.extend(found if isinstance(found, list) else [])
    return runs


def _logged_losses(path: Path) -> list[float]:
    import csv

    if not path.exists():
        return []
    with open(path) as fh:
        return [float(row["loss"]) for row in csv.DictReader(fh)]
