""":class:`PredictiveBaseFilter`: plans the base command over the horizon, applies the first.

Each control step: the reference (the command held over the horizon) and the obstacles within
reach; if the reference keeps every barrier, the command passes (no QP); otherwise, where the
reference itself is blocked, a route (:mod:`.routes`); then SQP iterations, each a
linearisation of the rollout and cost (:class:`~.horizon_model.HorizonModel`) and of the
distances at the iterate's poses (:func:`~.horizon_model.horizon_distances`) and one QP
(:class:`~.horizon_qp.HorizonQP`, the backend ``config.solver`` names, warm-started from the
previous step's answer shifted by the control period).

Safety and real time. Only the first command is applied, and it goes through the one-step
base filter (its rows, acceleration limits and lag margin), so the one-step guarantee is kept
exactly. When the planner fails (QP infeasible, solver error, an answer that violates a row of
its QP by more than :data:`~.horizon_qp.ROW_TOLERANCE`) or runs past ``budget_ms``, the
one-step filter filters ``fallback_nominal`` instead, and the result says so
(``fallback=True`` and a ``reason``). No exception leaves :meth:`PredictiveBaseFilter.filter`
for a solver failure.
"""

from __future__ import annotations

import time
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ..base_filter import BaseVelocityFilter
from ..geometry import ProtectedGeometry
from ..obstacles import ObstacleBounds, PrimitiveObstacles
from ..validation import checked_vector
from .config import PredictiveFilterConfig, PredictiveResult
from .horizon_model import HorizonModel, HorizonPairs, horizon_distances
from .backends import make_horizon_qp
from .horizon_qp import ROW_TOLERANCE, HorizonAnswer, HorizonProblem, HorizonQP, HorizonWarmStart
from .routes import RouteSearch


class _Failed(Exception):
    """The plan cannot be used (the message is the result's ``reason``)."""


class _Late(_Failed):
    pass


class _Plan(NamedTuple):
    commands: np.ndarray  # (N, 3)
    poses: np.ndarray  # (N, 3)
    route: str
    min_barrier: float
    iterations: int
    n_rows: int
    slack: float


@lru_cache(maxsize=8)
def _model(config: PredictiveFilterConfig) -> HorizonModel:
    return HorizonModel(config)


@lru_cache(maxsize=8)
def _qp(config: PredictiveFilterConfig) -> HorizonQP:
    return make_horizon_qp(config)


class PredictiveBaseFilter:
    """Receding-horizon barrier filter on the planar base command (see :mod:`recal.safety.predictive`).

    Args:
        geometry: the protected primitives (held boxes included), at the commanded arm pose.
        config: :class:`PredictiveFilterConfig`.
        base_filter: the one-step filter for the first command and the fallback (default one
            built from ``config.base_config()``).
    """

    def __init__(self, geometry: ProtectedGeometry, config: PredictiveFilterConfig | None = None,
                 base_filter: BaseVelocityFilter | None = None) -> None:
        self.geometry = geometry
        self.config = c = config or PredictiveFilterConfig()
        if c.horizon < 2 or c.step <= 0 or c.control_dt <= 0 or c.rows_per_node < 1:
            raise ValueError("config: horizon >= 2, rows_per_node >= 1 and positive step, control_dt are required")
        self.base_filter = base_filter or BaseVelocityFilter(geometry, c.base_config())
        self.model = _model(c)
        self.qp = _qp(c)
        a = np.asarray(c.a_max, float)
        self._accel = np.concatenate([a * c.control_dt, np.tile(a * c.step, c.horizon - 1)])
        self._vmax = np.tile(np.asarray(c.v_max, float), c.horizon)
        self._node_slot = np.full(c.horizon + 1, -1)
        self._node_slot[c.nodes] = np.arange(len(c.nodes))
        self.routes = RouteSearch(geometry, c)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and the route (a new episode)."""
        self._plan: np.ndarray | None = None
        self._answer: HorizonAnswer | None = None  # the last step's first QP answer (warm start)
        self.routes.reset()

    # ------------------------------------------------------------------ main
    def filter(self, q: np.ndarray, nominal, obstacles: PrimitiveObstacles | None = None, previous_command=None,
               current_velocity=None, fallback_nominal=None) -> PredictiveResult:
        """Filter one base command.

        Args:
            q: configuration of the geometry's model (nq,), arms at their commanded pose.
            nominal: (v_x, v_y, omega) upstream command, held over the horizon.
            obstacles: PrimitiveObstacles in the base frame (or None).
            previous_command: the command applied last step (acceleration limits).
            current_velocity: executed base velocity (lag model and margin; default previous).
            fallback_nominal: what the one-step filter filters if the plan is not used
                (default ``nominal``).
        """
        t0 = time.perf_counter()
        u_nom = checked_vector(nominal, "nominal", 3)
        u_prev = np.zeros(3) if previous_command is None else checked_vector(previous_command, "previous_command", 3)
        w0 = u_prev if current_velocity is None else checked_vector(current_velocity, "current_velocity", 3)
        u_fb = u_nom if fallback_nominal is None else checked_vector(fallback_nominal, "fallback_nominal", 3)
        if obstacles is not None and not isinstance(obstacles, PrimitiveObstacles):
            raise ValueError(f"obstacles: expected PrimitiveObstacles (the horizon model uses exact primitives), "
                             f"got {type(obstacles).__name__}")
        self.geometry.update(q, jacobians=False)
        reason, plan = "", None
        try:
            plan = self._solve(u_nom, obstacles, u_prev, w0, t0)
        except _Failed as failed:
            reason = str(failed)
        except Exception as exc:  # never raise in the control loop: the one-step filter takes over
            reason = f"error: {type(exc).__name__}: {exc}"
        if plan is not None:
            self._plan = plan.commands.reshape(-1).copy()  # the next warm start, used now or not
            try:
                self._check_time(t0, "plan")
            except _Late as late:
                reason, plan = str(late), None
        elif not reason.startswith("late"):
            self._plan = self._answer = None  # a failed plan is no warm start; an unfinished one keeps the last
        mpc_ms = (time.perf_counter() - t0) * 1e3
        if plan is None:
            base = self.base_filter.filter(q, u_fb, obstacles, u_prev, w0)
            return PredictiveResult(base.command, True, reason, None, None, "fallback", float("nan"), 0, 0,
                                    float("nan"), base, mpc_ms, (time.perf_counter() - t0) * 1e3)
        base = self.base_filter.filter(q, plan.commands[0], obstacles, u_prev, w0)
        return PredictiveResult(base.command, False, "", plan.commands, plan.poses, plan.route, plan.min_barrier,
                                plan.iterations, plan.n_rows, plan.slack, base, mpc_ms,
                                (time.perf_counter() - t0) * 1e3)

    # ------------------------------------------------------------------ the plan
    def _solve(self, u_nom, obstacles, u_prev, w0, t0) -> _Plan:
        """The plan (raises _Failed when it cannot be used)."""
        c = self.config
        N, nodes = c.horizon, c.nodes
        previous_answer, self._answer = self._answer, None  # a warm start for the next step only
        U_nom, ref, tangents, v_ref = self._reference(u_nom, w0)
        b = np.concatenate([u_prev, np.zeros(3 * N - 3)])
        accel_ok = bool(np.all(np.abs(self.qp.difference @ U_nom - b) <= self._accel + 1e-9))
        bounds = self._near_obstacles(obstacles)
        if bounds is None:
            self.routes.drop()
            return _Plan(U_nom.reshape(N, 3), ref, "free", float("inf"), 0, 0, 0.0)
        start = horizon_distances(self.geometry, bounds, np.zeros((1, 3)), c.detection_range)
        at_ref = horizon_distances(self.geometry, bounds, ref[nodes - 1], c.detection_range, c.pairs_per_obstacle)
        at_ref = at_ref._replace(node=nodes[at_ref.node] - 1)
        required = self._required(at_ref, start)
        if accel_ok and np.all(at_ref.distance >= required):
            # minimal intervention: the command itself keeps every barrier over the horizon
            self.routes.drop()
            h = at_ref.distance - c.d_min
            return _Plan(U_nom.reshape(N, 3), ref, "follow", float(h.min()) if len(h) else float("inf"), 0, 0, 0.0)
        routes = self.routes
        route, previous_route = "follow", routes.current
        node_min = np.full(N, np.inf)
        np.minimum.at(node_min, at_ref.node, at_ref.distance)
        blocked = node_min < c.d_min + c.route_margin
        if c.route and np.hypot(u_nom[0], u_nom[1]) > 0.05 and np.any(blocked):
            self._check_time(t0, "route")
            route, ref, tangents, v_ref = routes.update(bounds, ref, tangents, v_ref, blocked)
        else:
            routes.drop()
        turned = (routes.current is None) != (previous_route is None) or (
            routes.current is not None and routes.current.heading != previous_route.heading)
        warm = self._warm_start(previous_answer, turned)
        U = self._initial_guess(U_nom, ref, u_prev, turned)
        iterations, n_rows, min_barrier, max_slack = 0, 0, float("inf"), 0.0
        poses = None
        for it in range(c.sqp_iterations):
            self._check_time(t0, f"SQP iteration {it}")
            poses, JP, r, Jr = self.model.linearise(U, ref, tangents, v_ref, w0, u_prev)
            pairs = horizon_distances(self.geometry, bounds, poses[nodes - 1], c.detection_range,
                                      c.pairs_per_obstacle)
            pairs = pairs._replace(node=nodes[pairs.node] - 1)
            req = self._required(pairs, start)
            pairs, req, slot = self._slots(pairs, req)
            rows = np.einsum("pi,pij->pj", pairs.gradient, JP.reshape(N, 3, 3 * N)[pairs.node])
            DU = self.qp.difference @ U - b
            problem = HorizonProblem(
                Jr.T @ Jr + 1e-6 * np.eye(3 * N), Jr.T @ r, -self._accel - DU, self._accel - DU,
                np.maximum(-self._vmax - U, -c.trust_region), np.minimum(self._vmax - U, c.trust_region),
                rows, req - pairs.distance, slot)
            answer = self.qp.solve(problem, warm if it == 0 else None)
            if answer.dU is None:
                raise _Failed(f"qp: {answer.status} (SQP iteration {it}, {pairs.size} barrier rows)")
            if not answer.violation.amount <= ROW_TOLERANCE:
                raise _Failed(f"violation: {answer.violation.where} by {answer.violation.amount:.1e} > "
                              f"{ROW_TOLERANCE:.0e} ({self.qp.name}, SQP iteration {it}, {pairs.size} barrier rows)")
            if it == 0:
                self._answer = answer
            dU, slack = answer.dU, answer.slack
            U = U + dU
            poses = poses + (JP @ dU).reshape(N, 3)  # first-order prediction at the new iterate
            iterations, n_rows, max_slack = it + 1, pairs.size, float(slack.max(initial=0.0))
            min_barrier = float(np.min(pairs.distance + rows @ dU - c.d_min)) if pairs.size else float("inf")
            if np.max(np.abs(dU)) < 1e-4:
                break
        if poses is None:
            poses = self.model.rollout(U, w0)
        return _Plan(U.reshape(N, 3), poses, route, min_barrier, iterations, n_rows, max_slack)

    def _warm_start(self, previous: HorizonAnswer | None, route_changed: bool) -> HorizonWarmStart | None:
        """The last step's first QP answer shifted by one control period (None without one, or
        on a new route, where the previous steps' commands say nothing of the next ones)."""
        if previous is None or previous.solution is None or route_changed or self._plan is None:
            return None
        return self.qp.layout.shifted(previous.solution, min(1.0, self.config.control_dt / self.config.step))

    def _check_time(self, t0: float, stage: str) -> None:
        if self.config.budget_ms is None:
            return
        ms = (time.perf_counter() - t0) * 1e3
        if ms > self.config.budget_ms:
            raise _Late(f"late: {ms:.1f} ms > {self.config.budget_ms:.1f} ms budget ({stage})")

    def _reference(self, u_nom: np.ndarray, w0: np.ndarray):
        """The command held over the horizon: its translation fixed in the start frame (the
        way the operator wants to go) while the body turns at its turn rate. Returns the
        commands that do that, U_ref (3N,) (u_0 is the command itself), the poses they reach
        (N, 3) (same lag model, so U_ref tracks them exactly), the unit motion direction
        (N, 2) and the start-frame velocity and turn rate (N, 3)."""
        N = self.config.horizon
        th = np.arange(N) * u_nom[2] * self.config.step
        c, s = np.cos(th), np.sin(th)
        U = np.column_stack([c * u_nom[0] + s * u_nom[1], -s * u_nom[0] + c * u_nom[1], np.full(N, u_nom[2])])
        poses = self.model.rollout(U.reshape(-1), w0)
        v = np.tile(u_nom, (N, 1))
        speed = np.hypot(u_nom[0], u_nom[1])
        if speed > 1e-3:
            tangents = v[:, :2] / speed
        else:  # not translating: "along" is the heading
            tangents = np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
        return U.reshape(-1), poses, tangents, v

    def _near_obstacles(self, obstacles: PrimitiveObstacles | None) -> ObstacleBounds | None:
        """Bounds of the obstacles the horizon can come within range of (None if none): the
        base travels at most N dt |v_max| and the robot reaches its primitives' extent."""
        if obstacles is None or len(obstacles) == 0:
            return None
        c = self.config
        geo = self.geometry
        robot = float(np.max(np.hypot(geo.positions[:, 0], geo.positions[:, 1]) + geo.bounding_radii))
        reach = c.horizon * c.step * float(np.hypot(c.v_max[0], c.v_max[1])) + robot + c.detection_range
        gap = np.hypot(obstacles.positions[:, 0], obstacles.positions[:, 1]) - obstacles.bounding_radii
        idx = np.flatnonzero(gap <= reach)
        return ObstacleBounds(obstacles, idx) if len(idx) else None

    def _required(self, pairs: HorizonPairs, start: HorizonPairs) -> np.ndarray:
        """d_min, relaxed for pairs that start inside it: d_min - (d_min - d_0)^+ (1 - gamma)^k."""
        c = self.config
        req = np.full(pairs.size, c.d_min)
        inside = start.distance < c.d_min
        if pairs.size and np.any(inside):
            deficit = {(int(g), int(o)): c.d_min - d for g, o, d in
                       zip(start.geometry[inside], start.obstacle[inside], start.distance[inside])}
            decay = (1.0 - c.gamma) ** (pairs.node + 1.0)
            for i, key in enumerate(zip(pairs.geometry.tolist(), pairs.obstacle.tolist())):
                if key in deficit:
                    req[i] -= deficit[key] * decay[i]
        return req

    def _slots(self, pairs: HorizonPairs, req: np.ndarray):
        """At most ``rows_per_node`` rows per node (the nearest to their bound) and the QP slot
        of each: (pairs, required, slot)."""
        R = self.config.rows_per_node
        if not pairs.size:
            return pairs, req, np.zeros(0, dtype=np.int64)
        order = np.lexsort((pairs.distance - req, pairs.node))
        node = pairs.node[order]
        first = np.searchsorted(node, node, side="left")
        rank = np.arange(len(node)) - first
        keep = order[rank < R]
        pairs, req = pairs.take(keep), req[keep]
        slot = self._node_slot[pairs.node + 1] * R + (rank[rank < R])
        return pairs, req, slot

    def _initial_guess(self, U_nom: np.ndarray, ref: np.ndarray, u_prev: np.ndarray, route_changed: bool) -> np.ndarray:
        """The previous plan shifted by one control period; without one (or on a new route) the
        commands that track the route's reference (finite differences, lag ignored) or the
        command. Projected into the box and the acceleration limits, so the QP is feasible."""
        c = self.config
        if self._plan is not None and not route_changed:
            P = self._plan.reshape(-1, 3)
            f = min(1.0, c.control_dt / c.step)
            U = (1.0 - f) * P + f * np.vstack([P[1:], P[-1:]])
        elif self.routes.current is not None:
            prev = np.vstack([np.zeros(3), ref[:-1]])
            dth = ref[:, 2] - prev[:, 2]
            mid = prev[:, 2] + 0.5 * dth
            dx, dy = ref[:, 0] - prev[:, 0], ref[:, 1] - prev[:, 1]
            cm, sm = np.cos(mid), np.sin(mid)
            U = np.column_stack([cm * dx + sm * dy, -sm * dx + cm * dy, dth]) / c.step
        else:
            U = U_nom.reshape(-1, 3).copy()
        U = np.clip(U, -self._vmax.reshape(-1, 3), self._vmax.reshape(-1, 3))
        accel = self._accel.reshape(-1, 3)
        prev = u_prev
        for k in range(len(U)):
            U[k] = np.clip(U[k], prev - accel[k], prev + accel[k])
            prev = U[k]
        return U.reshape(-1)
