"""Benchmarks of the students: batch-1 inference and distillation throughput (``recal bench student``).

Timings are measured here and reported by the bench command, never asserted by tests
(DESIGN.md section 9). Inputs are synthetic (:mod:`.synthetic`), so no simulator runs; the
shipped student in real episodes is timed by ``recal.evaluations.bench``.
"""

from __future__ import annotations

import resource
import tempfile
import time
from typing import Any

import numpy as np
import torch

from recal.digit.cloud_memory import CloudMemoryConfig
from recal.digit.types import Command

from .dataset import ChunkDataset, ShardWriter
from .distill import DistillConfig, DistillationTrainer
from .policy import RecurrentPolicy
from .student import StudentAdapter
from .synthetic import synthetic_observation, walking_observations


def benchmark_inference(encoder: str, n_points: int = 1024, iterations: int = 200, warmup: int = 20,
                        return_attention: bool = False, threads: int | None = 1,
                        memory: CloudMemoryConfig | None = None, runtime: str = "eager",
                        points: int | None = None) -> dict[str, Any]:
    """p50 / p99 / mean [ms] of one batch-1 ``StudentAdapter.adapt`` on CPU (features, network,
    clipping) for an untrained policy with ``encoder``. threads: torch intra-op threads for the
    measurement (restored after; default 1, the deployment setting: batch-1 ops are too small
    to split, and a descheduled second OpenMP thread stalls every op); None keeps the current one.
    memory: a student with this cloud memory, fed ``walking_observations`` (the memory's cost
    included; ``mean_remembered`` says how many remembered points it packed). runtime: the
    adapter's (``RUNTIMES``; a graph is built during the warm-up). points: the adapter reads that many of
    the ``n_points`` per step (``StudentAdapter(points=...)``; the draw included)."""
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        adapter = StudentAdapter(RecurrentPolicy(encoder), return_attention=return_attention, memory=memory,
                                 runtime=runtime, points=points)
        observations = (walking_observations(n_points, steps=warmup + iterations) if memory is not None
                        else [synthetic_observation(n_points, np.random.default_rng(0))] * (warmup + iterations))
        cmd = Command((0.5, 0.0), 0.2, 1.0, (0.3, -0.25, 0.0), (0.3, 0.25, 0.0))
        adapter.reset(observations[0])
        for obs in observations[:warmup]:
            adapter.adapt(obs, cmd)
        times = np.empty(iterations)
        remembered = np.zeros(iterations)
        for k, obs in enumerate(observations[warmup:]):
            t0 = time.perf_counter()
            _, info = adapter.adapt(obs, cmd)
            times[k] = time.perf_counter() - t0
            remembered[k] = info.n_remembered or 0
        ms = times * 1e3
        return {"encoder": encoder, "n_points": n_points, "iterations": iterations,
                "threads": torch.get_num_threads(), "return_attention": return_attention,
                "memory": memory is not None, "runtime": adapter.runtime, "points": points,
                "mean_remembered": float(remembered.mean()),
                "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                "mean_ms": float(ms.mean())}
    finally:
        torch.set_num_threads(previous)


def benchmark_training(encoder: str = "recal", batch_size: int = 16, iterations: int = 6, warmup: int = 2,
                       n_points: int = 1024, train_points: int | None = None, threads: int | None = None,
                       seed: int = 0) -> dict:
    """Training throughput of a default-size student on a small synthetic data set written
    to a temporary folder (the real data path: shards, chunks, lanes, normaliser, AdamW).

    Returns ``train_samples_per_s`` (labelled control steps per second, padding excluded),
    ``iteration_s`` (mean), and the process's peak resident memory [MB] so far.
    """
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        rng = np.random.default_rng(seed)
        with tempfile.TemporaryDirectory() as root:
            with ShardWriter(root, shard_episodes=8, teacher="synthetic") as writer:
                for ep in range(max(2, batch_size // 2)):
                    writer.begin_episode(ep, task="synthetic", seed=ep)
                    for _ in range(256):
                        obs = synthetic_observation(n_points, rng)
                        cmd = Command((0.5, 0.0), 0.0, 1.0, (0.3, -0.25, 0.0), (0.3, 0.25, 0.0))
                        label = np.concatenate([[0.5, 0.0, 0.0, 1.0], obs.joint_pos[12:20]])
                        writer.add(obs, cmd, label, blind=label)
                    writer.end_episode()
            torch.manual_seed(seed)
            config = DistillConfig(batch_size=batch_size, total_iterations=warmup + iterations, normalizer_chunks=8,
                                   log_every=0, checkpoint_every=0, progress=False, seed=seed,
                                   train_points=train_points)
            trainer = DistillationTrainer(RecurrentPolicy(encoder), ChunkDataset(root), config)
            trainer.learn(warmup)
            steps, t0 = 0, time.perf_counter()
            for _ in range(iterations):
                steps += trainer.learn(1)["steps"]
            seconds = time.perf_counter() - t0
        return {"encoder": encoder, "batch_size": batch_size, "chunk_len": config.chunk_len, "n_points": n_points,
                "train_points": train_points, "threads": torch.get_num_threads(),
                "train_samples_per_s": steps / seconds, "iteration_s": seconds / iterations,
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    finally:
        torch.set_num_threads(previous)
