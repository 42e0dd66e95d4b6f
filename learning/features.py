"""Observation and Command as float32 tensors, their collation, and the running normaliser.

One step becomes a dict of tensors (the *feature dict*) with these keys and trailing shapes:

    proprio      (47,)     s_t: joint positions, velocities, base angular velocity, quaternion
    command      (11,)     c_t: v (2), omega, eta, hand_right (3), hand_left (3), frozen
    held         (33,)     held-object rows bimanual, left, right, each [pos quat half active]
    points       (N, 3)    environment points, base frame [m]
    points_mask  (N,)      bool, False rows are padding (ignored by every encoder)
    queries      (37, 3)   robot and held-object query points, base frame [m]
    query_mask   (37,)     bool, False rows are inactive object corners
    blind        (12,)     the blind pipeline's WBC command (its IK of the hand targets),
                           read by every student (``BLIND_KEY``)

Batches put leading dimensions in front: (B, ...) for one step, (B, T, ...) for sequences.
The flat vectors (proprio, command, held) are what the normaliser standardises; point sets
stay in metres because the encoders reason about distances. ``subsample_points`` cuts a
batch to n of its points, one draw for training and deployment alike (every encoder is
invariant to the points' order and count).
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import torch
from torch import nn

from recal.digit.types import HELD_OBJECT_DIM, N_JOINTS, Command, Observation

PROPRIO_DIM = 2 * N_JOINTS + 3 + 4
COMMAND_DIM = 11
HELD_DIM = 3 * HELD_OBJECT_DIM
#: proprio, command and held concatenated: the vector the policy normalises.
FLAT_DIM = PROPRIO_DIM + COMMAND_DIM + HELD_DIM
WBC_DIM = 12
#: Where the current arm joints sit inside ``proprio`` (LLAPI order: legs 0-11, arms 12-19).
ARM_SLICE = slice(12, 20)
FEATURE_KEYS = ("proprio", "command", "held", "points", "points_mask", "queries", "query_mask")
#: The blind WBC command (12,), read by every student beside ``FEATURE_KEYS``. Shards store it
#: per step; a deployed student computes it with the blind pipeline's own IK (``HandIK``).
BLIND_KEY = "blind"
#: Where the arm joints sit inside a WBC command vector.
WBC_ARM_SLICE = slice(4, 12)


def command_vector(command: Command) -> np.ndarray:
    """c_t as (11,) float32: v_x, v_y, omega, eta, hand_right (3), hand_left (3), frozen."""
    out = np.empty(COMMAND_DIM, dtype=np.float32)
    out[0:2] = command.v
    out[2] = command.omega
    out[3] = command.eta
    out[4:7] = command.hand_right
    out[7:10] = command.hand_left
    out[10] = 1.0 if command.frozen else 0.0
    return out


def observation_arrays(observation: Observation, command: Command) -> dict[str, np.ndarray]:
    """The feature dict of one step as numpy arrays (float32 / bool), no batch dimension."""
    return {
        "proprio": observation.proprioception().astype(np.float32),
        "command": command_vector(command),
        "held": observation.held_objects.reshape(-1).astype(np.float32),
        "points": np.asarray(observation.points, dtype=np.float32),
        "points_mask": np.asarray(observation.points_mask, dtype=bool),
        "queries": observation.queries.astype(np.float32),
        "query_mask": np.asarray(observation.query_mask, dtype=bool),
    }


def step_features(observation: Observation, command: Command, blind=None) -> dict[str, torch.Tensor]:
    """The feature dict of one step as a batch of one: every tensor has a leading 1.
    blind: the blind WBC command vector (12,), added under ``BLIND_KEY`` when given."""
    arrays = observation_arrays(observation, command)
    if blind is not None:
        arrays[BLIND_KEY] = np.asarray(blind, dtype=np.float32).reshape(WBC_DIM)
    return {k: torch.from_numpy(np.array(v, copy=True)[None]) for k, v in arrays.items()}


def batch_observations(observations: Sequence[Observation], commands: Sequence[Command]) -> dict[str, torch.Tensor]:
    """Stack steps into a (B, ...) feature dict. All observations must share one point count N."""
    if len(observations) != len(commands):
        raise ValueError(f"commands: expected {len(observations)} (one per observation), got {len(commands)}")
    if not observations:
        raise ValueError("observations: empty batch")
    arrays = [observation_arrays(o, c) for o, c in zip(observations, commands)]
    n = {a["points"].shape[0] for a in arrays}
    if len(n) != 1:
        raise ValueError(f"points: observations in one batch must share N, got {sorted(n)}")
    return {k: torch.from_numpy(np.stack([a[k] for a in arrays])) for k in FEATURE_KEYS}


def collate_features(items: Iterable[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack feature dicts (e.g. dataset chunks) along a new leading dimension."""
    items = list(items)
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def subsample_points(batch: dict[str, torch.Tensor], n: int, generator: torch.Generator | None = None
                     ) -> dict[str, torch.Tensor]:
    """``batch`` with ``points`` (..., N, 3) / ``points_mask`` (..., N) cut to n random points
    per step, valid points drawn before invalid ones (unchanged if N <= n). Training draws on
    (B, T, N) chunks; a deployed student (``StudentAdapter(points=n)``) on its (1, N) step."""
    points, mask = batch["points"], batch["points_mask"]
    if n < 1:
        raise ValueError(f"train_points: must be at least 1, got {n}")
    if mask.shape[-1] <= n:
        return batch
    score = torch.rand(mask.shape, generator=generator) + mask.to(torch.float32)
    idx = score.topk(n, dim=-1, sorted=False).indices                      # (..., n)
    out = dict(batch)
    out["points"] = points.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, points.shape[-1]))
    out["points_mask"] = mask.gather(-1, idx)
    return out


def flat_vector(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """proprio, command, held and the blind arm joints concatenated on the last axis:
    (..., FLAT_DIM + 8)."""
    return torch.cat([batch["proprio"], batch["command"], batch["held"], blind_arms(batch)], dim=-1)


def blind_arms(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The blind pipeline's arm joints (..., 8) from ``batch[BLIND_KEY]``; a clear error when
    they are missing or not finite (old data written without a blind command has NaN there)."""
    if BLIND_KEY not in batch:
        raise ValueError(f"{BLIND_KEY}: this student reads the blind WBC command; the features lack it")
    u = batch[BLIND_KEY][..., WBC_ARM_SLICE]
    if not torch.isfinite(u).all():
        raise ValueError(f"{BLIND_KEY}: non-finite blind command (data collected without blind_fn?)")
    return u


def blind_equivalent(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The command part a residual head adds to: (v, omega, eta) of c_t and the blind IK
    solution's arm joints, what a blind pipeline passes on; in free space the residual is then
    zero and the head learns only the teacher's corrections."""
    cmd = batch["command"]
    return torch.cat([cmd[..., 0:4], blind_arms(batch)], dim=-1)


class RunningNormalizer(nn.Module):
    """Per-feature standardisation y = clip((x - mean) / max(std, min_std), -clip, clip).

    The statistics are buffers, so they travel in ``state_dict`` (and thus in checkpoints).
    ``update`` merges a batch with the parallel-variance formula (Chan et al.), so the result
    does not depend on how the data was split into batches. min_std keeps constant features
    (a flag that never changed in the data) from blowing up when they do change at run time.
    """

    def __init__(self, dim: int, min_std: float = 1e-2, clip: float = 10.0):
        super().__init__()
        self.dim = int(dim)
        self.min_std = float(min_std)
        self.clip = float(clip)
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Merge the rows of x (..., dim) (where ``mask`` (...) is True) into the statistics."""
        x = x.reshape(-1, self.dim).to(torch.float64)
        if mask is not None:
            x = x[mask.reshape(-1).bool()]
        x = x[torch.isfinite(x).all(dim=1)]
        n = x.shape[0]
        if n == 0:
            return
        b_mean = x.mean(dim=0)
        b_var = x.var(dim=0, unbiased=False)
        if self.count.item() == 0:
            self.mean.copy_(b_mean)
            self.var.copy_(b_var)
            self.count.fill_(n)
            return
        total = self.count + n
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * n + delta.pow(2) * self.count * n / total
        self.mean.add_(delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        std = self.var.sqrt().clamp_min(self.min_std).to(x.dtype)
        return ((x - self.mean.to(x.dtype)) / std).clamp(-self.clip, self.clip)
