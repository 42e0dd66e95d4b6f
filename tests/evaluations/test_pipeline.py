"""recal train student: the recipe is checked by field, the stages follow it, a rerun skips what
is done, and a run killed at any point and resumed ends with what an uninterrupted run ends with."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from recal.evaluations.cli import main
from recal.evaluations.pipeline import StudentRecipe, plan, run_pipeline, weights_hash

TINY = Path(__file__).resolve().parents[2] / "learning" / "configs" / "tiny.toml"


def _same(manifest):
    """What must not depend on the run's history: each stage's inputs, outputs and figures."""
    return [(s["name"], s["inputs"], s["outputs"], {k: v for k, v in s["info"].items() if k != "resumed_from_iteration"})
            for s in manifest["stages"]]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny-a")
    return out, run_pipeline(TINY, out, progress=False)


def test_the_stages_follow_the_recipe():
    recipe = StudentRecipe.from_dict({"dagger": {"rounds": 2, "beta": [0.3, 0.5], "average_last": 2}})
    stages = plan(recipe)
    assert [s.name for s in stages] == ["collect-0", "distill-0", "collect-1", "distill-1", "collect-2", "distill-2",
                                        "average", "select", "export"]
    by = {s.name: s for s in stages}
    assert by["collect-2"].args["student"] == "candidates/round-1/recal.pt" and by["collect-2"].args["beta"] == 0.5
    assert by["collect-2"].args["grids"][0]["seed"] == recipe.collect.seed + 2     # a new training split per round
    assert by["distill-2"].args["data"] == ["data/round-0", "data/round-1", "data/round-2"]
    assert by["distill-2"].args["init"] == "candidates/round-1/recal.pt"
    assert by["average"].args["checkpoints"] == ["candidates/round-1/recal.pt", "candidates/round-2/recal.pt"]
    assert by["select"].args["candidates"][-1] == "candidates/average/recal.pt"
    assert by["distill-0"].args["unsafe_step_weight"] == 1.0                    # teacher data: no student acted
    assert by["distill-2"].args["unsafe_step_weight"] == recipe.dagger.unsafe_step_weight


def test_a_round_of_several_grids_collects_each_into_its_own_folder_with_its_own_seeds():
    grids = [{"tasks": "reach,reach-held", "levels": "all", "episodes": 40},
             {"tasks": "adaptive-arm", "levels": "families", "episodes": 5}]
    recipe = StudentRecipe.from_dict({"collect": {"seed": 2, "grids": grids},
                                      "dagger": {"rounds": 2, "beta": [0.3, 0.3], "grids": grids}})
    by = {s.name: s for s in plan(recipe)}
    assert by["collect-0"].outputs == ("data/round-0/grid-0", "data/round-0/grid-1")
    assert [(g["tasks"], g["episodes"], g["seed"]) for g in by["collect-1"].args["grids"]] == [
        ("reach,reach-held", 40, 3), ("adaptive-arm", 5, 103)]
    assert by["distill-2"].args["data"] == [f"data/round-{r}/grid-{k}" for r in range(3) for k in range(2)]
    seeds = [g["seed"] for s in by.values() if s.kind == "collect" for g in s.args["grids"]]
    assert len(set(seeds)) == len(seeds)                                           # no scene played twice


def test_the_fine_tunes_weigh_unsafe_steps_as_the_recipe_says():
    recipe = StudentRecipe.from_dict({"dagger": {"rounds": 1, "beta": [0.3], "unsafe_step_weight": 4.0}})
    assert plan(recipe)[3].args["unsafe_step_weight"] == 4.0


@pytest.mark.parametrize("data, field", [
    ({"validation": {"seed": 0}}, "validation.seed: 0 is the test split"),
    ({"dagger": {"rounds": 2, "beta": [0.3]}}, "dagger.beta"),
    ({"distill": {"iters": 10}}, "distill.iters: not a field"),
    ({"encoder": "resnet"}, "encoder"),
    ({"learning_rate": 1.0}, "learning_rate: not a recipe field"),
    ({"dagger": {"rounds": 1, "beta": [0.3], "average_last": 3}}, "dagger.average_last"),
    ({"dagger": {"unsafe_step_weight": 0.5}}, "dagger.unsafe_step_weight"),
    ({"dagger": {"unsafe_step_weight": float("nan")}}, "dagger.unsafe_step_weight"),
    ({"collect": {"tasks": "reach", "grids": [{"tasks": "reach", "levels": "all", "episodes": 1}]}},
     "collect.grids: given with collect.tasks"),
    ({"dagger": {"grids": [{"tasks": "reach", "levels": "all"}]}}, r"dagger.grids\[0\]"),
    ({"dagger": {"grids": [{"tasks": "reach", "levels": "all", "episodes": 0}]}}, r"dagger.grids\[0\].episodes"),
    ({"dagger": {"grids": []}}, "dagger.grids"),
    ({"collect": {"seed": 999}}, "collect.seed"),                                  # past it scenes repeat the splits'
    ({"collect": {"seed": "2"}}, "collect.seed: must be a non-negative integer"),
    ({"validation": {"levels": "hard,slalom"}}, "validation.levels: 'slalom' is a held-out"),
    ({"dagger": {"grids": [{"tasks": "all", "levels": "held-out", "episodes": 1}]}}, r"dagger.grids\[0\].levels"),
    ({"collect": {"levels": "all,bogus"}}, "levels: unknown 'bogus'"),
])
def test_a_bad_recipe_is_refused_naming_its_field(data, field):
    with pytest.raises(ValueError, match=field):
        StudentRecipe.from_dict(data)


def test_the_committed_recipes_are_valid():
    configs = sorted(TINY.parent.glob("*.toml"))
    assert {p.stem for p in configs} >= {"recal", "pointnet", "voxel", "tiny"}
    recipes = {p.stem: StudentRecipe.from_toml(p) for p in configs}
    full = [recipes[n] for n in ("recal", "pointnet", "voxel")]
    assert [r.encoder for r in full] == ["recal", "pointnet", "voxel"]
    strip = lambda r: {k: v for k, v in r.to_dict().items() if k != "encoder"}  # noqa: E731
    assert strip(full[0]) == strip(full[1]) == strip(full[2])  # the same pipeline, data and rounds for the three
    from recal.evaluations.pipeline import collect_grids

    for part in (full[0].collect, full[0].dagger):  # the cases users meet, and the reaches not outweighed by walks
        assert any("families" in g.levels for g in collect_grids(part))
        assert any("reach" in g.tasks for g in collect_grids(part))


def test_the_cli_refuses_a_bad_config_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[validation]\nseed = 0\n")
    with pytest.raises(SystemExit) as exit_:
        main(["train", "student", "--config", str(bad), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2 and err.startswith("recal train: error: validation.seed:") and "\n" not in err


def test_the_run_selects_on_validation_and_exports_with_its_recipe(uninterrupted):
    out, manifest = uninterrupted
    assert [s["name"] for s in manifest["stages"]] == [s.name for s in plan(StudentRecipe.from_toml(TINY))]
    selection = json.loads((out / "selection.json").read_text())
    assert set(selection["scores"]) == {"round-0", "round-1", "average"}
    chosen = selection["scores"][selection["selected"]]
    assert all((s["worst_cell_cf"], s["cf"]) <= (chosen["worst_cell_cf"], chosen["cf"]) for s in selection["scores"].values())
    assert "--seed 1" in selection["split"]
    played = json.loads((out / "validation" / "round-0" / "results.json").read_text())
    assert {r["seed"] // 10000 for r in played} == {1}                              # validation seeds, never 0
    record = json.loads((out / "pointnet.json").read_text())["pipeline"]
    assert record["config_sha256"] == manifest["config_sha256"] and record["selected"] == selection["selected"]
    chosen = out / selection["scores"][selection["selected"]]["checkpoint"]
    assert weights_hash(out / "pointnet.pt") == weights_hash(chosen)


def test_a_rerun_skips_every_finished_stage(uninterrupted, monkeypatch):
    out, manifest = uninterrupted
    from recal.evaluations import pipeline

    monkeypatch.setattr(pipeline, "_in_fresh_process", lambda stage, *a: pytest.fail(f"ran {stage.name} again"))
    assert run_pipeline(TINY, out, progress=False) == manifest


def test_a_run_killed_twice_and_resumed_ends_as_the_uninterrupted_run(uninterrupted, tmp_path):
    out_a, manifest_a = uninterrupted
    out = tmp_path / "tiny-b"
    run_pipeline(TINY, out, until="collect-1", progress=False)                       # stopped at a stage boundary
    assert [s["name"] for s in json.loads((out / "manifest.json").read_text())["stages"]][-1] == "collect-1"
    cmd = [sys.executable, "-m", "recal.evaluations.cli", "train", "student", "--config", str(TINY), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = out / "runs" / "distill-1" / "metrics.csv"
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if metrics.is_file() and len(metrics.read_text().splitlines()) >= 6:        # in the middle of distill-1
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    killed = json.loads((out / "manifest.json").read_text())
    assert "distill-1" not in [s["name"] for s in killed["stages"]]
    time.sleep(1.0)                                                                    # the stage's process died with it
    manifest = run_pipeline(TINY, out, progress=False)
    assert _same(manifest) == _same(manifest_a)
    assert weights_hash(out / "pointnet.pt") == weights_hash(out_a / "pointnet.pt")
