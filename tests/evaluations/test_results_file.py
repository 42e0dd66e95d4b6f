"""recal eval's results.jsonl: whole lines, a torn last line run again, one run per folder."""

import json

import pytest

from recal.evaluations.results_file import ResultsFile, TornRecordWarning, read_records
from recal.evaluations.runner import run_eval

GRID = ("blind", "reach", "easy", 2, 0, 1)


def _without_timing(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in records]


def test_a_torn_last_line_is_dropped_with_a_warning_and_its_episode_runs_again(tmp_path):
    whole = run_eval(*GRID, tmp_path)
    log = tmp_path / "results.jsonl"
    text = log.read_text()
    log.write_text(text[: len(text) - 40])  # killed while writing the second record
    with pytest.warns(TornRecordWarning, match="cut short"):
        resumed = run_eval(*GRID, tmp_path)
    assert _without_timing(resumed) == _without_timing(whole)
    assert resumed[0]["wall_s"] == whole[0]["wall_s"]  # the first episode was kept, not run again
    lines = log.read_text().splitlines(keepends=True)
    assert len(lines) == 2 and all(line.endswith("\n") for line in lines)
    assert [json.loads(line)["seed"] for line in lines] == [0, 1]


def test_a_bad_line_before_the_last_is_refused_naming_it(tmp_path):
    log = tmp_path / "results.jsonl"
    log.write_text('{"task": "reach"}\n{"task": \n{"task": "reach"}\n')
    with pytest.raises(ValueError, match=r"results.jsonl line 2"):
        read_records(log)


def test_a_second_eval_on_the_same_out_is_refused_naming_the_lock(tmp_path):
    with ResultsFile(tmp_path / "results.jsonl"):  # another run holds the folder
        with pytest.raises(ValueError, match=r"results.jsonl.lock is held by another recal eval"):
            run_eval(*GRID, tmp_path)
    assert not (tmp_path / "results.json").exists()
    assert len(run_eval(*GRID, tmp_path)) == 2  # the lock goes with its holder


def test_every_record_is_one_whole_line(tmp_path):
    with ResultsFile(tmp_path / "r.jsonl") as results:
        results.append({"task": "reach", "note": "a\nb"})
        results.append({"task": "reach-held"})
    assert (tmp_path / "r.jsonl").read_text().count("\n") == 2
    assert [r["task"] for r in read_records(tmp_path / "r.jsonl")] == ["reach", "reach-held"]
