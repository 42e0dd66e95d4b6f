"""Shards on disk: writer/reader round trip, chunk padding, manifests, resuming, merging."""

import json
import os

import numpy as np
import pytest
import torch

from recal.learning import ChunkDataset, ShardWriter, label_weight, load_manifest, manifest_hash, merge_manifests
from recal.learning.synthetic import synthetic_observation


def write_episode(writer, episode_id, length, make_command, n_points=16, seed=0):
    rng = np.random.default_rng(seed)
    writer.begin_episode(episode_id, task="locomotion", level="easy", seed=seed)
    labels = []
    for t in range(length):
        label = rng.normal(size=12)
        writer.add(synthetic_observation(n_points, rng), make_command(vx=0.01 * t), label, weight=1.0 + t % 3)
        labels.append(label)
    writer.end_episode()
    return np.array(labels, dtype=np.float32)


def test_round_trip_gives_padded_64_step_chunks(tmp_path, make_command):
    writer = ShardWriter(str(tmp_path), shard_episodes=2, teacher="analytic", version="t1")
    lengths = {"a": 64, "b": 100, "c": 10}
    labels = {k: write_episode(writer, k, n, make_command, seed=i) for i, (k, n) in enumerate(lengths.items())}
    writer.close()

    manifest = merge_manifests(str(tmp_path))
    assert os.path.exists(tmp_path / "manifest.json")
    assert manifest["counts"] == {"shards": 2, "episodes": 3, "steps": 174}
    assert [s["episodes"] for s in manifest["shards"]] == [2, 1]
    assert manifest["teachers"] == ["analytic"] and manifest["seeds"] == [0, 1, 2]
    assert manifest["n_points"] == 16

    data = ChunkDataset(str(tmp_path), chunk_len=64)
    assert len(data) == 1 + 2 + 1
    by_id = {e["id"]: i for i, e in enumerate(data.episodes)}
    b_chunks = data.episode_chunks[by_id["b"]]
    first, last = data[b_chunks[0]], data[b_chunks[1]]
    assert first["mask"].all() and int(first["chunk"]) == 0 and int(last["chunk"]) == 1
    assert last["mask"][:36].all() and not last["mask"][36:].any()
    assert last["points"].shape == (64, 16, 3) and last["label"].shape == (64, 12)
    np.testing.assert_array_equal(last["label"][:36].numpy(), labels["b"][64:])
    assert (last["label"][36:] == 0).all() and not last["points_mask"][36:].any()
    c = data[data.episode_chunks[by_id["c"]][0]]
    assert int(c["mask"].sum()) == 10
    np.testing.assert_array_equal(c["weight"][:3, 0].numpy(), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(first["command"][5, 0].item(), 0.05, rtol=1e-6)   # the step order is kept


def test_a_restarted_writer_skips_done_episodes_and_continues_numbering(tmp_path, make_command):
    writer = ShardWriter(str(tmp_path), shard_episodes=1, writer_id="w3")
    write_episode(writer, 0, 5, make_command)
    write_episode(writer, 1, 5, make_command)
    writer.begin_episode(2)                       # a crash mid-episode: never written
    writer.add(synthetic_observation(16), make_command(), np.zeros(12))
    del writer

    again = ShardWriter(str(tmp_path), shard_episodes=1, writer_id="w3")
    assert again.done_episodes == {"0", "1"} and again.is_done(1) and not again.is_done(2)
    with pytest.raises(ValueError, match="already written"):
        again.begin_episode(0)
    write_episode(again, 2, 7, make_command)
    again.close()
    files = sorted(f for f in os.listdir(tmp_path) if f.startswith("shard-"))
    assert files == ["shard-w3-00000.pt", "shard-w3-00001.pt", "shard-w3-00002.pt"]
    assert load_manifest(str(tmp_path))["counts"]["steps"] == 17


def test_writers_in_separate_processes_merge_and_duplicates_are_refused(tmp_path, make_command):
    for wid, eps in (("a", ["e0", "e1"]), ("b", ["e2"])):
        with ShardWriter(str(tmp_path), writer_id=wid) as w:
            for e in eps:
                write_episode(w, e, 3, make_command)
    merged = merge_manifests(str(tmp_path))
    assert merged["counts"]["episodes"] == 3 and {w["writer"] for w in merged["writers"]} == {"a", "b"}
    h = manifest_hash(str(tmp_path))
    assert h == manifest_hash(merged) == ChunkDataset(str(tmp_path)).manifest_hash()

    with ShardWriter(str(tmp_path), writer_id="c") as w:
        write_episode(w, "e3", 3, make_command)
    assert manifest_hash(str(tmp_path)) != h                    # more data, another hash
    with ShardWriter(str(tmp_path), writer_id="d") as w:
        write_episode(w, "e0", 3, make_command)
    with pytest.raises(ValueError, match="e0"):
        load_manifest(str(tmp_path))


def test_writer_validates_its_input(tmp_path, make_command):
    w = ShardWriter(str(tmp_path))
    with pytest.raises(RuntimeError, match="begin_episode"):
        w.add(synthetic_observation(16), make_command(), np.zeros(12))
    w.begin_episode("x")
    with pytest.raises(ValueError, match="label"):
        w.add(synthetic_observation(16), make_command(), np.full(12, np.nan))
    w.add(synthetic_observation(16), make_command(), np.zeros(12))
    with pytest.raises(ValueError, match="points"):
        w.add(synthetic_observation(17), make_command(), np.zeros(12))
    with pytest.raises(ValueError, match="writer_id"):
        ShardWriter(str(tmp_path), writer_id="a/b")


def test_shard_files_are_plain_torch_dicts(tmp_path, make_command):
    with ShardWriter(str(tmp_path)) as w:
        write_episode(w, "e", 4, make_command)
    shard = torch.load(tmp_path / "shard-w0-00000.pt", weights_only=True)
    assert shard["points"].dtype == torch.float32 and shard["points_mask"].dtype == torch.bool
    assert shard["label"].shape == (4, 12) and shard["episode"].tolist() == [0, 0, 0, 0]
    assert json.loads((tmp_path / "manifest-w0.json").read_text())["episodes"][0]["length"] == 4


def test_label_weight_grows_with_the_teacher_deviation():
    blind = np.zeros(12)
    assert np.all(label_weight(blind, blind) == 1.0)
    teacher = blind.copy()
    teacher[0] = -0.5          # base braked hard
    teacher[9] = 0.05          # right arm moved a little
    w = label_weight(blind, teacher)
    np.testing.assert_allclose(w[:3], 5.0)
    np.testing.assert_allclose(w[3], 1.0)
    np.testing.assert_allclose(w[4:8], 1.0)
    np.testing.assert_allclose(w[8:], 1.0 + 4.0 * 0.5)
    with pytest.raises(ValueError, match="blind_vector"):
        label_weight(np.zeros(11), blind)


def test_several_folders_are_one_data_set_with_their_episodes_in_place(tmp_path, make_command):
    teacher_dir, dagger_dir = str(tmp_path / "teacher"), str(tmp_path / "dagger")
    with ShardWriter(teacher_dir, shard_episodes=1, teacher="analytic") as w:    # both writers are "w0":
        a = write_episode(w, "a", 70, make_command, seed=1)                      # shard names repeat
    with ShardWriter(dagger_dir, shard_episodes=1, teacher="analytic") as w:
        b = write_episode(w, "b", 30, make_command, seed=2)
    data = ChunkDataset([teacher_dir, dagger_dir])
    assert data.manifest["sources"] == [teacher_dir, dagger_dir]
    assert data.manifest["counts"] == {"shards": 2, "episodes": 2, "steps": 100}
    assert len(data) == 3                                                        # 64 + 6, then 30
    np.testing.assert_array_equal(data[0]["label"].numpy(), a[:64])
    np.testing.assert_array_equal(data[2]["label"][:30].numpy(), b)
    assert data.manifest_hash() not in (manifest_hash(teacher_dir), manifest_hash(dagger_dir))
    assert ChunkDataset([teacher_dir]).manifest_hash() == manifest_hash(teacher_dir)
    with pytest.raises(ValueError, match="two folders"):
        ChunkDataset([teacher_dir, teacher_dir])


def test_the_executed_command_of_each_step_is_recorded_unshifted_across_chunks(tmp_path, make_command):
    """ChunkDataset's ``executed``: the command executed at each step, the chunk's own rows."""
    rng = np.random.default_rng(0)
    writer = ShardWriter(str(tmp_path / "rec"))
    writer.begin_episode("a")
    executed = rng.normal(size=(70, 12)).astype(np.float32)
    for t in range(70):
        writer.add(synthetic_observation(8, rng), make_command(), rng.normal(size=12), executed=executed[t])
    writer.end_episode()
    writer.close()
    first, second = ChunkDataset(str(tmp_path / "rec"))[0], ChunkDataset(str(tmp_path / "rec"))[1]
    np.testing.assert_array_equal(first["executed"].numpy(), executed[:64])
    np.testing.assert_array_equal(second["executed"][:6].numpy(), executed[64:])
    assert "previous" not in first                    # no student reads the step before's any more
