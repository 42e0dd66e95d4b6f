"""recal.safety: control-barrier-function QP safety filters for any Pinocchio robot.

One control step: :class:`ProtectedGeometry` (the robot's convex primitives at q) ->
:func:`compute_distances` against :class:`PrimitiveObstacles` / :class:`PointCloudObstacles`
(base frame) -> :func:`barrier_rows` (discrete-time CBF rows, linear in the decision) -> a QP
(:func:`solve_qp`, DAQP by default) in :class:`BaseVelocityFilter` (planar base velocity) or
:class:`EndEffectorFilter` (differential IK of the hands) -> a :class:`FilterResult`.
Each filter assembles its QP from row and bound sources (:mod:`recal.safety.rows`: a
:class:`RowSource` emits a :class:`Constraint` ``G x <= h``, a :class:`BoundSource` emits
:class:`Bounds`); a new constraint is a small class passed as one of the filter's ``sources``.
:class:`BatchedBaseFilter` filters N robots of one model in one compiled call (training with
the filter in the loop). :class:`PredictiveBaseFilter` plans the base command over a horizon (CasADi SQP) and keeps the
one-step filter as its first-step check and fallback.
:func:`check_barrier_trajectory` verifies a recorded trajectory in your own tests.
"""

from .barriers import BarrierRows, barrier_gradient, barrier_rows, base_velocity_map, discrete_gamma, lag_margin
from .base_filter import BaseFilterConfig, BaseVelocityFilter, RelativeMotion
from .batched_base_filter import BatchedBaseFilter, BatchedFilterResult
from .batched_ee_filter import BatchedArmResult, BatchedEndEffectorFilter
from .distances import CLOUD, PairDistances, compute_distances
from .ee_filter import EndEffectorFilter, EndEffectorFilterConfig
from .geometry import ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles
from .predictive import PredictiveBaseFilter, PredictiveFilterConfig, PredictiveResult
from .qp import QPSolution, solve_qp
from .result import EndEffectorResult, FilterResult
from .rows import BoundSource, Bounds, Constraint, RowSource
from .verification import BarrierReport, barrier_history, check_barrier_trajectory, worst_violation

__all__ = [
    "BarrierReport",
    "BarrierRows",
    "BaseFilterConfig",
    "BaseVelocityFilter",
    "BatchedArmResult",
    "BatchedBaseFilter",
    "BatchedEndEffectorFilter",
    "BatchedFilterResult",
    "BoundSource",
    "Bounds",
    "CLOUD",
    "Constraint",
    "EndEffectorFilter",
    "EndEffectorFilterConfig",
    "EndEffectorResult",
    "FilterResult",
    "PairDistances",
    "PointCloudObstacles",
    "PredictiveBaseFilter",
    "PredictiveFilterConfig",
    "PredictiveResult",
    "PrimitiveObstacles",
    "ProtectedGeometry",
    "QPSolution",
    "RelativeMotion",
    "RowSource",
    "barrier_gradient",
    "barrier_history",
    "barrier_rows",
    "base_velocity_map",
    "check_barrier_trajectory",
    "compute_distances",
    "discrete_gamma",
    "lag_margin",
    "solve_qp",
    "worst_violation",
]
