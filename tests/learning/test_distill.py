"""Distillation on synthetic data: the loss falls, checkpoints round-trip, resuming continues."""

import csv
import math

import numpy as np
import pytest
import torch

from recal.digit import Command
from recal.learning import (ChunkDataset, DistillConfig, DistillationTrainer, RecurrentPolicy, ShardWriter,
                            StudentAdapter, cosine_lr)
from recal.learning.distill import stationary_weighting
from recal.learning.features import FEATURE_KEYS
from recal.learning.synthetic import synthetic_observation

N_POINTS = 24


def synthetic_label(obs, cmd) -> np.ndarray:
    """A teacher that brakes and lifts the right elbow as the right hand nears a point."""
    pts = obs.points[obs.points_mask]
    d = np.min(np.linalg.norm(pts - obs.queries[8], axis=1)) if len(pts) else 10.0
    near = 1.0 - np.tanh(3.0 * d)
    label = np.concatenate([cmd.v, [cmd.omega, cmd.eta], obs.joint_pos[12:20]])
    label[0] *= 1.0 - near
    label[4 + 7] += 0.5 * near
    return label


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill")
    rng = np.random.default_rng(0)
    with ShardWriter(str(root), shard_episodes=4, teacher="synthetic") as w:
        for ep in range(12):
            w.begin_episode(ep, task="locomotion", level="easy", seed=ep)
            for _ in range(int(rng.integers(40, 100))):
                obs = synthetic_observation(N_POINTS, rng)
                cmd = Command((rng.uniform(0, 1), 0.0), rng.uniform(-0.3, 0.3), 1.0, (0.3, -0.2, 0), (0.3, 0.2, 0))
                blind = np.concatenate([cmd.v, [cmd.omega, cmd.eta], obs.joint_pos[12:20]])
                w.add(obs, cmd, synthetic_label(obs, cmd), blind=blind)
            w.end_episode()
    return str(root)


def small_policy():
    return RecurrentPolicy("recal", proj_dim=64, hidden_size=64, encoder_kwargs=dict(d_model=32, heads=4, out_dim=64))


CONFIG = DistillConfig(batch_size=8, lr=3e-3, lr_min=3e-4, total_iterations=150, normalizer_chunks=32,
                       log_every=5, checkpoint_every=0, progress=False)


def eval_loss(trainer, data):
    batch = {k: torch.stack([data[i][k] for i in range(len(data))]) for k in data[0]}
    with torch.no_grad():
        return float(trainer.loss(batch)[0])


def test_distillation_fits_a_geometry_dependent_teacher_and_round_trips(data_dir, tmp_path):
    data = ChunkDataset(data_dir)
    trainer = DistillationTrainer(small_policy(), data, CONFIG, log_dir=str(tmp_path / "run"))
    trainer.fit_normalizer()
    before = eval_loss(trainer, data)
    trainer.learn(150)
    after = eval_loss(trainer, data)
    assert after < 0.25 * before, (before, after)

    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert len(rows) == 30 and int(rows[-1]["iteration"]) == 150

    path = trainer.save(str(tmp_path / "student.pt"))
    ckpt = torch.load(path, weights_only=True)
    assert {"model", "optimizer", "iteration", "config", "normalizer", "data_manifest_hash"} <= set(ckpt)
    assert ckpt["data_manifest_hash"] == data.manifest_hash() and ckpt["iteration"] == 150

    adapter = StudentAdapter.load(path)
    chunk = data[0]
    feats = {k: chunk[k][None] for k in (*FEATURE_KEYS, "blind")}
    trainer.policy.eval()
    with torch.no_grad():
        expected, _ = trainer.policy(feats)
        got, _ = adapter.policy(feats)
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_resume_continues_the_iteration_count_and_the_schedule(data_dir, tmp_path):
    data = ChunkDataset(data_dir)
    trainer = DistillationTrainer(small_policy(), data, CONFIG)
    trainer.learn(4)
    path = trainer.save(str(tmp_path / "ckpt.pt"))
    resumed = DistillationTrainer.resume(path, data)
    assert resumed.iteration == 4
    torch.testing.assert_close(resumed.policy.normalizer.mean, trainer.policy.normalizer.mean)
    metrics = resumed.learn(3)
    assert resumed.iteration == 7 and metrics["iteration"] == 7
    assert metrics["lr"] == pytest.approx(cosine_lr(6, 150, 3e-3, 3e-4))
    with pytest.raises(ValueError, match="data_manifest_hash"):
        other = DistillationTrainer(small_policy(), data, CONFIG)
        other.data_hash = "0" * 16
        other.load(path, strict_data=True)


def test_cosine_schedule_runs_from_lr_to_lr_min():
    assert cosine_lr(0, 100, 1e-4, 1e-5) == pytest.approx(1e-4)
    assert cosine_lr(50, 100, 1e-4, 1e-5) == pytest.approx(5.5e-5)
    assert cosine_lr(100, 100, 1e-4, 1e-5) == pytest.approx(1e-5)
    assert cosine_lr(500, 100, 1e-4, 1e-5) == pytest.approx(1e-5)
    assert math.isclose(DistillConfig().huber_beta, 0.1) and DistillConfig().chunk_len == 64


def test_stationary_weighting_scales_the_base_only_where_the_command_stands_still():
    weight = torch.full((2, 3, 12), 2.0)
    command = torch.zeros(2, 3, 11)
    command[0, 1, 0] = 0.3  # walking step
    command[1, 2, 2] = -0.1  # turning step
    out = stationary_weighting(weight, command, 10.0)
    still = torch.ones(2, 3, dtype=torch.bool)
    still[0, 1] = still[1, 2] = False
    torch.testing.assert_close(out[still][:, 0:3], torch.full((4, 3), 20.0))
    torch.testing.assert_close(out[~still][:, 0:3], torch.full((2, 3), 2.0))
    torch.testing.assert_close(out[..., 3:], weight[..., 3:])
    assert stationary_weighting(weight, command, 1.0) is weight


def test_stand_still_steps_weigh_the_base_error_more_and_old_runs_resume_only_at_that_weight(data_dir, tmp_path,
                                                                                           monkeypatch):
    import recal.learning.distill as distill

    data = ChunkDataset(data_dir)
    batch = {k: torch.stack([data[i][k] for i in range(4)]) for k in data[0]}
    batch["command"][..., 0:3] = 0.0  # every step stands still
    batch["label"][..., 0] += 0.05  # a base label the untrained student misses by ~5 cm/s
    torch.manual_seed(0)
    trainer = DistillationTrainer(small_policy(), data, CONFIG)
    with torch.no_grad():
        weighted = float(trainer.loss(batch)[0])
        monkeypatch.setattr(distill, "STATIONARY_BASE_WEIGHT", 1.0)
        plain = float(trainer.loss(batch)[0])
    monkeypatch.undo()
    assert weighted > 1.5 * plain
    ckpt = trainer.checkpoint()
    del ckpt["config"]["version"]                                              # an older run's config
    ckpt["config"]["stationary_base_weight"] = distill.STATIONARY_BASE_WEIGHT
    torch.save(ckpt, tmp_path / "old.pt")
    assert "stationary_base_weight" not in vars(DistillationTrainer.resume(str(tmp_path / "old.pt"), data).config)
    del ckpt["config"]["stationary_base_weight"]  # a run from before the field: the paper's weighting alone
    torch.save(ckpt, tmp_path / "older.pt")
    with pytest.raises(ValueError, match="stationary_base_weight: .*older.pt"):
        DistillationTrainer.resume(str(tmp_path / "older.pt"), data)


def test_averaging_checkpoints_means_the_weights_and_refuses_another_normaliser(data_dir, tmp_path):
    from recal.learning import average_checkpoints

    data = ChunkDataset(data_dir)
    trainer = DistillationTrainer(small_policy(), data, CONFIG)
    trainer.learn(2)
    first = trainer.save(str(tmp_path / "a.pt"))
    trainer.learn(3)
    second = trainer.save(str(tmp_path / "b.pt"))
    a, b = (torch.load(p, weights_only=True)["model"] for p in (first, second))
    averaged = average_checkpoints([first, second])
    assert averaged["averaged_from"] == [first, second] and "optimizer" not in averaged
    key = "head.weight"
    assert not torch.equal(a[key], b[key])
    torch.testing.assert_close(averaged["model"][key], (a[key] + b[key]) / 2)
    torch.save(averaged, tmp_path / "avg.pt")
    StudentAdapter.load(str(tmp_path / "avg.pt"))                 # a student like any other
    for name, value in averaged["model"].items():                 # the normaliser exactly, not a mean of it
        if name.startswith("normalizer."):
            assert torch.equal(value, b[name])
    trainer.learn(1)                                              # a third student: an average of three,
    third_round = trainer.save(str(tmp_path / "b2.pt"))           # then averaged again with another
    torch.save(average_checkpoints([first, second, third_round]), tmp_path / "avg3.pt")
    average_checkpoints([str(tmp_path / "avg3.pt"), first])
    other = DistillationTrainer(small_policy(), data, CONFIG)
    other.policy.normalizer.mean += 1.0
    third = other.save(str(tmp_path / "c.pt"))
    with pytest.raises(ValueError, match="normaliser"):
        average_checkpoints([first, third])
    with pytest.raises(ValueError, match="at least two"):
        average_checkpoints([first])


RESUME_CONFIG = DistillConfig(batch_size=4, lr=3e-3, lr_min=3e-4, total_iterations=6, normalizer_chunks=8,
                              log_every=1, checkpoint_every=3, progress=False, train_points=16)


def _logged(run) -> list[tuple[str, str, str, str]]:
    """(iteration, loss, lr, grad_norm) of every metrics.csv row, as written (exact text)."""
    with open(run / "metrics.csv") as fh:
        return [(r["iteration"], r["loss"], r["lr"], r["grad_norm"]) for r in csv.DictReader(fh)]


def _trainer(data, initial, run) -> DistillationTrainer:
    """A fresh trainer of ``RESUME_CONFIG`` from the weights ``initial``, logging into ``run``."""
    policy = small_policy()
    policy.load_state_dict(initial)
    return DistillationTrainer(policy, data, RESUME_CONFIG, log_dir=str(run))


def _runs(data, run, other) -> tuple[DistillationTrainer, DistillationTrainer]:
    """(an uninterrupted 6-iteration run in ``run``, a fresh trainer from the same weights in ``other``)."""
    initial = small_policy().state_dict()
    whole = _trainer(data, initial, run)
    whole.learn(6)
    return whole, _trainer(data, initial, other)


def _assert_same_weights(a: DistillationTrainer, b: DistillationTrainer) -> None:
    for (name, x), y in zip(a.policy.state_dict().items(), b.policy.state_dict().values()):
        assert torch.equal(x, y), name


def test_a_killed_run_resumed_from_its_latest_checkpoint_equals_the_uninterrupted_run_bit_for_bit(data_dir, tmp_path):
    data = ChunkDataset(data_dir)
    whole, killed = _runs(data, tmp_path / "whole", tmp_path / "killed")
    killed.learn(5)  # then "killed": the latest checkpoint is iteration 3's, the log holds 1..5
    assert torch.load(killed.latest_path, weights_only=True)["iteration"] == 3
    resumed = DistillationTrainer.resume(killed.latest_path, data, log_dir=str(tmp_path / "killed"))
    assert resumed.iteration == 3
    resumed.learn(3)

    assert [row[0] for row in _logged(tmp_path / "killed")] == ["1", "2", "3", "4", "5", "6"]  # each iteration once
    assert _logged(tmp_path / "killed") == _logged(tmp_path / "whole")
    _assert_same_weights(resumed, whole)
    # and the optimiser's moments, so a further resume stays on the same curve
    for x, y in zip(resumed.optimizer.state_dict()["state"].values(), whole.optimizer.state_dict()["state"].values()):
        assert all(torch.equal(x[k], y[k]) for k in x)


def test_ctrl_c_saves_the_finished_iteration_and_the_resume_goes_on_bit_for_bit(data_dir, tmp_path):
    import signal

    data = ChunkDataset(data_dir)
    whole, trainer = _runs(data, tmp_path / "whole", tmp_path / "run")
    draw = trainer._next_batch
    calls = []

    def interrupted_draw():
        calls.append(1)
        if len(calls) == 2:  # Ctrl-C arrives during the second iteration
            signal.raise_signal(signal.SIGINT)
        return draw()

    trainer._next_batch = interrupted_draw
    with pytest.raises(KeyboardInterrupt, match="iteration 2"):
        trainer.learn(6)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    assert torch.load(trainer.latest_path, weights_only=True)["iteration"] == 2
    resumed = DistillationTrainer.resume(trainer.latest_path, data, log_dir=str(tmp_path / "run"))
    resumed.learn(4)
    assert _logged(tmp_path / "run") == _logged(tmp_path / "whole")
    _assert_same_weights(resumed, whole)


def test_a_torn_last_log_row_is_dropped_on_resume(data_dir, tmp_path):
    data = ChunkDataset(data_dir)
    trainer = DistillationTrainer(small_policy(), data, RESUME_CONFIG, log_dir=str(tmp_path))
    trainer.learn(3)
    with open(tmp_path / "metrics.csv", "a") as fh:
        fh.write("4,0.12")  # a kill in the middle of writing iteration 4's row
    resumed = DistillationTrainer.resume(trainer.latest_path, data, log_dir=str(tmp_path))
    resumed.learn(1)
    assert [row[0] for row in _logged(tmp_path)] == ["1", "2", "3", "4"]
