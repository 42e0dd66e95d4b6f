"""Configuration and result of :class:`~recal.safety.predictive.filter.PredictiveBaseFilter`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..base_filter import BaseFilterConfig
from ..result import FilterResult


@dataclass(frozen=True)
class PredictiveFilterConfig:
    """Parameters of :class:`PredictiveBaseFilter` (SI units)."""

    horizon: int = 15  # N planned steps
    step: float = 0.1  # [s] per planned step (N step = 1.5 s)
    control_dt: float = 0.02  # [s] period at which the filter is called (warm-start shift)
    d_min: float = 0.05  # clearance [m]
    detection_range: float = 0.3  # pairs farther than this at a node give no row [m]
    alpha: float = 5.0  # [1/s]: recovery rate of a pair that starts inside d_min
    v_max: tuple[float, float, float] = (1.0, 0.5, 1.0)
    a_max: tuple[float, float, float] = (2.0, 2.0, 4.0)
    tracking_lag: float = 0.0  # [s], first-order lag of the controller underneath
    # cost weights: pose along / across the reference motion [1/m], yaw [1/rad], velocity
    # deviation [s/m], turn-rate deviation [s/rad], smoothness per step (v_x, v_y, omega)
    w_along: float = 2.0
    w_lateral: float = 1.0
    w_yaw: float = 1.0
    w_velocity: float = 0.3
    w_turn: float = 0.1
    w_smooth: tuple[float, float, float] = (0.5, 0.5, 0.2)
    terminal: float = 2.0  # extra factor on the last node's pose error
    sqp_iterations: int = 1  # per control step (1: real-time iteration)
    trust_region: float = 0.5  # |dU| per SQP iteration [m/s, rad/s]
    dense_nodes: int = 5  # rows on every node up to this one, then on every other node (and the last)
    rows_per_node: int = 16
    pairs_per_obstacle: int = 6  # per node: the primitives nearest to each obstacle
    # [ms] of wall-clock time per call, past which the one-step filter takes over (a robot's
    # control loop); None: no clock, the work per call is bounded by this configuration alone
    # (sqp_iterations, the route candidates), so the answer does not depend on the machine's load
    budget_ms: float | None = 15.0
    # the horizon QP's backend (recal.safety.predictive.horizon_qp.HORIZON_QP_BACKENDS): "daqp" or
    # "qpoases" through CasADi's conic, "osqp" natively; DAQP is the default, see horizon_qp
    solver: str = "daqp"
    # route selection (see recal.safety.predictive.routes)
    route: bool = True
    route_margin: float = 0.005  # [m] above d_min for a reference pose to count as clear
    lateral_offsets: tuple[float, ...] = (0.15, 0.3, 0.5, 0.75, 1.0, 1.3, 1.6)  # [m], both sides
    heading_offsets: tuple[float, ...] = (np.pi / 2,)  # [rad] from the motion direction, both signs
    # passages (routes.RouteSearch._passage): where no lateral way stays clear and the reference
    # walks into an opening narrower than the unturned body, a route through it turned. On the
    # validation split they pass 38 of 42 passable gaps against 32 and lose no Hard episode
    passages: bool = True
    # a passage's headings: [rad] from the motion, both signs, sideways
    # and up to 30 degrees either way of it
    passage_headings: tuple[float, ...] = tuple(np.deg2rad((90.0, 80.0, 100.0, 70.0, 110.0, 60.0, 120.0)))
    # (and routes square to the box obstacles in reach, routes.RouteSearch._aligned: the motion
    # along a box's normal where that is within aligned_range [rad] of the command's)
    aligned_range: float = float(np.deg2rad(35.0))
    heading_lateral_offsets: tuple[float, ...] = (0.03, 0.06, 0.1, 0.15, 0.3)  # [m], with a heading
    heading_hold: float = 0.15  # [rad]: a turned route holds its progress until turned this close
    passage_hold: float = 0.035  # [rad]: a passage, which fits within a few degrees
    route_speed: float = 0.5  # [m/s]: a passage's reference moves no faster along its motion
    heading_cost: float = 0.35  # [m per rad] of turning, against metres of lateral offset
    route_hysteresis: float = 0.3  # [m]: routes turned to the current route's side are this much cheaper
    route_lookahead: float = 1.0  # [m]: a route must be clear this far on from the first blocked node
    route_lookahead_step: float = 0.05  # [m]
    # [m]: an obstacle is a side of an opening (routes.RouteSearch._narrowest_opening) when it
    # stands wholly on one side of the reference's line, within this of it
    opening_span: float = 1.5
    passage_tolerance: float = 0.04  # [m] below d_min: a turned route chosen is kept while its poses keep this much
    passage_memory: int = 100  # control steps a passage is remembered after the command's line cleared
    aligned_bonus: float = 0.02  # [m] of room: a route square to a wall is preferred to one as roomy
    route_room: float = 0.1  # [m] above d_min: a turned route is chosen by its least clearance up to this much
    route_room_cost: float = 0.05  # [m of clearance per m of route cost]: the tie-break between roomy routes
    centring_step: float = 0.01  # [m]: a turned route is centred in its clear stretch on this grid
    centring_span: float = 0.1  # [m] either way of the route chosen
    route_keep: float = 0.15  # [m]: a current passage this much cheaper again (no dither between neighbours)
    route_retry: int = 4  # control steps to keep a blocked route before searching again
    side_commit: int = 50  # control steps a turned route keeps its side while nothing is clear on it

    @property
    def gamma(self) -> float:
        return float(1.0 - np.exp(-self.alpha * self.step))

    @property
    def nodes(self) -> np.ndarray:
        """Nodes (1..N) that carry barrier rows."""
        N = self.horizon
        k = list(range(1, min(self.dense_nodes, N) + 1)) + list(range(self.dense_nodes + 2, N + 1, 2))
        return np.array(sorted(set(k) | {N}), dtype=np.int64)

    def base_config(self) -> BaseFilterConfig:
        """The one-step filter used for the first command and as the fallback."""
        return BaseFilterConfig(dt=self.control_dt, d_min=self.d_min, detection_range=max(self.detection_range, 0.5),
                                v_max=self.v_max, a_max=self.a_max, tracking_lag=self.tracking_lag)


@dataclass(frozen=True)
class PredictiveResult:
    """What :meth:`PredictiveBaseFilter.filter` returns.

    command: (v_x, v_y, omega) to apply [m/s, m/s, rad/s] (the one-step filter's output).
    fallback: True when the plan was not used (then ``reason`` says why: ``"late: ..."``,
        ``"qp: ..."``, ``"error: ..."``) and the one-step filter filtered the fallback nominal.
    plan: (N, 3) planned commands, poses: (N, 3) predicted (x, y, yaw) of nodes 1..N in the
        start frame (None on fallback).
    route: the reference used: ``"free"`` (no obstacle within reach: the command passes),
        ``"follow"`` (the command as given), ``"lateral+0.50"``, ``"heading+90"``,
        ``"heading-90,lateral+0.03"``, ... (a route; ``" (blocked)"`` appended when nothing is
        clear now and the previous route is kept), ``"blocked"`` (no clear route: the plan
        tracks the command and stops safely), or ``"fallback"``.
    min_barrier: smallest predicted d - d_min over the rows (linearised at the plan) [m].
    iterations: SQP iterations run; n_rows: barrier rows of the last QP; slack: largest
        barrier slack of the last QP [m] (0 when the linearised plan keeps every barrier).
    base: the one-step filter's result (first-command check or fallback).
    mpc_ms: time of the planner; total_ms: of the whole call.
    """

    command: np.ndarray
    fallback: bool
    reason: str
    plan: np.ndarray | None
    poses: np.ndarray | None
    route: str
    min_barrier: float
    iterations: int
    n_rows: int
    slack: float
    base: FilterResult
    mpc_ms: float
    total_ms: float

    @property
    def feasible(self) -> bool:
        return self.base.feasible
