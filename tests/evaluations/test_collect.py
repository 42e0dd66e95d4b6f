"""recal collect / recal distill end to end on one short episode."""

import json

import numpy as np
import pytest
import torch

from recal.evaluations.cli import build_parser, main
from recal.evaluations.collect import DEFAULT_BARRIER_ROWS, TRAINING_SEED_OFFSET, run_collect, training_seed
from recal.learning import ChunkDataset, StudentAdapter, load_manifest


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    manifest = run_collect("reach", "easy", 1, seed=3, workers=1, out=out, progress=False)
    return out, manifest


def test_training_seeds_never_meet_evaluation_seeds():
    # recal eval: seed * 10000 + k, with seed < 1000 in practice; training starts above all of them.
    assert training_seed(0, 0) == TRAINING_SEED_OFFSET
    assert training_seed(999, 9999) < training_seed(1000, 0)
    assert 999 * 10000 + 9999 < training_seed(0, 0)


def test_one_episode_collect_writes_a_manifest_with_the_seed_rule(data):
    out, manifest = data
    assert manifest["counts"]["episodes"] == 1 and manifest["failed"] == []
    (episode,) = manifest["episodes"]
    assert episode["task"] == "reach" and episode["seed"] == training_seed(3, 0)
    written = json.loads((out / "manifest.json").read_text())
    assert "10000000" in written["seed_rule"] and written["collection"][0]["episodes"] == 1
    writer = json.loads((out / "manifest-w0.json").read_text())
    assert writer["seed_rule"] == written["seed_rule"] and writer["n_points"] == 1024
    item = ChunkDataset(str(out))[0]
    assert item["points_mask"].any()                            # the egocentric cloud is recorded
    assert torch.isfinite(item["blind"][item["mask"]]).all()    # the blind (IK) label too


def test_collect_resumes_without_duplicating(data):
    out, _ = data
    again = run_collect("reach", "easy", 1, seed=3, workers=2, out=out, progress=False)
    assert again["counts"]["episodes"] == 1
    assert len(load_manifest(str(out))["episodes"]) == 1
    runs = [json.loads(l) for l in (out / "collect_runs.jsonl").read_text().splitlines()]
    assert runs[-1]["collected_episodes"] == 0


def test_a_resumed_collection_removes_the_temporary_files_of_a_killed_one(data):
    out, _ = data
    orphans = [out / "shard-w0-00007.pt.tmp.4242", out / "shard-w3-00000.pt.tmp.17", out / "manifest-w1.json.tmp.99"]
    for path in orphans:
        path.write_bytes(b"half a file")
    run_collect("reach", "easy", 1, seed=3, workers=1, out=out, progress=False)
    assert not any(path.exists() for path in orphans)
    assert len(load_manifest(str(out))["episodes"]) == 1   # the data itself untouched


@pytest.fixture(scope="module")
def distilled(data, tmp_path_factory):
    out, _ = data
    tmp = tmp_path_factory.mktemp("distill")
    run, export = tmp / "run", tmp / "ckpts" / "recal.pt"
    rc = main(["distill", "--encoder", "recal", "--data", str(out), "--out", str(run), "--iterations", "5",
               "--batch-size", "2", "--export", str(export)])
    assert rc == 0
    return run, export


def test_five_iteration_distill_writes_a_loadable_checkpoint(data, distilled, capsys):
    out, _ = data
    run, export = distilled
    record = json.loads((run / "distill.json").read_text())
    assert record["iterations"] == 5 and np.isfinite(record["final_loss"])
    assert record["data_manifest_hash"] == ChunkDataset(str(out)).manifest_hash()
    assert "recal distill" in record["command"]
    import torch

    assert record["device"] == ("cuda" if torch.cuda.is_available() else "cpu")  # --device auto
    exported = json.loads(export.with_suffix(".json").read_text())
    assert exported["commands"][0].startswith("recal ") and exported["commands"][-1] == record["command"]
    assert export.stat().st_size < (run / "checkpoint.pt").stat().st_size   # no optimiser state
    for path in (run / "checkpoint.pt", export):
        student = StudentAdapter.load(str(path), return_attention=False)
        assert student.checkpoint_info["iteration"] == 5
    # --resume continues to a larger total; without it an existing run is refused.
    assert main(["distill", "--data", str(out), "--out", str(run), "--iterations", "6", "--batch-size", "2",
                 "--resume"]) == 0
    assert json.loads((run / "distill.json").read_text())["iterations"] == 6
    with pytest.raises(SystemExit) as exit_info:  # the CLI turns bad input into a message and exit code 2
        main(["distill", "--data", str(out), "--out", str(run), "--iterations", "7"])
    assert exit_info.value.code == 2
    assert "--resume" in capsys.readouterr().err


def test_a_dagger_round_fine_tunes_from_a_student_on_two_data_folders(data, distilled, tmp_path, capsys):
    out, _ = data
    _, export = distilled
    dagger = tmp_path / "dagger"
    assert main(["collect", "--tasks", "reach", "--levels", "easy", "--episodes", "1", "--seed", "5", "--student",
                 str(export), "--beta", "0.5", "--out", str(dagger)]) == 0
    run, tuned = tmp_path / "r1", tmp_path / "r1.pt"
    assert main(["distill", "--data", f"{out},{dagger}", "--init", str(export), "--out", str(run), "--iterations", "2",
                 "--batch-size", "2", "--export", str(tuned)]) == 0
    record = json.loads((run / "distill.json").read_text())
    assert record["init"] == str(export) and record["data_summary"]["counts"]["episodes"] == 2
    assert record["data_manifest_hash"] == ChunkDataset([str(out), str(dagger)]).manifest_hash()
    chain = json.loads(tuned.with_suffix(".json").read_text())["commands"]
    first = json.loads(export.with_suffix(".json").read_text())["commands"]
    assert chain[:len(first)] == first and any("--student" in c for c in chain) and chain[-1] == record["command"]
    start = StudentAdapter.load(str(export)).policy.normalizer.mean
    torch.testing.assert_close(StudentAdapter.load(str(tuned)).policy.normalizer.mean, start)   # kept from init
    # the two rounds averaged: a student whose json lists both chains and the average
    soup = tmp_path / "soup.pt"
    assert main(["average", "--checkpoints", f"{export},{tuned}", "--export", str(soup)]) == 0
    record = json.loads(soup.with_suffix(".json").read_text())
    assert record["commands"][:len(chain)] == chain and record["commands"][-1].startswith("recal average")
    assert record["averaged_from"] == [str(export), str(tuned)]
    weights = [StudentAdapter.load(str(p)).policy.head.weight for p in (export, tuned, soup)]
    torch.testing.assert_close(weights[2], (weights[0] + weights[1]) / 2)
    # --deflection-gain: written into the average and its json, loaded by the adapter; a bad one refused
    assert StudentAdapter.load(str(soup)).deflection_gain == 1.0
    gained = tmp_path / "gained.pt"
    assert main(["average", "--checkpoints", f"{export},{tuned}", "--export", str(gained),
                 "--deflection-gain", "1.2"]) == 0
    assert StudentAdapter.load(str(gained)).deflection_gain == 1.2
    assert json.loads(gained.with_suffix(".json").read_text())["deflection_gain"] == 1.2
    with pytest.raises(SystemExit) as exit_info:
        main(["average", "--checkpoints", f"{export},{tuned}", "--export", str(tmp_path / "bad.pt"),
              "--deflection-gain", "0"])
    assert exit_info.value.code == 2 and "deflection_gain" in capsys.readouterr().err
    assert not (tmp_path / "bad.pt").exists()


def test_workers_write_their_own_shards_and_a_resume_with_other_workers_skips_done_episodes(tmp_path):
    run_collect("reach", "easy", 2, seed=4, workers=2, out=tmp_path, progress=False)
    manifest = load_manifest(str(tmp_path))
    assert sorted(w["writer"] for w in manifest["writers"]) == ["w0", "w1"]
    assert manifest["counts"]["episodes"] == 2
    again = run_collect("reach", "easy", 3, seed=4, workers=1, out=tmp_path, progress=False)
    assert again["counts"]["episodes"] == 3                      # one new episode, none repeated
    assert sorted(e["seed"] for e in again["episodes"]) == [training_seed(4, k) for k in range(3)]


def test_students_run_in_the_evaluation_with_the_point_cloud(distilled):
    from recal.evaluations import methods
    from recal.evaluations.methods import EvalConfig
    from recal.evaluations.runner import run_episode

    _, export = distilled
    config = EvalConfig(checkpoint_dir=export.parent)
    assert methods.checkpoint_path("recal", config=config) == export
    assert methods.needs_perception("recal+shield") and not methods.needs_perception("teacher")
    record = run_episode("reach", "easy", 0, "recal+shield", config=config)
    assert record["method"] == "recal+shield" and record["steps"] > 100
    # the shield filters the arms on the reaches and walking with swaying arms (the adapter's to
    # move), there at the base filter's clearance; frozen arms and a held box: the base only
    from recal.digit import DigitKinematics

    kin = DigitKinematics()
    shields = {task: methods.make_adapter("recal+shield", task, kin, config).config
               for task in ("reach", "reach-held", "adaptive-arm", "frozen-arm", "carrying")}
    assert {task: c.arms is not None for task, c in shields.items()} == {
        "reach": True, "reach-held": True, "adaptive-arm": True, "frozen-arm": False, "carrying": False}
    assert shields["adaptive-arm"].arms.d_min == shields["adaptive-arm"].base.d_min > shields["reach"].arms.d_min
    with pytest.raises(ValueError, match="checkpoint-dir"):
        methods.make_adapter("pointnet", "reach", kin, config)


def test_remembered_cloud_data_trains_a_student_that_remembers(data, distilled, tmp_path):
    from recal.evaluations.collect import _memory_for

    out, _ = data
    mem = tmp_path / "mem"
    assert main(["collect", "--tasks", "reach", "--levels", "easy", "--episodes", "1", "--seed", "6", "--memory",
                 "--out", str(mem)]) == 0
    manifest = load_manifest(str(mem))
    assert manifest["cloud_memory"]["horizon"] == 6.0 and manifest["cloud_memory"]["reserve"] == 256
    assert "cloud_memory" not in load_manifest(str(out))          # old data: no key, unchanged hash
    with pytest.raises(ValueError, match="memory"):              # resuming it without the memory
        run_collect("reach", "easy", 2, seed=6, out=mem, progress=False)
    with pytest.raises(ValueError, match="cloud_memory"):        # one student, one kind of cloud
        load_manifest([str(out), str(mem)])
    run, export = tmp_path / "run", tmp_path / "recal.pt"
    assert main(["distill", "--data", str(mem), "--out", str(run), "--iterations", "2", "--batch-size", "2",
                 "--export", str(export)]) == 0
    assert json.loads((run / "distill.json").read_text())["data_summary"]["cloud_memory"] == manifest["cloud_memory"]
    student = StudentAdapter.load(str(export), return_attention=False)
    assert student.remembered is not None and student.remembered.config.horizon == 6.0
    assert StudentAdapter.load(str(export), remember=False).remembered is None
    # DAgger data: a memory student's is recorded with its memory; a current-cloud student's cannot have one
    assert _memory_for(str(export), False) == manifest["cloud_memory"]
    with pytest.raises(ValueError, match="memory"):
        _memory_for(str(distilled[1]), True)
    assert _memory_for(str(distilled[1]), False) is None


def test_a_student_keeps_the_cameras_of_its_data_from_collection_to_evaluation(data, distilled, tmp_path, monkeypatch):
    from recal.evaluations import methods
    from recal.evaluations.collect import _sensors_for
    from recal.learning.student import sensor_config

    out, _ = data
    assert {name: pitch for name, _, pitch in load_manifest(str(out))["sensors"]["mounts"]}["chest"] == pytest.approx(
        np.radians(30.0))                                      # the default rig, named in the manifest
    legacy = tmp_path / "legacy"
    assert main(["collect", "--tasks", "reach", "--levels", "easy", "--episodes", "1", "--seed", "7",
                 "--chest-pitch", "20", "--out", str(legacy)]) == 0
    written = json.loads(next(legacy.glob("manifest-w*.json")).read_text())
    chest = {name: pitch for name, _, pitch in written["sensors"]["mounts"]}["chest"]
    assert chest == pytest.approx(np.radians(20.0))
    assert "sensors" not in load_manifest(str(legacy))         # the legacy rig: no key, the old hashes hold
    with pytest.raises(ValueError, match="chest_pitch"):       # resuming with the default camera
        run_collect("reach", "easy", 2, seed=7, out=legacy, progress=False)
    with pytest.raises(ValueError, match="sensors"):           # one student, one camera rig
        load_manifest([str(out), str(legacy)])
    run, export = tmp_path / "run", tmp_path / "ckpts" / "recal.pt"
    assert main(["distill", "--data", str(legacy), "--out", str(run), "--iterations", "2", "--batch-size", "2",
                 "--export", str(export)]) == 0
    assert sensor_config(str(export)).chest_pitch == pytest.approx(20.0)  # no key: the legacy rig
    assert sensor_config(str(distilled[1])).chest_pitch == pytest.approx(30.0)
    # DAgger data with that student: its cameras, and no other
    assert _sensors_for(str(export), None) == written["sensors"]
    with pytest.raises(ValueError, match="chest_pitch"):
        _sensors_for(str(export), 30.0)
    # the evaluation gives it its cameras, and refuses to give it others
    config = methods.EvalConfig(checkpoint_dir=export.parent)
    tilted = methods.EvalConfig(checkpoint_dir=export.parent, chest_pitch=20.0)
    methods._student_sensors.cache_clear()
    assert methods.sensors_for("recal", config).chest_pitch == pytest.approx(20.0)
    assert methods.sensors_for("blind+shield", config).chest_pitch == pytest.approx(30.0)
    assert methods.sensors_for("blind+shield", tilted).chest_pitch == pytest.approx(20.0)
    assert methods.sensors_for("teacher", tilted) is None
    with pytest.raises(ValueError, match="chest_pitch"):
        methods.sensors_for("recal", methods.EvalConfig(checkpoint_dir=export.parent, chest_pitch=30.0))
    methods._student_sensors.cache_clear()


def test_a_label_margin_is_recorded_in_the_teacher_names_and_a_resume_must_keep_it(tmp_path):
    manifest = run_collect("reach", "easy", 1, seed=5, workers=1, out=tmp_path, progress=False, label_margin=0.03)
    assert manifest["teachers"] == ["AnalyticReachTeacher+0.03m"]
    assert json.loads((tmp_path / "manifest-w0.json").read_text())["label_margin"] == 0.03
    assert json.loads((tmp_path / "collect_runs.jsonl").read_text().splitlines()[-1])["label_margin"] == 0.03
    with pytest.raises(ValueError, match="label_margin"):
        run_collect("reach", "easy", 2, seed=5, workers=1, out=tmp_path, progress=False)
    for bad in (-0.01, float("nan"), 0.5):
        with pytest.raises(ValueError, match="label_margin"):
            run_collect("reach", "easy", 1, seed=5, out=tmp_path / "x", progress=False, label_margin=bad)
    with pytest.raises(ValueError, match="label_margin"):
        run_collect("reach", "easy", 1, seed=5, out=tmp_path / "x", progress=False, label_margin=0.03,
                    reach_teacher="teacher-rl", loco_teacher="teacher-mpc")


@pytest.mark.parametrize("task", ["adaptive-arm", "reach"])
def test_collected_data_records_the_teachers_barrier_rows_and_its_labels_meet_them(tmp_path, task):
    """Locomotion: the base filter's rows (and the arm filter's); reach: the end-effector
    filter's rows moved onto the arm and height targets."""
    manifest = run_collect(task, "hard", 1, seed=2, workers=1, out=tmp_path, progress=False, barrier_rows=12)
    assert manifest["barrier_rows"] == 12
    data = ChunkDataset(str(tmp_path))
    items = [data[k] for k in data.episode_chunks[0]]
    rows = torch.cat([it["barrier"][it["mask"]] for it in items]).double()
    labels = torch.cat([it["label"][it["mask"]] for it in items]).double()
    active = rows[..., 12] < 1.0  # INACTIVE_ROW has h = 1
    assert active.any(dim=1).float().mean() > 0.05            # the Hard scene brings obstacles in range
    on_base = rows[..., 0:3].abs().sum(-1) > 0
    on_arms = rows[..., 3:12].abs().sum(-1) > 0
    assert (active & (on_base if task == "adaptive-arm" else on_arms)).any()
    if task == "reach":
        assert not (active & on_base).any()                   # the reach teacher stands the base still
    slack = rows[..., 12] - torch.einsum("tkj,tj->tk", rows[..., :12], labels)
    assert torch.quantile(slack[active], 0.01) > -1e-3        # the teacher's command met the rows it recorded
    assert (slack[active] < 1e-3).any()                       # and some bound it
    with pytest.raises(ValueError, match="barrier_rows"):
        run_collect(task, "hard", 2, seed=2, workers=1, out=tmp_path, progress=False, barrier_rows=0)


def test_the_cli_records_as_many_barrier_rows_as_run_collect_by_default():
    assert build_parser().parse_args(["collect", "--out", "x"]).barrier_rows == DEFAULT_BARRIER_ROWS


def test_imitation_replays_an_episode_as_the_student_would_have_stepped_it(data, distilled):
    """Teacher-forced over whole chunks with the state carried between them: the commands
    equal the student stepping the recorded observations one by one."""
    from recal.learning.features import ARM_SLICE
    from recal.learning.replay import replay_episode

    out, _ = data
    _, export = distilled
    dataset = ChunkDataset(str(out))
    assert len(dataset.episode_chunks[0]) > 1                  # the state crosses a chunk boundary
    policy = StudentAdapter.load(str(export)).policy
    run = replay_episode(policy, dataset, 0)
    hidden, stepped = None, []
    with torch.inference_mode():
        for k in dataset.episode_chunks[0]:
            item = dataset[k]
            for t in range(int(item["mask"].sum())):
                features = {key: v[t].unsqueeze(0) for key, v in item.items() if v.dim() > 1}
                command, hidden = policy.step(features, hidden)
                stepped.append(command[0].double().numpy())
    np.testing.assert_allclose(run["command"], np.stack(stepped), atol=1e-4)
    length = load_manifest(str(out))["episodes"][0]["length"]
    assert run["label"].shape == (length, 12) and run["arms"].shape == (length, 8)
    np.testing.assert_array_equal(run["arms"][0], dataset[0]["proprio"][0, ARM_SLICE].double().numpy())


def test_recal_imitation_reports_each_cell_of_the_data(data, distilled, capsys):
    out, _ = data
    _, export = distilled
    assert main(["imitation", "--checkpoint", str(export), "--data", str(out), "--episodes", "0", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    (cell,) = report["cells"]
    assert cell == "reach/easy"
    row = report["cells"][cell]
    assert row["steps"] == load_manifest(str(out))["episodes"][0]["length"] and row["episodes"] == 1
    for name in ("arm_error", "base_error", "omega_error", "height_error", "label_step", "plan_lead"):
        assert 0.0 <= row[name]["median"] <= row[name]["p90"] and np.isfinite(row[name]["mean"])
    assert row["arm_error"]["mean"] > 0.0                       # a 5-iteration student misses the labels
    with pytest.raises(SystemExit) as exit_info:
        main(["imitation", "--checkpoint", str(export), "--data", str(out), "--episodes", "-1"])
    assert exit_info.value.code == 2


def test_a_device_is_resolved_or_refused_by_name():
    import torch

    from recal.evaluations.distill import training_device

    assert training_device("cpu") == "cpu"
    assert training_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="device: expected auto, cpu, cuda or cuda:N, got 'tpu'"):
        training_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device: 'cuda:1' asked for, but torch sees no GPU"):
            training_device("cuda:1")

