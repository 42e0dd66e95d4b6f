"""A run killed with SIGKILL takes its local workers with it (``backends.die_with``).

Found in a real run: ``recal train student`` killed during its first collection left the two
collect workers running for 40 minutes, and they wrote their shards into the folder a new run was
filling, so the data's manifest named steps its shards did not hold.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")

RUNS = {
    "collect": "from recal.evaluations.collect import run_collect\n"
               "run_collect('frozen-arm', 'easy', 40, seed=3, workers=2, out={out!r}, progress=False)",
    "eval": "from pathlib import Path\nfrom recal.evaluations.runner import run_eval\n"
            "run_eval('teacher', 'frozen-arm', 'easy', 40, 1, 2, Path({out!r}))",
}


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has ended; only its parent's wait is missing


@pytest.mark.parametrize("run", sorted(RUNS))
def test_a_killed_run_leaves_no_worker_running(run, tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", RUNS[run].format(out=str(tmp_path / "out"))],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2:
            workers = [c for c in _children(proc.pid) if _alive(c)]
            if proc.poll() is not None:
                pytest.fail(f"the {run} ended before its workers were seen")
            time.sleep(0.2)
        assert len(workers) >= 2, f"the {run} started no 2 workers in 120 s"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 10  # the 40 episodes take minutes: only a worker that dies ends this soon
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), f"workers {workers} outlived the killed {run}"
    finally:
        if proc.poll() is None:
            proc.kill()
