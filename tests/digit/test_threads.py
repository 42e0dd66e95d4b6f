"""A control loop runs on the threads it is given: ``use_threads`` sets torch's, every BLAS /
OpenMP library's and numba's pool, and bad counts are refused by name."""

import subprocess
import sys

import pytest

from recal.digit.threads import threads_in_use, use_threads

CHILD = """
import json, numpy, torch
from recal.digit.threads import use_threads, threads_in_use
before = threads_in_use()
after = use_threads({n})
print(json.dumps([before, after, threads_in_use()]))
"""


@pytest.mark.parametrize("n", [1, 2])
def test_every_pool_takes_the_count_and_keeps_it(n):
    import json

    # a fresh interpreter: the pools start at the library defaults (every core)
    out = subprocess.run([sys.executable, "-c", CHILD.format(n=n)], capture_output=True, text=True, check=True,
                         env={"PATH": "", "OMP_NUM_THREADS": "2"})
    before, after, later = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(after) >= {"torch", "numba"} and len(after) >= 3  # torch, numba and at least one BLAS / OpenMP pool
    assert all(v == n for v in after.values()), after
    assert later == after  # the limits stay after the call


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_a_bad_count_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="threads"):
        use_threads(bad)


def test_eval_config_and_cli_refuse_a_bad_count():
    from recal.evaluations.methods import EvalConfig

    with pytest.raises(ValueError, match="threads"):
        EvalConfig(threads=0)
    res = subprocess.run([sys.executable, "-m", "recal.evaluations.cli", "eval", "--methods", "blind", "--tasks",
                          "frozen-arm", "--levels", "easy", "--episodes", "1", "--out", "unused", "--threads", "0"],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "threads" in res.stderr and "Traceback" not in res.stderr


def test_busy_processes_spin_and_are_stopped():
    import time

    from recal.evaluations.bench import busy_processes

    with busy_processes(2) as spinners:
        time.sleep(0.2)
        assert len(spinners) == 2 and all(p.poll() is None for p in spinners)  # still spinning
    assert all(p.poll() is not None for p in spinners)
    with pytest.raises(ValueError, match="busy"):
        with busy_processes(-1):
            pass
    assert threads_in_use()["torch"] >= 1
