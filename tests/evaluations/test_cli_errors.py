"""The CLI's one error path: bad input gives one line naming the file or field and exit code 2,
a traceback only with --debug; Ctrl-C gives one line and 130, with workers too."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from recal.digit import Command
from recal.evaluations.cli import main
from recal.learning import ShardWriter
from recal.learning.synthetic import synthetic_observation

SHIPPED = Path(__file__).resolve().parents[2] / "learning" / "checkpoints"


def run(capsys, *argv) -> tuple[int, str]:
    """(exit code, stderr) of ``recal argv``; the error must be one line."""
    with pytest.raises(SystemExit) as exit_info:
        main(list(argv))
    rc = exit_info.value.code
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    return rc, err


def assert_one_line_error(rc: int, err: str, command: str, *names: str) -> None:
    assert rc == 2, err
    (line,) = [l.split("\r")[-1] for l in err.splitlines() if "recal " in l]  # tqdm may draw a bar above
    assert line.startswith(f"recal {command}: error: "), line
    for name in names:
        assert name in line, (name, line)


@pytest.fixture(scope="module")
def bad_checkpoints(tmp_path_factory) -> dict[str, Path]:
    """A truncated, a random and an empty student checkpoint, each as ``<kind>/recal.pt``."""
    root = tmp_path_factory.mktemp("bad")
    whole = (SHIPPED / "recal.pt").read_bytes()
    contents = {"truncated": whole[: len(whole) // 2], "random": np.random.default_rng(0).bytes(4096), "empty": b""}
    paths = {}
    for kind, data in contents.items():
        (root / kind).mkdir()
        (root / kind / "recal.pt").write_bytes(data)
        paths[kind] = root / kind / "recal.pt"
    return paths


@pytest.fixture(scope="module")
def synthetic_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(0)
    with ShardWriter(str(root), shard_episodes=2, teacher="synthetic") as w:
        for ep in range(2):
            w.begin_episode(ep, task="reach", level="easy", seed=ep)
            for _ in range(70):
                obs = synthetic_observation(16, rng)
                cmd = Command((0.2, 0.0), 0.0, 1.0, (0.3, -0.2, 0), (0.3, 0.2, 0))
                label = np.concatenate([cmd.v, [cmd.omega, cmd.eta], obs.joint_pos[12:20]])
                w.add(obs, cmd, label, blind=label)
            w.end_episode()
    return root


EVAL = ("eval", "--methods", "blind", "--tasks", "reach", "--levels", "easy", "--episodes", "1", "--workers", "1")


def test_an_out_that_is_a_file_or_cannot_be_made_is_named(capsys, tmp_path):
    afile = tmp_path / "results"
    afile.write_text("x")
    assert_one_line_error(*run(capsys, *EVAL, "--out", str(afile)), "eval", "out", str(afile))
    assert_one_line_error(*run(capsys, *EVAL, "--out", str(afile / "sub")), "eval", "out", str(afile / "sub"))


@pytest.mark.parametrize("kind", ["truncated", "random", "empty"])
def test_a_bad_student_checkpoint_is_named_by_every_command_that_reads_one(capsys, tmp_path, bad_checkpoints, kind):
    path = bad_checkpoints[kind]
    assert_one_line_error(*run(capsys, "eval", "--methods", "recal", "--tasks", "reach", "--levels", "easy",
                               "--episodes", "1", "--workers", "1", "--checkpoint-dir", str(path.parent),
                               "--out", str(tmp_path / "ev")), "eval", str(path))
    assert_one_line_error(*run(capsys, "collect", "--tasks", "reach", "--levels", "easy", "--episodes", "1",
                               "--student", str(path), "--out", str(tmp_path / "col")), "collect", str(path))
    assert_one_line_error(*run(capsys, "imitation", "--checkpoint", str(path), "--data", str(tmp_path)),
                          "imitation", str(path))
    assert_one_line_error(*run(capsys, "figures", "attention", "--checkpoint", str(path),
                               "--out", str(tmp_path / "a.png")), "figures", str(path))


def test_a_renamed_pointnet_student_is_refused_as_recal_by_name(capsys, tmp_path):
    shutil.copy(SHIPPED / "pointnet.pt", tmp_path / "recal.pt")
    rc, err = run(capsys, "eval", "--methods", "recal", "--tasks", "reach", "--levels", "easy", "--episodes", "1",
                  "--workers", "1", "--checkpoint-dir", str(tmp_path), "--out", str(tmp_path / "ev"))
    assert_one_line_error(rc, err, "eval", "'recal'", "'pointnet'", str(tmp_path / "recal.pt"))
    assert not (tmp_path / "ev" / "results.jsonl").exists()  # refused before any episode


def test_legged_assets_missing_or_fake_are_refused_once_before_the_workers(capsys, tmp_path):
    missing = tmp_path / "nowhere"
    legged = ("--wbc", "legged", "--workers", "2", "--out", str(tmp_path / "ev"))
    assert_one_line_error(*run(capsys, *EVAL[:-2], *legged, "--legged-assets", str(missing)),
                          "eval", "legged_assets", str(missing))
    fake = tmp_path / "fake"
    fake.mkdir()
    for name in ("locomotion_actor.pt", "digit-v3-fast.xml", "digit-v3.xml"):
        (fake / name).write_bytes(b"not a real asset")
    rc, err = run(capsys, *EVAL[:-2], *legged, "--legged-assets", str(fake))
    assert_one_line_error(rc, err, "eval", "legged_assets")
    assert err.count("error") == 1


def test_recal_table_refuses_records_without_a_task_and_an_empty_list(capsys, tmp_path):
    (tmp_path / "notask.json").write_text(json.dumps([{"method": "blind", "level": "easy", "seed": 0}]))
    assert_one_line_error(*run(capsys, "table", "--results", str(tmp_path / "notask.json"), "--out", str(tmp_path / "t")),
                          "table", "'task'", "notask.json")
    (tmp_path / "empty.json").write_text("[]")
    assert_one_line_error(*run(capsys, "table", "--results", str(tmp_path / "empty.json"), "--out", str(tmp_path / "t")),
                          "table", "no records", "empty.json")
    assert not (tmp_path / "t" / "table.md").exists()


def test_recal_distill_names_a_bad_data_folder_shard_checkpoint_or_batch_size(capsys, tmp_path, synthetic_data,
                                                                               bad_checkpoints):
    def distill(data, out, *more):
        return run(capsys, "distill", "--data", str(data), "--out", str(tmp_path / out), "--iterations", "2",
                   "--batch-size", "2", *more)

    (tmp_path / "empty").mkdir()
    assert_one_line_error(*distill(tmp_path / "empty", "a"), "distill", str(tmp_path / "empty"))
    assert_one_line_error(*distill(tmp_path / "missing", "b"), "distill", str(tmp_path / "missing"))
    broken = tmp_path / "broken"
    shutil.copytree(synthetic_data, broken)
    (shard,) = broken.glob("shard-*.pt")
    shard.write_bytes(shard.read_bytes()[:200])
    assert_one_line_error(*distill(broken, "c"), "distill", str(shard))
    shard.unlink()
    assert_one_line_error(*distill(broken, "c2"), "distill", str(shard))
    assert_one_line_error(*distill(synthetic_data, "d", "--init", str(bad_checkpoints["truncated"])),
                          "distill", str(bad_checkpoints["truncated"]))
    resumed = tmp_path / "e"
    resumed.mkdir()
    (resumed / "checkpoint.pt").write_bytes(b"")
    assert_one_line_error(*distill(synthetic_data, "e", "--resume"), "distill", str(resumed / "checkpoint.pt"))
    assert_one_line_error(*run(capsys, "distill", "--data", str(synthetic_data), "--out", str(tmp_path / "f"),
                               "--iterations", "2", "--batch-size", "0"), "distill", "batch_size")


@pytest.mark.parametrize("flag, value, field", [("--episodes", "0", "episodes"), ("--workers", "0", "workers"),
                                                ("--workers", "-2", "workers"), ("--seed", "-1", "seed")])
def test_a_bad_grid_is_refused_up_front_naming_the_field(capsys, tmp_path, flag, value, field):
    argv = dict(zip(EVAL[1::2], EVAL[2::2]))
    argv[flag] = value
    rc, err = run(capsys, "eval", *[x for kv in argv.items() for x in kv], "--out", str(tmp_path / "ev"))
    assert_one_line_error(rc, err, "eval", field)
    assert not (tmp_path / "ev").exists()  # nothing started
    rc, err = run(capsys, "collect", "--tasks", "reach", "--levels", "easy", flag, value, "--out", str(tmp_path / "c"))
    assert_one_line_error(rc, err, "collect", field)


def test_debug_shows_the_traceback(tmp_path):
    afile = tmp_path / "results"
    afile.write_text("x")
    with pytest.raises(ValueError, match="out"):
        main([*EVAL, "--out", str(afile), "--debug"])


def test_ctrl_c_with_workers_prints_one_line_and_exits_130(tmp_path):
    """SIGINT to the whole process group (as a terminal's Ctrl-C) once the workers are running."""
    out = tmp_path / "ev"
    proc = subprocess.Popen([sys.executable, "-m", "recal.evaluations.cli", "eval", "--methods", "blind",
                             "--tasks", "reach", "--levels", "easy,medium,hard", "--episodes", "6", "--workers", "2",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True, text=True)
    try:
        while proc.poll() is None and not ((out / "results.jsonl").exists()
                                           and (out / "results.jsonl").read_text().count("\n") >= 1):
            try:
                proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert [l.split("\r")[-1] for l in err.splitlines() if "recal " in l] == ["recal eval: interrupted"]
