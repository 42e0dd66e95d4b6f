"""Method names of ``recal eval`` and the adapters behind them."""

from __future__ import annotations

from recal.digit import DigitKinematics

METHODS = ("blind", "teacher")


def make_adapter(method: str, task: str, kin: DigitKinematics):
    """A fresh ``CommandAdapter`` for ``method`` on ``task``."""
    from .episodes import LOCOMOTION_TASKS

    if method == "blind":
        from recal.teachers.blind import Blind

        return Blind(kin)
    if method == "teacher":
        if task in LOCOMOTION_TASKS:
            from recal.teachers.locomotion import LocomotionTeacher

            return LocomotionTeacher(kin, frozen_arms=task != "adaptive-arm")
        from recal.teachers.reach import AnalyticReachTeacher

        return AnalyticReachTeacher(kin)
    raise ValueError(f"method: unknown {method!r} (expected one of {', '.join(METHODS)})")
