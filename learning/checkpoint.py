"""The student checkpoint: a plain ``torch.save`` dict, and the json record beside it.

One module owns the format, so the trainer that writes it, the adapter that deploys it and the
commands that export or average it agree on one set of keys:

    format               CHECKPOINT_FORMAT, checked on every load
    encoder              the student's encoder ("recal", "pointnet", "voxel"; older files: in
                         ``policy_spec`` only, ``checkpoint_encoder`` reads either)
    model                the policy's state dict (normaliser buffers included)
    policy_spec          ``RecurrentPolicy.spec()``: what ``RecurrentPolicy.from_spec`` rebuilds
    optimizer            AdamW state (training checkpoints only; an exported student drops it)
    trainer_state        the trainer's generators, lanes and carried LSTM state (training
                         checkpoints only: ``DistillationTrainer.trainer_state``, an exact resume)
    iteration            gradient steps taken
    config               ``asdict(DistillConfig)`` and its format's ``version``
    normalizer           the running normaliser's state dict
    data_manifest_hash   the training data's ``manifest_hash``
    cloud_memory         the cloud memory the data was recorded with (None: current clouds only)
    sensors              the depth sensors the data was recorded with (None: the legacy rig)

and optionally, set at export or averaging: ``deploy_points``, ``deflection_gain``
(``StudentAdapter.load`` defaults) and ``averaged_from``. Older files may hold ``walking_gain``
(a removed deployment gain: ``StudentAdapter.load`` accepts 1 and refuses any other value by
name) and removed ``policy_spec`` or ``config`` fields (``RecurrentPolicy.from_spec``,
``DistillationTrainer.resume``: the same rule).

The record beside ``model.pt`` is ``model.json`` (``record_path``): the commands that produced
the student (``commands``), its distillation record (``distill``) and its data's collection
runs; provenance for people and for ``recal eval``, never read to rebuild the network.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

import torch

from .policy import RecurrentPolicy

CHECKPOINT_FORMAT = "recal-student"
#: What only a trainer reads: an exported or averaged student drops it.
TRAINING_KEYS = ("optimizer", "trainer_state")


def training_checkpoint(policy: RecurrentPolicy, optimizer: torch.optim.Optimizer, iteration: int, config,
                        data_manifest_hash: str, manifest: dict) -> dict:
    """The checkpoint dict of a distillation run at ``iteration`` (``config``: its
    ``DistillConfig``; ``manifest``: its data's, for the cloud memory and cameras the student
    must deploy with)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "encoder": policy.spec()["encoder"],
        "model": policy.state_dict(),
        "policy_spec": policy.spec(),
        "optimizer": optimizer.state_dict(),
        "iteration": iteration,
        "config": asdict(config),
        "normalizer": policy.normalizer.state_dict(),
        "data_manifest_hash": data_manifest_hash,
        # the cloud memory the data was recorded with (None: current clouds); the student
        # adapter rebuilds it (``student.memory_config``)
        "cloud_memory": manifest.get("cloud_memory"),
        # the depth sensors the data was recorded with (None: the default rig); the
        # evaluation gives the student the same cameras (``student.sensor_config``)
        "sensors": manifest.get("sensors"),
    }


def load_checkpoint(path: str, map_location: str = "cpu") -> dict:
    """A student checkpoint dict, checked for its format. A missing, empty, truncated or
    foreign file raises ValueError naming it (torch's own errors on such files range from
    EOFError to RuntimeError and UnpicklingError)."""
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no checkpoint file there")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # any unreadable file is the same bad input to the user
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"{path}: not a readable checkpoint (empty, truncated or not a torch file: {reason})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    if not isinstance(ckpt.get("policy_spec"), dict) or "model" not in ckpt:
        raise ValueError(f"{path}: a {CHECKPOINT_FORMAT} checkpoint without its policy_spec or model")
    return ckpt


def checkpoint_encoder(ckpt: dict) -> str:
    """The encoder of a loaded checkpoint (its ``encoder`` key, or its policy spec's in files
    written before the key existed)."""
    return str(ckpt.get("encoder", ckpt["policy_spec"].get("encoder")))


def record_path(path: str | Path) -> Path:
    """Where the json record of the checkpoint at ``path`` lives: beside it, same stem."""
    return Path(path).with_suffix(".json")


def load_record(path: str | Path) -> dict:
    """The json record beside the checkpoint at ``path`` ({} when it has none: a trainer's
    periodic checkpoints carry no record)."""
    record = record_path(path)
    return json.loads(record.read_text()) if record.is_file() else {}


def save_checkpoint(ckpt: dict, path: str, record: dict | None = None) -> str:
    """Write ``ckpt`` to ``path`` (atomically: a reader never sees half a file) and ``record``,
    if given, as json beside it; returns the path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(ckpt, tmp)
    os.replace(tmp, path)
    if record is not None:
        record_path(path).write_text(json.dumps(record, indent=1) + "\n")
    return path


def export_checkpoint(checkpoint: str, path: str, record: dict | None = None) -> str:
    """Write ``checkpoint`` without its optimiser state to ``path`` (and ``record`` as json
    beside it): the deployable student, a third of the size, which a trainer cannot resume."""
    ckpt = load_checkpoint(checkpoint)
    for key in TRAINING_KEYS:
        ckpt.pop(key, None)
    return save_checkpoint(ckpt, path, record)


def average_checkpoints(paths: Sequence[str]) -> dict:
    """One checkpoint whose weights are the mean of those at ``paths`` (weight averaging, as in
    SWA): students of one architecture and one normaliser, e.g. the rounds of one DAgger chain
    (``--init`` keeps the normaliser) or the periodic checkpoints of one run. The normaliser,
    integer buffers and every other field come from the last path (exactly: so an average can
    be averaged again with students fine-tuned from it); ``averaged_from`` lists the paths."""
    if len(paths) < 2:
        raise ValueError(f"checkpoints: expected at least two to average, got {len(paths)}")
    ckpts = [load_checkpoint(p) for p in paths]
    last = ckpts[-1]
    spec = RecurrentPolicy.from_spec(last["policy_spec"], where=str(paths[-1])).spec()
    for path, ckpt in zip(paths, ckpts):
        if RecurrentPolicy.from_spec(ckpt["policy_spec"], where=str(path)).spec() != spec:
            raise ValueError(f"checkpoints: {path} holds another architecture than {paths[-1]}")
        if ckpt["model"].keys() != last["model"].keys():
            raise ValueError(f"checkpoints: {path} holds other weights than {paths[-1]}")
        for key, value in ckpt["model"].items():
            if key.startswith("normalizer.") and not torch.equal(value, last["model"][key]):
                raise ValueError(f"checkpoints: {path} has another normaliser ({key}) than {paths[-1]}; "
                                 "average students fine-tuned from one another")
    # the normaliser is one and the same (checked above): copied, since the mean of equal
    # float64 values can differ from them in the last bit, and a later average would refuse it
    model = {key: (torch.stack([c["model"][key] for c in ckpts]).mean(dim=0)
                   if torch.is_floating_point(value) and not key.startswith("normalizer.") else value.clone())
             for key, value in last["model"].items()}
    out = {key: value for key, value in last.items() if key not in TRAINING_KEYS}
    out.update(model=model, averaged_from=[str(p) for p in paths])
    return out
