"""The ``bevenv`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .scenarios import SCENARIOS


def _scenario_list(text: str) -> list[str]:
    from .scenarios import get_scenario

    return [get_scenario(name.strip()).name for name in text.split(",") if name.strip()]


def _cmd_bench(args) -> int:
    from .eval.bench_sim import format_sim_bench, run_sim_bench

    rows = run_sim_bench(args.scenarios, steps=args.steps, seed=args.seed)
    print(format_sim_bench(rows))
    return 0


def _cmd_rollout(args) -> int:
    from .eval.rollout import format_rollout, run_rollouts

    summary = run_rollouts(args.scenarios, episodes=args.episodes, steps=args.steps, seed=args.seed, out_dir=Path(args.out))
    print(format_rollout(summary))
    print(f"figures written to {args.out}/")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bevenv", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    all_scenarios = ",".join(SCENARIOS)

    bench = sub.add_parser("bench", help="ms per step: raw highway-env vs bevenv at two image sizes")
    bench.add_argument("--scenarios", type=_scenario_list, default=None, help=f"comma-separated, default all: {all_scenarios}")
    bench.add_argument("--steps", type=int, default=200)
    bench.add_argument("--seed", type=int, default=0)
    bench.set_defaults(func=_cmd_bench)

    rollout = sub.add_parser("rollout", help="short closed-loop rollouts: episode stats, stage timings, mosaic figures")
    rollout.add_argument("--scenarios", type=_scenario_list, default=None, help=f"comma-separated, default all: {all_scenarios}")
    rollout.add_argument("--episodes", type=int, default=1)
    rollout.add_argument("--steps", type=int, default=100, help="step limit per episode")
    rollout.add_argument("--seed", type=int, default=0)
    rollout.add_argument("--out", default="runs/rollout")
    rollout.set_defaults(func=_cmd_rollout)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return args.func(args)
    except ValueError as err:
        print(f"bevenv: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
