"""Merging evaluation results into one table (``recal table``)."""

import json

import pytest

from recal.evaluations.cli import main
from recal.evaluations.table import load_records, merge_records, renamed, select_methods


def _record(method, seed, cf, task="frozen-arm", level="hard", wall_s=1.0, **extra):
    r = {"task": task, "level": level, "method": method, "seed": seed, "cf": cf, "dev": 0.1,
         "progress": 1.0 if cf else 0.5, "wall_s": wall_s}
    r.update(extra)
    return r


def test_merge_keeps_each_episode_once_in_first_seen_order():
    a = [_record("blind", 0, 1), _record("teacher", 0, 1)]
    b = [_record("blind", 0, 1, wall_s=7.0), _record("blind", 1, 0)]  # a rerun of blind/0: other wall time only
    merged = merge_records([a, b, b])
    assert [(r["method"], r["seed"]) for r in merged] == [("blind", 0), ("teacher", 0), ("blind", 1)]
    assert merged[0]["wall_s"] == 1.0  # the first record of an episode is kept


def test_merge_refuses_one_episode_with_two_results():
    with pytest.raises(ValueError, match="frozen-arm/hard/recal@0/3.*--rename"):
        merge_records([[_record("recal@0", 3, 1)], [_record("recal@0", 3, 0)]])


def test_merge_tells_chest_cameras_apart():
    tilted = _record("blind+shield", 0, 0, chest_pitch=30)
    merged = merge_records([[_record("blind+shield", 0, 1)], [tilted]])
    assert len(merged) == 2


def test_rename_a_base_name_renames_its_seeds():
    rename = {"recal": "recal-c30", "pointnet@1": "pn-one"}
    assert renamed("recal@2", rename) == "recal-c30@2"
    assert renamed("recal", rename) == "recal-c30"
    assert renamed("pointnet@1", rename) == "pn-one"
    assert renamed("recal+shield", rename) == "recal+shield"
    with pytest.raises(ValueError, match="other@0"):  # renamed before the comparison: the same clash
        merge_records([[_record("recal@0", 3, 1)], [_record("recal@0", 3, 0)]], {"recal": "other"})
    # the same episode of two students renamed apart is two rows
    merged = merge_records([[_record("recal@0", 3, 1)], merge_records([[_record("recal@0", 3, 0)]], {"recal": "new"})])
    assert [r["method"] for r in merged] == ["recal@0", "new@0"]


def test_select_methods_orders_rows_and_names_a_missing_one():
    records = [_record("blind", 0, 1), _record("recal@0", 0, 1), _record("recal@1", 0, 0), _record("teacher", 0, 1)]
    assert [r["method"] for r in select_methods(records, ["teacher", "recal"])] == ["teacher", "recal@0", "recal@1"]
    with pytest.raises(ValueError, match="methods: no record of 'voxel'"):
        select_methods(records, ["voxel"])


def test_recal_table_writes_merged_results_and_table(tmp_path, capsys):
    first = tmp_path / "first"
    first.mkdir()
    (first / "results.json").write_text(json.dumps([_record("teacher", s, 1) for s in range(2)]
                                                   + [_record("recal@0", s, s % 2) for s in range(2)]))
    second = tmp_path / "second.jsonl"  # a resume log of another run: the same teacher episodes again
    second.write_text("\n".join(json.dumps(r) for r in [_record("teacher", 0, 1, wall_s=3.0)]
                                + [_record("recal@1", s, 1) for s in range(2)]))
    header = tmp_path / "header.md"
    header.write_text("Students on the tilted rig.\n")
    out = tmp_path / "table"
    assert main(["table", "--results", f"{first},{second}", "--rename", "recal=recal-c30",
                 "--methods", "teacher,recal-c30", "--header", str(header), "--out", str(out)]) == 0
    records = load_records(out)
    assert len(records) == 6
    table = (out / "table.md").read_text()
    assert table.startswith("Students on the tilted rig.\n\n`recal table --results")
    assert "Episodes per cell: 2." in table
    # seed 0 scores 0.5, seed 1 scores 1.0: mean 0.75, standard deviation over seeds 0.35
    assert "| Hard | recal-c30 (2 seeds) | 0.75 ± 0.35 | 0.75 ± 0.35 |" in table  # success derived: all paths done
    assert "| Hard | teacher | 1.00 | 1.00 |" in table
    with pytest.raises(SystemExit):
        main(["table", "--results", str(first), "--rename", "recal", "--out", str(out)])
    assert "rename: expected OLD=NEW" in capsys.readouterr().err
