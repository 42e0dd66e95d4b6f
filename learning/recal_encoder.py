"""The RECAL geometry encoder: robot and held-object queries cross-attend to the point cloud.

    e_j = MLP_p(p_j)                      shared over the N environment points
    q_i = MLP_q(x_i) + E_i                the 37 query points plus a learned identity E_i
    a_i = softmax_j( <W_q q_i, W_k e_j> / sqrt(d_h) )   over the valid points and one sink
    z_i = q_i + W_o sum_j a_ij W_v e_j,   z_i += FFN(z_i)          (per head, concatenated)
    out = MLP_c( [z_1 W_c, ..., z_37 W_c, query_mask] )            a flat vector

With ``distance_bias`` (the default) each head adds ``-s_h |p_j - x_i|^2`` to the logits (``s_h = softplus``
of a learned scalar, starting at 1 / (2 * 0.3 m)^2): the locality prior of "which obstacle
is near which robot point", which absolute-position dot products must otherwise learn from
data; a head can still widen (s_h -> 0) to look at distant geometry along the motion. The
sink gets no bias.

With ``relative_values`` each head's value also carries ``[p_j, 1]`` (its last 4 dimensions,
the sink's 0): the head returns the weighted centroid of the points it attends to and the
weight on real points w_ih, so ``r_ih = sum_j a_ij p_j - w_ih x_i = sum_j a_ij (p_j - x_i)``,
the offset from the query to what that head looks at, enters ``z_i`` as (r_ih, w_ih) in place
of 4 learned value dimensions. A plain value is a function of the point's absolute position
only; the offset is the robot-to-obstacle geometry a collision correction depends on, which
the FFN must otherwise rebuild from the sum of absolute embeddings and ``q_i``.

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
OFFSET = 4    # value dimensions per head that carry [p, 1] with relative_values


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
                 n_queries: int = N_QUERIES, distance_bias: bool = True, relative_values: bool = False):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model: {d_model} is not divisible by heads={heads}")
        self.config = dict(d_model=d_model, heads=heads, query_dim=query_dim, out_dim=out_dim, n_queries=n_queries,
                           distance_bias=bool(distance_bias), relative_values=bool(relative_values))
        self.distance_bias = bool(distance_bias)
        self.relative_values = bool(relative_values)
        head_dim = d_model // heads
        # with relative_values, OFFSET of each head's value dimensions are [p, 1] (see forward)
        self.value_dim = head_dim - (OFFSET if self.relative_values else 0)
        if self.value_dim < 1:
            raise ValueError(f"d_model: {d_model} / heads={heads} leaves no learned value dimension with relative_values")
        # with the distance bias, GEOMETRY of each head's query/key dimensions are the fixed
        # [x, 1, |x|^2] . s_h [2 p, -|p|^2, -1] (see forward) and the learned part is narrower
        self.key_dim = head_dim - (GEOMETRY if self.distance_bias else 0)
        if self.key_dim < 1:
            raise ValueError(f"d_model: {d_model} / heads={heads} leaves no learned key dimension with distance_bias")
        if self.distance_bias:  # softplus^-1 of 1 / (2 * 0.3^2) per head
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
        if self.relative_values:  # [p, 1] per head; the sink's [0, 0, 0, 0] (masked points get no weight)
            pa = torch.cat([points, torch.ones_like(points[..., :1])], -1)
            pa = torch.cat([pa, pa.new_zeros(b, 1, OFFSET)], dim=1)           # (B, N+1, OFFSET)
            vh = torch.cat([vh, pa.unsqueeze(1).expand(-1, self.heads, -1, -1)], -1)
        attn_mask = None
        if pmask is not None:
            valid = torch.cat([pmask, torch.ones(b, 1, dtype=torch.bool, device=pmask.device)], dim=1)
            attn_mask = valid[:, None, None, :]                           # (B, 1, 1, N+1)
        scale = None
        if self.distance_bias:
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
            scale = 1.0

        weights = None
        if return_attention:
            scores = qh @ kh.transpose(-2, -1) * (1.0 / math.sqrt(qh.shape[-1]) if scale is None else scale)
            if attn_mask is not None:
                scores = scores.masked_fill(~attn_mask, float("-inf"))
            weights = scores.softmax(dim=-1)                               # (B, H, M, N+1)
            ctx = weights @ vh
        else:
            ctx = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=attn_mask, scale=scale)
        if self.relative_values:  # (centroid, w) -> (centroid - w x_i, w): the offset to what each head sees
            centroid, w = ctx[..., -OFFSET:-1], ctx[..., -1:]
            offset = centroid - w * queries.unsqueeze(1)
            ctx = torch.cat([ctx[..., :-OFFSET], offset, w], -1)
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


def add_relative_values(state: dict[str, torch.Tensor], config: dict, prefix: str = "") -> dict[str, torch.Tensor]:
    """The weights of an encoder without ``relative_values`` (``state``, its ``config``) for one
    with them: each head keeps its first learned value dimensions, and the output projection's
    columns that will read the offsets start at zero, so the new encoder starts as the old one
    less 4 value dimensions per head and learns from there what the offsets add. prefix: the
    encoder's key prefix in a policy's state dict (``"encoder."``)."""
    if config.get("relative_values"):
        raise ValueError("config: this encoder already has relative_values")
    heads, d_model = int(config["heads"]), int(config["d_model"])
    head_dim = d_model // heads
    key_rows = heads * (head_dim - (GEOMETRY if config.get("distance_bias", False) else 0))
    keep = torch.ones(d_model, dtype=torch.bool).view(heads, head_dim)
    keep[:, head_dim - OFFSET:] = False
    out = dict(state)
    rows = torch.cat([torch.ones(key_rows, dtype=torch.bool), keep.flatten()])
    for name in ("kv_proj.weight", "kv_proj.bias"):
        out[prefix + name] = state[prefix + name][rows].clone()
    weight = state[prefix + "out_proj.weight"].clone()
    weight[:, ~keep.flatten()] = 0.0
    out[prefix + "out_proj.weight"] = weight
    return out
