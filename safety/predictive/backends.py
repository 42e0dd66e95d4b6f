"""The horizon QP's backends by name: the one place that knows every implementation.

Kept apart from :mod:`.horizon_qp` (the QP's form and the backend contract), which each
backend module imports: a factory there would close an import circle with them.
"""

from __future__ import annotations

from .config import PredictiveFilterConfig
from .horizon_qp import HORIZON_QP_BACKENDS, HorizonQP


def make_horizon_qp(config: PredictiveFilterConfig) -> HorizonQP:
    """The backend ``config.solver`` names (see :data:`HORIZON_QP_BACKENDS`)."""
    if config.solver == "osqp":
        from .horizon_osqp import OsqpHorizonQP

        return OsqpHorizonQP(config)
    if config.solver in ("daqp", "qpoases"):
        from .horizon_casadi import CasadiHorizonQP

        return CasadiHorizonQP(config)
    raise ValueError(f"config.solver: expected one of {HORIZON_QP_BACKENDS}, got {config.solver!r}")
