"""The results table, laid out like Table I of the paper: rows level x method, columns
task x {CF, Dev}. Cells give the mean over episodes; Dev is the mean of the per-episode
Dev over episodes that had any safe step.

A student evaluated at several training seeds (methods ``recal@0``, ``recal@1``, ...) is one
row, ``recal (3 seeds)``: CF is the mean over seeds of each seed's CF, +- the standard
deviation over seeds; Dev the mean over seeds. A footnote names each student's checkpoints
and the teachers that labelled its data."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from .episodes import TASKS
from .locomotion_scenes import LEVELS
from .metrics import STALL_PROGRESS, stalled

TASK_TITLES = {"adaptive-arm": "Adaptive-arm loco.", "frozen-arm": "Frozen-arm loco.", "carrying": "Object carrying",
               "reach": "Stationary reach", "reach-held": "Reach w/ held obj."}


def cell_statistics(records: list[dict]) -> dict:
    """(task, level, method) -> {cf, dev, n, cf_std_err} over the records."""
    groups = defaultdict(list)
    for r in records:
        groups[(r["task"], r["level"], r["method"])].append(r)
    out = {}
    for key, rs in groups.items():
        cf = np.array([r["cf"] for r in rs], dtype=float)
        devs = [r["dev"] for r in rs if r["dev"] is not None]
        drift = [r["base_drift_m"] for r in rs if r.get("base_drift_m") is not None]
        out[key] = {
            "drift": float(np.mean(drift)) if drift else None,
            "drift_max": float(np.max(drift)) if drift else None,
            "cf": float(cf.mean()),
            "cf_se": float(cf.std(ddof=1) / np.sqrt(len(cf))) if len(cf) > 1 else 0.0,
            "dev": float(np.mean(devs)) if devs else None,
            "n": len(rs),
            "stalled": sum(stalled(r) for r in rs),
        }
    return out


def method_rows(methods: list[str]) -> dict[str, list[str]]:
    """Table rows in order: row label -> the methods it merges (a student's seeds together)."""
    groups: dict[str, list[str]] = {}
    for m in methods:
        groups.setdefault(m.partition("@")[0] if "@" in m else m, []).append(m)
    return {(f"{base} ({len(ms)} seeds)" if len(ms) > 1 else ms[0]): ms for base, ms in groups.items()}


def merge_seeds(cells: list[dict]) -> dict:
    """One cell from the same cell of several training seeds: CF mean and spread over seeds."""
    if len(cells) == 1:
        return dict(cells[0], cf_seed_std=None)
    cf = np.array([c["cf"] for c in cells])
    devs = [c["dev"] for c in cells if c["dev"] is not None]
    drift = [c["drift"] for c in cells if c.get("drift") is not None]
    drift_max = [c["drift_max"] for c in cells if c.get("drift_max") is not None]
    return {"cf": float(cf.mean()), "cf_seed_std": float(cf.std(ddof=1)), "dev": float(np.mean(devs)) if devs else None,
            "drift": float(np.mean(drift)) if drift else None, "drift_max": max(drift_max) if drift_max else None,
            "n": sum(c["n"] for c in cells), "stalled": sum(c["stalled"] for c in cells), "seeds": len(cells)}


def _students_note(records: list[dict]) -> list[str]:
    seen: dict[str, dict] = {}
    for r in records:
        if r.get("student"):
            seen.setdefault(r["method"], r["student"])
    if not seen:
        return []
    parts = []
    for method, info in seen.items():
        teachers = ", ".join(info.get("teachers") or ["unknown (no json beside the checkpoint)"])
        parts.append(f"{method}: `{info['checkpoint']}` (training seed {info.get('training_seed')}), labelled by {teachers}")
    return ["", "Students and the teachers that labelled their data: " + "; ".join(parts) + "."]


def format_table(records: list[dict], command: str | None = None) -> str:
    stats = cell_statistics(records)
    tasks = [t for t in TASKS if any(k[0] == t for k in stats)]
    levels = [l for l in LEVELS if any(k[1] == l for k in stats)]
    methods = list(dict.fromkeys(r["method"] for r in records))
    rows = method_rows(methods)

    def cell(task, level, members):
        found = [stats[(task, level, m)] for m in members if (task, level, m) in stats]
        return merge_seeds(found) if found else None

    lines = []
    if command:
        lines.append(f"`{command}`")
        lines.append("")
    header = "| Level | Method | " + " | ".join(f"{TASK_TITLES[t]} CF | Dev" for t in tasks) + " |"
    lines.append(header)
    lines.append("|" + "---|" * (2 + 2 * len(tasks)))
    for level in levels:
        for label, members in rows.items():
            cells = []
            for t in tasks:
                s = cell(t, level, members)
                if s is None:
                    cells += ["-", "-"]
                    continue
                cells.append(f"{s['cf']:.2f}" + ("" if s["cf_seed_std"] is None else f" ± {s['cf_seed_std']:.2f}"))
                cells.append("-" if s["dev"] is None else f"{s['dev']:.3f}")
            lines.append(f"| {level.capitalize()} | {label} | " + " | ".join(cells) + " |")
    n = sorted({s["n"] for s in stats.values()})
    wbcs = sorted({r.get("wbc", "servo") for r in records})
    wbc_text = {"servo": "the servoed stand-in (`ServoWBC`)",
                "legged": "the learned legged policy (`LeggedWBC`) on the full Digit V3 model; a fall counts as not "
                          "collision-free"}
    falls = {m: sum(bool(r.get("fell")) for r in records if r["method"] == m) for m in methods}
    lines.append("")
    lines.append(f"Episodes per cell: {', '.join(map(str, n))}. CF: collision-free success; Dev: planar velocity "
                 "error [m/s] (locomotion) or hand-to-target distance [m] (reach), over safe steps only "
                 "(no contact, clearance above 0.05 m in locomotion, 0.02 m in reach). WBC: "
                 + "; ".join(wbc_text[w] for w in wbcs) + ".")
    if any(len(ms) > 1 for ms in rows.values()):
        lines.append("Rows with several training seeds: CF is the mean over seeds ± the standard deviation over "
                     "seeds (episodes per cell are per seed).")
    if "legged" in wbcs:
        lines.append("Falls: " + ", ".join(f"{m} {k}" for m, k in falls.items()) + ".")
    lines.extend(_students_note(records))
    loco = [t for t in tasks if any(r.get("progress") is not None for r in records if r["task"] == t)]
    if loco:
        lines.append("")
        lines.append(f"Stalled locomotion episodes (ended short of {STALL_PROGRESS:.0%} of the path), of each cell's:")
        lines.append("")
        lines.append("| Level | Method | " + " | ".join(TASK_TITLES[t] for t in loco) + " |")
        lines.append("|" + "---|" * (2 + len(loco)))
        for level in levels:
            for label, members in rows.items():
                cells = [("-" if (s := cell(t, level, members)) is None else f"{s['stalled']}/{s['n']}")
                         for t in loco]
                lines.append(f"| {level.capitalize()} | {label} | " + " | ".join(cells) + " |")
    reach = [t for t in tasks if any(r.get("base_drift_m") is not None for r in records if r["task"] == t)]
    if reach:
        lines.append("")
        lines.append("Base drift in the reach tasks (the base is asked to stand still; the hand targets are in the "
                     "base frame, so Dev alone would not show a base that moves away): mean / largest planar "
                     "distance [m] of the base from its start, per episode, of each cell's:")
        lines.append("")
        lines.append("| Level | Method | " + " | ".join(TASK_TITLES[t] for t in reach) + " |")
        lines.append("|" + "---|" * (2 + len(reach)))
        for level in levels:
            for label, members in rows.items():
                cells = [("-" if (s := cell(t, level, members)) is None or s["drift"] is None
                          else f"{s['drift']:.3f} / {s['drift_max']:.3f}") for t in reach]
                lines.append(f"| {level.capitalize()} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
