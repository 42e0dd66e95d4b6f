"""``recal figures forces``: mean contact force per body region on the Hard tasks, one bar
group per method (the paper's force figure)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

REGION_ORDER = ("torso", "hips", "arms", "legs", "held_object")


def force_summary(records: list[dict], level: str = "hard") -> dict[str, dict[str, float]]:
    """method -> region -> mean force [N] over the level's episodes (0 where never in contact)."""
    sums: dict = defaultdict(lambda: defaultdict(float))
    counts: dict = defaultdict(int)
    for r in records:
        if r["level"] != level:
            continue
        counts[r["method"]] += 1
        for region, force in r["force_mean_by_region"].items():
            sums[r["method"]][region] += force
    return {m: {reg: sums[m][reg] / counts[m] for reg in REGION_ORDER} for m in counts}


def plot_forces(results_dir: Path, out: Path, level: str = "hard") -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = json.loads((Path(results_dir) / "results.json").read_text())
    summary = force_summary(records, level)
    methods = list(summary)
    x = np.arange(len(REGION_ORDER))
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k, m in enumerate(methods):
        ax.bar(x + (k - (len(methods) - 1) / 2) * width, [summary[m][r] for r in REGION_ORDER], width, label=m)
    ax.set_xticks(x, [r.replace("_", " ") for r in REGION_ORDER])
    ax.set_ylabel("mean contact force per episode [N]")
    ax.set_title(f"Contact force by body region, {level.capitalize()} tasks")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return summary
