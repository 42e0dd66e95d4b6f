"""``recal figures forces``: mean contact force per body region on the Hard tasks, one bar
group per method (the paper's force figure)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

REGION_ORDER = ("torso", "hips", "arms", "legs", "held_object")


def force_summary(records: list[dict], level: str = "hard", pool_seeds: bool = False) -> dict[str, dict[str, float]]:
    """method -> region -> mean force [N] over the level's episodes (0 where never in contact).
    ``pool_seeds``: a student's training seeds (``pointnet@0``, ``pointnet@1``, ...) count as one
    method (``pointnet``)."""
    sums: dict = defaultdict(lambda: defaultdict(float))
    counts: dict = defaultdict(int)
    for r in records:
        if r["level"] != level:
            continue
        method = r["method"].split("@")[0] if pool_seeds else r["method"]
        counts[method] += 1
        for region, force in r["force_mean_by_region"].items():
            sums[method][region] += force
    return {m: {reg: sums[m][reg] / counts[m] for reg in REGION_ORDER} for m in counts}


def plot_forces(results_dir: Path, out: Path, level: str = "hard", methods: list[str] | None = None) -> dict:
    """Bars of ``force_summary`` per region, one per method: ``methods`` in that order (None:
    every method of the level in the results; a student's training seeds pooled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = json.loads((Path(results_dir) / "results.json").read_text())
    summary = force_summary(records, level, pool_seeds=True)
    if methods is None:
        methods = list(summary)
    else:
        missing = [m for m in methods if m not in summary]
        if missing or not methods:
            raise ValueError(f"methods: {missing or methods} not among the {level} results "
                             f"({', '.join(summary) or 'none'})")
        summary = {m: summary[m] for m in methods}
    x = np.arange(len(REGION_ORDER))
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k, m in enumerate(methods):
        ax.bar(x + (k - (len(methods) - 1) / 2) * width, [summary[m][r] for r in REGION_ORDER], width, label=m)
    ax.set_xticks(x, [r.replace("_", " ") for r in REGION_ORDER])
    ax.set_ylabel("mean contact force per episode [N]")
    ax.set_title(f"Contact force by body region, {level.capitalize()} tasks")
    ax.legend(fontsize="small", ncol=1 + len(methods) // 8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return summary


# ------------------------------------------------------------------------------ attention
HAND_QUERIES = {"left_hand": 5, "right_hand": 8}  # indices in digit.queries.QUERY_NAMES


def attention_trace(checkpoint: str, task: str = "adaptive-arm", level: str = "hard", seed: int = 0) -> dict:
    """Play one episode with the student of ``checkpoint`` and keep, per control step, the
    cloud, the query points, the hands' attention over the points and on the sink, and the
    privileged clearance (for choosing the moments; the student never reads it)."""
    from recal.digit import DigitKinematics
    from recal.learning import StudentAdapter

    from .tasks import make_episode
    from .runner import ClearanceMonitor, make_simulator, play

    kin = DigitKinematics()
    episode = make_episode(task, level, seed, kin)
    from recal.learning.student import sensor_config

    sim = make_simulator(episode, "recal", seed, sensors=sensor_config(checkpoint))  # the cameras of its data
    student = StudentAdapter.load(checkpoint, return_attention=True)
    if not student.return_attention:
        raise ValueError(f"checkpoint: {checkpoint} is not a RECAL-encoder student (no attention)")
    monitor = ClearanceMonitor(sim)
    hands = list(HAND_QUERIES.values())
    trace: dict[str, list] = {k: [] for k in ("t", "points", "mask", "queries", "attention", "sink")}
    clearance = [monitor()]  # before each step: what the robot was at when the student looked
    for step in play(episode, sim, student):
        seen, info = step.observation, step.info
        trace["t"].append(step.t)
        # a memory student attends over its remembered cloud, not the sensor's
        trace["points"].append(np.array(seen.points if info.points is None else info.points))
        trace["mask"].append(np.array(seen.points_mask if info.points_mask is None else info.points_mask))
        trace["queries"].append(seen.queries.copy())
        trace["attention"].append(info.attention[hands])
        trace["sink"].append(info.sink[hands])
        clearance.append(monitor())
    trace["clearance"] = clearance[:-1]
    return {k: np.asarray(v) for k, v in trace.items()}


def attention_moments(clearance: np.ndarray, n: int = 4) -> list[int]:
    """One step per n-th of the episode: where the robot is nearest an obstacle in it."""
    bounds = np.linspace(0, len(clearance), n + 1).astype(int)
    return [int(a + np.argmin(clearance[a:b])) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def plot_attention(checkpoint: str, out: Path, task: str = "adaptive-arm", level: str = "hard",
                   seed: int = 0) -> dict:
    """The paper's attention figure: left-hand (blue) and right-hand (red) attention over the
    egocentric cloud at four moments of a locomotion episode, top view in the base frame.
    Returns, per moment, the time, clearance, and each hand's weight on the sink and on the
    points within 0.3 m of it."""
    from recal.digit.threads import use_threads

    use_threads(1)  # batch-1 inference: more threads only oversubscribe
    trace = attention_trace(checkpoint, task, level, seed)
    return plot_attention_trace(trace, out, f"{task} {level} (seed {seed})") | {
        "checkpoint": str(checkpoint), "task": task, "level": level, "seed": seed}


def plot_attention_trace(trace: dict, out: Path, label: str) -> dict:
    """The figure of :func:`plot_attention` from an :func:`attention_trace`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    moments = attention_moments(trace["clearance"])
    fig, axes = plt.subplots(1, len(moments), figsize=(4 * len(moments), 4.2), squeeze=False)
    summary = []
    # one colour scale for the whole figure, so a spread-out (uniform) attention looks faint
    top = max(float(max((trace["attention"][k][:, trace["mask"][k]].max(initial=0.0) for k in moments),
                        default=0.0)), 1e-6)
    for ax, k in zip(axes[0], moments):
        pts, mask, qs = trace["points"][k][trace["mask"][k]], trace["mask"][k], trace["queries"][k]
        ax.scatter(pts[:, 0], pts[:, 1], s=2, c="0.8", linewidths=0)
        row = {"t": float(trace["t"][k]), "clearance_m": float(trace["clearance"][k])}
        for h, (name, color) in enumerate((("left_hand", "tab:blue"), ("right_hand", "tab:red"))):
            w = trace["attention"][k][h][mask]
            if len(pts):
                rgba = np.tile(matplotlib.colors.to_rgba(color), (len(pts), 1))
                rgba[:, 3] = np.clip(w / top, 0.0, 1.0)
                ax.scatter(pts[:, 0], pts[:, 1], s=4 + 40 * w / top, c=rgba, linewidths=0)
            hand = qs[HAND_QUERIES[name]]
            ax.plot(hand[0], hand[1], marker="o", ms=7, mec="k", c=color)
            near = np.linalg.norm(pts - hand, axis=1) < 0.3
            row[f"{name}_sink"] = float(trace["sink"][k][h])
            row[f"{name}_near_points"] = float(w[near].sum())
        body = qs[:13]
        ax.plot(body[:, 0], body[:, 1], "k.", ms=4)
        ax.set_xlim(-0.6, 2.0)
        ax.set_ylim(-1.3, 1.3)
        ax.set_aspect("equal")
        ax.set_title(f"t = {row['t']:.1f} s, clearance {row['clearance_m']:.2f} m\n"
                     f"sink L {row['left_hand_sink']:.2f}  R {row['right_hand_sink']:.2f}", fontsize=9)
        ax.set_xlabel("x (base) [m]")
        summary.append(row)
    axes[0][0].set_ylabel("y (base) [m]")
    fig.suptitle(f"Hand-query attention, {label}", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return {"moments": summary}
