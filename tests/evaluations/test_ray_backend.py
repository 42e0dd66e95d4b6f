"""The Ray backend runs the same episodes as the local one: the same records, the same shards,
and the same resume (each episode once)."""

import json

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")

from recal.evaluations.backends import Backend  # noqa: E402
from recal.evaluations.collect import run_collect  # noqa: E402
from recal.evaluations.runner import run_eval  # noqa: E402
from recal.evaluations.table import VOLATILE_FIELDS  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _strip(records):
    return [{k: v for k, v in r.items() if k not in VOLATILE_FIELDS} for r in records]


def test_an_evaluation_on_ray_gives_the_local_records_and_resumes_each_episode_once(tmp_path, local_ray):
    grid = ("blind,teacher", "frozen-arm,reach", "easy")
    local = run_eval(*grid, 2, 5, 2, tmp_path / "local")
    # a run stopped after its first episode per cell, then resumed on the cluster
    run_eval(*grid, 1, 5, 2, tmp_path / "ray", backend="ray")
    resumed = run_eval(*grid, 2, 5, 2, tmp_path / "ray", backend="ray")
    assert _strip(resumed) == _strip(local)
    lines = [json.loads(x) for x in (tmp_path / "ray" / "results.jsonl").read_text().splitlines()]
    keys = [(r["task"], r["level"], r["method"], r["seed"]) for r in lines]
    assert len(keys) == len(set(keys)) == 8                       # each episode once


def test_a_collection_on_ray_writes_the_local_shards(tmp_path, local_ray):
    from recal.learning import ChunkDataset

    a = run_collect("reach", "easy", 2, seed=3, workers=2, out=tmp_path / "local", progress=False)
    b = run_collect("reach", "easy", 2, seed=3, workers=2, out=tmp_path / "ray", progress=False, backend="ray")
    assert a["failed"] == b["failed"] == []
    assert sorted(e["id"] for e in a["episodes"]) == sorted(e["id"] for e in b["episodes"])
    da, db = ChunkDataset(str(tmp_path / "local")), ChunkDataset(str(tmp_path / "ray"))
    others = {e["id"]: e for e in db.episodes}
    for e in da.episodes:
        x, y = _steps(da, e), _steps(db, others[e["id"]])
        assert x.keys() == y.keys() and len(x["command"]) == e["length"]
        for key in x:
            np.testing.assert_array_equal(x[key].numpy(), y[key].numpy(), err_msg=key)


def _steps(dataset, episode):
    """Every recorded array of one episode, from its shard."""
    shard = dataset._shard(episode)
    lo, hi = episode["start"], episode["start"] + episode["length"]
    return {k: v[lo:hi] for k, v in shard.items() if k != "episode"}


def test_a_bad_backend_is_named():
    with pytest.raises(ValueError, match="backend"):
        Backend("slurm")
    with pytest.raises(ValueError, match="address"):
        Backend("local", 1, "auto")
