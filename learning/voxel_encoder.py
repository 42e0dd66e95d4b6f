"""The voxel baseline: a robot-centred occupancy grid, height slices as 2-D CNN channels.

The grid spans x, y in [-0.8, 0.8) m and z in [z_min, z_min + 2.0) m of the base frame at
5 cm: 32 x 32 x 40 cells. The base frame sits at the pelvis, about 1 m above the floor, so
z_min = -1.0 covers the floor to 1 m above the pelvis (Digit's head). A cell is 1 when any
valid point falls in it; masked points and points outside the grid are dropped.
Voxelisation is one ``scatter_`` over a flat index, so it is vectorised over the batch.

    occ (B, 40, 32, 32) -> CNN (three stride-2 convs) -> (B, 64 * 4 * 4) -> MLP -> g
    out = MLP([g, MLP_q(queries * mask, mask)])

The robot and object query points enter as a flat vector beside the grid features: this
encoder must learn robot-environment relations indirectly (paper, Baselines).
"""

from __future__ import annotations

import torch
from torch import nn

from recal.digit.types import N_QUERIES

from .recal_encoder import mlp


class VoxelEncoder(nn.Module):
    """(points (B, N, 3), points_mask (B, N), queries (B, 37, 3), query_mask (B, 37)) -> (B, out_dim).

    extent: (x, y, z) size of the grid [m]; resolution [m]; z_min: bottom of the grid [m].
    """

    name = "voxel"

    def __init__(self, extent: tuple[float, float, float] = (1.6, 1.6, 2.0), resolution: float = 0.05,
                 z_min: float = -1.0, channels: tuple[int, ...] = (32, 64, 64), out_dim: int = 128):
        super().__init__()
        self.config = dict(extent=list(extent), resolution=resolution, z_min=z_min,
                           channels=list(channels), out_dim=out_dim)
        self.out_dim = out_dim
        self.resolution = float(resolution)
        self.shape = tuple(int(round(e / resolution)) for e in extent)   # (X, Y, Z)
        nx, ny, nz = self.shape
        self.register_buffer("origin", torch.tensor([-extent[0] / 2, -extent[1] / 2, z_min]), persistent=False)
        convs: list[nn.Module] = []
        c_in = nz
        for c in channels:
            convs += [nn.Conv2d(c_in, c, kernel_size=3, stride=2, padding=1), nn.ELU()]
            c_in = c
        self.cnn = nn.Sequential(*convs, nn.Flatten())
        side_x, side_y = nx, ny
        for _ in channels:
            side_x, side_y = (side_x + 1) // 2, (side_y + 1) // 2
        self.grid_mlp = mlp([c_in * side_x * side_y, 128], activate_last=True)
        self.query_mlp = mlp([N_QUERIES * 4, 64], activate_last=True)
        self.head = mlp([128 + 64, out_dim], activate_last=True)

    def voxelize(self, points: torch.Tensor, points_mask: torch.Tensor) -> torch.Tensor:
        """Occupancy (B, Z, X, Y) in {0, 1}: channel k is the height slice [z_min + k res, +res)."""
        b = points.shape[0]
        nx, ny, nz = self.shape
        idx = torch.floor((points - self.origin.to(points.dtype)) / self.resolution).long()   # (B, N, 3)
        ix, iy, iz = idx.unbind(-1)
        inside = (points_mask.bool() & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
                  & torch.isfinite(points).all(dim=-1))
        cells = nx * ny * nz
        flat = (iz * nx + ix) * ny + iy
        flat = torch.where(inside, flat, torch.full_like(flat, cells))   # one spare cell for the rest
        grid = points.new_zeros(b, cells + 1)
        grid.scatter_(1, flat, 1.0)
        return grid[:, :cells].view(b, nz, nx, ny)

    def forward(self, points: torch.Tensor, points_mask: torch.Tensor, queries: torch.Tensor,
                query_mask: torch.Tensor) -> torch.Tensor:
        g = self.grid_mlp(self.cnn(self.voxelize(points, points_mask)))
        qmask = query_mask.bool().unsqueeze(-1)
        q = torch.where(qmask, queries, torch.zeros((), dtype=queries.dtype))
        q = torch.cat([q, qmask.to(q.dtype)], dim=-1).reshape(queries.shape[0], -1)
        return self.head(torch.cat([g, self.query_mlp(q)], dim=-1))
