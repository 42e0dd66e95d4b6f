"""An episode of recal collect must not depend on what the worker played before it (issue 42):
``--episodes 1`` of a cell, or a resumed collection, must record the same episode bit for bit
as the full uninterrupted run. Still open, so this reproduction is a strict xfail."""

import subprocess
import sys

import pytest
import torch

from recal.evaluations.collect import run_collect
from recal.learning import ChunkDataset

EPISODE = "carrying/hard/10000000"


def _steps(folder, episode_id: str) -> dict[str, torch.Tensor]:
    data = ChunkDataset(str(folder))
    (e,) = [e for e in data.episodes if e["id"] == episode_id]
    shard = data._shard(e)
    return {k: v[e["start"]: e["start"] + e["length"]] for k, v in shard.items() if k != "episode"}


@pytest.mark.xfail(strict=True, reason=(
    "issue 42, open: process state carried across episodes. Bisected: the coal.distance calls of one "
    "episode (a blind frozen-arm episode's clearance monitor alone suffices) change a later carrying "
    "episode in the same process from step 49 (barrier rows 6e-8, then the physics; 628 steps instead "
    "of 621). Ruled out: the worker's kinematics and blind IK, the teachers, numba's compiled "
    "signatures, default configs, heap layout, gc, safety's chain and zero-remainder caches, "
    "pinocchio's RNG"))
def test_an_episode_records_the_same_after_another_episode_as_in_a_fresh_process(tmp_path):
    alone = tmp_path / "alone"  # a fresh interpreter: what --episodes 1 of the cell records
    subprocess.run([sys.executable, "-c", "from recal.evaluations.collect import run_collect; "
                    f"run_collect('carrying', 'hard', 1, seed=0, workers=1, out={str(alone)!r}, progress=False)"],
                   check=True)
    full = tmp_path / "full"
    run_collect("frozen-arm,carrying", "hard", 1, seed=0, workers=1, out=full, progress=False)
    a, b = _steps(full, EPISODE), _steps(alone, EPISODE)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].shape == b[key].shape and torch.equal(a[key].nan_to_num(), b[key].nan_to_num()), key
