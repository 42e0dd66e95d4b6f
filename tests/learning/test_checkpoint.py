"""The student checkpoint format: what is written is what loads, and the record sits beside it."""

from pathlib import Path

import pytest
import torch

import recal.learning
from recal.learning import RecurrentPolicy, StudentAdapter
from recal.learning.checkpoint import (CHECKPOINT_FORMAT, export_checkpoint, load_checkpoint, load_record,
                                       record_path, save_checkpoint)


def _student_checkpoint() -> dict:
    policy = RecurrentPolicy("voxel", proj_dim=16, hidden_size=16, encoder_kwargs=dict(channels=(4, 4, 4)))
    return {"format": CHECKPOINT_FORMAT, "model": policy.state_dict(), "policy_spec": policy.spec(),
            "optimizer": {"state": {}}, "iteration": 3, "data_manifest_hash": "x"}


def test_a_saved_checkpoint_loads_with_its_record_beside_it(tmp_path):
    path = save_checkpoint(_student_checkpoint(), str(tmp_path / "deep" / "s.pt"), {"commands": ["recal distill"]})
    assert record_path(path) == tmp_path / "deep" / "s.json"
    assert load_record(path) == {"commands": ["recal distill"]}
    assert load_checkpoint(path)["iteration"] == 3
    assert not list((tmp_path / "deep").glob("*.tmp.*"))          # written atomically, nothing left over
    assert load_record(save_checkpoint(_student_checkpoint(), str(tmp_path / "bare.pt"))) == {}


def test_an_exported_student_drops_the_optimiser_and_keeps_the_rest(tmp_path):
    trained = save_checkpoint(_student_checkpoint(), str(tmp_path / "checkpoint.pt"))
    exported = load_checkpoint(export_checkpoint(trained, str(tmp_path / "student.pt"), {"distill": {}}))
    assert "optimizer" not in exported and exported["iteration"] == 3
    assert load_record(tmp_path / "student.pt") == {"distill": {}}
    StudentAdapter.load(str(tmp_path / "student.pt"))


def test_another_format_is_refused_naming_the_file(tmp_path):
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=f"other.pt: not a {CHECKPOINT_FORMAT} checkpoint"):
        load_checkpoint(str(tmp_path / "other.pt"))


def test_every_committed_student_loads():
    paths = sorted((Path(recal.learning.__file__).parent / "checkpoints").rglob("*.pt"))
    if not paths:
        pytest.skip("the shipped students are not in this checkout")
    for path in paths:
        assert load_checkpoint(str(path))["format"] == CHECKPOINT_FORMAT
        StudentAdapter.load(str(path))
