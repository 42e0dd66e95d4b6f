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

from .distances import CLOUD, PairDistances
from .geometry import MAX_VERTICES, ProtectedGeometry
from .row_kernel import barrier_levels, vertex_rows

_BASE_MAP = np.zeros((0, MAX_VERTICES, 3, 3))  # vertex_rows: the base velocity map


def discrete_gamma(alpha: float, dt: float) -> float:
    """gamma = 1 - exp(-alpha dt): per-step decay allowed by ``dh/dt >= -alpha h``."""
    return float(1.0 - np.exp(-alpha * dt))


def lag_margin(approach_speed: np.ndarray, tau: float, accel: float | None = None) -> np.ndarray:
    """Extra clearance [m] for a controller that tracks velocity with a first-order lag tau [s],
    and with ``accel``, at most that deceleration [m/s^2].

    If the executed velocity v_e lags the command, ``dv_e/dt = (v_c - v_e) / tau``, then after
    the command drops to a safe value v_c the part still travels ``tau (v_e - v_c)`` further
    than the command implies (the integral of the exponentially decaying error). Reserving
    ``tau * max(0, s)`` along each pair's normal (s the approach speed) covers the worst case
    v_c = 0 (full stop). A controller that also limits its deceleration to a (``dv_e/dt =
    clip((v_c - v_e) / tau, -a, a)``) brakes at a down to the knee speed ``a tau`` and
    exponentially below it, so from s > a tau it travels ``(s^2 - (a tau)^2) / (2 a) + a tau^2``
    (0.53 m from 1.2 m/s with tau = 0.25 s and a = 1.5 m/s^2, against tau s = 0.30 m).
    """
    s = np.maximum(approach_speed, 0.0)
    if accel is None:
        return tau * s
    knee = accel * tau
    return np.where(s <= knee, tau * s, (s * s - knee * knee) / (2.0 * accel) + accel * tau * tau)


class BarrierRows(NamedTuple):
    """Linear inequalities ``G x <= h`` with the pair each row comes from."""

    G: np.ndarray  # (m, nx)
    h: np.ndarray  # (m,)
    pair: np.ndarray  # (m,) index into PairDistances
    point: np.ndarray  # (m, 3) the vertex of the row, base frame
    vertex: np.ndarray | None = None  # (m,) flat core-vertex id (primitive * 8 + vertex slot)

    @property
    def inactive(self) -> bool:
        return len(self.h) == 0


PointMap = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(geometry index (m,), points (m, 3)) -> displacement Jacobian A (m, 3, nx)."""


def base_velocity_map(dt: float) -> PointMap:
    """A(p) for x = (v_x, v_y, omega): displacement ``dt (v + omega z x p)``.

    The returned map also has ``rows(g, p, n)``: the rows ``-n^T A(p)`` (m, 3) directly,
    ``nx`` (3) and ``dt``, which :func:`barrier_rows` uses to skip building A.
    """

    def point_map(_g: np.ndarray, p: np.ndarray) -> np.ndarray:
        A = np.zeros((len(p), 3, 3))
        A[:, 0, 0] = dt
        A[:, 1, 1] = dt
        A[:, 0, 2] = -dt * p[:, 1]
        A[:, 1, 2] = dt * p[:, 0]
        return A

    def rows(_g: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        G = np.empty((len(p), 3))
        np.multiply(n[:, :2], -dt, out=G[:, :2])
        # -dt (n_y p_x - n_x p_y)
        G[:, 2] = dt * (n[:, 0] * p[:, 1] - n[:, 1] * p[:, 0])
        return G

    point_map.rows = rows
    point_map.nx = 3
    point_map.dt = dt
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
        second_order: bound E(points) [m] on the displacement remainder of the linear map
            (callable of points, or (G, 8) per core vertex).
        max_displacement: bound on |displacement| of a point over the step [m] (scalar,
            callable of points, or (G, 8) per core vertex), used only to drop rows that can
            never bind.
        vertex_maps: optional precomputed A of every core vertex (G, 8, 3, nx), used instead
            of ``point_map``.
    """
    if vertex_maps is not None:
        nx = vertex_maps.shape[3]
    elif getattr(point_map, "nx", None) is not None:
        nx = point_map.nx
    else:
        nx = point_map(np.zeros(1, dtype=np.int64), np.zeros((1, 3))).shape[2]
    if len(pairs) == 0:
        return BarrierRows(np.zeros((0, nx)), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3)),
                           np.zeros(0, dtype=np.int64))
    compiled = vertex_maps is not None or getattr(point_map, "dt", None) is not None
    per_vertex = (geometry.size, MAX_VERTICES)
    if compiled and not callable(second_order) and not callable(max_displacement):
        # the same rows from one compiled pass (row_kernel.vertex_rows)
        maps = _BASE_MAP if vertex_maps is None else vertex_maps
        E = _zero_remainder(per_vertex) if second_order is None else second_order
        c = np.ascontiguousarray
        return BarrierRows(*vertex_rows(
            c(geometry.vertices), c(geometry.vertex_mask), c(pairs.geometry), c(pairs.obstacle), c(pairs.distance),
            c(pairs.normal), c(pairs.core_point), _NO_OFFSET if pairs.offset is None else c(pairs.offset),
            _per_pair(margin, len(pairs)), float(d_min), float(gamma),
            _filled(E, per_vertex), _filled(max_displacement, per_vertex), maps,
            float(getattr(point_map, "dt", 0.0) or 0.0)))
    g = pairs.geometry
    n = pairs.normal
    # one candidate row per (pair, vertex slot), (P, 8); the padded slots are masked out below
    Vg = geometry.vertices.take(g, axis=0)  # (P, 8, 3)
    rhs = np.einsum("pki,pi->pk", Vg, n)
    rhs -= np.einsum("pi,pi->p", pairs.core_point, n)[:, None]
    np.maximum(rhs, 0.0, out=rhs)  # sigma = n^T (v - c) >= 0 in exact arithmetic
    h = pairs.distance - d_min
    if np.ndim(margin) or margin != 0.0:
        h = h - margin
    level = reference_barrier(pairs, h)
    base = h - (1.0 - gamma) * level
    if pairs.offset is not None:
        base -= pairs.offset
    rhs += base[:, None]
    if second_order is not None:
        if callable(second_order):
            rhs -= np.reshape(second_order(Vg.reshape(-1, 3)), rhs.shape)
        else:  # per core vertex (G, 8)
            rhs -= np.asarray(second_order).take(g, axis=0)
    real = geometry.vertex_mask.take(g, axis=0)
    # a row whose right side is at least smax can never bind: -n^T A x <= |A x| <= smax <= rhs
    if callable(max_displacement):
        real &= rhs < np.reshape(max_displacement(Vg.reshape(-1, 3)), rhs.shape)
    elif np.ndim(max_displacement) == 2:
        real &= rhs < np.asarray(max_displacement).take(g, axis=0)
    else:
        real &= rhs < max_displacement
    flat = real.ravel().nonzero()[0]
    pi = flat >> 3  # MAX_VERTICES = 8 slots per pair
    vflat = g.take(pi)
    vflat <<= 3
    vflat += flat & 7
    pts = Vg.reshape(-1, 3).take(flat, axis=0)
    n_q = n.take(pi, axis=0)
    rhs = rhs.ravel().take(flat)
    if vertex_maps is not None:
        A = (vertex_maps.reshape(-1, 3, nx)).take(vflat, axis=0)
        G = -np.einsum("qi,qij->qj", n_q, A)
    elif getattr(point_map, "rows", None) is not None:
        G = point_map.rows(g.take(pi), pts, n_q)
    else:
        A = point_map(g.take(pi), pts)
        G = -np.einsum("qi,qij->qj", n_q, A)
    return BarrierRows(G, rhs, pi, pts, vflat)


_ZERO_REMAINDERS: dict[tuple, np.ndarray] = {}


def _zero_remainder(shape: tuple) -> np.ndarray:
    """A zero remainder bound per core vertex of ``shape``, shared (cached: the kernel wants an
    array, and a fresh broadcast costs more than the rows; writable only because numba compiles
    read-only arrays apart: never written)."""
    out = _ZERO_REMAINDERS.get(shape)
    if out is None:
        out = _ZERO_REMAINDERS[shape] = np.zeros(shape)
    return out


_NO_OFFSET = np.zeros(1)  # vertex_rows: one offset 0 for every pair


def _per_pair(x, n: int) -> np.ndarray:
    """A per-pair value for :func:`vertex_rows`: (n,) C-contiguous, or a scalar as (1,)."""
    if np.ndim(x) == 0:
        return np.array([float(x)])
    return _filled(x, (n,))


def _filled(x, shape) -> np.ndarray:
    """``x`` (scalar or array) as a C-contiguous float64 array of ``shape`` (one kernel
    specialisation for every caller)."""
    a = np.asarray(x, dtype=float)
    if a.shape == shape and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(np.broadcast_to(a, shape))


def reference_barrier(pairs: PairDistances, h: np.ndarray) -> np.ndarray:
    """H per pair: the minimum of ``h`` over the pairs of the same (primitive, obstacle), the
    cloud counting as one obstacle; for a primitive obstacle simply its own h."""
    if len(h) == 0:
        return h
    g = np.ascontiguousarray(pairs.geometry)
    return barrier_levels(g, np.ascontiguousarray(pairs.obstacle), np.ascontiguousarray(h, dtype=float),
                          int(g.max()) + 1)


def barrier_values(pairs: PairDistances, d_min: float) -> np.ndarray:
    """h = d - d_min per pair [m]."""
    return pairs.distance - d_min


def binding_pairs(names, pairs: PairDistances, rows: BarrierRows, x: np.ndarray, primitives, cloud, slack: float,
                  tol: float = 1e-7) -> list[tuple[str, str]]:
    """(primitive name, obstacle name) of the rows binding at x, each pair once, in row order.

    A row binds when ``G x >= h + slack - tol (1 + |h|)``. ``names`` are the primitives' names
    when the step was filtered (a held box may be detached since); a cloud point is named
    ``<cloud name>[<point index>]``. Both filters report their ``active_pairs`` with it.
    """
    if rows.inactive:
        return []
    h = rows.h
    active = rows.G @ x >= h + slack - tol * (1.0 + np.abs(h))  # the binding rows
    binding = sorted(set(rows.pair[active].tolist()))  # pair indices (a handful: a set beats np.unique)
    out, seen = [], set()
    if not binding:
        return out
    for g, o, k in zip(pairs.geometry.take(binding).tolist(), pairs.obstacle.take(binding).tolist(),
                       pairs.point_index.take(binding).tolist()):
        key = (names[g], f"{cloud.name}[{k}]" if o == CLOUD else primitives.names[o])
        if key not in seen:
            seen.add(key)
            out.append(key)
    return out
