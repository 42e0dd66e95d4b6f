"""The ``recal`` command: demo, eval, stress, table, collect, distill, average, imitation, figures and bench.

One error path for every subcommand (``main``): bad input (a ``ValueError``, an ``OSError`` such
as a missing or unreadable file) prints one line, ``recal <command>: error: <message>``, naming
the file or field, and exits 2 (``SystemExit``, as argparse does for a bad flag); Ctrl-C prints one line and exits 130 (workers ignore SIGINT and
the parent stops them). ``--debug`` shows the traceback instead. Anything else is a bug and keeps
its traceback.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path


def _cmd_demo(args) -> int:
    from recal.evaluations.demo import print_demo, run_demo

    report = run_demo(task=args.task, level=args.level, seed=args.seed)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_demo(report)
    if args.video:
        from recal.evaluations.demo import write_demo_video

        print(f"\n  video: {write_demo_video(Path(args.video), task=args.task, level=args.level, seed=args.seed)}")
    return 0


def _cmd_eval(args) -> int:
    from recal.evaluations.runner import run_eval
    from recal.evaluations.table import format_table

    records = run_eval(args.methods, args.tasks, args.levels, args.episodes, args.seed, args.workers, Path(args.out),
                       _eval_config(args), backend=args.backend, address=args.address)
    table = format_table(records, "recal " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    (Path(args.out) / "table.md").write_text(table)
    print(table)
    return 0


def _eval_config(args):
    """The ``EvalConfig`` of a command's flags; a flag not given falls back to its documented
    environment variable (``EvalConfig.from_env``)."""
    from recal.evaluations.methods import EvalConfig

    return EvalConfig.from_env(checkpoint_dir=getattr(args, "checkpoint_dir", None),
                               student_runtime=getattr(args, "student_runtime", None),
                               rl_teacher=getattr(args, "rl_teacher", None),
                               legged_assets=getattr(args, "legged_assets", None),
                               wbc=getattr(args, "wbc", None), chest_pitch=getattr(args, "chest_pitch", None),
                               realtime=getattr(args, "realtime", None) or None,
                               threads=getattr(args, "threads", None))


def _add_backend_flags(parser) -> None:
    """Where the episodes run (``recal.evaluations.backends``)."""
    parser.add_argument("--backend", choices=["local", "ray"], default="local",
                        help="local processes (--workers of them), or Ray tasks (--workers at a time; pip install "
                             "-e '.[ray]'); the same results and the same resume either way")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="with --backend ray: the cluster to join ('auto', or ray://HEAD:10001); default: start "
                             "a local Ray instance with --workers CPUs")


def _add_config_flags(parser, students: bool = True, wbc: bool = True) -> None:
    """The flags of an ``EvalConfig`` (each defaults to its environment variable, then to the package's)."""
    if students:
        parser.add_argument("--checkpoint-dir", default=None, metavar="DIR",
                            help="students load DIR/<encoder>.pt (default: $RECAL_CHECKPOINT_DIR, else the "
                                 "package's learning/checkpoints)")
        parser.add_argument("--student-runtime", default=None, choices=["eager", "torchscript", "onnx"],
                            help="how student networks run (default: $RECAL_STUDENT_RUNTIME, else eager)")
    parser.add_argument("--rl-teacher", default=None, metavar="CKPT",
                        help="the RL reach teacher's checkpoint (default: $RECAL_RL_TEACHER, else the package's "
                             "teachers/checkpoints/reach_rl.pt)")
    parser.add_argument("--realtime", action="store_true",
                        help="run the predictive teacher under its wall-clock budget (15 ms per step, then the "
                             "one-step filter), as on a robot; by default its work is bounded by its configuration "
                             "alone, so results do not depend on how busy the machine is")
    if wbc:
        parser.add_argument("--legged-assets", default=None, metavar="DIR",
                            help="the legged WBC's checkpoint and MJCF folder (default: $RECAL_LEGGED_ASSETS)")
    _add_threads_flag(parser)


def _add_threads_flag(parser) -> None:
    parser.add_argument("--threads", type=int, default=1, metavar="N",
                        help="threads of each control loop's torch, BLAS / OpenMP and numba pools (default 1: a "
                             "control loop shares its machine; more threads only oversubscribe it)")


def _cmd_stress(args) -> int:
    from recal.evaluations.stress import format_stress_table, plot_stress, run_stress

    out = Path(args.out)
    records = run_stress(args.methods, args.faults, args.tasks, args.level, args.episodes, args.seed, args.workers,
                         out, _eval_config(args), backend=args.backend, address=args.address)
    table = format_stress_table(records, "recal " + " ".join(shlex.quote(a) for a in args.argv))
    (out / "table.md").write_text(table)
    plot_stress(records, out / "stress.png")
    print(table)
    return 0


def _cmd_table(args) -> int:
    from recal.evaluations.table import format_table, load_records, merge_records, select_methods

    rename = {}
    for item in filter(None, (x.strip() for x in args.rename.split(","))):
        old, eq, new = item.partition("=")
        if not eq or not old.strip() or not new.strip():
            raise ValueError(f"rename: expected OLD=NEW, got {item!r}")
        rename[old.strip()] = new.strip()
    paths = [p.strip() for p in args.results.split(",") if p.strip()]
    if not paths:
        raise ValueError("results: expected at least one results file or folder")
    records = merge_records([load_records(p) for p in paths], rename)
    if args.methods:
        records = select_methods(records, [m.strip() for m in args.methods.split(",") if m.strip()])
    header = Path(args.header).read_text().rstrip() + "\n\n" if args.header else ""
    table = header + format_table(records, "recal " + " ".join(shlex.quote(a) for a in args.argv))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(records))
    (out / "table.md").write_text(table)
    print(table)
    return 0


def _cmd_collect(args) -> int:
    from recal.evaluations.collect import run_collect

    manifest = run_collect(args.tasks, args.levels, args.episodes, args.seed, args.workers, args.out,
                           student=args.student, beta=args.beta, argv=args.argv, reach_teacher=args.reach_teacher,
                           loco_teacher=args.loco_teacher, memory=args.memory, chest_pitch=args.chest_pitch,
                           label_margin=args.label_margin, barrier_rows=args.barrier_rows,
                           backend=args.backend, address=args.address,
                           config=_eval_config(args))
    summary = {"out": args.out, "counts": manifest.get("counts"), "failed": manifest["failed"],
               "seed_rule": manifest.get("seed_rule")}
    print(json.dumps(summary, indent=2))
    return 1 if manifest["failed"] else 0


def _cmd_distill(args) -> int:
    from recal.evaluations.distill import run_distill

    record = run_distill(args.encoder, args.seed, args.data, args.out, args.iterations, resume=args.resume,
                         batch_size=args.batch_size, lr=args.lr, lr_min=args.lr_min, threads=args.threads,
                         checkpoint_every=args.checkpoint_every, export=args.export, argv=args.argv,
                         train_points=args.train_points, init=args.init,
                         unsafe_step_weight=args.unsafe_step_weight, device=args.device)
    print(json.dumps({k: record[k] for k in ("checkpoint", "iterations", "final_loss", "mean_loss_last_10pct",
                                             "data_manifest_hash", "wall_s_this_run")}, indent=2))
    return 0


def _cmd_average(args) -> int:
    from recal.evaluations.distill import run_average

    checkpoints = [c.strip() for c in args.checkpoints.split(",") if c.strip()]
    record = run_average(checkpoints, args.export, argv=args.argv, deflection_gain=args.deflection_gain)
    print(json.dumps({k: record[k] for k in ("export", "averaged_from", "deflection_gain")
                      if k in record}, indent=2))
    return 0


def _cmd_imitation(args) -> int:
    from recal.evaluations.imitation import imitation_error

    data = [d.strip() for d in args.data.split(",") if d.strip()]
    report = imitation_error(args.checkpoint, data, None if args.episodes == 0 else args.episodes, args.points)
    print(json.dumps(report, indent=None if args.json else 2))
    return 0


def _cmd_figures(args) -> int:
    if args.kind == "attention":
        from recal.evaluations.figures import plot_attention
        from recal.evaluations.methods import checkpoint_path

        checkpoint = args.checkpoint or str(checkpoint_path("recal"))
        if not Path(checkpoint).is_file():
            raise ValueError(f"checkpoint: no file at {checkpoint}")
        summary = plot_attention(checkpoint, Path(args.out), args.task, args.level, args.seed)
    else:
        from recal.evaluations.figures import plot_forces

        if args.results is None:
            raise ValueError("results: `recal figures forces` needs --results DIR (a folder with results.json)")
        methods = [m for m in args.methods.split(",") if m] if args.methods else None
        summary = plot_forces(Path(args.results), Path(args.out), args.level, methods)
    print(json.dumps(summary, indent=2))
    return 0


def _numbers(text: str, field: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError as exc:
        raise ValueError(f"{field}: expected comma-separated numbers, got {text!r}") from exc


def _weights(text: str, names: tuple[str, ...], field: str) -> tuple[float, ...]:
    w = _numbers(text, field)
    if len(w) != len(names) or min(w) < 0 or sum(w) <= 0:
        raise ValueError(f"{field}: expected {len(names)} non-negative weights ({', '.join(names)}), got {text!r}")
    return w


def _cmd_train_student(args) -> int:
    from recal.evaluations.pipeline import run_pipeline, stage_report

    config = _eval_config(args)
    manifest = run_pipeline(args.config, args.out, until=args.until, eval_config=config)
    print(json.dumps({"out": args.out, "stages": stage_report(manifest)}, indent=1))
    return 0


def _cmd_train(args) -> int:
    from recal.evaluations.tasks import make_episode
    from recal.teachers.reach_env import ReachEnvConfig
    from recal.teachers.train_reach import latest_checkpoint, run_train, run_warm_start

    base = ReachEnvConfig()
    config = ReachEnvConfig(task_weights=_weights(args.task_weights, base.tasks, "task_weights"),
                            level_weights=_weights(args.level_weights, base.levels, "level_weights"))
    resume = args.resume
    if args.warm_start is not None:
        if resume or latest_checkpoint(Path(args.out)) is not None:
            raise ValueError("warm_start: starts a run (OUT must hold no checkpoint; without --resume)")
        run_warm_start(make_episode, args.warm_start, args.out, seed=args.seed, env_config=config,
                       threads=args.threads, argv=args.argv)
        resume = True  # PPO goes on from the warm-started actor
    record = run_train(make_episode, args.steps, args.seed, args.out, num_envs=args.num_envs,
                       num_steps_per_env=args.steps_per_env, resume=resume, export=args.export,
                       threads=args.threads, argv=args.argv, env_config=config)
    print(json.dumps({k: record.get(k) for k in ("steps", "iterations", "wall_s_this_run", "wall_s_total",
                                                 "final_reward_mean_last_100_episodes", "train_episodes_last",
                                                 "export")}, indent=2))
    return 0


def _cmd_bench(args) -> int:
    from recal.digit.threads import threads_in_use
    from recal.evaluations.bench import busy_processes

    threads = threads_in_use()  # as main set them (--threads)
    with busy_processes(args.busy):
        result = _bench(args)
    result = {"threads": threads, "busy_processes": args.busy, **result}
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def _bench(args) -> dict:
    if args.target == "reach-env":
        from recal.evaluations.bench import bench_reach_env

        result = bench_reach_env()
    elif args.target == "sim" and args.wbc == "legged":
        from recal.digit.bench import bench_legged

        result = bench_legged()
    elif args.target == "sim":
        from recal.evaluations.bench import bench_sim

        result = bench_sim()
    elif args.target == "eval":
        from recal.evaluations.bench import bench_eval

        result = bench_eval()
    elif args.target == "backends":
        from recal.evaluations.bench import bench_backends

        result = bench_backends()
    elif args.target == "shield":
        from recal.evaluations.bench import bench_shield

        result = bench_shield()
    elif args.target == "student":
        from recal.evaluations.bench import bench_student

        result = bench_student()
    else:
        from recal.evaluations.bench import bench_safety

        result = bench_safety()
    return result


def _cmd_render(args) -> int:
    """``recal render`` (an episode to a video or a still) and ``recal view`` (MuJoCo's viewer)."""
    from recal.evaluations import render

    overlays = tuple(o for o in args.overlays.split(",") if o) if args.overlays != "none" else ()
    if args.command == "view":
        try:
            record = render.view_episode(args.task, args.level, args.seed, args.method, overlays, _eval_config(args))
        except RuntimeError as exc:  # no display: one line, not a traceback
            print(f"recal view: {exc}", file=sys.stderr)
            return 1
        if record is not None:
            print(json.dumps({k: record[k] for k in ("task", "level", "method", "seed", "cf", "dev")}))
        return 0
    config = render.RenderConfig(width=args.width, height=args.height, stride=args.stride, overlays=overlays,
                                 max_steps=args.max_steps, backend=args.backend, azimuth=args.azimuth,
                                 elevation=args.elevation, distance=args.distance)
    summary = render.render_episode(args.task, args.level, args.seed, args.method, args.out, config,
                                    _eval_config(args))
    record = summary.pop("record")
    if record is not None:
        summary.update({k: record[k] for k in ("cf", "dev")})
    print(json.dumps(summary))
    return 0


#: the commands that train (their own --threads sizes torch's pool) or only read files
TRAINING_COMMANDS = ("distill", "train", "average", "table")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recal", description="Collision-aware command adaptation for Digit V3.")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="one Hard locomotion scene, blind and with the teacher")
    demo.add_argument("--task", default="adaptive-arm")
    demo.add_argument("--level", default="hard")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    demo.add_argument("--video", default=None, metavar="DIR",
                      help="also write DIR/demo.mp4 (DIR/demo.gif without recal[render]): blind and RECAL side by side")
    demo.set_defaults(func=_cmd_demo)

    ev = sub.add_parser("eval", help="run methods x tasks x levels and write results.json and table.md")
    ev.add_argument("--methods", default="blind,teacher",
                    help="comma-separated: blind, teacher, teacher-mpc (predictive locomotion teacher), teacher-rl (reach "
                         "tasks; --rl-teacher), recal, pointnet, voxel, recal+shield, blind+shield (the shield alone on "
                         "the blind command), or all; students load <--checkpoint-dir>/<encoder>.pt")
    ev.add_argument("--tasks", default="all")
    ev.add_argument("--levels", default="all")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--workers", type=int, default=2)
    ev.add_argument("--out", required=True,
                    help="the results folder: resumed from its results.jsonl (a line cut short by a kill is run "
                         "again); one recal eval at a time, a second on the same folder refuses, naming its lock")
    ev.add_argument("--wbc", choices=["servo", "legged"], default="servo",
                    help="the blind WBC: the servoed stand-in, or the learned legged policy (--legged-assets)")
    ev.add_argument("--chest-pitch", type=float, default=None, metavar="DEG",
                    help="the chest camera DEG down for the methods that perceive without a checkpoint "
                         "(blind+shield; default 30); students always get the cameras of their data, and "
                         "a different DEG for one is refused")
    _add_config_flags(ev)
    _add_backend_flags(ev)
    ev.set_defaults(func=_cmd_eval)

    st = sub.add_parser("stress", help="methods under sensor, controller and command faults: results.json, table.md "
                                       "and stress.png (CF against fault severity)")
    st.add_argument("--methods", default="teacher,teacher-mpc,recal,recal+shield,blind+shield")
    st.add_argument("--faults", default="all",
                    help="comma-separated (recal.evaluations.faults.FAULTS) or all; the fault-free episodes always run")
    st.add_argument("--tasks", default="all")
    st.add_argument("--level", default="hard")
    st.add_argument("--episodes", type=int, default=20, help="per task and fault")
    st.add_argument("--seed", type=int, default=0, help="0: the test split's seeds, as the published tables")
    st.add_argument("--workers", type=int, default=2)
    st.add_argument("--out", required=True, help="the results folder (resumed from its results.jsonl)")
    st.add_argument("--wbc", choices=["servo", "legged"], default="servo")
    st.add_argument("--chest-pitch", type=float, default=None, metavar="DEG")
    _add_config_flags(st)
    _add_backend_flags(st)
    st.set_defaults(func=_cmd_stress)

    tab = sub.add_parser("table", help="merge the results of several evaluations into one results.json and table.md")
    tab.add_argument("--results", required=True,
                     help="comma-separated results.json / results.jsonl files or recal eval folders, merged in order; "
                          "an episode met twice is kept once (refused if its results differ)")
    tab.add_argument("--rename", default="",
                     help="comma-separated OLD=NEW method names (a base name renames its seeds: recal=recal-c30)")
    tab.add_argument("--methods", default=None,
                     help="comma-separated rows to keep, in this order (a base name keeps its seeds); default: all")
    tab.add_argument("--header", default=None, help="a markdown file written above the table")
    tab.add_argument("--out", required=True)
    tab.set_defaults(func=_cmd_table)

    col = sub.add_parser("collect", help="DAgger-style distillation data: teacher labels, teacher or student acts")
    col.add_argument("--tasks", default="all")
    col.add_argument("--levels", default="all")
    col.add_argument("--episodes", type=int, default=2, help="episodes per task and level")
    col.add_argument("--seed", type=int, default=0,
                     help="episode seeds 10_000_000 + seed * 10000 + k (disjoint from recal eval's seed * 10000 + k)")
    col.add_argument("--workers", type=int, default=1, help="processes, one ShardWriter each")
    col.add_argument("--student", default=None, help="a student checkpoint that acts (default: the teacher acts)")
    col.add_argument("--beta", type=float, default=0.0,
                     help="with --student: probability that the teacher's command is executed instead")
    col.add_argument("--reach-teacher", choices=["teacher", "teacher-rl"], default="teacher",
                     help="who labels the reach tasks: the analytic reach teacher or the RL one (as in the paper)")
    col.add_argument("--loco-teacher", choices=["teacher", "teacher-mpc"], default="teacher",
                     help="who labels the locomotion tasks: the one-step teacher or the predictive one")
    col.add_argument("--label-margin", type=float, default=0.0, metavar="M",
                     help="the analytic teachers label keeping M metres more clearance than in recal eval (every "
                          "d_min, detection range and push distance grows by M): a student's imitation error then "
                          "spends the margin instead of grazing the obstacle; recorded in the teacher names")
    col.add_argument("--barrier-rows", type=int, default=48, metavar="K",  # collect.DEFAULT_BARRIER_ROWS
                     help="record at each step the K barrier rows of the teacher's filters (base velocity, arms and "
                          "height) with the least slack at its command: the constraints it met, on the WBC command "
                          "(recal distill --unsafe-step-weight reads them; 0: none)")
    col.add_argument("--memory", action="store_true",
                     help="record remembered clouds: the current points plus the last seconds' (CloudMemory), "
                          "for students that keep what the forward cameras saw before (a memory student's DAgger "
                          "data always has its memory)")
    col.add_argument("--chest-pitch", type=float, default=None, metavar="DEG",
                     help="tilt the chest camera DEG down (default 30; recorded in the manifest, and students "
                          "distilled on the data get the same cameras in recal eval); a student that acts brings "
                          "its own cameras")
    col.add_argument("--out", required=True, help="the data folder (resumed if it holds finished episodes)")
    _add_config_flags(col, students=False, wbc=False)
    _add_backend_flags(col)
    col.set_defaults(func=_cmd_collect)

    dist = sub.add_parser("distill", help="train a student on collected data; writes OUT/checkpoint.pt and distill.json")
    dist.add_argument("--encoder", choices=["recal", "pointnet", "voxel"], default="recal")
    dist.add_argument("--seed", type=int, default=0)
    dist.add_argument("--data", required=True,
                      help="a folder written by recal collect, or several, comma-separated (e.g. teacher data and "
                           "DAgger rounds)")
    dist.add_argument("--out", required=True)
    dist.add_argument("--iterations", type=int, required=True, help="total iterations (also the cosine schedule's length)")
    dist.add_argument("--resume", action="store_true",
                      help="continue OUT/checkpoint.pt (kept every --checkpoint-every iterations and on Ctrl-C or "
                           "SIGTERM) exactly, up to --iterations; without one, start afresh")
    dist.add_argument("--batch-size", type=int, default=16, help="lanes of 64-step chunks per iteration")
    dist.add_argument("--lr", type=float, default=1e-4)
    dist.add_argument("--lr-min", type=float, default=1e-5)
    dist.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    dist.add_argument("--device", default="auto",
                      help="auto (a GPU where torch sees one, else the CPU), cpu, cuda or cuda:N")
    dist.add_argument("--train-points", type=int, default=None,
                      help="random cloud points per training step (valid first; default: all); the student still "
                           "deploys on the full cloud")
    dist.add_argument("--unsafe-step-weight", type=float, default=1.0,
                      help="factor on the loss weights of the steps where the command executed at collection "
                           "(the acting student's) lies outside one of the teacher's recorded barrier rows "
                           "(DAgger data from recal collect --barrier-rows; default 1: none)")
    dist.add_argument("--init", default=None,
                      help="start from this student checkpoint's weights and normaliser (fresh optimiser and "
                           "schedule), e.g. the previous DAgger round's student")
    dist.add_argument("--checkpoint-every", type=int, default=1000,
                      help="write OUT/checkpoint.pt and keep OUT/model_<it>.pt every N iterations (0: only on "
                           "Ctrl-C, SIGTERM and at the end)")
    dist.add_argument("--export", default=None,
                      help="also write a deployable copy (no optimiser state) here, with a json of the commands beside it")
    dist.set_defaults(func=_cmd_distill)

    avg = sub.add_parser("average", help="average the weights of students fine-tuned from one another (SWA-style), "
                                         "e.g. the rounds of one DAgger chain")
    avg.add_argument("--checkpoints", required=True, help="student checkpoints, comma-separated")
    avg.add_argument("--export", required=True, help="where to write the averaged student (a json of commands beside it)")
    avg.add_argument("--deflection-gain", type=float, default=None, metavar="G",
                     help="the deployment gain on the stand-still deflection (StudentAdapter deflection_gain) "
                          "written into the average; default: the last checkpoint's")
    avg.set_defaults(func=_cmd_average)

    imi = sub.add_parser("imitation", help="a student's teacher-forced error against the labels of recorded data, "
                                           "per task and level (and how the labels step and lead the arm), as JSON")
    imi.add_argument("--checkpoint", required=True, help="a student checkpoint")
    imi.add_argument("--data", required=True, help="a folder written by recal collect, or several, comma-separated")
    imi.add_argument("--episodes", type=int, default=10, help="the first N episodes of each task and level (0: all)")
    imi.add_argument("--points", type=int, default=None,
                     help="cloud points read per step (default: the checkpoint's deployed count, else all)")
    imi.add_argument("--json", action="store_true", help="compact single-line JSON")
    imi.set_defaults(func=_cmd_imitation)

    fig = sub.add_parser("figures", help="figures from results")
    fig.add_argument("kind", choices=["forces", "attention"],
                     help="forces: contact force by region from --results; attention: hand-query attention "
                          "of a RECAL student (--checkpoint) at four moments of one episode")
    fig.add_argument("--results", default=None, help="forces: a directory with results.json")
    fig.add_argument("--methods", default=None,
                     help="forces: comma-separated methods of the results, in bar order (default: all)")
    fig.add_argument("--checkpoint", default=None, help="attention: a RECAL student (default: the shipped one)")
    fig.add_argument("--task", default="adaptive-arm", help="attention: the episode's task")
    fig.add_argument("--seed", type=int, default=0, help="attention: the episode's seed")
    fig.add_argument("--out", required=True, help="the PNG to write")
    fig.add_argument("--level", default="hard")
    fig.set_defaults(func=_cmd_figures)

    train = sub.add_parser("train", help="train a teacher or a student")
    train_sub = train.add_subparsers(dest="teacher", required=True)
    rt = train_sub.add_parser("reach-teacher", help="the recurrent PPO reach teacher (rsl-rl) on the reach scenes; "
                                                    "writes OUT/model_<it>.pt, TensorBoard logs and train.json")
    rt.add_argument("--steps", type=int, required=True, help="total environment steps (rounded up to whole iterations)")
    rt.add_argument("--seed", type=int, default=0)
    rt.add_argument("--out", required=True)
    rt.add_argument("--num-envs", type=int, default=24, help="episodes stepped side by side")
    rt.add_argument("--steps-per-env", type=int, default=64, help="rollout length per iteration")
    rt.add_argument("--resume", action="store_true", help="continue from the latest OUT/model_<it>.pt up to --steps")
    rt.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    rt.add_argument("--task-weights", default="0.5,0.5", help="sampling weights of the tasks reach, reach-held")
    rt.add_argument("--level-weights", default="0.25,0.25,0.5", help="sampling weights of easy, medium, hard")
    rt.add_argument("--export", default=None,
                    help="also write the deployable teacher (RLReachTeacher.load) here, with a json of the run beside it")
    rt.add_argument("--warm-start", default=None, metavar="CK",
                    help="first DAgger the actor of the rsl-rl checkpoint CK (an OUT/model_<it>.pt) toward the analytic "
                         "reach teacher (teachers.train_reach.WarmStartConfig), then PPO from it")
    rt.set_defaults(func=_cmd_train)
    ts = train_sub.add_parser("student", help="a student from a recipe file: teacher data, distillation, DAgger rounds, "
                                              "selection on validation scenes, export (resumable; OUT/manifest.json)")
    ts.add_argument("--config", required=True, metavar="FILE",
                    help="the recipe (TOML; learning/configs/recal.toml, pointnet.toml, voxel.toml)")
    ts.add_argument("--out", required=True, help="the run folder (resumed from its manifest.json)")
    ts.add_argument("--until", default=None, metavar="STAGE",
                    help="stop after this stage (collect-0, distill-0, collect-1, ..., average, select, export)")
    _add_config_flags(ts, students=False)
    ts.set_defaults(func=_cmd_train_student)

    bench = sub.add_parser("bench", help="benchmarks, printed as one JSON object")
    bench.add_argument("target", choices=["sim", "safety", "eval", "student", "shield", "reach-env", "backends"])
    bench.add_argument("--json", action="store_true", help="compact single-line JSON")
    bench.add_argument("--wbc", choices=["servo", "legged"], default="servo",
                       help="for sim: the blind WBC (legged needs $RECAL_LEGGED_ASSETS)")
    bench.add_argument("--busy", type=int, default=0, metavar="K",
                       help="run K processes that spin on a core for the whole benchmark (a loaded machine: the "
                            "figures with the other core busy); reported as busy_processes")
    _add_threads_flag(bench)
    bench.set_defaults(func=_cmd_bench)
    _add_debug_flag(parser)

    for name, help_ in (("render", "an episode as a video (.mp4, .gif) or its closest approach as a .png, headless "
                                   "(MuJoCo offscreen through EGL or OSMesa; a matplotlib sketch without GL)"),
                        ("view", "an episode in MuJoCo's interactive viewer, at real time (needs a display)")):
        rend = sub.add_parser(name, help=help_)
        rend.add_argument("--task", default="adaptive-arm", help="adaptive-arm, frozen-arm, carrying, reach, reach-held")
        rend.add_argument("--level", default="hard", help="easy, medium or hard")
        rend.add_argument("--seed", type=int, default=0, help="the scene seed (recal eval's episode seeds)")
        rend.add_argument("--method", default="recal+shield", help="a method of recal eval (blind, teacher, recal, ...)")
        rend.add_argument("--overlays", default="cloud,barriers,targets,command",
                          help="comma-separated: cloud (perceived points), barriers (nearest pairs, coloured by h), "
                               "targets (hand targets), command (upstream and executed velocity); or none")
        if name == "render":
            rend.add_argument("--out", required=True, help="FILE.mp4 (needs recal[render]), FILE.gif or FILE.png")
            rend.add_argument("--width", type=int, default=640)
            rend.add_argument("--height", type=int, default=480)
            rend.add_argument("--stride", type=int, default=2, help="control steps per frame (2: 25 fps)")
            rend.add_argument("--max-steps", type=int, default=None, help="stop the episode after N control steps")
            rend.add_argument("--backend", choices=["auto", "gl", "sketch"], default="auto",
                              help="auto: MuJoCo offscreen where GL opens, else the sketch")
            rend.add_argument("--azimuth", type=float, default=35.0,
                              help="the chase camera's azimuth [deg] from behind the robot (90: from its left)")
            rend.add_argument("--elevation", type=float, default=-28.0, help="[deg], negative looks down")
            rend.add_argument("--distance", type=float, default=3.6, help="from the pelvis [m]")
        _add_config_flags(rend)
        rend.set_defaults(func=_cmd_render)
    return parser


def _add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """``--debug`` on the command and on every subcommand (``recal eval ... --debug`` reads as
    well as ``recal --debug eval ...``): show the traceback of an error instead of one line."""
    parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="on an error, show the Python traceback instead of one line")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _add_debug_flag(sub)


def _one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (an OSError's names its file)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]  # recorded by collect and distill
    name = f"recal {args.command}"
    debug = getattr(args, "debug", False)
    try:
        if args.command not in TRAINING_COMMANDS:  # a control loop runs here or in workers
            from recal.digit.threads import use_threads

            use_threads(getattr(args, "threads", 1))
        return args.func(args)
    except KeyboardInterrupt as exc:
        if debug:
            raise
        detail = _one_line(exc) if str(exc) else ""
        print(f"{name}: interrupted" + (f" ({detail})" if detail else ""), file=sys.stderr)
        sys.exit(130)
    except (ValueError, OSError) as exc:  # bad input: a clear message naming the file or field
        if debug:
            raise
        print(f"{name}: error: {_one_line(exc)}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    sys.exit(main())
