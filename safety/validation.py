"""Input checks shared by the filters' entry points.

Bad input gets a clear error naming the argument (shape, NaN), never a silent NaN out: each
filter validates what it is given with these before any geometry or QP work.
"""

from __future__ import annotations

import numpy as np


def checked_vector(value, name: str, n: int) -> np.ndarray:
    """``value`` as a float array of shape (n,); ``ValueError`` naming ``name`` if its shape is
    wrong or it holds NaN / inf."""
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a
