"""Episode metrics: CF, Dev on safe steps only, forces by region."""

import numpy as np
import pytest

from recal.digit import Contact
from recal.digit.sim_base import StepResult
from recal.evaluations.metrics import SAFE_CLEARANCE, EpisodeMetrics
from recal.evaluations.table import cell_statistics, format_table


def _contact(region, force):
    return Contact(region, "g", "o", force, np.zeros(3))


def test_cf_is_lost_by_one_unintended_contact_and_kept_by_foot_contacts():
    m = EpisodeMetrics(0.02)
    feet = StepResult((), (_contact("feet", 100.0),))
    for _ in range(10):
        m.add(feet, 0.5, 0.1)
    assert m.record()["cf"] == 1
    m.add(StepResult((_contact("arms", 30.0),), ()), 0.0, 0.1)
    assert m.record()["cf"] == 0


def test_dev_counts_only_safe_steps():
    m = EpisodeMetrics(0.02)
    m.add(StepResult((), ()), 1.0, 0.2)  # safe
    m.add(StepResult((), ()), SAFE_CLEARANCE["locomotion"] / 2, 5.0)  # near contact: ignored
    m.add(StepResult((_contact("torso", 50.0),), ()), 0.0, 7.0)  # in contact: ignored
    r = m.record()
    assert r["dev"] == 0.2
    assert r["safe_fraction"] == 1 / 3


def test_forces_are_grouped_by_region_and_averaged_over_contact_steps():
    m = EpisodeMetrics(0.02)
    m.add(StepResult((_contact("hands", 10.0), _contact("arms", 20.0)), ()), 0.0, 0.0)
    m.add(StepResult((_contact("arms", 50.0),), ()), 0.0, 0.0)
    r = m.record()
    assert r["force_mean_by_region"]["arms"] == (30.0 + 50.0) / 2
    assert r["force_peak_by_region"]["arms"] == 50.0
    assert r["time_in_contact_s_by_region"]["arms"] == 2 * 0.02


def test_table_has_a_row_per_level_and_method():
    records = [{"task": "reach", "level": lvl, "method": m, "seed": s, "cf": s % 2, "dev": 0.01 * s}
               for lvl in ("easy", "hard") for m in ("blind", "teacher") for s in range(4)]
    stats = cell_statistics(records)
    assert stats[("reach", "easy", "blind")]["cf"] == 0.5
    table = format_table(records, "recal eval ...")
    rows = [line for line in table.splitlines() if line.startswith("| Easy") or line.startswith("| Hard")]
    assert len(rows) == 4


def test_stalled_locomotion_episodes_are_counted_per_cell():
    records = [{"task": "adaptive-arm", "level": "hard", "method": m, "seed": s, "cf": 1, "dev": 0.1,
                "progress": p} for m, ps in (("teacher", (1.0, 0.5, 0.99)), ("teacher-mpc", (1.0, 0.97, 0.99)))
               for s, p in enumerate(ps)]
    records.append({"task": "reach", "level": "hard", "method": "teacher", "seed": 0, "cf": 1, "dev": 0.01,
                    "progress": None})
    stats = cell_statistics(records)
    assert stats[("adaptive-arm", "hard", "teacher")]["stalled"] == 1
    assert stats[("adaptive-arm", "hard", "teacher-mpc")]["stalled"] == 0
    assert stats[("reach", "hard", "teacher")]["stalled"] == 0
    table = format_table(records)
    stall_rows = table.split("Stalled locomotion episodes")[1].splitlines()
    assert "| Hard | teacher | 1/3 |" in stall_rows and "| Hard | teacher-mpc | 0/3 |" in stall_rows


def test_a_students_training_seeds_share_one_row_with_their_spread_and_teachers():
    cf_by_seed = {0: (1, 1, 1, 1), 1: (1, 1, 0, 0), 2: (1, 0, 0, 0)}          # 1.0, 0.5, 0.25
    student = {"checkpoint": "recal-s0.pt", "training_seed": 0, "teachers": ["LocomotionTeacher"]}
    records = [{"task": "frozen-arm", "level": "hard", "method": f"recal@{k}", "seed": s, "cf": c, "dev": 0.1,
                "progress": 1.0, "student": dict(student, checkpoint=f"recal-s{k}.pt", training_seed=k)}
               for k, cfs in cf_by_seed.items() for s, c in enumerate(cfs)]
    records += [{"task": "frozen-arm", "level": "hard", "method": "teacher", "seed": s, "cf": 1, "dev": 0.1,
                 "progress": 1.0} for s in range(4)]
    table = format_table(records)
    spread = np.std([1.0, 0.5, 0.25], ddof=1)
    # records from before success: a locomotion one's is derived (CF, and the path completed)
    mean = f"{np.mean([1.0, 0.5, 0.25]):.2f} ± {spread:.2f}"
    assert f"| Hard | recal (3 seeds) | {mean} | {mean} |" in table
    assert "| Hard | teacher | 1.00 | 1.00 |" in table
    assert "recal@1: `recal-s1.pt` (training seed 1), labelled by LocomotionTeacher" in table
    assert "| Hard | recal (3 seeds) | 0/12 |" in table


def test_method_names_with_training_seeds_are_parsed_and_checked():
    from recal.evaluations.methods import checkpoint_path, parse_method, student_checkpoint

    assert parse_method("recal+shield@2") == ("recal+shield", 2)
    assert parse_method("teacher") == ("teacher", None)
    assert student_checkpoint("recal+shield@2").name == "recal-s2.pt"
    assert student_checkpoint("voxel") == checkpoint_path("voxel")
    for bad in ("teacher@1", "recal@x", "nope"):
        with pytest.raises(ValueError, match="methods"):
            parse_method(bad)


def test_reach_base_drift_is_tabled_per_cell_mean_and_largest():
    records = [{"task": "reach", "level": "hard", "method": m, "seed": s, "cf": 1, "dev": 0.01, "progress": None,
                "base_drift_m": d} for m, ds in (("teacher", (0.0, 0.0)), ("recal+shield", (0.1, 0.3)))
               for s, d in enumerate(ds)]
    records.append({"task": "reach", "level": "hard", "method": "blind", "seed": 0, "cf": 0, "dev": 0.02})  # older record
    stats = cell_statistics(records)
    assert stats[("reach", "hard", "recal+shield")]["drift"] == pytest.approx(0.2)
    assert stats[("reach", "hard", "recal+shield")]["drift_max"] == pytest.approx(0.3)
    assert stats[("reach", "hard", "blind")]["drift"] is None
    table = format_table(records)
    drift_rows = table.split("Base drift")[1].splitlines()
    assert "| Hard | recal+shield | 0.200 / 0.300 |" in drift_rows
    assert "| Hard | blind | - |" in drift_rows
