"""recal stress: the grid it plays, what it does with an episode that raises, its resume and its table."""

import json

import pytest

from recal.evaluations import stress
from recal.evaluations.cli import main
from recal.evaluations.stress import format_stress_table, run_stress, stress_summary

GRID = dict(methods="teacher,blind+shield", faults="camera-dead,nan-command", tasks="reach-held", episodes=1,
            seed=0, workers=1)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("stress")
    return out, run_stress(out=out, **GRID)


def test_the_grid_skips_faults_that_cannot_reach_a_method_and_always_plays_none(small_run):
    out, records = small_run
    played = sorted((r["method"], r["fault"]) for r in records)
    assert played == [("blind+shield", "camera-dead"), ("blind+shield", "nan-command"), ("blind+shield", "none"),
                      ("teacher", "nan-command"), ("teacher", "none")]     # a teacher reads no camera
    assert all("error" not in r for r in records)
    assert all(r["command_faults"] == (r["steps"] // 25 if r["fault"] == "nan-command" else 0) for r in records)
    assert json.loads((out / "results.json").read_text()) == records


def test_a_finished_run_resumes_without_playing_again(small_run, monkeypatch):
    out, records = small_run
    monkeypatch.setattr(stress, "_worker", lambda job, config: pytest.fail(f"played {job} again"))
    assert run_stress(out=out, **GRID) == records


def test_an_episode_that_raises_is_recorded_and_the_run_goes_on(tmp_path, monkeypatch):
    real = stress.run_episode

    def flaky(task, level, seed, method, config, fault):
        if fault.name == "nan-command":
            raise RuntimeError("the simulator broke\nat step 3")
        return real(task, level, seed, method, config=config, fault=fault)

    monkeypatch.setattr(stress, "run_episode", flaky)
    records = run_stress(out=tmp_path, **{**GRID, "methods": "teacher"})
    bad = [r for r in records if r["fault"] == "nan-command"]
    assert len(records) == 2 and len(bad) == 1
    assert bad[0]["error"] == "RuntimeError: the simulator broke at step 3" and bad[0]["cf"] == 0
    summary = stress_summary(records)
    assert summary["teacher"]["nan-command"]["errors"] == 1
    assert summary["teacher"]["nan-command"]["tolerated"] is False           # raised: never tolerated
    assert "(1 raised)" in format_stress_table(records) and "raised: 1" in format_stress_table(records)


def test_tolerated_compares_cf_with_the_same_episodes_without_the_fault():
    def rec(fault, seed, cf):
        return {"method": "m", "fault": fault, "task": "carrying", "level": "hard", "seed": seed, "cf": cf,
                "success": cf}

    records = [rec("none", s, 1) for s in range(20)] + [rec("push", s, int(s != 0)) for s in range(20)] \
        + [rec("speed-x2", s, int(s > 1)) for s in range(20)]
    summary = stress_summary(records)["m"]
    assert summary["push"]["cf_drop"] == pytest.approx(0.05) and summary["push"]["tolerated"] is True
    assert summary["speed-x2"]["cf_drop"] == pytest.approx(0.10) and summary["speed-x2"]["tolerated"] is False
    table = format_stress_table(records)
    assert "| push | controller | 0.95 (0.95) yes |" in table and "0.90 (0.90) **no**" in table
    assert "n/a" not in table.split("## Tolerated")[0].split("| none |")[1].split("\n")[0]


def test_the_cli_writes_the_table_and_the_figure(small_run, tmp_path, capsys):
    out, records = small_run
    (tmp_path / "results.jsonl").write_text((out / "results.jsonl").read_text())  # already played
    args = ["stress", "--methods", GRID["methods"], "--faults", GRID["faults"], "--tasks", "reach-held",
            "--episodes", "1", "--workers", "1", "--out", str(tmp_path)]
    assert main(args) == 0
    table = (tmp_path / "table.md").read_text()
    assert "| camera-dead | sensor | n/a |" in table and "recal stress --methods" in table
    assert (tmp_path / "stress.png").stat().st_size > 10_000


@pytest.mark.parametrize("flag, value, field", [("--faults", "bogus", "faults"), ("--level", "extreme", "level"),
                                                ("--episodes", "0", "episodes")])
def test_bad_flags_get_one_line_naming_the_field(tmp_path, capsys, flag, value, field):
    with pytest.raises(SystemExit) as exit_:
        main(["stress", "--tasks", "reach-held", "--out", str(tmp_path), flag, value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"recal stress: error: {field}:") and "\n" not in err
