"""Discrete-time control-barrier rows, linear in the filter's decision variable.

Barrier of a pair (robot primitive i, obstacle j): ``h = d - d_min - m`` with d the signed
distance [m], d_min the required clearance and m an extra margin (tracking lag, see
:func:`lag_margin`). Over one control period the filter enforces the discrete condition

    h_next >= (1 - gamma) h,        gamma = 1 - exp(-alpha dt) in (0, 1],

the exact discretisation of ``dh/dt >= -alpha h``; from ``h >= 0`` it keeps ``h >= 0``
forever (forward invariance) and lets h decay at most geometrically, which is what brakes a
part smoothly as it nears the margin.

Rows from a supporting plane (rigorous, not only first order). Write the primitive as
``core (+) ball(r)`` with core vertices v_k (see :mod:`recal.safety.geometry`), n the unit
normal from the obstacle to the robot, c the core witness. For *any* unit n the signed
distance after a rigid motion T of the primitive is bounded below by the support planes:

    d_next >= min_k n^T (T v_k - c) + d = d + min_k (sigma_k + n^T (T v_k - v_k)),
    sigma_k = n^T (v_k - c) >= 0.

With the point displacement ``T v - v = A(v) x + e``, linear in the decision x up to a
second-order remainder ``|e| <= E``, the condition holds if, for every vertex k,

    n^T A(v_k) x >= -gamma h - sigma_k + E          (one row per vertex)

so a flat face or a capsule lying along a wall is handled (its far vertices get rows), and a
row whose right side is at least ``max_displacement`` can never bind and is dropped.

A point cloud is one obstacle per primitive: its barrier is ``H = min_x h_x``, the minimum
over the points. The condition ``H_next >= (1 - gamma) H`` holds if *every* point x keeps
``h_next(x) >= (1 - gamma) H`` (not ``(1 - gamma) h_x``: a point farther than the nearest one
may close in faster, down to the level the nearest one may reach). So each cloud row reads

    n^T A(v_k) x >= -(sigma_k + h_x - tau - (1 - gamma) H) + E

with tau the pair's cluster offset (see :mod:`recal.safety.distances`: the row then covers
every point of its cluster). For a single obstacle (H = h_x, tau = 0) this is the row above.
Only points with ``h_x - (1 - gamma) H < max_displacement`` give rows, which is why a filter
can ask :func:`recal.safety.distances.compute_distances` for a thin ``band`` of points. For a
unique witness on a vertex (sigma = 0) the row is the usual first-order CBF row
``grad_x h . x >= -gamma h``; :func:`barrier_gradient` gives that gradient.

Decision variables and A(v):

* base velocity, x = (v_x, v_y, omega) in [m/s, m/s, rad/s]: a base-frame point moves by
  ``dt (v + omega z x p)`` over the period (obstacles, fixed in the world, move by minus the
  base motion in the base frame: only the relative motion matters), so
  ``A(p) = dt [[1, 0, -p_y], [0, 1, p_x], [0, 0, 0]]`` (the rows carry dt);
* joint and height displacements, x = (dq, dz) in [rad, m]: ``A(p) = [J_p, z]`` with J_p the
  point Jacobian. x is already a displacement, so there is *no* 1/dt (the mistake in mink
  1.3.0's collision limit, which bounds a displacement by a velocity-sized term).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from .distances import PairDistances
from .geometry import ProtectedGeometry


def discrete_gamma(alpha: float, dt: float) -> float:
    """gamma = 1 - exp(-alpha dt): per-step decay allowed by ``dh/dt >= -alpha h``."""
    return float(1.0 - np.exp(-alpha * dt))


def lag_margin(approach_speed: np.ndarray, tau: float) -> np.ndarray:
    """Extra clearance [m] for a controller that tracks velocity with a first-order lag tau [s].

    If the executed velocity v_e lags the command, ``dv_e/dt = (v_c - v_e) / tau``, then after
    the command drops to a safe value v_c the part still travels ``tau (v_e - v_c)`` further
    than the command implies (the integral of the exponentially decaying error). Reserving
    ``tau * max(0, approach speed)`` along each pair's normal covers the worst case v_c = 0
    (full stop). Acceleration limits of the controller only slow the convergence further; add
    ``v^2 / (2 a_max)`` by choosing tau >= v_max / (2 a_max) if they dominate.
    """
    return tau * np.maximum(approach_speed, 0.0)


class BarrierRows(NamedTuple):
    """Linear inequalities ``G x <= h`` with the pair each row comes from."""

    G: np.ndarray  # (m, nx)
    h: np.ndarray  # (m,)
    pair: np.ndarray  # (m,) index into PairDistances
    point: np.ndarray  # (m, 3) the vertex of the row, base frame

    @property
    def inactive(self) -> bool:
        return len(self.h) == 0


PointMap = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(geometry index (m,), points (m, 3)) -> displacement Jacobian A (m, 3, nx)."""


def base_velocity_map(dt: float) -> PointMap:
    """A(p) for x = (v_x, v_y, omega): displacement ``dt (v + omega z x p)``."""

    def point_map(_g: np.ndarray, p: np.ndarray) -> np.ndarray:
        A = np.zeros((len(p), 3, 3))
        A[:, 0, 0] = dt
        A[:, 1, 1] = dt
        A[:, 0, 2] = -dt * p[:, 1]
        A[:, 1, 2] = dt * p[:, 0]
        return A

    return point_map


def barrier_gradient(pairs: PairDistances, point_map: PointMap) -> np.ndarray:
    """First-order gradient of each pair's distance w.r.t. x: ``n^T A(c)`` (P, nx).

    c is the core witness; for a rigid motion this equals ``n^T A(p)`` at the surface witness
    p = c - r n since the two differ by a vector along n.
    """
    A = point_map(pairs.geometry, pairs.core_point)
    return np.einsum("pi,pij->pj", pairs.normal, A)


def barrier_rows(
    geometry: ProtectedGeometry,
    pairs: PairDistances,
    point_map: PointMap | None,
    gamma: float,
    d_min: float,
    margin: np.ndarray | float = 0.0,
    second_order: Callable[[np.ndarray], np.ndarray] | None = None,
    max_displacement: Callable[[np.ndarray], np.ndarray] | np.ndarray | float = np.inf,
    *,
    vertex_maps: np.ndarray | None = None,
) -> BarrierRows:
    """Vertex rows ``-n^T A(v_k) x <= sigma_k + h - tau - (1 - gamma) H - E`` (see module doc).

    Args:
        geometry: updated protected geometry (vertices at the current configuration).
        pairs: distances with witnesses, normals and cluster offsets.
        point_map: displacement Jacobian of a base-frame point w.r.t. x.
        gamma: discrete decay in (0, 1].
        d_min: clearance [m]; margin: extra margin per pair [m] (scalar or (P,)).
        second_order: bound E(points) [m] on the displacement remainder of the linear map.
        max_displacement: bound on |displacement| of a point over the step [m] (scalar,
            callable of points, or (G, 8) per core vertex), used only to drop rows that can
            never bind.
        vertex_maps: optional precomputed A of every core vertex (G, 8, 3, nx), used instead
            of ``point_map``.
    """
    if vertex_maps is not None:
        nx = vertex_maps.shape[3]
    else:
        nx = point_map(np.zeros(1, dtype=np.int64), np.zeros((1, 3))).shape[2]
    if len(pairs) == 0:
        return BarrierRows(np.zeros((0, nx)), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
    g = pairs.geometry
    V = geometry.vertices[g]  # (P, 8, 3)
    valid = geometry.vertex_mask[g]
    n = pairs.normal
    sigma = ((V - pairs.core_point[:, None, :]) @ n[:, :, None])[:, :, 0]
    sigma = np.maximum(sigma, 0.0)  # >= 0 in exact arithmetic
    h = pairs.distance - d_min - np.broadcast_to(margin, pairs.distance.shape)
    level = reference_barrier(pairs, h)
    rhs = (h - pairs.offsets - (1.0 - gamma) * level)[:, None] + sigma  # (P, 8), before E
    pi, ki = np.nonzero(valid)
    pts = V[pi, ki]
    rhs = rhs[pi, ki]
    if second_order is not None:
        rhs = rhs - second_order(pts)
    if callable(max_displacement):
        smax = max_displacement(pts)
    elif np.ndim(max_displacement) == 2:
        smax = max_displacement[g[pi], ki]
    else:
        smax = max_displacement
    keep = rhs < smax  # otherwise -n^T A x <= |A x| <= smax <= rhs always
    pi, ki, pts, rhs = pi[keep], ki[keep], pts[keep], rhs[keep]
    A = vertex_maps[g[pi], ki] if vertex_maps is not None else point_map(g[pi], pts)
    G = -(n[pi][:, None, :] @ A)[:, 0, :]
    return BarrierRows(G, rhs, pi, pts)


def reference_barrier(pairs: PairDistances, h: np.ndarray) -> np.ndarray:
    """H per pair: the minimum of ``h`` over the pairs of the same (primitive, obstacle), the
    cloud counting as one obstacle; for a primitive obstacle simply its own h."""
    if len(h) == 0:
        return h
    width = int(pairs.obstacle.max()) + 2
    key = pairs.geometry * width + (pairs.obstacle + 1)
    if not np.any(pairs.obstacle == -1):
        return h
    low = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(low, key, h)
    return np.where(pairs.obstacle == -1, low[key], h)


def barrier_values(pairs: PairDistances, d_min: float) -> np.ndarray:
    """h = d - d_min per pair [m]."""
    return pairs.distance - d_min
