"""The PointNet baseline: one shared MLP over environment, robot and object points, max-pooled.

Every point carries a one-hot type (environment, robot body keypoint, held-object corner):

    f_j = MLP([p_j, onehot_j])      for the N environment points, the 13 body queries and the
                                    24 object corners (inactive corners are masked)
    g   = max_j f_j over valid j    (0 when no point is valid)
    out = MLP_out(g)

A global summary: it does not bind which robot point is near which obstacle, which is the
inductive bias RECAL adds (paper, Baselines). The paper gives no widths; the default (64, 128)
keeps the per-point cost near RECAL's 64-d point embedding: one forward and backward pass over
1024 frames of 256 + 37 points took 0.98 s at (64, 128) against 2.8 s at (64, 128, 256) and
1.3 s for RECAL's encoder (one thread, this machine).
"""

from __future__ import annotations

import torch
from torch import nn

from recal.digit.queries import N_BODY_QUERIES
from recal.digit.types import N_QUERIES

from .recal_encoder import mlp

POINT_TYPES = ("environment", "robot", "object")


class PointNetEncoder(nn.Module):
    """(points (B, N, 3), points_mask (B, N), queries (B, 37, 3), query_mask (B, 37)) -> (B, out_dim)."""

    name = "pointnet"

    def __init__(self, widths: tuple[int, ...] = (64, 128), out_dim: int = 128):
        super().__init__()
        self.config = dict(widths=list(widths), out_dim=out_dim)
        self.out_dim = out_dim
        self.point_mlp = mlp([3 + len(POINT_TYPES), *widths])
        self.head = mlp([widths[-1], out_dim], activate_last=True)
        types = torch.zeros(N_QUERIES, len(POINT_TYPES))
        types[:N_BODY_QUERIES, 1] = 1.0
        types[N_BODY_QUERIES:, 2] = 1.0
        self.register_buffer("query_types", types, persistent=False)

    def forward(self, points: torch.Tensor, points_mask: torch.Tensor, queries: torch.Tensor,
                query_mask: torch.Tensor) -> torch.Tensor:
        b, n, _ = points.shape
        env_type = points.new_zeros(b, n, len(POINT_TYPES))
        env_type[..., 0] = 1.0
        x = torch.cat([
            torch.cat([points, env_type], dim=-1),
            torch.cat([queries, self.query_types.to(queries.dtype).expand(b, -1, -1)], dim=-1),
        ], dim=1)
        mask = torch.cat([points_mask.bool(), query_mask.bool()], dim=1).unsqueeze(-1)
        x = torch.where(mask, x, torch.zeros((), dtype=x.dtype))
        f = self.point_mlp(x)
        f = f.masked_fill(~mask, float("-inf")).amax(dim=1)
        f = torch.where(torch.isfinite(f), f, torch.zeros((), dtype=f.dtype))  # nothing valid -> 0
        return self.head(f)
