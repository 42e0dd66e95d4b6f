"""``recal stress``: what each method does under sensor, controller and command faults.

Methods x faults (``recal.evaluations.faults``) x tasks on one level (Hard by default) x
episodes, on the test split's seeds (``--seed 0``, as the published tables; nothing here is
tuned). A fault that cannot reach a method (a sensor fault and a privileged teacher, which
reads the scene, not the cameras) is not played and shows as ``n/a``.

An episode that raises is a finding, not a crash: its record carries ``error`` (the
exception, one line) and counts as not collision-free, and the run goes on. The records go to
``OUT/results.jsonl`` as they finish (resumable, one writer: ``ResultsFile``), then
``OUT/results.json``, ``OUT/table.md`` (CF and success per method and fault, which faults
each method tolerates) and ``OUT/stress.png`` (CF against each fault's severity).

A method *tolerates* a fault when its collision-free rate under it is at most ``TOLERANCE``
below its rate without it, over the same episodes, and no episode raised.
"""

from __future__ import annotations

import functools
import traceback
from collections import defaultdict
from pathlib import Path

from recal.digit.threads import use_threads

from .backends import Backend
from .faults import FAULTS, Fault, get_fault
from .methods import METHOD_NAMES, EvalConfig, applies, needs_perception, parse_method
from .runner import _expand, check_grid, check_methods, output_folder, play_jobs, record_key, run_episode
from .tasks import PLAYABLE_LEVELS, TASK_NAMES, plays

#: the methods of the stress table: the teachers, the student, and the shield behind each
STRESS_METHODS = "teacher,teacher-mpc,recal,recal+shield,blind+shield"
#: a drop in CF [fraction of episodes] a method tolerates (about one standard error at 100 episodes)
TOLERANCE = 0.05


def stress_key(record: dict) -> str:
    """The episode and fault a record is of (the resume key)."""
    return f"{record_key(record)}/{record.get('fault', 'none')}"


def _job_key(job, config: EvalConfig) -> str:
    task, level, method, seed, fault = job
    return stress_key({"task": task, "level": level, "method": method, "seed": seed, "wbc": config.wbc,
                       "chest_pitch": config.chest_pitch, "fault": fault})


def _worker(job, config: EvalConfig) -> dict:
    """One episode under its fault; an exception becomes the record's ``error``."""
    use_threads(config.threads)
    task, level, method, seed, fault = job
    try:
        return run_episode(task, level, seed, method, config=config, fault=get_fault(fault))
    except Exception as exc:  # noqa: BLE001 - counted in the table: the stress test's finding
        return {"task": task, "level": level, "method": method, "seed": seed, "wbc": config.wbc,
                "chest_pitch": config.chest_pitch, "fault": fault, "cf": 0, "success": 0,
                "error": f"{type(exc).__name__}: {' '.join(str(exc).split())}",
                "traceback": traceback.format_exc(limit=-4)}


def stress_jobs(methods: list[str], faults: list[str], tasks: list[str], level: str, episodes: int, seed: int,
                config: EvalConfig) -> list[tuple]:
    """(task, level, method, seed, fault) of every episode to play: those a method applies to
    and its faults can reach."""
    return [(t, level, m, seed * 10000 + k, f) for m in methods for f in faults for t in tasks
            for k in range(episodes)
            if applies(m, t) and plays(t, level) and get_fault(f).not_applicable(needs_perception(m), config.wbc) is None]


def run_stress(methods: str = STRESS_METHODS, faults: str = "all", tasks: str = "all", level: str = "hard",
               episodes: int = 20, seed: int = 0, workers: int = 2, out: Path = Path("runs/stress"),
               config: EvalConfig = EvalConfig(), backend: str = "local", address: str | None = None) -> list[dict]:
    """Play the grid (resuming from ``out/results.jsonl``) and write results.json."""
    check_grid(episodes, seed, workers)
    method_list = _expand(methods, METHOD_NAMES, "methods", check=parse_method)
    fault_list = _expand(faults, tuple(FAULTS), "faults")
    if "none" not in fault_list:
        fault_list.insert(0, "none")  # the reference every fault is compared with
    task_list = _expand(tasks, TASK_NAMES, "tasks")
    if level not in PLAYABLE_LEVELS:
        raise ValueError(f"level: unknown {level!r} (expected one of {', '.join(PLAYABLE_LEVELS)})")
    check_methods(method_list, config)
    jobs = stress_jobs(method_list, fault_list, task_list, level, episodes, seed, config)
    if not jobs:
        raise ValueError(f"methods: none of {method_list} applies to the tasks {task_list}")
    return play_jobs(jobs, functools.partial(_worker, config=config), output_folder(out),
                     Backend(backend, workers, address), functools.partial(_job_key, config=config), stress_key,
                     desc="stress episodes")


# ---------------------------------------------------------------------------- the table
def stress_summary(records: list[dict]) -> dict:
    """method -> fault -> {episodes, cf, success, errors, command_faults, infeasible_steps,
    min_distance, tolerated}: rates over the fault's episodes; ``tolerated`` compares CF with
    the same method's ``none`` episodes of the same seeds (None for ``none`` itself)."""
    cells: dict = defaultdict(lambda: defaultdict(list))
    for r in records:
        cells[r["method"]][r.get("fault", "none")].append(r)
    summary: dict = {}
    for method, by_fault in cells.items():
        reference = {(r["task"], r["seed"]): r for r in by_fault.get("none", [])}
        summary[method] = {}
        for fault, rs in by_fault.items():
            n = len(rs)
            errors = sum("error" in r for r in rs)
            cell = {"episodes": n, "cf": sum(r["cf"] for r in rs) / n, "success": sum(r["success"] for r in rs) / n,
                    "errors": errors, "command_faults": sum(r.get("command_faults", 0) for r in rs),
                    "infeasible_steps": sum(r.get("infeasible_steps", 0) for r in rs),
                    "min_distance": min((r["min_distance"] for r in rs if "min_distance" in r), default=None),
                    "tolerated": None}
            paired = [(r, reference[(r["task"], r["seed"])]) for r in rs if (r["task"], r["seed"]) in reference]
            if fault != "none" and paired:
                drop = sum(ref["cf"] - r["cf"] for r, ref in paired) / len(paired)
                cell["cf_drop"] = drop
                cell["tolerated"] = bool(drop <= TOLERANCE and errors == 0)
            summary[method][fault] = cell
    return summary


def format_stress_table(records: list[dict], command: str | None = None) -> str:
    """table.md: CF (success) per method and fault, then what each method tolerates."""
    summary = stress_summary(records)
    methods = list(dict.fromkeys(r["method"] for r in records))
    faults = [f for f in FAULTS if any(f in summary[m] for m in methods)]
    levels = sorted({r["level"] for r in records})
    tasks = sorted({r["task"] for r in records})
    per_cell = sorted({n for m in methods for n in _episodes_per_task(records, m)})
    lines = ["# Stress: collision-free rate (success) under faults", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [f"Level {', '.join(levels)}; tasks {', '.join(tasks)}; {', '.join(map(str, per_cell))} episodes per "
              f"task and fault; WBC {', '.join(sorted({r.get('wbc', 'servo') for r in records}))}. "
              f"n/a: the fault cannot reach the method (it reads no sensor). A method tolerates a fault "
              f"(yes) when its CF drops by at most {TOLERANCE:.2f} against the same episodes without it and no "
              f"episode raised.", ""]
    lines += ["| fault | kind | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for f in faults:
        row = [f, FAULTS[f].kind]
        for m in methods:
            c = summary[m].get(f)
            if c is None:
                row.append("n/a")
                continue
            mark = "" if c["tolerated"] is None else (" yes" if c["tolerated"] else " **no**")
            err = f" ({c['errors']} raised)" if c["errors"] else ""
            row.append(f"{c['cf']:.2f} ({c['success']:.2f}){mark}{err}")
        lines.append("| " + " | ".join(row) + " |")
    errors = sum("error" in r for r in records)
    held = sum(r.get("command_faults", 0) for r in records)
    lines += ["", f"Episodes: {len(records)}; raised: {errors}; refused upstream commands held by the control "
                  f"loop: {held}.", "", "## Tolerated / not", ""]
    for m in methods:
        yes = [f for f in faults if summary[m].get(f, {}).get("tolerated") is True]
        no = [f for f in faults if summary[m].get(f, {}).get("tolerated") is False]
        lines.append(f"- **{m}**: tolerates {', '.join(yes) or 'none of its faults'}; "
                     + (f"does not tolerate {', '.join(no)}." if no else "no fault it met lowered its CF."))
    lines += ["", "## Steps a filter found no command meeting its rows (feasible=False)", "",
              "| method | " + " | ".join(faults) + " |", "|---|" + "---|" * len(faults)]
    for m in methods:
        lines.append(f"| {m} | " + " | ".join(str(summary[m][f]["infeasible_steps"]) if f in summary[m] else "n/a"
                                            for f in faults) + " |")
    return "\n".join(lines) + "\n"


def _episodes_per_task(records: list[dict], method: str) -> set[int]:
    counts: dict = defaultdict(int)
    for r in records:
        if r["method"] == method:
            counts[(r["task"], r.get("fault", "none"))] += 1
    return set(counts.values())


def plot_stress(records: list[dict], out: Path) -> Path:
    """stress.png: CF against severity, one panel per fault family, one line per method, from
    the fault-free episodes (at the family's ``origin``) to each severity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = stress_summary(records)
    methods = list(dict.fromkeys(r["method"] for r in records))
    colours = {m: f"C{i}" for i, m in enumerate(methods)}  # one colour per method in every panel
    families: dict[str, list[Fault]] = defaultdict(list)
    for f in FAULTS.values():
        if f.family != "none":
            families[f.family].append(f)
    fig, axes = plt.subplots(2, (len(families) + 1) // 2, figsize=(3.0 * ((len(families) + 1) // 2), 6.0),
                             sharey=True, squeeze=False)
    for ax, (family, members) in zip(axes.flat, families.items()):
        members = sorted(members, key=lambda f: f.severity)
        for m in methods:
            if "none" not in summary[m]:
                continue
            points = [(f.severity, summary[m][f.name]["cf"]) for f in members if f.name in summary[m]]
            if points:
                xs, ys = zip((members[0].origin, summary[m]["none"]["cf"]), *points)
                ax.plot(xs, ys, marker="o", label=m, color=colours[m])
        ax.set_title(family, fontsize=9)
        ax.set_xlabel(members[0].unit, fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(families):]:
        ax.axis("off")
    axes.flat[0].set_ylabel("collision-free")
    legend = {}
    for ax in axes.flat:
        legend.update(zip(*reversed(ax.get_legend_handles_labels())))
    fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=len(methods), fontsize=8)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
