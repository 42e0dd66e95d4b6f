"""An episode of recal collect must not depend on what the worker played before it (issue 42):
``--episodes 1`` of a cell, or a resumed collection, must record the same episode bit for bit
as the full uninterrupted run. The state an episode carried over was Coal's: the Box support
function's ``inflate``, set by the first query of the process (``recal.safety.coal_state``),
which the worker now resets before every episode."""

import subprocess
import sys

import torch

from recal.evaluations.collect import run_collect
from recal.learning import ChunkDataset

EPISODE = "carrying/hard/10000000"


def _steps(folder, episode_id: str) -> dict[str, torch.Tensor]:
    data = ChunkDataset(str(folder))
    (e,) = [e for e in data.episodes if e["id"] == episode_id]
    shard = data._shard(e)
    return {k: v[e["start"]: e["start"] + e["length"]] for k, v in shard.items() if k != "episode"}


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
