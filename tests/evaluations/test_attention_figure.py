"""The attention figure: moment choice and the per-moment summary, on a synthetic trace."""

import numpy as np
import pytest

from recal.evaluations.cli import main
from recal.evaluations.figures import attention_moments, plot_attention_trace


def test_moments_are_the_nearest_approach_of_each_quarter():
    clearance = np.full(40, 0.3)
    clearance[[3, 17, 25, 38]] = [0.1, 0.05, 0.2, 0.0]
    assert attention_moments(clearance) == [3, 17, 25, 38]


def test_summary_reports_sink_and_attention_near_each_hand(tmp_path):
    n, steps = 6, 8
    pts = np.zeros((steps, n, 3), np.float32)
    pts[:, :3] = [[0.5, 0.3, 0.0], [0.55, 0.3, 0.0], [1.5, 0.0, 0.0]]   # two near the left hand
    mask = np.zeros((steps, n), bool)
    mask[:, :3] = True
    queries = np.zeros((steps, 37, 3))
    queries[:, 5] = [0.5, 0.25, 0.0]      # left hand
    queries[:, 8] = [0.5, -0.25, 0.0]     # right hand
    attention = np.zeros((steps, 2, n))
    attention[:, 0, :3] = [0.4, 0.3, 0.1]  # left: 0.7 near, 0.2 sink
    attention[:, 1, 2] = 0.05              # right: on the far point, 0.95 sink
    trace = {"t": np.arange(steps) * 0.02, "points": pts, "mask": mask, "queries": queries,
             "attention": attention, "sink": np.tile([0.2, 0.95], (steps, 1)),
             "clearance": np.linspace(0.3, 0.0, steps)}
    out = tmp_path / "attention.png"
    moments = plot_attention_trace(trace, out, "synthetic")["moments"]
    assert out.stat().st_size > 0 and len(moments) == 4
    assert moments[-1]["t"] == pytest.approx(0.14)  # clearance falls: last step of each quarter
    for m in moments:
        assert m["left_hand_near_points"] == pytest.approx(0.7)
        assert m["right_hand_near_points"] == pytest.approx(0.0)
        assert m["right_hand_sink"] == pytest.approx(0.95)


@pytest.mark.parametrize("argv, field", [
    (["figures", "forces"], "results"),
    (["figures", "attention", "--checkpoint", "missing.pt"], "checkpoint"),
])
def test_figures_cli_names_the_missing_argument(tmp_path, capsys, argv, field):
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", str(tmp_path / "f.png")])
    assert exc.value.code == 2
    assert f"error: {field}" in capsys.readouterr().err


def _force_records(tmp_path):
    import json

    from recal.evaluations.figures import REGION_ORDER

    def record(method, level, arms):
        forces = {r: 0.0 for r in REGION_ORDER}
        forces["arms"] = arms
        return {"method": method, "level": level, "force_mean_by_region": forces}

    records = [record("teacher", "hard", 0.0), record("blind", "hard", 30.0), record("blind", "hard", 10.0),
               record("blind", "easy", 99.0), record("recal@0", "hard", 4.0), record("recal@1", "hard", 8.0)]
    (tmp_path / "results.json").write_text(json.dumps(records))
    return tmp_path


def test_forces_figure_keeps_the_named_methods_in_order(tmp_path):
    from recal.evaluations.figures import plot_forces

    results = _force_records(tmp_path)
    summary = plot_forces(results, tmp_path / "forces.png", "hard", ["recal", "blind"])
    assert list(summary) == ["recal", "blind"]
    assert summary["blind"]["arms"] == pytest.approx(20.0)  # the easy episode is not averaged in
    assert summary["recal"]["arms"] == pytest.approx(6.0)   # its two training seeds pooled
    assert (tmp_path / "forces.png").stat().st_size > 0
    assert set(plot_forces(results, tmp_path / "all.png", "hard")) == {"teacher", "blind", "recal"}


def test_forces_figure_names_a_method_not_in_the_results(tmp_path, capsys):
    results = _force_records(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(["figures", "forces", "--results", str(results), "--methods", "recal,pointnet",
              "--out", str(tmp_path / "f.png")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: methods" in err and "pointnet" in err
