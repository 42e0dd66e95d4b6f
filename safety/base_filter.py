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

The QP is assembled from row and bound sources (:mod:`recal.safety.rows`): the barrier rows
(:class:`BaseBarrierRows`), the velocity box (:class:`VelocityBox`), the acceleration limits
(:class:`AccelerationLimit`, the first to give way) and any ``sources`` the user adds.

Parts that move relative to the base within the period (a walking gait's legs: the swing foot
runs ahead of the pelvis) are covered by a :class:`RelativeMotion` bound: per primitive the most
any of its points moves beyond the base's own motion, horizontally D_h and vertically D_v [m],
given the executed base velocity. A pair with normal n then moves by at most
``|n_xy| D_h + |n_z| D_v`` more toward the obstacle, which its rows subtract in full (as E).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from functools import partial
from typing import NamedTuple, Protocol

import numpy as np

from .barriers import BarrierRows, barrier_rows, base_velocity_map, binding_pairs, discrete_gamma, lag_margin
from . import cloud_kernel, row_kernel
from .distances import PairDistances, compute_distances
from .geometry import ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles, split_obstacles
from .qp import safest_command, solve_qp
from .result import FilterResult
from .rows import Bounds, collected_rows, intersected_bounds, split_sources, stacked
from .validation import checked_vector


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
    # The controller's deceleration limit [m/s^2] (None: none): with tracking_lag, the lag
    # margin is the stopping distance of a lag with that limit (barriers.lag_margin)
    tracking_accel: float | None = None
    # point-cloud reduction (rigorous, see distances): one row set per (primitive, cell of this
    # side [m]) cluster; None keeps every point in the relevance band. 0.1 m cut the rows 3x on
    # the Digit benchmark (a wall 10 cm away) and the filter time by a third
    cluster_size: float | None = 0.1
    max_points_per_geometry: int | None = None  # cap on clusters per primitive (merges the rest)
    solver: str = "daqp"
    # Where no command meets every row, the safest command turns at most this much [rad/s]
    # faster than the base turns now (None: any turn in the velocity box). A lagging WBC keeps
    # turning, and a turn swings the body's far corners, which the first-order rows underrate:
    # wedged in an opening, the unlimited safest command turned at the full rate and the lag
    # carried a corner 2 cm inside d_min (docs/experiments.md)
    safest_turn: float | None = None

    @property
    def gamma(self) -> float:
        return discrete_gamma(self.alpha, self.dt)


class BaseStep(NamedTuple):
    """What the base filter's row and bound sources read at one step (base frame, SI)."""

    q: np.ndarray  # configuration of the geometry's model (nq,); the geometry is updated at it
    pairs: PairDistances  # the pairs in range this step
    previous_command: np.ndarray | None  # last filtered (v_x, v_y, omega), None on the first step
    current_velocity: np.ndarray  # executed base velocity (3,) (the lag margin's)


class RelativeMotion(Protocol):
    """Primitives that move relative to the base within one control period, beyond the base's
    own rigid motion (the legs of a walking gait)."""

    def displacement(self, current_velocity: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(horizontal, vertical) [m] per primitive (G,): the most any point of it moves relative
        to the base over the next period of ``dt`` [s] when the executed base velocity is
        ``current_velocity`` (v_x, v_y, omega); zeros for the primitives that do not move."""
        ...


def _phi(t: float) -> float:
    return float(np.expm1(t) - t)


def _se2_phi(theta: float) -> tuple[float, float]:
    """(phi(theta), phi(theta) / theta) of the SE(2) remainder for a turn of theta [rad]."""
    phi = _phi(theta)
    return phi, (phi / theta if theta > 0 else 0.0)


def _se2_remainder(rxy, speed: float, dt: float, phi: float, phi_lin: float):
    """E [m] = |p_xy| phi(theta) + |v| dt phi(theta) / theta (see the module docstring)."""
    return rxy * phi + speed * dt * phi_lin


class BaseBarrierRows:
    """The barrier rows of the base velocity: per protected core vertex p and pair in range,

        -n^T A(p) u <= sigma + h - tau - (1 - gamma) H - E(p),   A(p) = dt [[1, 0, -p_y], [0, 1, p_x], 0],

    (see :mod:`recal.safety.barriers`) with E the SE(2) remainder bound over the whole velocity
    box (module docstring) and, with ``tracking_lag``, h lowered by the lag margin of the
    current velocity's approach speed.

    Args:
        geometry: the protected primitives (updated by the filter at each step's q).
        config: :class:`BaseFilterConfig` (its dt, gamma, d_min, v_max, tracking_lag).
        relative_motion: a :class:`RelativeMotion` bound of parts moving relative to the base
            (None: the geometry moves rigidly with the base).
    """

    def __init__(self, geometry: ProtectedGeometry, config: BaseFilterConfig,
                 relative_motion: RelativeMotion | None = None) -> None:
        self.geometry, self.config = geometry, config
        self.relative_motion = relative_motion
        self._displaced: tuple | None = None  # ((bound, velocity), (D_h, D_v)) of the last call
        vmax = np.asarray(config.v_max, float)
        phi, phi_lin = _se2_phi(vmax[2] * config.dt)
        # (phi, phi / theta, |v|_max, omega_max) of the remainder bound E over the velocity box
        self._motion = (phi, phi_lin, float(np.hypot(vmax[0], vmax[1])), float(vmax[2]))
        self._point_map = base_velocity_map(config.dt)
        self._vertices = self._bounds = None  # vertex_bounds, for the geometry's vertices then

    def vertex_bounds(self):
        """(E, max displacement, relevance band) per core vertex / primitive at the geometry's
        current vertices, computed once per geometry update: E (G, 8) [m], the most a vertex
        moves over one step for any command in the box plus E (G, 8) [m], and per primitive
        the band [m] beyond which no cloud point can bind a row."""
        c = self.config
        V = self.geometry.vertices
        if self._vertices is V:
            return self._bounds
        phi, phi_lin, v_b, w_max = self._motion
        rxy = np.hypot(V[..., 0], V[..., 1])  # (G, 8)
        E = _se2_remainder(rxy, v_b, c.dt, phi, phi_lin)
        smax = c.dt * (v_b + w_max * rxy) + E
        reach = smax + E
        if c.tracking_lag > 0.0:  # lag margins differ between points by at most this
            reach = reach + lag_margin(v_b + w_max * rxy, c.tracking_lag, c.tracking_accel)
        reach = np.where(self.geometry.vertex_mask, reach, 0.0)
        self._vertices, self._bounds = V, (E, smax, reach.max(axis=1) + 1e-6)
        return self._bounds

    def compute_qp_inequalities(self, step: BaseStep) -> BarrierRows:
        """The rows ``G u <= h`` of ``step.pairs`` (one per pair and core vertex that can bind)."""
        c, pairs = self.config, step.pairs
        margin = 0.0
        if c.tracking_lag > 0.0 and len(pairs):
            # the executed velocity of each core witness, v + omega z x p, against its normal
            v, p, n = step.current_velocity, pairs.core_point, pairs.normal
            approach = -(n[:, 0] * (v[0] - v[2] * p[:, 1]) + n[:, 1] * (v[1] + v[2] * p[:, 0]))
            margin = lag_margin(approach, c.tracking_lag, c.tracking_accel)
        E, smax, _ = self.vertex_bounds()
        if self.relative_motion is not None and len(pairs):
            # each pair's extra approach: the relative motion along its normal, subtracted in full
            D_h, D_v = self._displacement(step.current_velocity)
            n = pairs.normal
            extra = np.hypot(n[:, 0], n[:, 1]) * D_h.take(pairs.geometry) + np.abs(n[:, 2]) * D_v.take(pairs.geometry)
            if extra.any():
                pairs = replace(pairs, offset=pairs.offsets + extra)
        return barrier_rows(self.geometry, pairs, self._point_map, c.gamma, c.d_min, margin, E, smax)

    def relevance_band(self, current_velocity: np.ndarray | None = None) -> np.ndarray:
        """Per primitive [m]: cloud points farther than this beyond its nearest point can never
        bind a row (the reach of :meth:`vertex_bounds`, plus the relative motion's)."""
        band = self.vertex_bounds()[2]
        if self.relative_motion is None:
            return band
        D_h, D_v = self._displacement(np.zeros(3) if current_velocity is None else current_velocity)
        return band + np.hypot(D_h, D_v)

    def _displacement(self, current_velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The relative motion's (D_h, D_v) at this velocity, computed once per filter call
        (the cloud's band and the rows both read it)."""
        key = (id(self.relative_motion), np.asarray(current_velocity, dtype=float).tobytes())
        if self._displaced is None or self._displaced[0] != key:
            self._displaced = (key, self.relative_motion.displacement(current_velocity, self.config.dt))
        return self._displaced[1]

    def hold_at(self, rows: BarrierRows, u: np.ndarray) -> bool:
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
        E, _, _ = self.vertex_bounds()
        return bool((Gu <= rows.h + E.reshape(-1).take(rows.vertex) - E_u).all())


class VelocityBox:
    """``-v_max <= u <= v_max`` [m/s, m/s, rad/s]: the commands the base may be given."""

    def __init__(self, v_max) -> None:
        vmax = np.asarray(v_max, float)
        self.bounds = Bounds(-vmax, vmax.copy(), "velocity box")

    def compute_qp_bounds(self, step: BaseStep) -> Bounds:
        return self.bounds


class AccelerationLimit:
    """``|u - u_prev| <= a_max dt``: the command changes by at most a_max [m/s^2, m/s^2,
    rad/s^2] over the period dt [s] (nothing on the first step, without a previous command).
    The filter gives these bounds up first (before the barrier rows) when they conflict."""

    def __init__(self, a_max, dt: float) -> None:
        self.step = None if a_max is None else np.asarray(a_max, float) * dt

    def compute_qp_bounds(self, step: BaseStep) -> Bounds | None:
        u_prev = step.previous_command
        if u_prev is None or self.step is None:
            return None
        return Bounds(u_prev - self.step, u_prev + self.step, "acceleration limit")


def _within_box(lb: np.ndarray, ub: np.ndarray, accel: Bounds) -> tuple[np.ndarray, np.ndarray]:
    """The acceleration bounds inside the box ``[lb, ub]``; a previous command outside the box
    accelerates back toward it (the box wins over the acceleration limit)."""
    lb_a, ub_a = np.maximum(lb, accel.lower), np.minimum(ub, accel.upper)
    lb_a, ub_a = np.minimum(lb_a, ub), np.maximum(ub_a, lb)
    return np.minimum(lb_a, ub_a), np.maximum(lb_a, ub_a)


class BaseVelocityFilter:
    """Minimal change to a planar base command that keeps every protected primitive clear.

    Args:
        geometry: the protected primitives (held boxes included).
        config: :class:`BaseFilterConfig`.
        sources: extra row / bound sources (:mod:`recal.safety.rows`), read with a
            :class:`BaseStep`: their rows join the barrier rows, their bounds the velocity box.
        relative_motion: a :class:`RelativeMotion` bound of parts that move relative to the
            base (a gait's legs, e.g. :class:`recal.digit.gait.GaitMotionBound`); None: rigid.
    """

    def __init__(self, geometry: ProtectedGeometry, config: BaseFilterConfig | None = None, sources=(),
                 relative_motion: RelativeMotion | None = None) -> None:
        self.geometry = geometry
        self.relative_motion = relative_motion
        self.config = config or BaseFilterConfig()
        self._extra_rows, self._extra_bounds = split_sources(sources)
        cloud_kernel.warm_up()  # the kernels compile (or load) here, not in the first control step
        row_kernel.warm_up()

    @property
    def config(self) -> BaseFilterConfig:
        return self._config

    @config.setter
    def config(self, config: BaseFilterConfig) -> None:
        """A new configuration rebuilds the sources that depend on it."""
        self._config = config
        self.barrier = BaseBarrierRows(self.geometry, config, self.relative_motion)
        self.velocity_box = VelocityBox(config.v_max)
        self.acceleration = AccelerationLimit(config.a_max, config.dt)
        self._weights = np.diag(np.asarray(config.weights, float))

    # ------------------------------------------------------------------ pieces
    def relevance_band(self, current_velocity: np.ndarray | None = None) -> np.ndarray:
        """Per primitive [m]: cloud points farther than this beyond its nearest point can
        never bind a row (see barriers: the row's right side then exceeds any displacement)."""
        return self.barrier.relevance_band(current_velocity)

    def distances(self, q: np.ndarray, obstacles, current_velocity: np.ndarray | None = None
                  ) -> tuple[PairDistances, PrimitiveObstacles | None, PointCloudObstacles | None]:
        prims, cloud = split_obstacles(obstacles)
        self.geometry.update(q, jacobians=False)
        c = self.config
        band = self.relevance_band(current_velocity) if cloud is not None else None
        pairs = compute_distances(
            self.geometry, prims, cloud, c.detection_range, c.cluster_size, c.max_points_per_geometry,
            band=band,
        )
        return pairs, prims, cloud

    def rows(self, pairs: PairDistances, current_velocity: np.ndarray) -> BarrierRows:
        """Barrier rows ``G u <= h`` for the pairs (see :class:`BaseBarrierRows`)."""
        return self.barrier.compute_qp_inequalities(BaseStep(None, pairs, None, current_velocity))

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
        u_nom = checked_vector(nominal, "nominal", 3)
        u_prev = None if previous_command is None else checked_vector(previous_command, "previous_command", 3)
        v_cur = u_prev if current_velocity is None else checked_vector(current_velocity, "current_velocity", 3)
        if v_cur is None:
            v_cur = np.zeros(3)
        pairs, prims, cloud = self.distances(q, obstacles, v_cur)
        t_dist = time.perf_counter()
        step = BaseStep(q, pairs, u_prev, v_cur)
        barrier = self.barrier.compute_qp_inequalities(step)
        rows = stacked(barrier, collected_rows(self._extra_rows, step, 3))

        box = self.velocity_box.compute_qp_bounds(step)
        lb, ub = intersected_bounds(box.lower, box.upper, self._extra_bounds, step)
        W = self._weights
        accel = self.acceleration.compute_qp_bounds(step)
        lb_a, ub_a = (lb, ub) if accel is None else _within_box(lb, ub, accel)
        qp_ms = 0.0
        feasible, slack = True, 0.0
        u_clip = np.clip(u_nom, lb_a, ub_a)
        if self._passes(barrier, rows, u_clip):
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
                u, slack, ms = safest_command(rows, W, *self._safest_box(lb, ub, v_cur), c.solver)
                qp_ms += ms
        u = np.where(np.isfinite(u), u, 0.0)
        return FilterResult(
            command=u,
            feasible=feasible,
            name_active_pairs=partial(binding_pairs, tuple(self.geometry.names), pairs, barrier, u.copy(), prims, cloud,
                                      slack),
            min_barrier=float(pairs.distance.min() - c.d_min) if len(pairs) else float("inf"),
            slack=float(slack),
            n_ignored_points=pairs.n_ignored_points,
            distance_ms=(t_dist - t0) * 1e3,
            qp_ms=qp_ms,
            total_ms=(time.perf_counter() - t0) * 1e3,
            n_rows=len(rows.h),
            rows=barrier,
        )

    def _safest_box(self, lb: np.ndarray, ub: np.ndarray, v_cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The velocity box of the safest command: with ``safest_turn``, the turn rate within
        ``|omega_now| + safest_turn`` (the box itself where that leaves nothing)."""
        limit = self.config.safest_turn
        if limit is None:
            return lb, ub
        turn = abs(float(v_cur[2])) + float(limit)
        lo, hi = max(lb[2], -turn), min(ub[2], turn)
        if lo > hi:
            return lb, ub
        lb, ub = lb.copy(), ub.copy()
        lb[2], ub[2] = lo, hi
        return lb, ub

    def _passes(self, barrier: BarrierRows, rows, u: np.ndarray) -> bool:
        """Whether u meets the extra sources' rows exactly and the barrier rows with the
        remainder bound of u itself (:meth:`BaseBarrierRows.hold_at`)."""
        if rows is not barrier:
            n = len(barrier.h)
            if not (rows.G[n:] @ u <= rows.h[n:]).all():
                return False
        return self.barrier.hold_at(barrier, u)
