"""Training-time point subsampling: valid points first, shapes kept, a no-op when N <= n."""

import pytest
import torch

from recal.learning.features import subsample_points


def _batch(b=2, t=3, n=50, valid=20):
    points = torch.arange(b * t * n * 3, dtype=torch.float32).reshape(b, t, n, 3)
    mask = torch.zeros(b, t, n, dtype=torch.bool)
    mask[..., :valid] = True
    return {"points": points, "points_mask": mask, "proprio": torch.zeros(b, t, 5)}


def test_valid_points_are_drawn_first_and_rows_stay_whole():
    batch = _batch(valid=20)
    out = subsample_points(batch, 30, torch.Generator().manual_seed(0))
    assert out["points"].shape == (2, 3, 30, 3) and out["points_mask"].shape == (2, 3, 30)
    # all 20 valid points are kept in every step, plus 10 invalid ones
    assert torch.all(out["points_mask"].sum(-1) == 20)
    # each kept row is one of the original rows, with its own mask bit
    flat = batch["points"].reshape(-1, 3)
    ids = (out["points"][..., 0] / 3).long()                       # row id of each kept point
    assert torch.equal(flat[ids.reshape(-1)].reshape(out["points"].shape), out["points"])
    assert torch.equal(out["points_mask"], (ids % 50) < 20)
    assert out["proprio"] is batch["proprio"]


def test_fewer_slots_than_valid_points_keeps_only_valid_ones_and_varies_per_step():
    out = subsample_points(_batch(t=8, valid=40), 10, torch.Generator().manual_seed(1))
    assert bool(out["points_mask"].all())
    ids = (out["points"][..., 0] / 3).long() % 50
    sets = {tuple(sorted(x.tolist())) for x in ids.reshape(-1, 10)}
    assert len(sets) > 1  # a fresh subset per step


def test_no_op_when_the_cloud_is_small_and_bad_n_raises():
    batch = _batch(n=8, valid=8)
    assert subsample_points(batch, 16) is batch
    with pytest.raises(ValueError, match="train_points"):
        subsample_points(batch, 0)


def test_a_single_step_draws_what_a_one_step_sequence_draws():
    """The deployed student's (1, N) step and a (1, 1, N) training chunk take the same points
    from the same generator state: one rule for training and deployment."""
    seq = _batch(b=1, t=1, n=50, valid=35)
    step = {k: v[:, 0] for k, v in seq.items()}
    a = subsample_points(seq, 16, torch.Generator().manual_seed(3))
    b = subsample_points(step, 16, torch.Generator().manual_seed(3))
    assert b["points"].shape == (1, 16, 3) and b["points_mask"].shape == (1, 16)
    assert torch.equal(a["points"][:, 0], b["points"]) and torch.equal(a["points_mask"][:, 0], b["points_mask"])
