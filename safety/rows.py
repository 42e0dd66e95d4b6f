"""The row-source contract: how a constraint enters a filter's QP.

Both one-step filters solve

    minimise   1/2 x^T H x + g^T x
    subject to G x <= h            (rows: barriers, and any extra linear constraint)
               lower <= x <= upper (bounds: velocity boxes, joint limits, ...)

for their decision x (base filter: the base velocity (v_x, v_y, omega) [m/s, m/s, rad/s];
end-effector filter: the step (dq, dz) [rad, m]). Each constraint is a small object that
emits its own part of that problem for the step at hand:

* a :class:`RowSource` returns a :class:`Constraint` ``(G, h)`` from
  ``compute_qp_inequalities(step)``;
* a :class:`BoundSource` returns :class:`Bounds` ``(lower, upper)`` from
  ``compute_qp_bounds(step)``. Bounds are kept apart from rows because the solver treats
  them natively (DAQP: no row, no multiplier search over them).

Either returns None when it has nothing to add at this step. ``step`` is the filter's own
description of the step (:class:`~recal.safety.base_filter.BaseStep`,
:class:`~recal.safety.ee_filter.ArmStep`): the configuration, the pairs in range and what
else that filter knows. A new constraint is a new small class passed to the filter as one of
its ``sources``, not a new flag; the filter stacks the rows (its barrier rows first) and
intersects the bounds (its own limits first).

Rows from an extra source must be exact in x (linear constraints on the command or the step
itself); the filters' remainder bounds and exact checks cover their barrier rows only.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, Sequence, runtime_checkable

import numpy as np


class Constraint(NamedTuple):
    """Rows ``G x <= h`` on a filter's decision x, and what they keep (``about``, e.g.
    ``"barrier"``, ``"no reversing"``: names them in errors and when inspecting a step)."""

    G: np.ndarray  # (m, nx)
    h: np.ndarray  # (m,)
    about: str = ""

    @property
    def inactive(self) -> bool:
        return len(self.h) == 0


class Bounds(NamedTuple):
    """Bounds ``lower <= x <= upper`` (nx,) on a filter's decision x (``-inf`` / ``inf``:
    unbounded), and what they keep."""

    lower: np.ndarray
    upper: np.ndarray
    about: str = ""


@runtime_checkable
class RowSource(Protocol):
    """A source of QP rows: ``compute_qp_inequalities(step) -> Constraint | None``."""

    def compute_qp_inequalities(self, step) -> Constraint | None: ...


@runtime_checkable
class BoundSource(Protocol):
    """A source of QP bounds: ``compute_qp_bounds(step) -> Bounds | None``."""

    def compute_qp_bounds(self, step) -> Bounds | None: ...


def split_sources(sources: Sequence) -> tuple[tuple, tuple]:
    """(row sources, bound sources) of a filter's ``sources`` (an object may be both);
    ``ValueError`` naming ``sources`` for an object that is neither."""
    rows, bounds = [], []
    for s in sources:
        is_rows, is_bounds = isinstance(s, RowSource), isinstance(s, BoundSource)
        if not (is_rows or is_bounds):
            raise ValueError(f"sources: {type(s).__name__} has neither compute_qp_inequalities nor compute_qp_bounds")
        if is_rows:
            rows.append(s)
        if is_bounds:
            bounds.append(s)
    return tuple(rows), tuple(bounds)


def collected_rows(sources: Sequence[RowSource], step, nx: int) -> Constraint | None:
    """The rows of ``sources`` at ``step``, stacked in order (None when none adds a row)."""
    parts = []
    for s in sources:
        c = s.compute_qp_inequalities(step)
        if c is None or c.inactive:
            continue
        G, h = np.asarray(c.G, float).reshape(-1, nx), np.asarray(c.h, float).reshape(-1)
        if len(G) != len(h):
            raise ValueError(f"sources: {type(s).__name__} gave {len(G)} rows G and {len(h)} right sides h")
        parts.append((G, h))
    if not parts:
        return None
    if len(parts) == 1:
        return Constraint(parts[0][0], parts[0][1], "extra")
    return Constraint(np.vstack([G for G, _ in parts]), np.concatenate([h for _, h in parts]), "extra")


def stacked(first, extra: Constraint | None):
    """``first`` (a filter's barrier rows: anything with G, h) with the ``extra`` rows below it
    (``first`` itself when there are none: the barrier rows' own arrays, no copy)."""
    if extra is None:
        return first
    return Constraint(np.vstack([first.G, extra.G]), np.concatenate([first.h, extra.h]), "stacked")


def intersected_bounds(lower: np.ndarray, upper: np.ndarray, sources: Sequence[BoundSource], step):
    """``(lower, upper)`` intersected with the bounds of ``sources`` (the arrays themselves when
    no source adds bounds)."""
    for s in sources:
        b = s.compute_qp_bounds(step)
        if b is None:
            continue
        lower, upper = np.maximum(lower, b.lower), np.minimum(upper, b.upper)
    return lower, upper
