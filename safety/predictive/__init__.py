"""The receding-horizon barrier filter on the planar base: (x, y, yaw) over a horizon of ~1.5 s.

A one-step CBF-QP (:class:`~recal.safety.base_filter.BaseVelocityFilter`) is myopic: the
minimal change to a command pointing at a wide obstacle, or at a doorway narrower than the
shoulders, is to brake. This filter plans N body-frame commands ``u_k = (v_x, v_y, omega)_k``
[m/s, m/s, rad/s], each held for ``step`` [s], applies the first one, and plans again at the
next control step (warm-started from the previous plan, shifted by the control period).

The pieces, one module each: :mod:`.config` (configuration and result), :mod:`.horizon_model`
(motion model, cost residuals and the distances along a planned trajectory),
:mod:`.horizon_qp` (the SQP step's sparse QP and its backends' contract; :mod:`.horizon_casadi`
and :mod:`.horizon_osqp` the backends), :mod:`.routes` (which way around an obstacle)
and :mod:`.filter` (:class:`PredictiveBaseFilter`, which assembles them).
"""

from .backends import make_horizon_qp
from .config import PredictiveFilterConfig, PredictiveResult
from .filter import PredictiveBaseFilter
from .horizon_model import HorizonModel, HorizonPairs, first_clear, horizon_distances
from .horizon_qp import (
    HORIZON_QP_BACKENDS,
    ROW_TOLERANCE,
    HorizonAnswer,
    HorizonLayout,
    HorizonProblem,
    HorizonQP,
    HorizonWarmStart,
    RecordingHorizonQP,
    RowViolation,
    load_horizon_problems,
    save_horizon_problems,
)
from .routes import Route, RouteSearch

__all__ = [
    "HORIZON_QP_BACKENDS",
    "ROW_TOLERANCE",
    "HorizonAnswer",
    "HorizonLayout",
    "HorizonModel",
    "HorizonPairs",
    "HorizonProblem",
    "HorizonQP",
    "HorizonWarmStart",
    "PredictiveBaseFilter",
    "PredictiveFilterConfig",
    "PredictiveResult",
    "RecordingHorizonQP",
    "Route",
    "RouteSearch",
    "RowViolation",
    "first_clear",
    "horizon_distances",
    "load_horizon_problems",
    "make_horizon_qp",
    "save_horizon_problems",
]
