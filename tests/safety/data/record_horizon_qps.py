"""Writes horizon_qps.npz: real horizon QPs of the predictive teacher on Hard locomotion episodes.

    .venv/bin/python tests/safety/data/record_horizon_qps.py

One Hard episode (seed 0) of each locomotion task with ``PredictiveLocomotionTeacher`` (DAQP,
the default backend), every horizon QP recorded with the warm start the filter gave it
(``recal.evaluations.bench.record_horizon_problems``); kept: the problems with the most barrier
rows, those whose answer moves the first command most, and an even spread over the episodes,
:data:`KEEP` in all (kept small: the file is committed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recal.evaluations.bench import record_horizon_problems
from recal.safety.predictive import save_horizon_problems

KEEP = 24
OUT = Path(__file__).with_name("horizon_qps.npz")


def _selection(recorder) -> list[int]:
    problems = recorder.problems
    answers = [recorder.inner.solve(p, w) for p, w in zip(problems, recorder.warm_starts)]
    most_rows = np.argsort([-len(p.lower) for p in problems], kind="stable")[: KEEP // 3]
    largest_step = np.argsort([-np.max(np.abs(a.dU[:3])) for a in answers], kind="stable")[: KEEP // 3]
    chosen = list(dict.fromkeys([*most_rows.tolist(), *largest_step.tolist()]))
    spread = np.linspace(0, len(problems) - 1, 3 * KEEP).astype(int)
    for i in spread.tolist():
        if len(chosen) >= KEEP:
            break
        if i not in chosen:
            chosen.append(i)
    return sorted(chosen)


def main() -> None:
    recorder = record_horizon_problems()
    keep = _selection(recorder)
    save_horizon_problems(OUT, [recorder.problems[i] for i in keep], [recorder.warm_starts[i] for i in keep])
    print(f"{len(keep)} of {len(recorder.problems)} problems -> {OUT} ({OUT.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
