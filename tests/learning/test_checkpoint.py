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


#: (field, value a spec holds): removed architecture fields at the value still built
OLD_SPEC_FIELDS_AT_DEFAULT = {"blind_input": True, "previous_input": False, "previous_base": False}
OLD_RECAL_FIELDS_AT_DEFAULT = {"distance_bias": True, "relative_values": False}


def _old_recal_checkpoint(path, spec_fields=(), encoder_fields=(), config_fields=(), **extra) -> str:
    """A recal-student file as older versions wrote it (a version-1 policy spec): the removed
    fields stored at their defaults, then ``spec_fields`` / ``encoder_fields`` / ``config_fields`` ((name, value) or
    (name, None) to leave the field out) over them."""
    from dataclasses import asdict

    from recal.learning import DistillConfig

    policy = RecurrentPolicy("recal", proj_dim=16, hidden_size=16, encoder_kwargs=dict(d_model=16, heads=2))
    spec = {**{k: v for k, v in policy.spec().items() if k != "version"}, **OLD_SPEC_FIELDS_AT_DEFAULT}
    spec["encoder_kwargs"] = {**spec["encoder_kwargs"], **OLD_RECAL_FIELDS_AT_DEFAULT}
    config = {**asdict(DistillConfig()), "stationary_base_weight": 10.0, "barrier_weight": 0.0,
              "barrier_margin": 0.0, "previous_noise": 0.0}
    for target, changes in ((spec, spec_fields), (spec["encoder_kwargs"], encoder_fields), (config, config_fields)):
        for name, value in changes:
            target.pop(name, None) if value is None else target.__setitem__(name, value)
    ckpt = {"format": CHECKPOINT_FORMAT, "model": policy.state_dict(), "policy_spec": spec, "iteration": 3,
            "data_manifest_hash": "x", "config": config, **extra}
    return save_checkpoint(ckpt, str(path))


def test_an_old_checkpoint_with_removed_fields_at_their_defaults_loads_them_ignored(tmp_path):
    path = _old_recal_checkpoint(tmp_path / "old.pt", walking_gain=1.0)
    adapter = StudentAdapter.load(path)
    assert adapter.policy.spec() == RecurrentPolicy("recal", proj_dim=16, hidden_size=16,
                                                    encoder_kwargs=dict(d_model=16, heads=2)).spec()
    assert not set(OLD_SPEC_FIELDS_AT_DEFAULT) & set(adapter.policy.spec())     # not written again


@pytest.mark.parametrize("where,name,value", [
    ("spec", "blind_input", False), ("spec", "blind_input", None),          # None: absent (before the blind input)
    ("spec", "previous_input", True), ("spec", "previous_base", True),
    ("encoder", "distance_bias", False), ("encoder", "distance_bias", None),
    ("encoder", "relative_values", True)])
def test_an_old_checkpoint_that_needs_a_removed_architecture_is_refused_naming_field_and_file(tmp_path, where,
                                                                                              name, value):
    path = _old_recal_checkpoint(tmp_path / "needs-it.pt", **{f"{where}_fields": [(name, value)]})
    with pytest.raises(ValueError, match=rf"^{name}: .*needs-it\.pt"):
        StudentAdapter.load(path)


def test_an_old_checkpoint_with_a_walking_gain_is_refused_naming_it_and_the_file(tmp_path):
    path = _old_recal_checkpoint(tmp_path / "walks.pt", walking_gain=[1.0] * 4 + [0.8] * 8)
    with pytest.raises(ValueError, match=r"^walking_gain: .*walks\.pt"):
        StudentAdapter.load(path)


@pytest.mark.parametrize("name,value", [("stationary_base_weight", 1.0), ("stationary_base_weight", None),
                                        ("barrier_weight", 1.0), ("barrier_margin", 0.02), ("previous_noise", 0.03)])
def test_resuming_a_run_trained_with_a_removed_loss_option_is_refused_naming_field_and_file(tmp_path, name, value):
    """The training config's removed fields matter to a resume only (the deployed network is
    the same): at their defaults they are ignored, otherwise the trainer refuses to go on with
    another loss than the run began with."""
    from recal.learning import DistillationTrainer
    from recal.learning.distill import removed_config_fields

    default = torch.load(_old_recal_checkpoint(tmp_path / "ok.pt"), weights_only=True)["config"]
    assert removed_config_fields(default, "ok.pt").keys().isdisjoint(("stationary_base_weight", "barrier_weight"))
    path = _old_recal_checkpoint(tmp_path / "trained.pt", config_fields=[(name, value)], optimizer={})
    StudentAdapter.load(path)                                   # deploys: the loss is not the network
    with pytest.raises(ValueError, match=rf"^{name}: .*trained\.pt"):
        DistillationTrainer.resume(path, dataset=None)
