"""The RECAL geometry encoder: robot and held-object queries cross-attend to the point cloud.

    e_j = MLP_p(p_j)                      shared over the N environment points
    q_i = MLP_q(x_i) + E_i                the 37 query points plus a learned identity E_i
    a_i = softmax_j( <W_q q_i, W_k e_j> / sqrt(d_h) )   over the valid points and one sink
    z_i = q_i + W_o sum_j a_ij W_v e_j,   z_i += FFN(z_i)          (per head, concatenated)
    out = MLP_c( [z_1 W_c, ..., z_37 W_c, query_mask] )            a flat vector

Distance bias: each head adds ``-s_h |p_j - x_i|^2`` to the logits (``s_h = softplus``
of a learned scalar, starting at 1 / (2 * 0.3 m)^2): the locality prior of "which obstacle
is near which robot point", which absolute-position dot products must otherwise learn from
data; a head can still widen (s_h -> 0) to look at distant geometry along the motion. The
sink gets no bias.

(The first students' plain dot-product attention, ``distance_bias=False``, and the offset values
of ``relative_values=True``, which no shipped student uses, were removed; git history keeps them.)

The sink is a learned key/value pair that is always valid: a query with nothing relevant
nearby can put its attention there, so the weights over real points may sum to less than 1,
and a query still gets a finite feature when every point is masked. Masked points get zero
weight (and are zeroed before the MLP, so garbage in masked rows cannot leak); masked queries
are zeroed on input and output.

The attention runs through ``F.linear`` + ``F.scaled_dot_product_attention``: on a 2-core
CPU that is about 2.2x faster than ``nn.MultiheadAttention`` (stack notes). The weights are
computed explicitly only when asked for (``return_attention=True``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from recal.digit.types import N_QUERIES


GEOMETRY = 5  # query/key dimensions per head that carry the distance bias


def elu(x: torch.Tensor) -> torch.Tensor:
    """ELU as max(x, e^min(x, 0) - 1), the same function (e^x - 1 > x for x < 0, and 0 <= x
    otherwise), to float rounding, gradient included: F.elu uses expm1, which this CPU's torch
    runs without vectors (0.36 ms against 0.16 on a 1024 x 64 point hidden layer, measured)."""
    return torch.maximum(x, torch.exp(torch.clamp_max(x, 0.0)) - 1.0)


def mlp(sizes: list[int], activate_last: bool = False) -> nn.Sequential:
    """Linear layers with ELU between them (and after the last when ``activate_last``)."""
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2 or activate_last:
            layers.append(nn.ELU())
    return nn.Sequential(*layers)


class RecalEncoder(nn.Module):
    """(points (B, N, 3), points_mask (B, N), queries (B, 37, 3), query_mask (B, 37)) -> (B, out_dim).

    d_model: width of point and query embeddings; heads: attention heads (d_model divisible);
    query_dim: per-query width after compression; out_dim: the flat output.
    """

    name = "recal"

    def __init__(self, d_model: int = 64, heads: int = 4, query_dim: int = 16, out_dim: int = 128,
                 n_queries: int = N_QUERIES):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model: {d_model} is not divisible by heads={heads}")
        self.config = dict(d_model=d_model, heads=heads, query_dim=query_dim, out_dim=out_dim, n_queries=n_queries)
        head_dim = d_model // heads
        self.value_dim = head_dim
        # GEOMETRY of each head's query/key dimensions are the distance bias's fixed
        # [x, 1, |x|^2] . s_h [2 p, -|p|^2, -1] (see forward), so the learned part is narrower
        self.key_dim = head_dim - GEOMETRY
        if self.key_dim < 1:
            raise ValueError(f"d_model: {d_model} / heads={heads} leaves no learned key dimension beside the "
                             "distance bias")
        # softplus^-1 of 1 / (2 * 0.3^2) per head: a 0.3 m reach to start with
        self.distance_scale = nn.Parameter(torch.full((heads,), math.log(math.expm1(1.0 / (2 * 0.3**2)))))
        self.d_model, self.heads, self.n_queries, self.out_dim = d_model, heads, n_queries, out_dim
        self.point_mlp = mlp([3, d_model, d_model])
        self.query_mlp = mlp([3, d_model, d_model])
        self.query_identity = nn.Parameter(torch.randn(n_queries, d_model) * 0.1)
        # One fused projection for K and V of the points; Q from the queries.
        self.q_proj = nn.Linear(d_model, heads * self.key_dim)
        self.kv_proj = nn.Linear(d_model, heads * (self.key_dim + self.value_dim))
        self.out_proj = nn.Linear(d_model, d_model)
        self.sink = nn.Parameter(torch.randn(1, d_model) * 0.1)
        self.ffn = mlp([d_model, 2 * d_model, d_model])
        self.norm = nn.LayerNorm(d_model)
        self.compress_query = nn.Linear(d_model, query_dim)
        self.compress = mlp([n_queries * (query_dim + 1), 256, out_dim], activate_last=True)

    def _heads(self, x: torch.Tensor, head_width: int) -> torch.Tensor:
        """(B, N, H * head_width) -> (B, H, N, head_width); the width a constant, not read off
        ``x``, so an exported graph keeps it when N is 0 (no active query)."""
        return x.unflatten(-1, (self.heads, head_width)).transpose(1, 2)

    def forward(self, points: torch.Tensor, points_mask: torch.Tensor, queries: torch.Tensor,
                query_mask: torch.Tensor, return_attention: bool = False):
        """The flat features (B, out_dim); with ``return_attention`` also (B, heads, 37, N + 1)
        attention weights, the last column being the sink.

        At batch 1 without ``return_attention`` (a control step) only the active queries attend,
        over the valid points only: masked points get no weight and masked queries' features are
        zeroed anyway, so the result is the same to float rounding, for a fraction of the work
        (13 of the 37 queries on the walking tasks, 21 carrying, 29 with a box at the shelf)."""
        b = points.shape[0]
        pmask = points_mask.bool()
        qmask = query_mask.bool()
        if b == 1 and not return_attention:
            valid, active = pmask[0].nonzero().squeeze(1), qmask[0].nonzero().squeeze(1)
            z_active, _ = self._attend(points.index_select(1, valid), None, queries.index_select(1, active),
                                       self.query_identity.index_select(0, active), False)
            z = z_active.new_zeros(1, self.n_queries, z_active.shape[-1]).index_copy(1, active, z_active)
            weights = None
        else:
            points = torch.where(pmask.unsqueeze(-1), points, torch.zeros((), dtype=points.dtype))
            queries = torch.where(qmask.unsqueeze(-1), queries, torch.zeros((), dtype=queries.dtype))
            z, weights = self._attend(points, pmask, queries, self.query_identity, return_attention)
            z = z * qmask.unsqueeze(-1)                                    # masked queries -> 0
        flat = torch.cat([z, qmask.unsqueeze(-1).to(z.dtype)], dim=-1).reshape(b, -1)
        out = self.compress(flat)
        if return_attention:
            return out, weights
        return out

    def _attend(self, points: torch.Tensor, pmask: torch.Tensor | None, queries: torch.Tensor,
                identity: torch.Tensor, return_attention: bool):
        """Compressed per-query features (B, M, query_dim) of ``queries`` (B, M, 3) with their
        identity embeddings (M, d_model) attending over ``points`` (B, N, 3) and the sink;
        ``pmask`` (B, N) bool, or None when every point is valid. Second: the attention
        weights (B, H, M, N + 1) with ``return_attention``, else None."""
        b, n, _ = points.shape
        m = queries.shape[1]
        # the point MLP's last layer and the key/value projection are two linear maps in a row:
        # one product of their weights (e = MLP_p(p) itself is never needed)
        first, last = self.point_mlp[0], self.point_mlp[2]
        kv_weight = self.kv_proj.weight @ last.weight
        kv_bias = torch.addmv(self.kv_proj.bias, self.kv_proj.weight, last.bias)
        hidden = elu(F.linear(points, first.weight, first.bias))          # (B, N, d)
        q = self.query_mlp(queries) + identity                            # (B, M, d)
        split = (self.heads * self.key_dim, self.heads * self.value_dim)
        k, v = F.linear(hidden, kv_weight, kv_bias).split(split, dim=-1)
        sink_k, sink_v = F.linear(self.sink, self.kv_proj.weight, self.kv_proj.bias).split(split, dim=-1)
        k = torch.cat([k, sink_k.expand(b, 1, -1)], dim=1)                # (B, N+1, H * key_dim)
        v = torch.cat([v, sink_v.expand(b, 1, -1)], dim=1)
        qh = self._heads(F.linear(q, self.q_proj.weight, self.q_proj.bias), self.key_dim)
        kh, vh = self._heads(k, self.key_dim), self._heads(v, self.value_dim)
        attn_mask = None
        if pmask is not None:
            valid = torch.cat([pmask, torch.ones(b, 1, dtype=torch.bool, device=pmask.device)], dim=1)
            attn_mask = valid[:, None, None, :]                           # (B, 1, 1, N+1)
        # -s_h |p - x|^2 = [x, 1, |x|^2] . s_h [2 p, -|p|^2, -1]: the last GEOMETRY dimensions
        # of each head's query and key (the sink's are 0: no bias). Query, key and value
        # keep one head width, which CPU's fused kernel needs.
        h = self.heads
        s_h = F.softplus(self.distance_scale).view(1, h, 1, 1)
        qa = torch.cat([queries, torch.ones_like(queries[..., :1]), queries.square().sum(-1, keepdim=True)], -1)
        ka = torch.cat([2.0 * points, -points.square().sum(-1, keepdim=True), -torch.ones_like(points[..., :1])], -1)
        ka = torch.cat([ka, ka.new_zeros(b, 1, GEOMETRY)], dim=1)      # (B, N+1, GEOMETRY)
        qh = torch.cat([qh * (1.0 / math.sqrt(self.key_dim)), qa.unsqueeze(1).expand(-1, h, -1, -1)], -1)
        kh = torch.cat([kh, s_h * ka.unsqueeze(1)], -1)
        scale = 1.0  # the learned part is scaled above; the bias is not

        weights = None
        if return_attention:
            scores = qh @ kh.transpose(-2, -1) * scale
            if attn_mask is not None:
                scores = scores.masked_fill(~attn_mask, float("-inf"))
            weights = scores.softmax(dim=-1)                               # (B, H, M, N+1)
            ctx = weights @ vh
        else:
            ctx = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=attn_mask, scale=scale)
        ctx = ctx.transpose(1, 2).reshape(b, m, self.d_model)
        z = q + self.out_proj(ctx)
        z = z + self.ffn(self.norm(z))
        return self.compress_query(z), weights

    @torch.no_grad()
    def attention(self, points, points_mask, queries, query_mask) -> torch.Tensor:
        """Head-averaged attention (B, 37, N + 1): per query over the points, sink last.
        Rows of masked queries are zero."""
        _, w = self.forward(points, points_mask, queries, query_mask, return_attention=True)
        return w.mean(dim=1) * query_mask.bool().unsqueeze(-1)

