"""The results table, laid out like Table I of the paper with success first: rows level x
method, columns task x {Success, CF, Dev}. Cells give the mean over episodes; Dev is the mean
of the per-episode Dev over episodes that had any safe step. Success (``metrics``) counts the
task done: the path completed (or a correct stop where nothing can pass), the hands at their
goals; a locomotion record written before it existed has it derived from its CF and progress,
an older reach record shows "-".

A student evaluated at several training seeds (methods ``recal@0``, ``recal@1``, ...) is one
row, ``recal (3 seeds)``: CF is the mean over seeds of each seed's CF, +- the standard
deviation over seeds; Dev the mean over seeds. A footnote names each student's checkpoints
and the teachers that labelled its data."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from .tasks import PLAYABLE_LEVELS, TASKS
from .metrics import STALL_PROGRESS, recorded_success, stalled

TASK_TITLES = {"adaptive-arm": "Adaptive-arm loco.", "frozen-arm": "Frozen-arm loco.", "carrying": "Object carrying",
               "reach": "Stationary reach", "reach-held": "Reach w/ held obj."}


#: record fields that differ between two runs of one episode when the episode itself does not
VOLATILE_FIELDS = ("wall_s",)


#: The fields every record must have: what names its episode (``runner.record_key``).
RECORD_FIELDS = ("task", "level", "method", "seed")


def load_records(path: str | Path) -> list[dict]:
    """The records of ``recal eval``: a results.json (a list), a results.jsonl (one per line; a
    torn last line dropped with a warning, ``results_file``), or a folder holding either
    (results.json preferred). A file that is no list of records, holds none, or has a record
    without one of ``RECORD_FIELDS`` raises ValueError naming the file (and record and field)."""
    from .results_file import read_records

    path = Path(path)
    if path.is_dir():
        path = path / "results.json" if (path / "results.json").exists() else path / "results.jsonl"
    if not path.exists():
        raise ValueError(f"results: {path} does not exist")
    if path.suffix == ".jsonl":
        records = read_records(path)
    else:
        try:
            records = json.loads(path.read_text())
        except ValueError as exc:
            raise ValueError(f"results: {path} is not JSON ({exc})") from exc
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise ValueError(f"results: {path} is not a list of evaluation records")
    if not records:
        raise ValueError(f"results: {path} holds no records")
    for k, r in enumerate(records):
        missing = [f for f in RECORD_FIELDS if f not in r]
        if missing:
            raise ValueError(f"results: {path} record {k} has no {missing[0]!r} (not a recal eval record)")
    return records


def renamed(method: str, rename: dict[str, str]) -> str:
    """``method`` under ``rename`` (old -> new): an exact entry first; else an entry for its
    base name renames every training seed (``recal`` -> ``recal-c30`` makes ``recal@1``
    ``recal-c30@1``)."""
    if method in rename:
        return rename[method]
    base, at, seed = method.partition("@")
    return f"{rename[base]}@{seed}" if at and base in rename else method


def merge_records(record_lists: list[list[dict]], rename: dict[str, str] | None = None) -> list[dict]:
    """One list with each episode once (first-seen order), methods renamed by ``rename``; a
    locomotion record written before success gains it, derived (``metrics.recorded_success``).

    The same episode (:func:`recal.evaluations.runner.record_key`: task, level, method, seed,
    WBC, chest camera) met again is dropped when its result is the same (the fields in
    ``VOLATILE_FIELDS`` aside) and refused, ``ValueError`` naming the episode, when it differs:
    two students under one name must be renamed apart first.
    """
    from .runner import record_key

    rename = rename or {}
    merged: dict[str, dict] = {}
    for records in record_lists:
        for r in records:
            r = dict(r, method=renamed(r["method"], rename))
            if r.get("success") is None and recorded_success(r) is not None:
                r["success"] = recorded_success(r)  # a locomotion record from before success
            key = record_key(r)
            seen = merged.get(key)
            if seen is None:
                merged[key] = r
            elif _result(seen) != _result(r):
                raise ValueError(f"results: episode {key} appears twice with different results "
                                 "(rename one of the methods with --rename OLD=NEW)")
    return list(merged.values())


def _result(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in VOLATILE_FIELDS}


def select_methods(records: list[dict], methods: list[str]) -> list[dict]:
    """The records of ``methods`` (a base name selects its seeds: ``recal`` takes ``recal``,
    ``recal@0``, ``recal@1``...), ordered as ``methods`` (rows come in first-seen order);
    ``ValueError`` naming a method with no record."""
    out = []
    for m in methods:
        mine = [r for r in records if r["method"] == m or r["method"].partition("@")[0] == m and "@" in r["method"]]
        if not mine:
            raise ValueError(f"methods: no record of {m!r}")
        out += mine
    return out


def cell_statistics(records: list[dict]) -> dict:
    """(task, level, method) -> {cf, dev, n, cf_std_err} over the records."""
    groups = defaultdict(list)
    for r in records:
        groups[(r["task"], r["level"], r["method"])].append(r)
    out = {}
    for key, rs in groups.items():
        cf = np.array([r["cf"] for r in rs], dtype=float)
        success = [x for x in map(recorded_success, rs) if x is not None]
        final = [r["final_hand_error_m"] for r in rs if r.get("final_hand_error_m") is not None]
        devs = [r["dev"] for r in rs if r["dev"] is not None]
        drift = [r["base_drift_m"] for r in rs if r.get("base_drift_m") is not None]
        out[key] = {
            "drift": float(np.mean(drift)) if drift else None,
            "drift_max": float(np.max(drift)) if drift else None,
            "cf": float(cf.mean()),
            # success only where every record has it (a mix of old and new records is not a rate)
            "success": float(np.mean(success)) if success and len(success) == len(rs) else None,
            "final_error": float(np.median(final)) if final else None,
            "correct_stops": sum(bool(r.get("correct_stop")) for r in rs),
            "blocked": sum(bool(r.get("blocked")) for r in rs),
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
        return dict(cells[0], cf_seed_std=None, success_seed_std=None)
    cf = np.array([c["cf"] for c in cells])
    success = [c["success"] for c in cells]
    has_success = all(x is not None for x in success)
    finals = [c["final_error"] for c in cells if c.get("final_error") is not None]
    devs = [c["dev"] for c in cells if c["dev"] is not None]
    drift = [c["drift"] for c in cells if c.get("drift") is not None]
    drift_max = [c["drift_max"] for c in cells if c.get("drift_max") is not None]
    return {"cf": float(cf.mean()), "cf_seed_std": float(cf.std(ddof=1)), "dev": float(np.mean(devs)) if devs else None,
            "success": float(np.mean(success)) if has_success else None,
            "success_seed_std": float(np.std(success, ddof=1)) if has_success else None,
            "final_error": float(np.mean(finals)) if finals else None,
            "correct_stops": sum(c.get("correct_stops", 0) for c in cells),
            "blocked": sum(c.get("blocked", 0) for c in cells),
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
        runtime = info.get("runtime") or "eager"
        parts.append(f"{method}: `{info['checkpoint']}` (training seed {info.get('training_seed')}), labelled by {teachers}"
                     + ("" if runtime == "eager" else f", its network in the {runtime} runtime"))
    return ["", "Students and the teachers that labelled their data: " + "; ".join(parts) + "."]


def _stall_note(cell: dict) -> str:
    notes = [f"{cell[k]} {word}" for k, word in (("blocked", "blocked"), ("correct_stops", "correct")) if cell.get(k)]
    return f" ({', '.join(notes)})" if notes else ""


def format_table(records: list[dict], command: str | None = None) -> str:
    stats = cell_statistics(records)
    tasks = [t for t in TASKS if any(k[0] == t for k in stats)]
    levels = [l for l in PLAYABLE_LEVELS if any(k[1] == l for k in stats)]
    methods = list(dict.fromkeys(r["method"] for r in records))
    rows = method_rows(methods)

    def cell(task, level, members):
        found = [stats[(task, level, m)] for m in members if (task, level, m) in stats]
        return merge_seeds(found) if found else None

    lines = []
    if command:
        lines.append(f"`{command}`")
        lines.append("")
    header = "| Level | Method | " + " | ".join(f"{TASK_TITLES[t]} Success | CF | Dev" for t in tasks) + " |"
    lines.append(header)
    lines.append("|" + "---|" * (2 + 3 * len(tasks)))

    def rate(value, spread):
        return "-" if value is None else f"{value:.2f}" + ("" if spread is None else f" ± {spread:.2f}")

    for level in levels:
        for label, members in rows.items():
            cells = []
            for t in tasks:
                s = cell(t, level, members)
                if s is None:
                    cells += ["-", "-", "-"]
                    continue
                cells.append(rate(s["success"], s["success_seed_std"]))
                cells.append(rate(s["cf"], s["cf_seed_std"]))
                cells.append("-" if s["dev"] is None else f"{s['dev']:.3f}")
            lines.append(f"| {level.capitalize()} | {label} | " + " | ".join(cells) + " |")
    n = sorted({s["n"] for s in stats.values()})
    wbcs = sorted({r.get("wbc", "servo") for r in records})
    wbc_text = {"servo": "the servoed stand-in (`ServoWBC`)",
                "legged": "the learned legged policy (`LeggedWBC`) on the full Digit V3 model; a fall counts as not "
                          "collision-free"}
    falls = {m: sum(bool(r.get("fell")) for r in records if r["method"] == m) for m in methods}
    lines.append("")
    lines.append(f"Episodes per cell: {', '.join(map(str, n))}. Success: the task done - collision-free and the "
                 f"path completed (at least {STALL_PROGRESS:.0%} of it, or a correct stop where nothing can pass), "
                 "or collision-free with both hands within the goal tolerance at the end (5 cm, or the analytic "
                 "teacher's own final error + 1 cm where the goal is tight). CF: collision-free; Dev: planar "
                 "velocity error [m/s] (locomotion) or hand-to-target distance [m] (reach), over safe steps only "
                 "(no contact, clearance above 0.05 m in locomotion, 0.02 m in reach). WBC: "
                 + "; ".join(wbc_text[w] for w in wbcs) + ".")
    if any(len(ms) > 1 for ms in rows.values()):
        lines.append("Rows with several training seeds: CF is the mean over seeds ± the standard deviation over "
                     "seeds (episodes per cell are per seed).")
    if "legged" in wbcs:
        lines.append("Falls: " + ", ".join(f"{m} {k}" for m, k in falls.items()) + ".")
    lines.extend(_students_note(records))
    def side_table(title: str, columns: list[str], text) -> None:
        """A level x method table of one quantity per task (``text(cell)``; "-" where no cell)."""
        if not columns:
            return
        lines.extend(["", title, "", "| Level | Method | " + " | ".join(TASK_TITLES[t] for t in columns) + " |",
                      "|" + "---|" * (2 + len(columns))])
        for level in levels:
            for label, members in rows.items():
                cells = [("-" if (s := cell(t, level, members)) is None else text(s)) for t in columns]
                lines.append(f"| {level.capitalize()} | {label} | " + " | ".join(cells) + " |")

    def having(field: str) -> list[str]:
        return [t for t in tasks if any(r.get(field) is not None for r in records if r["task"] == t)]

    side_table(f"Stalled locomotion episodes (ended short of {STALL_PROGRESS:.0%} of the path), of each cell's; "
               "in brackets how many of them the method reported blocked (its filter held the command back "
               "against an obstacle through the last second) and the correct stops (a scene nothing can pass, "
               "no contact):", having("progress"), lambda s: f"{s['stalled']}/{s['n']}" + _stall_note(s))
    side_table("Final hand error in the reach tasks: the median over episodes of the larger distance [m] "
               "of the two hands to their goals at the end:", having("final_hand_error_m"),
               lambda s: "-" if s["final_error"] is None else f"{s['final_error']:.3f}")
    side_table("Base drift in the reach tasks (the base is asked to stand still; the hand targets are in the "
               "base frame, so Dev alone would not show a base that moves away): mean / largest planar "
               "distance [m] of the base from its start, per episode, of each cell's:", having("base_drift_m"),
               lambda s: "-" if s["drift"] is None else f"{s['drift']:.3f} / {s['drift_max']:.3f}")
    return "\n".join(lines) + "\n"
