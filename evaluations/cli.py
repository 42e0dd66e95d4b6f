"""The ``recal`` command: demo, eval, figures and bench."""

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

    records = run_eval(args.methods, args.tasks, args.levels, args.episodes, args.seed, args.workers, Path(args.out))
    table = format_table(records, "recal " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    (Path(args.out) / "table.md").write_text(table)
    print(table)
    return 0


def _cmd_figures(args) -> int:
    from recal.evaluations.figures import plot_forces

    summary = plot_forces(Path(args.results), Path(args.out), args.level)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_bench(args) -> int:
    if args.target == "sim":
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
    ev.add_argument("--methods", default="blind,teacher")
    ev.add_argument("--tasks", default="all")
    ev.add_argument("--levels", default="all")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--workers", type=int, default=2)
    ev.add_argument("--out", required=True)
    ev.set_defaults(func=_cmd_eval)

    fig = sub.add_parser("figures", help="figures from results")
    fig.add_argument("kind", choices=["forces"])
    fig.add_argument("--results", required=True, help="a directory with results.json")
    fig.add_argument("--out", required=True, help="the PNG to write")
    fig.add_argument("--level", default="hard")
    fig.set_defaults(func=_cmd_figures)

    bench = sub.add_parser("bench", help="benchmarks, printed as one JSON object")
    bench.add_argument("target", choices=["sim", "safety", "eval"])
    bench.add_argument("--json", action="store_true", help="compact single-line JSON")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
