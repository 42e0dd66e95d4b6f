"""Barrier rows in the data: recorded from the teacher's filters, carried by the shards, and
the distillation term that keeps the student's command inside them."""

import coal
import numpy as np
import pytest
import torch

from recal.digit import WBCCommand
from recal.digit.adapters import AdapterInfo
from recal.learning import (ChunkDataset, DAggerCollector, DistillConfig, DistillationTrainer, RecurrentPolicy,
                            ShardWriter, barrier_record, teacher_rows, unsafe_steps)
from recal.learning.dataset import INACTIVE_ROW
from recal.learning.synthetic import synthetic_observation
from recal.safety import BaseFilterConfig, BaseVelocityFilter, PrimitiveObstacles, ProtectedGeometry
from recal.safety.barriers import BarrierRows
from recal.safety.toy_models import single_primitive


def rows_of(G, h):
    G, h = np.asarray(G, float), np.asarray(h, float)
    return BarrierRows(G, h, np.zeros(len(h), int), np.zeros((len(h), 3)))


def cmd(*base):
    """A 12-d command with these leading components."""
    return np.concatenate([base, np.zeros(12 - len(base))])


def row(g, h):
    return np.concatenate([np.pad(np.asarray(g, float), (0, 12 - len(g))), [h]])


def test_barrier_record_keeps_the_least_slack_rows_with_unit_gradients():
    G = [[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, -3.0, 0.0], [0.0, 0.0, 1.0]]
    out = barrier_record(G, [1.0, 5.0, 0.3, 4.0], cmd(0.4), 3)
    assert out.shape == (3, 13) and out.dtype == np.float32
    # slacks at u: row 0 (0.5 - 0.4 = 0.1), row 2 (0.1 - 0), row 3 (4); the zero row is dropped
    np.testing.assert_allclose(out[0], row([1.0], 0.5))
    np.testing.assert_allclose(out[1], row([0.0, -1.0], 0.1))
    np.testing.assert_allclose(out[2], row([0.0, 0.0, 1.0], 4.0))
    padded = barrier_record(G, [1.0, 5.0, 0.3, 4.0], cmd(0.4), 6)
    np.testing.assert_array_equal(padded[3:], np.tile(INACTIVE_ROW, (3, 1)))
    np.testing.assert_array_equal(barrier_record(None, None, cmd(), 2), np.tile(INACTIVE_ROW, (2, 1)))
    with pytest.raises(ValueError, match="G"):
        barrier_record(np.ones((2, 13)), [0.0, 0.0], cmd(), 2)


def test_the_base_filters_command_meets_its_recorded_rows():
    model, gmodel = single_primitive("sphere", (0.1,))
    flt = BaseVelocityFilter(ProtectedGeometry(model, gmodel), BaseFilterConfig(dt=0.02, a_max=None, d_min=0.05))
    wall = PrimitiveObstacles([coal.Box(0.2, 4.0, 4.0)], [np.array([0.35, 0.0, 0.0])], ["wall"])
    res = flt.filter(np.zeros(0), [1.0, 0.3, 0.0], wall)
    assert res.rows is not None and len(res.rows.h) > 0
    G, h = teacher_rows(AdapterInfo(base_result=res))
    record = barrier_record(G, h, cmd(*res.command), 8)
    slack = record[:, 12] - record[:, :12] @ cmd(*res.command)
    assert slack.min() >= -1e-6 and slack.min() < 1e-4      # it brakes onto its binding row, not past it
    nominal = barrier_record(G, h, cmd(1.0, 0.3), 8)[0]
    assert nominal[:12] @ cmd(1.0, 0.3) > nominal[12]       # the nominal lay outside it


def _write(writer, n_steps, make_command, barrier=None, seed=0):
    rng = np.random.default_rng(seed)
    writer.begin_episode(f"e{seed}", task="adaptive-arm", level="hard", seed=seed)
    for _ in range(n_steps):
        writer.add(synthetic_observation(8, rng), make_command(vx=0.5), rng.normal(size=12), barrier=barrier)
    writer.end_episode()


def test_shards_carry_rows_and_folders_without_them_get_inactive_rows(tmp_path, make_command):
    with_rows, without = tmp_path / "rows", tmp_path / "plain"
    record = barrier_record([[1.0, 0.0, 0.0]], [0.2], cmd(), 4)
    with ShardWriter(str(with_rows), barrier_rows=4) as w:
        _write(w, 10, make_command, record, seed=1)
        _write(w, 5, make_command, None, seed=2)           # a step without rows: all inactive
    with ShardWriter(str(without)) as w:
        _write(w, 7, make_command, seed=3)
        with pytest.raises(ValueError, match="barrier"):
            w.begin_episode("x")
            w.add(synthetic_observation(8), make_command(), np.zeros(12), barrier=record)
    with pytest.raises(ValueError, match="barrier_rows"):
        ShardWriter(str(with_rows), barrier_rows=8)         # resuming with another count is refused
    w = ShardWriter(str(tmp_path / "bad"), barrier_rows=4)
    w.begin_episode("y")
    with pytest.raises(ValueError, match="barrier"):
        w.add(synthetic_observation(8), make_command(), np.zeros(12), barrier=np.zeros((4, 4)))

    assert ChunkDataset(str(without)).barrier_rows == 0 and "barrier" not in ChunkDataset(str(without))[0]
    data = ChunkDataset([str(with_rows), str(without)])
    assert data.barrier_rows == 4 and data.manifest["barrier_rows"] == 4
    by_seed = {e["seed"]: i for i, e in enumerate(data.episodes)}
    first = data[data.episode_chunks[by_seed[1]][0]]
    assert first["barrier"].shape == (64, 4, 13)
    np.testing.assert_array_equal(first["barrier"][:10].numpy(), np.broadcast_to(record, (10, 4, 13)))
    for seed in (2, 3):
        item = data[data.episode_chunks[by_seed[seed]][0]]
        n = int(item["mask"].sum())
        np.testing.assert_array_equal(item["barrier"][:n].numpy(), np.broadcast_to(INACTIVE_ROW, (n, 4, 13)))


class RowTeacher:
    """Brakes to 0.2 m/s and reports the barrier row it braked onto, as the base filter does."""

    rows = rows_of([[0.02, 0.0, 0.0], [0.0, 0.02, 0.0]], [0.004, 0.01])

    def reset(self, observation):
        pass

    def adapt(self, observation, command, privileged):
        class Result:
            rows = RowTeacher.rows
        return WBCCommand((0.2, 0.0), 0.0, command.eta, observation.joint_pos[12:20]), AdapterInfo(base_result=Result())


def test_the_collector_records_the_teachers_rows_at_its_label(tmp_path, make_command):
    writer = ShardWriter(str(tmp_path), barrier_rows=3)
    dagger = DAggerCollector(RowTeacher(), writer)
    obs = synthetic_observation(8)
    dagger.begin_episode(obs, "ep")
    for _ in range(4):
        dagger.step(obs, make_command(vx=0.8), privileged=None)
    dagger.end_episode()
    writer.close()
    item = ChunkDataset(str(tmp_path))[0]
    label = np.concatenate([[0.2, 0.0, 0.0], item["label"][0, 3:].numpy()])
    expected = barrier_record(RowTeacher.rows.G, RowTeacher.rows.h, label, 3)
    np.testing.assert_allclose(item["barrier"][:4].numpy(), np.broadcast_to(expected, (4, 3, 13)))
    np.testing.assert_allclose(expected[0], row([1.0], 0.2))   # binding at the label: zero slack


def _vx_episodes(path, make_command, step):
    """Six 40-step episodes against the row v_x <= 0.3; ``step(rng)`` gives a step's (label v_x,
    executed v_x or None)."""
    record = barrier_record([[1.0]], [0.3], cmd(), 2)
    rng = np.random.default_rng(0)
    with ShardWriter(str(path), barrier_rows=2) as w:
        for ep in range(6):
            w.begin_episode(ep, task="adaptive-arm", level="hard", seed=ep)
            for _ in range(40):
                obs = synthetic_observation(8, rng)
                vx, acted = step(rng)
                label = np.concatenate([[vx, 0.0, 0.0, 1.0], obs.joint_pos[12:20]])
                executed = None if acted is None else np.concatenate([[acted, 0.0, 0.0, 1.0], obs.joint_pos[12:20]])
                w.add(obs, make_command(vx=0.5), label, blind=label, barrier=record, executed=executed)
            w.end_episode()
    return ChunkDataset(str(path))


def _trained_vx_mean(data, **loss_options) -> float:
    """Mean v_x of a small student trained 120 iterations on ``data`` with these DistillConfig options."""
    torch.manual_seed(0)
    policy = RecurrentPolicy("recal", proj_dim=32, hidden_size=32, encoder_kwargs=dict(d_model=16, heads=2, out_dim=32))
    config = DistillConfig(batch_size=4, lr=3e-3, lr_min=3e-4, total_iterations=120, normalizer_chunks=8,
                           log_every=0, checkpoint_every=0, progress=False, **loss_options)
    DistillationTrainer(policy, data, config).learn(120)
    batch = {k: torch.stack([data[i][k] for i in range(len(data))]) for k in data[0]}
    with torch.no_grad():
        pred, _ = policy({k: batch[k] for k in policy.feature_keys}, reset=batch["chunk"] == 0)
    return float(pred[..., 0][batch["mask"]].mean())


def test_unsafe_steps_are_those_whose_executed_command_leaves_a_row_by_more_than_the_tolerance():
    rows = torch.tensor(np.array([[row([1.0], 0.3), row([0.0, 1.0], 0.1)]] * 4), dtype=torch.float32)
    executed = torch.tensor(np.array([cmd(0.2), cmd(0.305), cmd(0.35), cmd(0.0, 0.2)]), dtype=torch.float32)
    assert unsafe_steps(executed, rows).tolist() == [False, False, True, True]
    not_recorded = torch.full((1, 12), float("nan"))
    assert unsafe_steps(not_recorded, rows[:1]).tolist() == [False]


def test_the_unsafe_step_weight_pulls_the_student_toward_the_labels_of_unsafe_steps(tmp_path, make_command):
    """Indistinguishable steps, half labelled v_x = 0.2 where the acting command (0.5) crossed a
    row v_x <= 0.3, half labelled 0.6 where it (0.1) did not: the weight moves the student's v_x
    toward the unsafe steps' label."""
    data = _vx_episodes(tmp_path, make_command, lambda rng: (0.2, 0.5) if rng.random() < 0.5 else (0.6, 0.1))
    means = {factor: _trained_vx_mean(data, unsafe_step_weight=factor) for factor in (1.0, 6.0)}
    assert means[6.0] < 0.3 and means[6.0] < means[1.0] - 0.08


def test_an_unsafe_step_weight_on_data_without_rows_is_refused(tmp_path, make_command):
    with ShardWriter(str(tmp_path)) as w:
        _write(w, 5, make_command)
    policy = RecurrentPolicy("recal", proj_dim=32, hidden_size=32, encoder_kwargs=dict(d_model=16, heads=2, out_dim=32))
    with pytest.raises(ValueError, match="unsafe_step_weight"):
        DistillationTrainer(policy, ChunkDataset(str(tmp_path)), DistillConfig(batch_size=2, progress=False,
                                                                               unsafe_step_weight=3.0))
