"""``recal train student --config FILE``: one command from teacher data to a shipped student.

The recipe is one TOML file (:class:`StudentRecipe`; ``learning/configs/`` holds the committed
ones). Its stages, in order, each a folder of the run:

1. ``collect-0``: the teachers act and label (``recal collect``) -> ``data/round-0``;
2. ``distill-0``: a student from scratch on it (``recal distill``) -> ``candidates/round-0``;
3. for each DAgger round r = 1..R: ``collect-r`` (the round r-1 student acts with probability
   ``beta[r-1]``, the teachers label) -> ``data/round-r``, then ``distill-r``: round r-1's
   student fine-tuned on all the data so far -> ``candidates/round-r``;
4. ``average`` (when ``dagger.average_last`` >= 2): the weight average of the last rounds;
5. ``select``: every candidate evaluated on the validation split (``recal eval --seed
   validation.seed``), the best collision-free rate chosen (then success; a tie goes to the later
   candidate);
6. ``export``: the chosen student as ``OUT/<encoder>.pt``, its json naming the recipe (and its
   sha256), the commit, every stage and the validation scores.

Scene splits, by seed (disjoint): training episodes, the collections', are ``10_000_000 + s *
10000 + k`` with s = ``collect.seed + r`` for round r; validation episodes are ``recal eval``'s
``validation.seed * 10000 + k`` (seed >= 1); the test split is ``--seed 0``, the published
tables, which this pipeline never plays (a recipe naming it for validation is refused).

``OUT/manifest.json`` records each stage as it finishes: its inputs and outputs with their
hashes, start and end times and wall time. A rerun on the same folder skips the stages whose
outputs are still there with those hashes and resumes the first that is not (collection and
distillation resume inside a stage too: nothing is lost or counted twice). Each stage runs in a
fresh process, so a resumed run does what an uninterrupted one does: no stage depends on what
the process played before it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing as mp
import os
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

#: the test split: the published tables' seed, never played by the pipeline
TEST_SEED = 0


# ---------------------------------------------------------------------------- the recipe
@dataclass(frozen=True)
class Grid:
    """One collection grid, ``recal collect``'s: every task x level, ``episodes`` scenes each. A
    round may collect several (``grids``), so that short reaches are not outweighed by long walks."""

    tasks: str
    levels: str
    episodes: int


#: a collection seed s plays scenes 10000000 + s * 10000 + k (recal collect), disjoint from the
#: validation and test splits' s * 10000 + k only below this
MAX_COLLECT_SEED = 1000
#: grid k of a round collects with seed collect.seed + round + GRID_SEED_STEP * k
GRID_SEED_STEP = 100


@dataclass(frozen=True)
class CollectRecipe:
    """The teacher-acted collection: ``recal collect``'s grid (``tasks``, ``levels``, ``episodes``,
    or a list of ``grids``) and recording options, and who labels (``loco_teacher``: "teacher",
    the one-step filter, or "teacher-mpc", the predictive one; ``label_margin`` [m]: the analytic
    teachers' extra clearance). The DAgger rounds' collections use the same labellers and sensors."""

    tasks: str = "all"
    levels: str = "all"
    episodes: int = 40
    grids: tuple[Grid, ...] = ()
    seed: int = 2
    memory: bool = True
    chest_pitch: float | None = 30.0
    loco_teacher: str = "teacher"
    label_margin: float = 0.0


@dataclass(frozen=True)
class DistillRecipe:
    """The first student: ``recal distill``'s training from scratch."""

    iterations: int = 1500
    batch_size: int = 16
    lr: float = 1e-4
    lr_min: float = 1e-5
    train_points: int | None = 256
    checkpoint_every: int = 250


@dataclass(frozen=True)
class DaggerRecipe:
    """The DAgger rounds: ``rounds`` collections with the previous student acting (probability
    ``beta[r]`` per step), each followed by a fine-tune on all the data so far; ``average_last``:
    average the weights of that many last rounds (0 or 1: no average); ``unsafe_step_weight``:
    the fine-tunes' weight on the steps where the acting student left one of the teacher's
    barrier rows (``DistillConfig.unsafe_step_weight``; 1: none). Each round collects the grid
    ``tasks`` x ``levels`` x ``episodes``, or each of ``grids``."""

    rounds: int = 2
    beta: tuple[float, ...] = (0.3, 0.3)
    tasks: str = "all"
    levels: str = "all"
    episodes: int = 40
    grids: tuple[Grid, ...] = ()
    iterations: int = 800
    lr: float = 5e-5
    lr_min: float = 1e-5
    average_last: int = 0
    unsafe_step_weight: float = 1.0


@dataclass(frozen=True)
class ValidationRecipe:
    """Where the candidates are compared: ``recal eval`` on the validation split. The best
    candidate has the highest collision-free rate in its worst cell (task x level), then overall,
    then the highest success: a mean over cells would hide a task the student has lost."""

    seed: int = 1
    tasks: str = "all"
    levels: str = "hard"
    episodes: int = 10


@dataclass(frozen=True)
class StudentRecipe:
    """The whole recipe of one student (the TOML file's tables are the fields of the same name)."""

    encoder: str = "recal"
    seed: int = 0
    workers: int = 2
    device: str = "auto"  # distillation: a GPU where torch sees one, else the CPU
    collect: CollectRecipe = field(default_factory=CollectRecipe)
    distill: DistillRecipe = field(default_factory=DistillRecipe)
    dagger: DaggerRecipe = field(default_factory=DaggerRecipe)
    validation: ValidationRecipe = field(default_factory=ValidationRecipe)

    def __post_init__(self):
        from recal.learning.policy import ENCODERS

        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder: expected one of {sorted(ENCODERS)}, got {self.encoder!r}")
        for name, value, least in (("seed", self.seed, 0), ("workers", self.workers, 1),
                                   ("collect.episodes", self.collect.episodes, 1),
                                   *((f"collect.grids[{k}].episodes", g.episodes, 1)
                                     for k, g in enumerate(self.collect.grids)),
                                   ("distill.iterations", self.distill.iterations, 1),
                                   ("dagger.rounds", self.dagger.rounds, 0),
                                   ("dagger.episodes", self.dagger.episodes, 1),
                                   *((f"dagger.grids[{k}].episodes", g.episodes, 1)
                                     for k, g in enumerate(self.dagger.grids)),
                                   ("dagger.iterations", self.dagger.iterations, 1),
                                   ("dagger.average_last", self.dagger.average_last, 0),
                                   ("validation.episodes", self.validation.episodes, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name}: must be an integer of at least {least}, got {value!r}")
        if len(self.dagger.beta) != self.dagger.rounds:
            raise ValueError(f"dagger.beta: one probability per round ({self.dagger.rounds}), got "
                             f"{list(self.dagger.beta)}")
        seed = self.collect.seed
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"collect.seed: must be a non-negative integer, got {seed!r}")
        grids = max(len(collect_grids(self.collect)), len(collect_grids(self.dagger)))
        last = seed + self.dagger.rounds + GRID_SEED_STEP * (grids - 1)
        if last >= MAX_COLLECT_SEED:
            raise ValueError(f"collect.seed: the rounds' grids collect with seeds {self.collect.seed} to {last}; they "
                             f"must stay below {MAX_COLLECT_SEED} (above it scenes repeat the evaluation splits')")
        from .scene_families import HELD_OUT
        from .tasks import expand_levels

        named = [(f"collect.grids[{k}].levels" if self.collect.grids else "collect.levels", g.levels)
                 for k, g in enumerate(collect_grids(self.collect))]
        named += [(f"dagger.grids[{k}].levels" if self.dagger.grids else "dagger.levels", g.levels)
                  for k, g in enumerate(collect_grids(self.dagger))]
        for name, levels in [*named, ("validation.levels", self.validation.levels)]:
            held = [lv for lv in expand_levels(levels) if lv in HELD_OUT]
            if held:
                raise ValueError(f"{name}: {held[0]!r} is a held-out scene family (scene_families.HELD_OUT): no "
                                 "recipe collects or selects on it")
        if self.collect.loco_teacher not in ("teacher", "teacher-mpc"):
            raise ValueError(f"collect.loco_teacher: expected 'teacher' or 'teacher-mpc', got "
                             f"{self.collect.loco_teacher!r}")
        w = self.dagger.unsafe_step_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 1:
            raise ValueError(f"dagger.unsafe_step_weight: must be a finite number of at least 1, got {w!r}")
        if not all(0.0 <= b <= 1.0 for b in self.dagger.beta):
            raise ValueError(f"dagger.beta: probabilities in [0, 1], got {list(self.dagger.beta)}")
        if self.dagger.average_last > self.dagger.rounds + 1:
            raise ValueError(f"dagger.average_last: at most the {self.dagger.rounds + 1} candidates, got "
                             f"{self.dagger.average_last}")
        if self.validation.seed == TEST_SEED:
            raise ValueError(f"validation.seed: {TEST_SEED} is the test split (the published tables); pick 1 or "
                             "more")
        if not isinstance(self.validation.seed, int) or self.validation.seed < 0:
            raise ValueError(f"validation.seed: must be a non-negative integer, got {self.validation.seed!r}")

    @classmethod
    def from_dict(cls, data: dict) -> "StudentRecipe":
        """A recipe from the TOML tables; an unknown key is refused by its dotted name."""
        tables = {f.name: f.type for f in dataclasses.fields(cls)}
        parts = {"collect": CollectRecipe, "distill": DistillRecipe, "dagger": DaggerRecipe,
                 "validation": ValidationRecipe}
        kwargs = {}
        for key, value in data.items():
            if key not in tables:
                raise ValueError(f"{key}: not a recipe field (expected {', '.join(tables)})")
            if key in parts:
                if not isinstance(value, dict):
                    raise ValueError(f"{key}: expected a table")
                known = {f.name for f in dataclasses.fields(parts[key])}
                for sub in value:
                    if sub not in known:
                        raise ValueError(f"{key}.{sub}: not a field of [{key}] (expected {', '.join(sorted(known))})")
                if "beta" in value:
                    value = dict(value, beta=tuple(value["beta"]))
                if "grids" in value:
                    value = dict(value, grids=_grids(value, key))
                kwargs[key] = parts[key](**value)
            else:
                kwargs[key] = value
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, path: str | Path) -> "StudentRecipe":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"config: {path} is not TOML ({exc})") from exc
        return cls.from_dict(data)

    def to_dict(self) -> dict:
        """The recipe as the manifest stores it (JSON types: lists, not tuples)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


def _grids(table: dict, where: str) -> tuple[Grid, ...]:
    """``[where].grids`` as Grids: a list of tables with exactly tasks, levels and episodes,
    given instead of the table's own tasks / levels / episodes."""
    given = [k for k in ("tasks", "levels", "episodes") if k in table]
    if given:
        raise ValueError(f"{where}.grids: given with {where}.{given[0]}; give either grids or tasks, levels and "
                         "episodes")
    grids = table["grids"]
    if not isinstance(grids, list) or not grids:
        raise ValueError(f"{where}.grids: expected a non-empty list of tables, got {grids!r}")
    out = []
    for k, grid in enumerate(grids):
        if not isinstance(grid, dict) or set(grid) != {"tasks", "levels", "episodes"}:
            raise ValueError(f"{where}.grids[{k}]: expected a table of tasks, levels and episodes, got {grid!r}")
        out.append(Grid(**grid))
    return tuple(out)


def collect_grids(part: "CollectRecipe | DaggerRecipe") -> tuple[Grid, ...]:
    """The grids a collection plays: its ``grids``, else its one tasks x levels x episodes grid."""
    return part.grids or (Grid(part.tasks, part.levels, part.episodes),)


# ---------------------------------------------------------------------------- hashing
def file_hash(path: str | Path) -> str:
    """sha256 (hex, 16 chars) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def weights_hash(checkpoint: str | Path) -> str:
    """sha256 (16 chars) of a student's weights and normaliser, in key order: the same student
    whatever the file's container bytes."""
    from recal.learning import load_checkpoint

    ckpt = load_checkpoint(str(checkpoint))
    h = hashlib.sha256()
    for group in ("model", "normalizer"):
        state = ckpt.get(group) or {}
        for key in sorted(state):
            value = state[key]
            h.update(key.encode())
            h.update(value.detach().cpu().contiguous().numpy().tobytes() if hasattr(value, "detach")
                     else json.dumps(value, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def output_hash(path: Path) -> str:
    """A stage output's hash: a data folder's episode manifest, a checkpoint's weights, a file's bytes."""
    from recal.learning.dataset import manifest_hash

    if path.is_dir():
        return manifest_hash(str(path))
    if path.suffix == ".pt":
        return weights_hash(path)
    return file_hash(path)


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                              text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


# ---------------------------------------------------------------------------- the stages
@dataclass(frozen=True)
class Stage:
    """One stage: ``kind`` (collect, distill, average, select, export) and its arguments."""

    name: str
    kind: str
    args: dict
    outputs: tuple[str, ...]  # relative to the run folder


def plan(recipe: StudentRecipe) -> list[Stage]:
    """The stages of ``recipe``, in order."""
    enc, c, d, g = recipe.encoder, recipe.collect, recipe.distill, recipe.dagger
    cand = lambda r: f"candidates/round-{r}/{enc}.pt"  # noqa: E731 - a path rule, read at each use

    def collect(r: int, part, student: str | None, beta: float) -> Stage:
        grids = collect_grids(part)
        folders = [f"data/round-{r}"] if len(grids) == 1 else [f"data/round-{r}/grid-{k}" for k in range(len(grids))]
        args = [dict(tasks=x.tasks, levels=x.levels, episodes=x.episodes, seed=c.seed + r + GRID_SEED_STEP * k,
                     out=folder) for k, (x, folder) in enumerate(zip(grids, folders))]
        return Stage(f"collect-{r}", "collect", dict(grids=args, student=student, beta=beta), tuple(folders))

    stages = [collect(0, c, None, 0.0)]
    stages.append(Stage("distill-0", "distill", dict(data=list(stages[0].outputs), init=None, iterations=d.iterations,
                                                      lr=d.lr, lr_min=d.lr_min, unsafe_step_weight=1.0, export=cand(0)),
                        (cand(0),)))
    data = list(stages[0].outputs)
    for r in range(1, g.rounds + 1):
        stages.append(collect(r, g, cand(r - 1), g.beta[r - 1]))
        data += stages[-1].outputs
        stages.append(Stage(f"distill-{r}", "distill", dict(data=list(data), init=cand(r - 1), iterations=g.iterations,
                                                             lr=g.lr, lr_min=g.lr_min,
                                                             unsafe_step_weight=g.unsafe_step_weight, export=cand(r)),
                            (cand(r),)))
    candidates = [cand(r) for r in range(g.rounds + 1)]
    if g.average_last >= 2:
        average = f"candidates/average/{enc}.pt"
        stages.append(Stage("average", "average", dict(checkpoints=candidates[-g.average_last:], export=average),
                            (average,)))
        candidates.append(average)
    stages.append(Stage("select", "select", dict(candidates=candidates), ("selection.json",)))
    stages.append(Stage("export", "export", dict(), (f"{enc}.pt",)))
    return stages


def _run_stage(stage: Stage, recipe: StudentRecipe, out: Path, config, progress: bool) -> dict:
    """Do one stage (in the stage's own process); returns what the manifest records of it."""
    from recal.digit.threads import use_threads

    use_threads(config.threads)
    a, enc = stage.args, recipe.encoder
    manifest = json.loads((out / "manifest.json").read_text())
    argv = ["train", "student", "--config", manifest["config_path"], "--out", str(out), "--until", stage.name]
    if stage.kind == "collect":
        from .collect import run_collect

        c, episodes = recipe.collect, 0
        for grid in a["grids"]:  # one after the other: a resumed stage finds the grids done so far done
            manifest = run_collect(grid["tasks"], grid["levels"], grid["episodes"], grid["seed"], recipe.workers,
                                   out / grid["out"], student=None if a["student"] is None else str(out / a["student"]),
                                   beta=a["beta"], progress=progress, memory=c.memory, chest_pitch=c.chest_pitch,
                                   loco_teacher=c.loco_teacher, label_margin=c.label_margin, config=config, argv=argv)
            if manifest["failed"]:
                raise ValueError(f"{stage.name}: episodes failed: {', '.join(manifest['failed'])}")
            episodes += len(manifest["episodes"])
        return {"episodes": episodes}
    if stage.kind == "distill":
        from .distill import run_distill

        d = recipe.distill
        record = run_distill(enc, recipe.seed, ",".join(str(out / p) for p in a["data"]), str(out / f"runs/{stage.name}"),
                             a["iterations"], resume=True, batch_size=d.batch_size, lr=a["lr"], lr_min=a["lr_min"],
                             threads=config.threads, checkpoint_every=d.checkpoint_every, export=str(out / a["export"]),
                             progress=progress, argv=argv,
                             train_points=d.train_points, init=None if a["init"] is None else str(out / a["init"]),
                             unsafe_step_weight=a["unsafe_step_weight"], device=recipe.device)
        return {"iterations": record["iterations"], "final_loss": record["final_loss"], "device": record["device"],
                "resumed_from_iteration": record["resumed_from_iteration"]}
    if stage.kind == "average":
        from .distill import run_average

        run_average([str(out / p) for p in a["checkpoints"]], str(out / a["export"]),
                    argv=argv)
        return {"averaged_from": a["checkpoints"]}
    if stage.kind == "select":
        return _select(a["candidates"], recipe, out, config)
    if stage.kind == "export":
        return _export(recipe, out)
    raise ValueError(f"stage: unknown kind {stage.kind!r}")


def _select(candidates: list[str], recipe: StudentRecipe, out: Path, config) -> dict:
    """Each candidate on the validation split; the best collision-free rate, then success."""
    from .runner import run_eval

    v, scores = recipe.validation, {}
    for path in candidates:
        name = Path(path).parent.name
        records = run_eval(recipe.encoder, v.tasks, v.levels, v.episodes, v.seed, recipe.workers,
                           out / "validation" / name, dataclasses.replace(config, checkpoint_dir=out / Path(path).parent))
        cells: dict[str, list[int]] = {}
        for r in records:
            cells.setdefault(f"{r['task']}/{r['level']}", []).append(r["cf"])
        worst = min(cells, key=lambda cell: (sum(cells[cell]) / len(cells[cell]), cell))
        scores[name] = {"worst_cell_cf": sum(cells[worst]) / len(cells[worst]), "worst_cell": worst,
                        "cf": sum(r["cf"] for r in records) / len(records),
                        "success": sum(r["success"] for r in records) / len(records), "episodes": len(records),
                        "checkpoint": path}
    rank = lambda kv: (scores[kv[1]]["worst_cell_cf"], scores[kv[1]]["cf"], scores[kv[1]]["success"], kv[0])  # noqa: E731
    ranked = sorted(enumerate(scores), key=rank)
    selected = ranked[-1][1]
    report = {"selected": selected, "scores": scores, "split": f"validation (recal eval --seed {v.seed})"}
    (out / "selection.json").write_text(json.dumps(report, indent=1) + "\n")
    return {"selected": selected, "scores": {k: {key: s[key] for key in ("worst_cell_cf", "worst_cell", "cf", "success")}
                                             for k, s in scores.items()}}


def _export(recipe: StudentRecipe, out: Path) -> dict:
    """The selected candidate as OUT/<encoder>.pt, its json naming the recipe and the commit."""
    from recal.learning import load_checkpoint
    from recal.learning.checkpoint import load_record, save_checkpoint

    selection = json.loads((out / "selection.json").read_text())
    chosen = out / selection["scores"][selection["selected"]]["checkpoint"]
    manifest = json.loads((out / "manifest.json").read_text())
    record = load_record(chosen)
    record["pipeline"] = {"config": manifest["config_path"], "config_sha256": manifest["config_sha256"],
                          "recipe": manifest["recipe"], "commit": manifest["commit"],
                          "selected": selection["selected"], "validation": selection["scores"],
                          "stages": [{k: s[k] for k in ("name", "outputs", "wall_s")} for s in manifest["stages"]]}
    save_checkpoint(load_checkpoint(str(chosen)), str(out / f"{recipe.encoder}.pt"), record)
    return {"selected": selection["selected"]}


def _stage_main(stage: Stage, recipe: StudentRecipe, out: str, config, progress: bool, result: str,
                parent: int) -> None:
    """A stage's process: its report, or its error on one line, to ``result`` (json)."""
    import signal

    from .backends import die_with

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent answers Ctrl-C and stops this process
    die_with(parent)
    try:
        report = {"ok": True, "info": _run_stage(stage, recipe, Path(out), config, progress)}
    except (ValueError, OSError) as exc:
        report = {"ok": False, "error": " ".join(str(exc).split()) or type(exc).__name__}
    Path(result).write_text(json.dumps(report))


def _in_fresh_process(stage: Stage, recipe: StudentRecipe, out: Path, config, progress: bool) -> dict:
    result = out / f".{stage.name}.result.json"
    result.unlink(missing_ok=True)
    proc = mp.get_context("spawn").Process(target=_stage_main, args=(stage, recipe, str(out), config, progress,
                                                                      str(result), os.getpid()))
    proc.start()
    try:
        proc.join()
    except BaseException:
        proc.terminate()
        proc.join()
        raise
    if not result.is_file():
        raise RuntimeError(f"{stage.name}: its process ended with code {proc.exitcode} and no report")
    report = json.loads(result.read_text())
    result.unlink()
    if not report["ok"]:
        raise ValueError(f"{stage.name}: {report['error']}")
    return report["info"]


# ---------------------------------------------------------------------------- the run
def _write_manifest(path: Path, manifest: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(tmp, path)


def _done(entry: dict | None, stage: Stage, out: Path) -> bool:
    """Whether a manifest entry's outputs are all there with the hashes it recorded, made from
    the inputs that are there now (a stage before it that was run again changes them)."""
    if entry is None:
        return False
    now = {p: output_hash(out / p) for p in _inputs(stage) if (out / p).exists()}
    return now == entry["inputs"] and all((out / p).exists() and output_hash(out / p) == h
                                          for p, h in entry["outputs"].items())


def run_pipeline(config_path: str | Path, out: str | Path, until: str | None = None, progress: bool = True,
                 eval_config=None) -> dict:
    """Run (or resume) the recipe at ``config_path`` in ``out``; returns the manifest. ``until``:
    stop after that stage. ``eval_config``: the ``EvalConfig`` episodes are built with (the
    students' folder is each candidate's own)."""
    from .methods import EvalConfig
    from .runner import output_folder

    config_path = Path(config_path)
    recipe = StudentRecipe.from_toml(config_path)
    eval_config = eval_config or EvalConfig()
    stages = plan(recipe)
    if until is not None and until not in {s.name for s in stages}:
        raise ValueError(f"until: no stage {until!r} (stages: {', '.join(s.name for s in stages)})")
    out = output_folder(Path(out))
    path = out / "manifest.json"
    sha = file_hash(config_path)
    if path.is_file():
        manifest = json.loads(path.read_text())
        if manifest["recipe"] != recipe.to_dict():
            raise ValueError(f"config: {out} was run with another recipe (config_sha256 {manifest['config_sha256']}, "
                             f"{manifest['config_path']}); use another --out")
    else:
        manifest = {"config_path": str(config_path), "config_sha256": sha, "recipe": recipe.to_dict(),
                    "commit": _commit(), "stages": []}
        _write_manifest(path, manifest)
    entries = {s["name"]: s for s in manifest["stages"]}
    for i, stage in enumerate(stages):
        if _done(entries.get(stage.name), stage, out):
            if progress:
                print(f"stage {i + 1}/{len(stages)} {stage.name}: done", file=sys.stderr)
        else:
            if progress:
                print(f"stage {i + 1}/{len(stages)} {stage.name} ...", file=sys.stderr)
            started = time.time()
            t0 = time.perf_counter()
            info = _in_fresh_process(stage, recipe, out, eval_config, progress)
            inputs = {p: output_hash(out / p) for p in _inputs(stage) if (out / p).exists()}
            entry = {"name": stage.name, "kind": stage.kind, "inputs": inputs,
                     "outputs": {p: output_hash(out / p) for p in stage.outputs}, "info": info,
                     "started": started, "finished": time.time(), "wall_s": time.perf_counter() - t0}
            manifest["stages"] = [s for s in manifest["stages"] if s["name"] != stage.name] + [entry]
            entries[stage.name] = entry
            _write_manifest(path, manifest)
        if stage.name == until:
            break
    return manifest


def _inputs(stage: Stage) -> list[str]:
    a = stage.args
    if stage.kind == "collect":
        return [a["student"]] if a["student"] else []
    if stage.kind == "distill":
        return list(a["data"]) + ([a["init"]] if a["init"] else [])
    if stage.kind == "average":
        return list(a["checkpoints"])
    if stage.kind == "select":
        return list(a["candidates"])
    return ["selection.json"]


def stage_report(manifest: dict) -> list[dict]:
    """name, wall time [s] and the stage's own figures, in order (what ``recal train student`` prints)."""
    return [{"stage": s["name"], "wall_s": round(s["wall_s"], 1), **s["info"]} for s in manifest["stages"]]


__all__ = ["StudentRecipe", "run_pipeline", "plan", "weights_hash", "stage_report", "TEST_SEED"]
