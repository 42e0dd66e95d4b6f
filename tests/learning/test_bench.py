"""The students' benchmarks run and report what ``recal bench student`` reads (never timed here)."""

from recal.digit.cloud_memory import CloudMemoryConfig
from recal.learning.bench import benchmark_inference, benchmark_training


def test_benchmark_reports_percentiles():
    r = benchmark_inference("voxel", n_points=64, iterations=5, warmup=1)
    assert r["p99_ms"] >= r["p50_ms"] > 0 and r["n_points"] == 64 and r["threads"] == 1
    m = benchmark_inference("voxel", n_points=64, iterations=30, warmup=10, memory=CloudMemoryConfig(reserve=16))
    assert m["memory"] and 0 < m["mean_remembered"] <= 16     # the walking view leaves points behind
    s = benchmark_inference("voxel", n_points=64, iterations=5, warmup=1, points=16)
    assert s["points"] == 16 and s["n_points"] == 64


def test_training_benchmark_reports_throughput_on_its_synthetic_data():
    r = benchmark_training("voxel", batch_size=2, iterations=1, warmup=1, n_points=16, train_points=8, threads=1)
    assert r["train_samples_per_s"] > 0 and r["iteration_s"] > 0 and r["peak_rss_mb"] > 0
    assert (r["batch_size"], r["n_points"], r["train_points"], r["threads"]) == (2, 16, 8, 1)
