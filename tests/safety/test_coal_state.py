"""Coal's one state carried across queries (``recal.safety.coal_state``): a Box distance
answered after a reset is the one the first query of a fresh process gets (issue 42)."""

import subprocess
import sys

import pytest

#: A box of half-side 1 beside another, 1 m apart along x: the second box's negative half-side
#: faces the first, so the distance is 1 - 1e-10 where Coal inflates it and 1 where it does not.
#: Before it, optionally, a capsule against a turned box: a first Box support query whose
#: direction has no zero component (Coal then never inflates in that process).
_SCRIPT = """
import sys
import numpy as np
import coal
from recal.safety.coal_state import forget_first_box_query

def beside():
    return coal.distance(coal.Box(2, 2, 2), coal.Transform3s(), coal.Box(2, 2, 2),
                         coal.Transform3s(np.eye(3), np.array([3.0, 0.5, 0.25])),
                         coal.DistanceRequest(), coal.DistanceResult())

def turned():
    c, s = np.cos(0.3), np.sin(0.3)
    rx, rz = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    coal.distance(coal.Capsule(0.1, 0.4), coal.Transform3s(), coal.Box(1, 1, 1),
                  coal.Transform3s((rz @ rx @ rz.T @ rx).T, np.array([2.0, 0.3, 0.1])),
                  coal.DistanceRequest(), coal.DistanceResult())

reset = 0
for step in sys.argv[1:]:
    if step == "turned":
        turned()
    elif step == "reset":
        reset = forget_first_box_query()
print(repr(beside()), reset)
"""


def _run(*steps: str) -> tuple[float, int]:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, *steps], check=True, capture_output=True, text=True).stdout
    distance, reset = out.split()
    return float(distance), int(reset)


def test_a_box_distance_after_a_reset_is_the_one_of_a_fresh_process():
    fresh, _ = _run()
    after, reset = _run("turned", "reset")
    assert after == fresh
    if reset == 0:
        pytest.skip("this Coal exports no Box support statics (nothing to reset)")
    assert reset == 2  # without and with swept sphere
    carried, _ = _run("turned")
    assert carried != fresh  # the state the reset forgets: else this test shows nothing
