"""CBF-QP safety filter on the planar base velocity command (v_x, v_y, omega).

    minimise   1/2 (u - u_nom)^T W (u - u_nom)
    subject to barrier rows (one per protected primitive vertex vs obstacle in range),
               -v_max <= u <= v_max,   |u - u_prev| <= a_max dt   (when u_prev is given)

u = (v_x, v_y, omega) in the base frame [m/s, m/s, rad/s], held constant over the control
period dt [s]. The base moves by the SE(2) exponential of (v, omega) dt; a base-frame point p
moves by ``dt (v + omega z x p)`` plus a remainder bounded by

    E(p) = |p_xy| phi(theta) + |v|_max dt phi(theta) / theta,   phi(t) = e^t - 1 - t,
    theta = omega_max dt,

(from the series of e^{i theta} and (e^{i theta} - 1)/(i theta)), which the rows carry, so the
discrete barrier condition holds for the exact motion, not only to first order.

Priorities when rows conflict: barrier rows > acceleration limits > nothing else; if the rows
cannot be met even with the full velocity box (penetrating, boxed in), the filter returns the
safest command: the one that minimises a uniform slack t on every row (moving along the
barrier gradients, away from the obstacles), and among those the slowest (brake), with
``feasible=False``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial

import numpy as np

from .barriers import barrier_rows, base_velocity_map, discrete_gamma, lag_margin
from . import cloud_kernel, row_kernel
from .distances import CLOUD, PairDistances, compute_distances
from .geometry import ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles
from .qp import solve_qp
from .result import FilterResult


@dataclass(frozen=True)
class BaseFilterConfig:
    """Parameters of :class:`BaseVelocityFilter` (SI units)."""

    dt: float = 0.02  # control period [s]
    alpha: float = 5.0  # barrier decay rate [1/s]: gamma = 1 - exp(-alpha dt)
    d_min: float = 0.05  # clearance to keep [m]
    detection_range: float = 0.5  # pairs farther than this are ignored [m]
    v_max: tuple[float, float, float] = (1.0, 0.5, 1.0)  # |v_x|, |v_y| [m/s], |omega| [rad/s]
    a_max: tuple[float, float, float] | None = (2.0, 2.0, 4.0)  # [m/s^2, m/s^2, rad/s^2]
    weights: tuple[float, float, float] = (1.0, 1.0, 0.3)  # W diagonal: a turn costs less
    # Velocity tracking lag of the controller underneath [s] (first-order time constant); 0 for
    # exact kinematics. 0.15 to 0.4 s for a legged WBC (see barriers.lag_margin).
    tracking_lag: float = 0.0
    # point-cloud reduction (rigorous, see distances): one row set per (primitive, cell of this
    # side [m]) cluster; None keeps every point in the relevance band. 0.1 m cut the rows 3x on
    # the Digit benchmark (a wall 10 cm away) and the filter time by a third
    cluster_size: float | None = 0.1
    max_points_per_geometry: int | None = None  # cap on clusters per primitive (merges the rest)
    solver: str = "daqp"

    @property
    def gamma(self) -> float:
        return discrete_gamma(self.alpha, self.dt)


def _phi(t: float) -> float:
    return float(np.expm1(t) - t)


def _se2_phi(theta: float) -> tuple[float, float]:
    """(phi(theta), phi(theta) / theta) of the SE(2) remainder for a turn of theta [rad]."""
    phi = _phi(theta)
    return phi, (phi / theta if theta > 0 else 0.0)


def _se2_remainder(rxy, speed: float, dt: float, phi: float, phi_lin: float):
    """E [m] = |p_xy| phi(theta) + |v| dt phi(theta) / theta (see the module docstring)."""
    return rxy * phi + speed * dt * phi_lin


def _as_obstacle_lists(obstacles):
    if obstacles is None:
        return None, None
    if isinstance(obstacles, PrimitiveObstacles):
        return obstacles, None
    if isinstance(obstacles, PointCloudObstacles):
        return None, obstacles
    prims, clouds = [], []
    items = obstacles if isinstance(obstacles, (list, tuple)) else [obstacles]
    for o in items:
        if isinstance(o, PrimitiveObstacles):
            prims.append(o)
        elif isinstance(o, PointCloudObstacles):
            clouds.append(o)
        else:
            raise ValueError(
                f"obstacles: expected PrimitiveObstacles / PointCloudObstacles, got {type(o).__name__}"
            )
    if len(prims) > 1 or len(clouds) > 1:
        raise ValueError("obstacles: pass at most one PrimitiveObstacles and one PointCloudObstacles")
    return (prims[0] if prims else None), (clouds[0] if clouds else None)


def _vector(value, name: str, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


class BaseVelocityFilter:
    """Minimal change to a planar base command that keeps every protected primitive clear.

    Args:
        geometry: the protected primitives (held boxes included).
        config: :class:`BaseFilterConfig`.
    """

    def __init__(self, geometry: ProtectedGeometry, config: BaseFilterConfig | None = None) -> None:
        self.geometry = geometry
        self.config = config or BaseFilterConfig()
        cloud_kernel.warm_up()  # the kernels compile (or load) here, not in the first control step
        row_kernel.warm_up()

    # ------------------------------------------------------------------ pieces
    def _motion_bounds(self):
        """(phi, phi / theta, |v|_max, omega_max) of the SE(2) remainder bound E."""
        c = self.config
        cache = getattr(self, "_motion_cache", None)
        if cache is not None and cache[0] is c:
            return cache[1]
        out = self._motion_bounds_of(c)
        self._motion_cache = (c, out)
        return out

    @staticmethod
    def _motion_bounds_of(c):
        vmax = np.asarray(c.v_max, float)
        phi, phi_lin = _se2_phi(vmax[2] * c.dt)
        return phi, phi_lin, float(np.hypot(vmax[0], vmax[1])), float(vmax[2])

    def _box_constants(self):
        """(-v_max, v_max, a_max dt or None, W) for the current config (cached; read-only)."""
        c = self.config
        cache = getattr(self, "_box_cache", None)
        if cache is None or cache[0] is not c:
            vmax = np.asarray(c.v_max, float)
            step = None if c.a_max is None else np.asarray(c.a_max, float) * c.dt
            cache = self._box_cache = (c, (-vmax, vmax.copy(), step, np.diag(np.asarray(c.weights, float))))
        return cache[1]

    def _second_order(self, p: np.ndarray) -> np.ndarray:
        """E(p) [m]: remainder of the linear point displacement over one step."""
        phi, phi_lin, v_b, _ = self._motion_bounds()
        return _se2_remainder(np.hypot(p[..., 0], p[..., 1]), v_b, self.config.dt, phi, phi_lin)

    def _max_displacement(self, p: np.ndarray) -> np.ndarray:
        """Bound [m] on |linear displacement| + E of a point over one step, for any command."""
        _, _, v_b, w_max = self._motion_bounds()
        return self.config.dt * (v_b + w_max * np.hypot(p[..., 0], p[..., 1])) + self._second_order(p)

    def _vertex_bounds(self):
        """(E, max displacement, relevance band) per core vertex / primitive at the geometry's
        current vertices, computed once per geometry update (the same formulas as
        :meth:`_second_order` and :meth:`_max_displacement`)."""
        c = self.config
        V = self.geometry.vertices
        cache = getattr(self, "_vertex_cache", None)
        if cache is not None and cache[0] is V and cache[1] is c:
            return cache[2]
        phi, phi_lin, v_b, w_max = self._motion_bounds()
        rxy = np.hypot(V[..., 0], V[..., 1])  # (G, 8)
        E = _se2_remainder(rxy, v_b, c.dt, phi, phi_lin)
        smax = c.dt * (v_b + w_max * rxy) + E
        reach = smax + E
        if c.tracking_lag > 0.0:  # lag margins differ between points by at most this
            reach = reach + c.tracking_lag * (v_b + w_max * rxy)
        reach = np.where(self.geometry.vertex_mask, reach, 0.0)
        out = (E, smax, reach.max(axis=1) + 1e-6)
        self._vertex_cache = (V, c, out)
        return out

    def relevance_band(self) -> np.ndarray:
        """Per primitive [m]: cloud points farther than this beyond its nearest point can
        never bind a row (see barriers: the row's right side then exceeds any displacement)."""
        return self._vertex_bounds()[2]

    def distances(self, q: np.ndarray, obstacles) -> tuple[PairDistances, PrimitiveObstacles | None, PointCloudObstacles | None]:
        prims, cloud = _as_obstacle_lists(obstacles)
        self.geometry.update(q, jacobians=False)
        c = self.config
        band = self.relevance_band() if cloud is not None else None
        pairs = compute_distances(
            self.geometry, prims, cloud, c.detection_range, c.cluster_size, c.max_points_per_geometry,
            band=band,
        )
        return pairs, prims, cloud

    def rows(self, pairs: PairDistances, current_velocity: np.ndarray):
        """Barrier rows ``G u <= h`` for the pairs (see module docstring)."""
        c = self.config
        point_map = base_velocity_map(c.dt)
        margin = 0.0
        if c.tracking_lag > 0.0 and len(pairs):
            A = point_map(pairs.geometry, pairs.core_point)
            vel = np.einsum("pij,j->pi", A, current_velocity) / c.dt
            margin = lag_margin(-np.einsum("pi,pi->p", pairs.normal, vel), c.tracking_lag)
        E, smax, _ = self._vertex_bounds()
        return barrier_rows(self.geometry, pairs, point_map, c.gamma, c.d_min, margin, E, smax)

    # ------------------------------------------------------------------ main
    def filter(
        self,
        q: np.ndarray,
        nominal,
        obstacles=None,
        previous_command=None,
        current_velocity=None,
    ) -> FilterResult:
        """Filter one base command.

        Args:
            q: configuration of the geometry's model (nq,).
            nominal: (v_x, v_y, omega) command to filter [m/s, m/s, rad/s].
            obstacles: PrimitiveObstacles, PointCloudObstacles, or a list of one of each, in
                the base frame.
            previous_command: last filtered command, for the acceleration limits.
            current_velocity: executed base velocity (for the lag margin; default previous).
        """
        t0 = time.perf_counter()
        c = self.config
        u_nom = _vector(nominal, "nominal", 3)
        u_prev = None if previous_command is None else _vector(previous_command, "previous_command", 3)
        v_cur = u_prev if current_velocity is None else _vector(current_velocity, "current_velocity", 3)
        if v_cur is None:
            v_cur = np.zeros(3)
        pairs, prims, cloud = self.distances(q, obstacles)
        t_dist = time.perf_counter()
        rows = self.rows(pairs, v_cur)

        lb, ub, step, W = self._box_constants()
        if u_prev is not None and step is not None:
            lb_a, ub_a = np.maximum(lb, u_prev - step), np.minimum(ub, u_prev + step)
            # a previous command outside the box: accelerate back toward the box
            lb_a, ub_a = np.minimum(lb_a, ub), np.maximum(ub_a, lb)
            lb_a, ub_a = np.minimum(lb_a, ub_a), np.maximum(lb_a, ub_a)
        else:
            lb_a, ub_a = lb, ub
        qp_ms = 0.0
        feasible, slack = True, 0.0
        u_clip = np.clip(u_nom, lb_a, ub_a)
        if self._passes(rows, u_clip):
            u = u_clip  # minimal intervention: nothing binds, the nominal passes (clipped)
        else:
            sol = solve_qp(W, -W @ u_nom, rows.G, rows.h, lb_a, ub_a, c.solver)
            qp_ms += sol.solve_ms
            if not sol.success and (lb_a is not lb):
                sol = solve_qp(W, -W @ u_nom, rows.G, rows.h, lb, ub, c.solver)
                qp_ms += sol.solve_ms
            if sol.success:
                u = sol.x
            else:
                feasible = False
                u, slack, ms = self._safest(rows, W, lb, ub)
                qp_ms += ms
        u = np.where(np.isfinite(u), u, 0.0)
        return FilterResult(
            command=u,
            feasible=feasible,
            name_active_pairs=partial(_active_pairs, tuple(self.geometry.names), pairs, rows, u.copy(), prims, cloud, slack),
            min_barrier=float(pairs.distance.min() - c.d_min) if len(pairs) else float("inf"),
            slack=float(slack),
            n_ignored_points=pairs.n_ignored_points,
            distance_ms=(t_dist - t0) * 1e3,
            qp_ms=qp_ms,
            total_ms=(time.perf_counter() - t0) * 1e3,
            n_rows=len(rows.h),
            rows=rows,
        )

    def _passes(self, rows, u: np.ndarray) -> bool:
        """Whether the command u meets every row with the remainder bound of u itself.

        The rows carry E for the whole velocity box (the QP may pick any command in it); for one
        given u the remainder of the exact motion is at most ``E_u(p) = |p_xy| phi(theta_u) +
        |v_u| dt phi(theta_u) / theta_u``, theta_u = |omega_u| dt, which is 0 for a pure
        translation and for u = 0: standing still, or moving straight, is not refused for a
        rotation it does not make. Dropped rows stay unbinding (E_u <= E)."""
        if rows.inactive:
            return True
        Gu = rows.G @ u
        if (Gu <= rows.h).all():
            return True
        c = self.config
        phi, phi_lin = _se2_phi(abs(float(u[2])) * c.dt)
        E_u = _se2_remainder(np.hypot(rows.point[:, 0], rows.point[:, 1]), float(np.hypot(u[0], u[1])), c.dt, phi, phi_lin)
        E, _, _ = self._vertex_bounds()
        return bool((Gu <= rows.h + E.reshape(-1).take(rows.vertex) - E_u).all())

    def _safest(self, rows, W, lb, ub):
        """min 1/2 eps u^T W u + 1/2 rho t^2 s.t. G u - t <= h, lb <= u <= ub, t >= 0."""
        return safest_command(rows, W, lb, ub, self.config.solver)


def safest_command(rows, W, lb, ub, solver="daqp"):
    """Uniformly relaxed rows: the smallest slack t, then the smallest weighted command.

    Returns (x, t, qp_ms); x is zero (full brake / no motion) if even this QP fails.
    """
    n = W.shape[0]
    eps, rho = 1e-4, 1e4  # slack first: t is in metres, the command term only breaks ties
    H = np.zeros((n + 1, n + 1))
    H[:n, :n] = eps * W
    H[n, n] = rho
    A = np.hstack([rows.G, -np.ones((len(rows.h), 1))])
    lbx = np.append(lb, 0.0)
    ubx = np.append(ub, 1e3)
    sol = solve_qp(H, np.zeros(n + 1), A, rows.h, lbx, ubx, solver)
    if not sol.success:
        return np.zeros(n), float(np.max(-rows.h, initial=0.0)), sol.solve_ms
    return sol.x[:n], float(sol.x[n]), sol.solve_ms


def _active_pairs(names, pairs, rows, x, prims, cloud, slack, tol=1e-7):
    """(primitive name, obstacle name) of the rows binding at x (names: the primitives' names
    when the step was filtered)."""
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
        key = (names[g], f"{cloud.name}[{k}]" if o == CLOUD else prims.names[o])
        if key not in seen:
            seen.add(key)
            out.append(key)
    return out
