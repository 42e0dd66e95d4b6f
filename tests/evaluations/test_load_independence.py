"""The evaluation does not depend on how busy the machine is: the predictive teacher's work per
step is bounded by its configuration, not by the clock, unless a real-time run is asked for."""

import multiprocessing as mp
import time

from recal.evaluations.methods import EvalConfig, make_adapter
from recal.evaluations.runner import run_episode
from recal.evaluations.table import VOLATILE_FIELDS

#: Hard frozen-arm scene 1 has two doorways across its path
DOORWAY = ("frozen-arm", "hard", 1)


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _doorway_record() -> dict:
    record = run_episode(*DOORWAY, "teacher-mpc")
    return {k: v for k, v in record.items() if k not in VOLATILE_FIELDS}


def test_a_doorway_episode_of_the_predictive_teacher_is_the_same_on_a_busy_machine():
    quiet = _doorway_record()
    busy = mp.get_context("fork").Process(target=_spin, args=(600.0,), daemon=True)
    busy.start()
    try:
        loaded = _doorway_record()
    finally:
        busy.terminate()
        busy.join()
    assert loaded == quiet
    assert "late" not in quiet["fallbacks"]     # no step handed over because the clock ran out
    assert quiet["cf"] == 1 and quiet["success"] == 1


def test_a_realtime_run_puts_the_planner_under_its_wall_clock_budget():
    from recal.digit import DigitKinematics

    kin = DigitKinematics()
    offline = make_adapter("teacher-mpc", "frozen-arm", kin, EvalConfig())
    realtime = make_adapter("teacher-mpc", "frozen-arm", kin, EvalConfig(realtime=True))
    assert offline.predictive_config.planner_config().budget_ms is None
    assert realtime.predictive_config.planner_config().budget_ms == 15.0
