"""Every script in examples/ runs (briefly) and writes what it says it writes."""

from __future__ import annotations

import runpy
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_walk_into_a_wall_runs_and_writes_a_gif_per_adapter(tmp_path, capsys):
    module = runpy.run_path(str(EXAMPLES / "walk_into_a_wall.py"), run_name="example")
    module["main"]([str(tmp_path), "--steps", "20"])
    printed = capsys.readouterr().out.strip().split("\n")
    assert len(printed) == 2 and "Blind" in printed[0] and "LocomotionTeacher" in printed[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blind.gif", "locomotionteacher.gif"]
