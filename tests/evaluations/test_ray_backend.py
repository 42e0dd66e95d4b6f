"""The Ray backend runs the same episodes as the local one: the same records, the same shards,
and the same resume (each episode once).

Ray runs in a fresh process forked from a clean forkserver, never in the test process itself:
a process that has started Ray must not fork (later tests fork local workers)."""

import json
import multiprocessing as mp

import numpy as np
import pytest

pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")

from recal.evaluations.backends import Backend  # noqa: E402
from recal.evaluations.table import VOLATILE_FIELDS  # noqa: E402


def _in_fresh_process(fn, *args):
    """``fn(*args)`` in a fresh (non-daemonic: it forks workers of its own) forkserver child."""
    context = mp.get_context("forkserver")
    receive, send = context.Pipe(duplex=False)
    child = context.Process(target=_call, args=(send, fn, args))
    child.start()
    send.close()
    try:
        ok, value = receive.recv()
    finally:
        child.join()
    if not ok:
        raise AssertionError(f"in the fresh process: {value}")
    return value


def _call(send, fn, args):
    import traceback

    try:
        send.send((True, fn(*args)))
    except BaseException:
        send.send((False, traceback.format_exc()))


def _strip(records):
    return [{k: v for k, v in r.items() if k not in VOLATILE_FIELDS} for r in records]


def _evaluations(root: str) -> tuple[list, list, list]:
    """A local evaluation, then the same grid on Ray: stopped after one episode per cell and
    resumed. Returns both runs' records and the Ray run's results.jsonl records."""
    from pathlib import Path

    import ray

    from recal.evaluations.runner import run_eval

    root = Path(root)
    grid = ("blind,teacher", "frozen-arm,reach", "easy")
    local = run_eval(*grid, 2, 5, 2, root / "local")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_eval(*grid, 1, 5, 2, root / "ray", backend="ray")
        resumed = run_eval(*grid, 2, 5, 2, root / "ray", backend="ray")
    finally:
        ray.shutdown()
    lines = [json.loads(x) for x in (root / "ray" / "results.jsonl").read_text().splitlines()]
    return _strip(local), _strip(resumed), lines


def _collections(root: str) -> tuple[dict, dict]:
    from pathlib import Path

    import ray

    from recal.evaluations.collect import run_collect

    root = Path(root)
    a = run_collect("reach", "easy", 2, seed=3, workers=2, out=root / "local", progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        b = run_collect("reach", "easy", 2, seed=3, workers=2, out=root / "ray", progress=False, backend="ray")
    finally:
        ray.shutdown()
    return a, b


def test_an_evaluation_on_ray_gives_the_local_records_and_resumes_each_episode_once(tmp_path):
    local, resumed, lines = _in_fresh_process(_evaluations, str(tmp_path))
    assert resumed == local
    keys = [(r["task"], r["level"], r["method"], r["seed"]) for r in lines]
    assert len(keys) == len(set(keys)) == 8                       # each episode once


def test_a_collection_on_ray_writes_the_local_shards(tmp_path):
    from recal.learning import ChunkDataset

    a, b = _in_fresh_process(_collections, str(tmp_path))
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
