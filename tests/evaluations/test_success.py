"""Success counts the task: a hand that stops short, or a robot that stalls where a way exists,
is collision-free but not a success; a stop in front of a scene nothing can pass is."""

import numpy as np
import pytest

from recal.digit import AdapterInfo, WBCCommand
from recal.evaluations import methods
from recal.evaluations.metrics import (REACH_GOAL_TOLERANCE, correct_stop, goal_tolerance, locomotion_success,
                                       reach_success)
from recal.evaluations.runner import run_episode
from recal.evaluations.table import format_table


def test_reach_success_needs_the_hands_at_the_goal_and_no_contact():
    assert reach_success({"cf": 1, "final_hand_error_m": 0.03})
    assert not reach_success({"cf": 1, "final_hand_error_m": 0.3})       # stopped short
    assert not reach_success({"cf": 0, "final_hand_error_m": 0.01})      # there, through the shelf
    # a tight goal: the tolerance is what the teacher reaches with its clearance kept
    assert goal_tolerance(None) == goal_tolerance(0.02) == REACH_GOAL_TOLERANCE
    assert goal_tolerance(0.12) == pytest.approx(0.13)
    assert reach_success({"cf": 1, "final_hand_error_m": 0.125}, goal_tolerance(0.12))


def test_locomotion_success_counts_stalls_against_and_correct_stops_for():
    done = {"cf": 1, "progress": 1.0, "passable": True}
    stall = {"cf": 1, "progress": 0.4, "passable": True}
    stop = {"cf": 1, "progress": 0.4, "passable": False}
    through = {"cf": 0, "progress": 1.0, "passable": False}
    assert locomotion_success(done) and not locomotion_success(stall)
    assert locomotion_success(stop) and correct_stop(stop) and not correct_stop(stall)
    assert not locomotion_success(through) and not locomotion_success({"cf": 0, "progress": 1.0})
    tucked = {"cf": 1, "progress": 1.0, "passable": False}  # judged at the start pose; arms tucked in, it passed
    assert locomotion_success(tucked) and not correct_stop(tucked)


class FrozenArms:
    """A "student" that holds the arms where they start and the base still: it touches nothing
    and reaches nothing."""

    def reset(self, observation):
        self.u = observation.joint_pos[12:].copy()

    def adapt(self, observation, command, privileged):
        return WBCCommand((0.0, 0.0), 0.0, command.eta, self.u), AdapterInfo()


def test_a_student_that_freezes_its_arms_scores_reach_cf_one_and_success_zero(monkeypatch):
    frozen = methods.MethodSpec("frozen", lambda task, kin, config, checkpoint: FrozenArms())
    monkeypatch.setitem(methods.METHODS, "frozen", frozen)
    records = [run_episode("reach", level, 0, "frozen") for level in ("easy", "hard")]
    teacher = run_episode("reach", "easy", 0, "teacher")
    for r in records:
        assert r["cf"] == 1 and r["success"] == 0
        assert r["final_hand_error_m"] > r["goal_tolerance_m"]
    assert teacher["success"] == 1 and teacher["final_hand_error_m"] < records[0]["final_hand_error_m"]
    table = format_table(records + [teacher])
    assert "| Easy | frozen | 0.00 | 1.00 |" in table and "| Easy | teacher | 1.00 | 1.00 |" in table


def test_a_generated_locomotion_scene_is_passable_and_completing_it_is_a_success():
    r = run_episode("frozen-arm", "easy", 0, "teacher")
    assert r["passable"] is True and r["cf"] == 1 and r["progress"] > 0.95
    assert r["success"] == 1 and r["correct_stop"] is False
    assert np.isfinite(r["dev"])
