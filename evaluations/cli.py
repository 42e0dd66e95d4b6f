"""The ``recal`` command: demo, eval, collect, distill, figures and bench."""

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
    return 0


def _cmd_eval(args) -> int:
    from recal.evaluations.runner import run_eval
    from recal.evaluations.table import format_table

    records = run_eval(args.methods, args.tasks, args.levels, args.episodes, args.seed, args.workers, Path(args.out),
                       wbc=args.wbc)
    table = format_table(records, "recal " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    (Path(args.out) / "table.md").write_text(table)
    print(table)
    return 0


def _cmd_collect(args) -> int:
    from recal.evaluations.collect import run_collect

    manifest = run_collect(args.tasks, args.levels, args.episodes, args.seed, args.workers, args.out,
                           student=args.student, beta=args.beta, argv=args.argv)
    summary = {"out": args.out, "counts": manifest.get("counts"), "failed": manifest["failed"],
               "seed_rule": manifest.get("seed_rule")}
    print(json.dumps(summary, indent=2))
    return 1 if manifest["failed"] else 0


def _cmd_distill(args) -> int:
    from recal.evaluations.distill import run_distill

    record = run_distill(args.encoder, args.seed, args.data, args.out, args.iterations, resume=args.resume,
                         batch_size=args.batch_size, lr=args.lr, lr_min=args.lr_min, threads=args.threads,
                         checkpoint_every=args.checkpoint_every, export=args.export, argv=args.argv)
    print(json.dumps({k: record[k] for k in ("checkpoint", "iterations", "final_loss", "mean_loss_last_10pct",
                                             "data_manifest_hash", "wall_s_this_run")}, indent=2))
    return 0


def _cmd_figures(args) -> int:
    from recal.evaluations.figures import plot_forces

    summary = plot_forces(Path(args.results), Path(args.out), args.level)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_bench(args) -> int:
    if args.target == "sim" and args.wbc == "legged":
        from recal.digit.legged_sim import bench_legged

        result = bench_legged()
    elif args.target == "sim":
        from recal.evaluations.bench import bench_sim

        result = bench_sim()
    elif args.target == "eval":
        from recal.evaluations.bench import bench_eval

        result = bench_eval()
    else:
        from recal.evaluations.bench import bench_safety

        result = bench_safety()
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recal", description="Collision-aware command adaptation for Digit V3.")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="one Hard locomotion scene, blind and with the teacher")
    demo.add_argument("--task", default="adaptive-arm")
    demo.add_argument("--level", default="hard")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    demo.set_defaults(func=_cmd_demo)

    ev = sub.add_parser("eval", help="run methods x tasks x levels and write results.json and table.md")
    ev.add_argument("--methods", default="blind,teacher",
                    help="comma-separated: blind, teacher, recal, pointnet, voxel, recal+shield, or all; students "
                         "load <dir>/<encoder>.pt, dir = $RECAL_CHECKPOINT_DIR or the package's learning/checkpoints")
    ev.add_argument("--tasks", default="all")
    ev.add_argument("--levels", default="all")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--workers", type=int, default=2)
    ev.add_argument("--out", required=True)
    ev.add_argument("--wbc", choices=["servo", "legged"], default="servo",
                    help="the blind WBC: the servoed stand-in, or the learned legged policy "
                         "(assets from $RECAL_LEGGED_ASSETS)")
    ev.set_defaults(func=_cmd_eval)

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
    col.add_argument("--out", required=True, help="the data folder (resumed if it holds finished episodes)")
    col.set_defaults(func=_cmd_collect)

    dist = sub.add_parser("distill", help="train a student on collected data; writes OUT/checkpoint.pt and distill.json")
    dist.add_argument("--encoder", choices=["recal", "pointnet", "voxel"], default="recal")
    dist.add_argument("--seed", type=int, default=0)
    dist.add_argument("--data", required=True, help="a folder written by recal collect")
    dist.add_argument("--out", required=True)
    dist.add_argument("--iterations", type=int, required=True, help="total iterations (also the cosine schedule's length)")
    dist.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt up to --iterations")
    dist.add_argument("--batch-size", type=int, default=16, help="lanes of 64-step chunks per iteration")
    dist.add_argument("--lr", type=float, default=1e-4)
    dist.add_argument("--lr-min", type=float, default=1e-5)
    dist.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    dist.add_argument("--checkpoint-every", type=int, default=1000, help="also keep OUT/model_<it>.pt every N iterations (0: never)")
    dist.add_argument("--export", default=None,
                      help="also write a deployable copy (no optimiser state) here, with a json of the commands beside it")
    dist.set_defaults(func=_cmd_distill)

    fig = sub.add_parser("figures", help="figures from results")
    fig.add_argument("kind", choices=["forces"])
    fig.add_argument("--results", required=True, help="a directory with results.json")
    fig.add_argument("--out", required=True, help="the PNG to write")
    fig.add_argument("--level", default="hard")
    fig.set_defaults(func=_cmd_figures)

    bench = sub.add_parser("bench", help="benchmarks, printed as one JSON object")
    bench.add_argument("target", choices=["sim", "safety", "eval"])
    bench.add_argument("--json", action="store_true", help="compact single-line JSON")
    bench.add_argument("--wbc", choices=["servo", "legged"], default="servo",
                       help="for sim: the blind WBC (legged needs $RECAL_LEGGED_ASSETS)")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]  # recorded by collect and distill
    try:
        return args.func(args)
    except ValueError as exc:  # bad input: a clear message naming the field, not a traceback
        parser.exit(2, f"recal: error: {exc}\n")


if __name__ == "__main__":
    sys.exit(main())
