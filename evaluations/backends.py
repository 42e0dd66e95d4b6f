"""Where episodes run: local processes (the default) or a Ray cluster (``pip install -e ".[ray]"``).

An episode (``recal eval``) or a worker's share of episodes (``recal collect``) is the unit of
work. Results come back to the process that started the run, which alone writes the results
file (``results.jsonl``) or merges the manifests, so a run resumes the same way whichever
backend ran it, and an interrupted Ray run resumes locally or the other way round.

Ray: ``address`` None starts a local Ray instance with ``workers`` CPUs; ``"auto"`` joins the
cluster this machine belongs to (``ray start --head`` here, ``ray start --address HEAD:6379`` on
every worker node); ``"ray://HEAD:10001"`` connects through Ray Client. Ray keeps its worker
processes between tasks, so what a worker builds once (a compiled student, the numba kernels)
serves its later episodes, as in a local worker. Every worker needs the package installed (the
same commit) and any third-party assets a method reads at the same path; collection workers
write their shards into ``--out``, which must therefore be a folder every node sees (a shared
filesystem). See docs/cluster.md.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
from dataclasses import dataclass
from functools import partial
from typing import Callable, Iterable, Iterator

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Backend:
    """name: "local" or "ray"; workers: local processes, or Ray tasks in flight at once (and the
    CPUs of a Ray instance started here); address: the Ray cluster to join (None: start one here)."""

    name: str = "local"
    workers: int = 1
    address: str | None = None

    def __post_init__(self):
        if self.name not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {self.name!r}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers: must be an integer of at least 1, got {self.workers!r}")
        if self.address is not None and self.name != "ray":
            raise ValueError("address: only the ray backend joins a cluster (add --backend ray)")

    def map_unordered(self, fn: Callable, jobs: Iterable, initializer: Callable | None = None) -> Iterator:
        """``fn(job)`` for every job, results in the order they finish. ``initializer`` runs once
        in each local worker process (Ray workers are set up by Ray)."""
        jobs = list(jobs)
        if not jobs:
            return iter(())
        if self.name == "ray":
            return _ray_map(fn, jobs, self.workers, self.address)
        if self.workers == 1:
            return map(fn, jobs)
        if _ray_running():
            raise ValueError("backend: this process runs Ray, and forking local workers from it is unsafe "
                             "(use --backend ray, or --workers 1)")
        return _pool_map(fn, jobs, self.workers, initializer)


def _ray_running() -> bool:
    import sys

    ray = sys.modules.get("ray")
    return ray is not None and ray.is_initialized()


def _pool_map(fn, jobs, workers, initializer) -> Iterator:
    with mp.get_context("fork").Pool(workers, initializer=partial(_local_worker, os.getpid(), initializer)) as pool:
        yield from pool.imap_unordered(fn, jobs, chunksize=1)


def _local_worker(parent: int, initializer: Callable | None) -> None:
    die_with(parent)
    if initializer is not None:
        initializer()


def die_with(parent: int) -> None:
    """End this process when ``parent`` (the process that started it) ends, even by SIGKILL
    (Linux ``PR_SET_PDEATHSIG``), so a killed run leaves no worker writing into its folder or
    spending the machine; elsewhere a no-op. Every local worker and pipeline stage calls it."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it ended before the request took effect
        os._exit(1)


def connect_ray(workers: int, address: str | None):
    """Ray, initialised once per process: joined to ``address``, or a local instance with
    ``workers`` CPUs. ImportError names the extra to install."""
    try:
        import ray
    except ImportError as exc:
        raise ValueError("backend: ray is not installed (pip install -e \".[ray]\")") from exc
    if not ray.is_initialized():
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    return ray


def _apply(fn: Callable, job):
    """A Ray task: ``fn(job)`` (Ray's remote functions must be plain functions, not partials)."""
    return fn(job)


def _ray_map(fn, jobs, workers, address) -> Iterator:
    """Submit ``workers`` tasks at a time (one CPU each) and yield each result as it finishes; on
    an interruption the tasks still running are cancelled."""
    ray = connect_ray(workers, address)
    task = ray.remote(num_cpus=1, max_retries=0)(_apply)
    shared = ray.put(fn)  # one copy of the function (and the configuration it carries) for every task
    pending = list(reversed(jobs))
    running = []
    try:
        while pending or running:
            while pending and len(running) < workers:
                running.append(task.remote(shared, pending.pop()))
            done, running = ray.wait(running, num_returns=1)
            yield ray.get(done[0])
    finally:
        for ref in running:
            ray.cancel(ref, force=True)
