"""Small synthetic inputs shared by the learning tests."""

import numpy as np
import pytest
import torch

from recal.digit import Command


def random_batch(b: int = 2, n: int = 40, t: int | None = None, seed: int = 0, valid: float = 0.7) -> dict:
    """A feature dict (B, ...) or (B, T, ...) of random but plausible values."""
    g = torch.Generator().manual_seed(seed)
    lead = (b,) if t is None else (b, t)
    qmask = torch.zeros(*lead, 37, dtype=torch.bool)
    qmask[..., :13] = True
    qmask[..., 21:29] = True   # the left-hand box is held
    pmask = torch.rand(*lead, n, generator=g) < valid
    points = torch.rand(*lead, n, 3, generator=g) * 2 - 1
    points = points * pmask.unsqueeze(-1)
    queries = (torch.rand(*lead, 37, 3, generator=g) - 0.5) * qmask.unsqueeze(-1)
    proprio = torch.randn(*lead, 47, generator=g) * 0.3
    command = torch.randn(*lead, 11, generator=g) * 0.3
    blind = torch.cat([command[..., :4], proprio[..., 12:20] + 0.1 * torch.randn(*lead, 8, generator=g)], dim=-1)
    return {
        "proprio": proprio,
        "command": command,
        "blind": blind,
        "held": torch.randn(*lead, 33, generator=g) * 0.1,
        "points": points,
        "points_mask": pmask,
        "queries": queries,
        "query_mask": qmask,
    }


def a_command(vx: float = 0.4, frozen: bool = False) -> Command:
    return Command((vx, 0.0), 0.1, 0.95, (0.3, -0.25, 0.0), (0.3, 0.25, 0.0), frozen)


@pytest.fixture(autouse=True)
def _seeded_single_threaded_torch():
    """Seeded, and one intra-op thread: these models are tiny, and on a shared 2-core machine
    a second OpenMP thread that gets descheduled makes every op wait (10x slowdowns seen)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def make_batch():
    return random_batch


@pytest.fixture
def make_command():
    return a_command


@pytest.fixture
def rng():
    return np.random.default_rng(0)
