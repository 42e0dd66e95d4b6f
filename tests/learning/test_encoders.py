"""The geometry encoders: shapes, masking, the attention sink, order invariance, voxelisation."""

import pytest
import torch

from recal.learning import PointNetEncoder, RecalEncoder, VoxelEncoder, make_encoder
from recal.learning.recal_encoder import elu

ENCODER_NAMES = ("recal", "pointnet", "voxel")
#: every encoder, with its constructor's keyword arguments
VARIANTS = (("recal", {}), ("pointnet", {}), ("voxel", {}))
#: the RECAL variants the attention tests run on
RECAL_KWARGS = ({},)


def _args(batch):
    return batch["points"], batch["points_mask"], batch["queries"], batch["query_mask"]


@pytest.mark.parametrize("name", ENCODER_NAMES)
def test_every_encoder_gives_its_declared_width(name, make_batch):
    enc = make_encoder(name)
    out = enc(*_args(make_batch(b=3, n=50)))
    assert out.shape == (3, enc.out_dim)
    assert torch.isfinite(out).all()


def test_unknown_encoder_name_is_rejected():
    with pytest.raises(ValueError, match="encoder"):
        make_encoder("transformer")


def _garble_masked(batch, seed=1):
    """Masked point rows (and masked query rows) replaced by large random values, then the
    masked point rows shuffled among themselves."""
    g = torch.Generator().manual_seed(seed)
    out = dict(batch)
    pts = batch["points"].clone()
    pm = batch["points_mask"]
    pts[~pm] = torch.randn(int((~pm).sum()), 3, generator=g) * 50
    for b in range(pts.shape[0]):
        idx = torch.nonzero(~pm[b]).flatten()
        pts[b, idx] = pts[b, idx[torch.randperm(len(idx), generator=g)]]
    out["points"] = pts
    q = batch["queries"].clone()
    qm = batch["query_mask"]
    q[~qm] = torch.randn(int((~qm).sum()), 3, generator=g) * 50
    out["queries"] = q
    return out


@pytest.mark.parametrize("b", (1, 2))  # batch 1: a control step (RECAL gathers what is valid)
@pytest.mark.parametrize("name,kwargs", VARIANTS)
def test_masked_points_and_queries_do_not_change_the_output(name, kwargs, b, make_batch):
    enc = make_encoder(name, **kwargs).eval()
    batch = make_batch(b=b, n=60, valid=0.5)
    torch.testing.assert_close(enc(*_args(_garble_masked(batch))), enc(*_args(batch)), rtol=0, atol=1e-6)


@pytest.mark.parametrize("kwargs", RECAL_KWARGS)
def test_recal_output_depends_on_valid_points_and_active_queries(kwargs, make_batch):
    """The masking test above is only meaningful if the inputs do matter."""
    enc = RecalEncoder(**kwargs).eval()
    batch = make_batch(b=1, n=60)
    base = enc(*_args(batch))
    moved = dict(batch, points=batch["points"] + 0.3 * batch["points_mask"].unsqueeze(-1))
    assert not torch.allclose(enc(*_args(moved)), base, atol=1e-5)
    qmask = batch["query_mask"].clone()
    qmask[0, 21:29] = False
    assert not torch.allclose(enc(*_args(dict(batch, query_mask=qmask))), base, atol=1e-5)


@pytest.mark.parametrize("kwargs", RECAL_KWARGS)
def test_the_sink_lets_a_query_attend_to_nothing(kwargs, make_batch):
    enc = RecalEncoder(**kwargs).eval()
    batch = make_batch(b=2, n=30)
    w = enc.attention(*_args(batch))                   # (B, 37, N + 1)
    active = batch["query_mask"]
    over_points = w[..., :-1].sum(-1)
    assert (over_points[active] < 1.0).all() and (w[..., -1][active] > 0).all()
    torch.testing.assert_close(w.sum(-1)[active], torch.ones(int(active.sum())))
    assert (w[..., :-1] * (~batch["points_mask"]).unsqueeze(1) == 0).all()      # masked points get nothing

    none = dict(batch, points_mask=torch.zeros_like(batch["points_mask"]))
    out, weights = enc(*_args(none), return_attention=True)
    assert torch.isfinite(out).all()
    assert (weights[..., :-1] == 0).all()
    torch.testing.assert_close(weights[..., -1], torch.ones_like(weights[..., -1]))


@pytest.mark.parametrize("kwargs", RECAL_KWARGS)
def test_explicit_attention_path_matches_the_fused_kernel(kwargs, make_batch):
    enc = RecalEncoder(**kwargs).eval()
    batch = make_batch(b=2, n=45)
    fused = enc(*_args(batch))
    explicit, _ = enc(*_args(batch), return_attention=True)
    torch.testing.assert_close(explicit, fused, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kwargs", RECAL_KWARGS)
def test_a_single_step_attends_with_its_active_queries_over_its_valid_points_only(kwargs, make_batch):
    """Batch 1 gathers the active queries and the valid points: the same features (float32
    rounding) as the masked batch computation, also with no valid point or no active query."""
    enc = RecalEncoder(**kwargs).eval()
    batch = make_batch(b=1, n=50, valid=0.6)
    cases = {"mixed": batch,
             "no valid point": dict(batch, points_mask=torch.zeros_like(batch["points_mask"])),
             "every point valid": dict(batch, points_mask=torch.ones_like(batch["points_mask"])),
             "no active query": dict(batch, query_mask=torch.zeros_like(batch["query_mask"])),
             "every query active": dict(batch, query_mask=torch.ones_like(batch["query_mask"]))}
    other = make_batch(b=1, n=50, seed=3)
    for name, case in cases.items():
        single = enc(*_args(case))
        padded = enc(*(torch.cat([a, b]) for a, b in zip(_args(case), _args(other))))[:1]  # batch 2: masked
        assert torch.isfinite(single).all(), name
        torch.testing.assert_close(single, padded, rtol=1e-5, atol=1e-6, msg=name)
    assert not torch.allclose(enc(*_args(cases["mixed"])), enc(*_args(cases["every point valid"])), atol=1e-5)


def test_elu_is_torchs_elu_in_value_and_gradient():
    x = torch.cat([torch.linspace(-20.0, 20.0, 4001), torch.tensor([0.0, -1e-9, 1e-9, 88.0, -88.0])])
    mine, ref = x.clone().requires_grad_(), x.clone().requires_grad_()
    y, y_ref = elu(mine), torch.nn.functional.elu(ref)
    torch.testing.assert_close(y, y_ref, rtol=0, atol=2e-7)
    y.sum().backward()
    y_ref.sum().backward()
    torch.testing.assert_close(mine.grad, ref.grad, rtol=0, atol=2e-7)


@pytest.mark.parametrize("name,kwargs", VARIANTS)
def test_point_order_does_not_matter(name, kwargs, make_batch):
    enc = make_encoder(name, **kwargs).eval()
    batch = make_batch(b=2, n=64)
    perm = torch.randperm(64)
    shuffled = dict(batch, points=batch["points"][:, perm], points_mask=batch["points_mask"][:, perm])
    torch.testing.assert_close(enc(*_args(shuffled)), enc(*_args(batch)), rtol=1e-5, atol=1e-5)


def test_voxel_grid_marks_the_cell_of_a_known_point_only():
    enc = VoxelEncoder()
    assert enc.shape == (32, 32, 40)
    res = 0.05
    ix, iy, iz = 5, 20, 33
    centre = torch.tensor([-0.8 + res * (ix + 0.5), -0.8 + res * (iy + 0.5), -1.0 + res * (iz + 0.5)])
    points = torch.stack([centre, torch.tensor([0.1, 0.1, 0.1]), torch.tensor([5.0, 0.0, 0.0])]).unsqueeze(0)
    mask = torch.tensor([[True, False, True]])          # second masked, third outside the grid
    occ = enc.voxelize(points, mask)
    assert occ.shape == (1, 40, 32, 32)
    assert occ[0, iz, ix, iy] == 1.0
    assert occ.sum() == 1.0


def test_voxel_grid_counts_distinct_cells_per_batch_item():
    enc = VoxelEncoder()
    points = torch.tensor([[[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.3, 0.0, 0.0]],
                           [[0.01, 0.01, 0.01], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, True], [True, False, False]])
    occ = enc.voxelize(points, mask)
    assert occ[0].sum() == 2.0 and occ[1].sum() == 1.0


def test_distance_bias_pulls_attention_toward_the_nearest_points(make_batch):
    """With the bias (and nothing learned yet) a query attends more to points near it."""
    batch = make_batch(b=1, n=200)
    enc = RecalEncoder().eval()
    with torch.no_grad():
        enc.distance_scale.fill_(4.0)  # softplus(4) ~ 4 per m^2
        w = enc.attention(*_args(batch))[0, :, :-1]                 # (37, N)
    q, p = batch["queries"][0], batch["points"][0]
    d = torch.cdist(q, p)
    valid, active = batch["points_mask"][0], batch["query_mask"][0]
    for i in torch.nonzero(active).flatten().tolist():
        near = valid & (d[i] <= d[i][valid].median())
        far = valid & ~near
        assert w[i][near].sum() > w[i][far].sum()
