"""The ``recal`` command: ``demo`` and ``bench`` (later issues add more subcommands)."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_demo(args) -> int:
    from recal.evaluations.demo import print_demo, run_demo

    report = run_demo(seconds=args.seconds, speed=args.speed, seed=args.seed)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_demo(report)
    return 0


def _cmd_bench(args) -> int:
    if args.target == "sim":
        from recal.evaluations.bench import bench_sim

        result = bench_sim()
    else:
        from recal.safety.bench import run_benchmark

        result = run_benchmark()
    print(json.dumps(result, indent=2 if not args.json else None))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recal", description="Collision-aware command adaptation for Digit V3.")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the blind WBC through a small cluttered scene")
    demo.add_argument("--seconds", type=float, default=10.0)
    demo.add_argument("--speed", type=float, default=0.6)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    demo.set_defaults(func=_cmd_demo)
    bench = sub.add_parser("bench", help="benchmarks, printed as one JSON object")
    bench.add_argument("target", choices=["sim", "safety"])
    bench.add_argument("--json", action="store_true", help="compact single-line JSON")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
