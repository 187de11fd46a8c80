"""The ``bevenv`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .argtypes import comma_list, count_list, image_size, seed, seed_list
from .eval.backend import TasksFailed, add_backend_arguments
from .eval.prediction_table import add_paper_table_arguments
from .scenarios import SCENARIOS


def _scenario_list(text: str) -> list[str]:
    from .scenarios import get_scenario

    return [get_scenario(name).name for name in comma_list(text)]


def _episode_counts(text: str) -> int | tuple[int, ...]:
    counts = tuple(int(n) for n in comma_list(text))
    return counts[0] if len(counts) == 1 else counts


def _cmd_bench(args) -> int:
    from .eval.bench_sim import (format_render_bench, format_sim_bench, format_traffic_bench, run_render_bench,
                                 run_sim_bench, run_traffic_bench)

    print(format_sim_bench(run_sim_bench(args.scenarios, steps=args.steps, seed=args.seed)))
    if args.vehicles:
        print(format_traffic_bench(run_traffic_bench(args.vehicles, steps=args.steps, seed=args.seed)))
    print(format_render_bench(run_render_bench(steps=args.steps, seed=args.seed)))
    return 0


def _cmd_rollout(args) -> int:
    from .eval.rollout import format_rollout, run_rollouts

    summary = run_rollouts(args.scenarios, episodes=args.episodes, steps=args.steps, seed=args.seed, out_dir=Path(args.out))
    print(format_rollout(summary))
    print(f"figures written to {args.out}/")
    return 0


def _cmd_eval(args) -> int:
    if args.closed_loop:
        from .eval.closed_loop import run_closed_loop_command

        return run_closed_loop_command(args)
    from .eval.runner import evaluate
    from .eval.summary import format_table

    result = evaluate(
        args.scenarios, args.predictors, episodes=args.episodes, seed=args.seed, steps=args.steps,
        workers=args.workers, out=args.out, progress=not args.quiet, env_kwargs={"ego": args.ego},
        perception=args.perception, map_source=args.map_source, overwrite=args.overwrite, backend=args.backend,
        ray_address=args.ray_address, batch_envs=args.batch_envs,
    )
    print(format_table(result.summary))
    print(f"results in {result.out_dir}/: results.jsonl, summary.json, summary.csv")
    if args.figures:
        from .eval.figures import forecast_figure
        from .eval.runner import resolve_predictors

        predictors = resolve_predictors(args.predictors)
        for scenario in args.scenarios:
            path = forecast_figure(scenario, predictors, result.out_dir / "figures" / f"{scenario}.png",
                                   seed=args.seed, env_kwargs={"ego": args.ego}, perception=args.perception,
                                   map_source=args.map_source)
            print(f"figure: {path}")
    return 0


def _cmd_bench_stack(args) -> int:
    from .atomic import check_writable, write_json_atomic
    from .eval.bench_stack import format_stack_bench, run_stack_bench, stack_figure

    check_writable(args.out)
    rows = [run_stack_bench(c, args.data, scenes=args.scenes, warmup=args.warmup, threads=args.threads,
                            progress=not args.quiet, predictor=p) for c in args.map_checkpoints for p in args.predictors]
    print(format_stack_bench(rows))
    write_json_atomic(args.out, rows)
    print(f"rows: {args.out}; figure: {stack_figure(rows, args.figure)}")
    return 0


def _cmd_bench_backend(args) -> int:
    from .eval.backend import ray_available
    from .eval.bench_backend import format_backend_bench, run_backend_bench

    if not ray_available():
        raise ValueError("bench-backend compares with Ray: pip install 'bevenv[ray]'")
    bench = run_backend_bench(args.scenarios, args.predictors, episodes=args.episodes, steps=args.steps,
                              workers=args.workers, repeats=args.repeats, seed=args.seed)
    print(format_backend_bench(bench, args.workers))
    return 0


def _cmd_bench_loop(args) -> int:
    from .atomic import check_writable, write_json_atomic
    from .eval.bench_loop import format_step_bench, format_throughput_bench, run_step_bench, run_throughput_bench

    check_writable(args.out)
    step = run_step_bench(args.perception, args.predictor, episodes=args.episodes, steps=args.steps, seed=args.seed)
    print(format_step_bench(step))
    throughput = run_throughput_bench(args.perception, episodes=args.eval_episodes, steps=args.steps,
                                      batch_envs=args.batch_envs, seed=args.seed)
    print(format_throughput_bench(throughput))
    write_json_atomic(args.out, {"step": step, "throughput": throughput})
    return 0


def _cmd_paper_table(args) -> int:
    from .eval.prediction_table import run_paper_table_command

    return run_paper_table_command(args)


def _cmd_generate(args) -> int:
    from .dataset import DatasetSpec, generate

    spec = DatasetSpec(
        scenarios=tuple(args.scenarios), episodes=args.episodes, split=args.split, seed=args.seed,
        max_steps=args.steps, frame_stride=args.stride,
        env_options={"image_size": list(args.image_size), "depth": args.depth, "ego": args.ego},
    )
    manifest = generate(args.out, spec, workers=args.workers, progress=not args.quiet, backend=args.backend,
                        ray_address=args.ray_address, only=args.only)
    done = sum(1 for e in manifest["shards"] if "sha256" in e)
    print(f"{done} of {len(manifest['shards'])} episodes in {args.out}/ (manifest.json lists them)")
    return 0


def _cmd_gallery(args) -> int:
    from .town.gallery import draw_gallery
    from .town.splits import map_seeds

    seeds = args.seeds if args.seeds is not None else map_seeds(args.split, args.count)
    draw_gallery(seeds, args.out, tile_px=args.tile_px, columns=args.columns)
    print(f"{len(seeds)} maps drawn to {args.out}")
    return 0


def _cmd_video(args) -> int:
    from .eval.video import run_video_command

    return run_video_command(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bevenv", description=__doc__,
                                     epilog="--debug anywhere on the line: tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True)
    all_scenarios = ",".join(SCENARIOS)

    bench = sub.add_parser("bench", help="ms per step: raw highway-env vs bevenv at two image sizes")
    bench.add_argument("--scenarios", type=_scenario_list, default=None, help=f"comma-separated, default all: {all_scenarios}")
    bench.add_argument("--steps", type=int, default=200)
    bench.add_argument("--vehicles", type=lambda s: [int(v) for v in s.split(",") if v], default=[],
                       help="also Highway with these vehicle counts against raw highway-env, e.g. 20,50,100")
    bench.add_argument("--seed", type=seed, default=0)
    bench.set_defaults(func=_cmd_bench)

    rollout = sub.add_parser("rollout", help="short closed-loop rollouts: episode stats, stage timings, mosaic figures")
    rollout.add_argument("--scenarios", type=_scenario_list, default=None, help=f"comma-separated, default all: {all_scenarios}")
    rollout.add_argument("--episodes", type=int, default=1)
    rollout.add_argument("--steps", type=int, default=100, help="step limit per episode")
    rollout.add_argument("--seed", type=seed, default=0)
    rollout.add_argument("--out", default="runs/rollout")
    rollout.set_defaults(func=_cmd_rollout)

    gallery = sub.add_parser("gallery", help="draw generated Town maps as one contact sheet (PNG)")
    gallery.add_argument("--seeds", type=seed_list, default=None, help="comma-separated map seeds (default: the first --count of --split)")
    gallery.add_argument("--split", choices=["train", "val", "test"], default="train")
    gallery.add_argument("--count", type=int, default=12)
    gallery.add_argument("--tile-px", type=int, default=256)
    gallery.add_argument("--columns", type=int, default=None)
    gallery.add_argument("--out", default="runs/town_gallery.png")
    gallery.set_defaults(func=_cmd_gallery)

    gen = sub.add_parser("generate", help="rollouts to a sharded, resumable dataset on disk")
    gen.add_argument("--scenarios", type=_scenario_list, default=list(SCENARIOS), help=f"comma-separated, default all: {all_scenarios}")
    gen.add_argument("--episodes", type=_episode_counts, default=10,
                     help="per scenario: one count for all (10), or one per scenario (40,50,200)")
    gen.add_argument("--split", choices=["train", "val", "test"], default="train")
    gen.add_argument("--seed", type=seed, default=0, help="first episode seed within the split's range")
    gen.add_argument("--steps", type=int, default=200, help="step limit per episode")
    gen.add_argument("--stride", type=int, default=1, help="keep every n-th step as a frame")
    gen.add_argument("--image-size", type=image_size, default=(160, 96), help="WIDTHxHEIGHT")
    gen.add_argument("--depth", action="store_true", help="store per-pixel depth too")
    gen.add_argument("--ego", choices=["autopilot", "agent"], default="autopilot")
    gen.add_argument("--workers", type=int, default=1)
    gen.add_argument("--only", type=_scenario_list, default=None,
                     help="generate only these of --scenarios now (the manifest lists all; run again without it for the rest)")
    gen.add_argument("--out", required=True)
    gen.add_argument("--quiet", action="store_true")
    add_backend_arguments(gen)
    gen.set_defaults(func=_cmd_generate)

    ev = sub.add_parser("eval", help="open-loop forecasting metrics over rollouts; resumes an interrupted run")
    ev.add_argument("--scenarios", type=comma_list, default=list(SCENARIOS), help=f"comma-separated, default all: {all_scenarios}")
    ev.add_argument("--predictors", type=comma_list, required=True, help="comma-separated registry names")
    ev.add_argument("--episodes", type=int, default=5, help="per scenario; episode i uses seed + i")
    ev.add_argument("--seed", type=seed, default=0)
    ev.add_argument("--steps", type=int, default=200, help="step limit per episode")
    ev.add_argument("--workers", type=int, default=1, help="processes running whole episodes (with --backend ray: the local Ray's CPUs)")
    ev.add_argument("--batch-envs", type=int, default=1,
                    help="open loop with --perception: run this many episodes side by side, the map model batched across them")
    ev.add_argument("--out", default="runs/eval", help="results.jsonl, summary.json, summary.csv go here")
    ev.add_argument("--ego", choices=["autopilot", "agent"], default="autopilot",
                    help="who drives the ego: highway-env's IDM/MOBIL (default) or the IDLE meta-action")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.add_argument("--overwrite", action="store_true",
                    help="replace records in --out that another producer (code, checkpoint, options) made under the same names")
    ev.add_argument("--no-figures", dest="figures", action="store_false", help="skip the forecast figure per scenario")
    from .eval.closed_loop import add_closed_loop_arguments

    add_closed_loop_arguments(ev)
    add_backend_arguments(ev)
    ev.set_defaults(func=_cmd_eval)

    from .eval.video import add_video_arguments

    from .agents.perception.cli import add_commands as add_perception_commands

    add_perception_commands(sub)  # train-map, eval-map, bench-map, cache-features, bev-figure

    from .agents.predictors.hivt.cli import add_commands as add_predictor_commands

    add_predictor_commands(sub)  # train-predictor

    stack = sub.add_parser("bench-stack", help="the runtime claim: decode path vs direct (BEV) path, per stage, batch 1")
    stack.add_argument("--map-checkpoints", type=comma_list, default=["checkpoints/maptr.pt"], help="comma-separated map models")
    stack.add_argument("--data", default="data/pred_test", help="a `bevenv generate --stride 1` dataset: the scenes")
    stack.add_argument("--predictors", type=comma_list, default=["hivt"],
                       help="hivt (baseline vs bev) and/or densetnt (baseline vs bev-agents, both decoding the map): a row each")
    stack.add_argument("--scenes", type=int, default=100)
    stack.add_argument("--warmup", type=int, default=10)
    stack.add_argument("--threads", type=int, default=1)
    stack.add_argument("--out", default="runs/bench_stack.json")
    stack.add_argument("--figure", default="docs/figures/runtime.png", help="the runtime-scaling figure")
    stack.add_argument("--quiet", action="store_true")
    stack.set_defaults(func=_cmd_bench_stack)

    bb = sub.add_parser("bench-backend", help="episodes/min of the local and the Ray backend at 1 and 2 workers, side by side")
    bb.add_argument("--scenarios", type=comma_list, default=["Roundabout"])
    bb.add_argument("--predictors", type=comma_list, default=["constant_velocity"])
    bb.add_argument("--episodes", type=int, default=24, help="per scenario and run (long enough for a steady window)")
    bb.add_argument("--steps", type=int, default=100)
    bb.add_argument("--workers", type=count_list, default=[1, 2], help="comma-separated worker counts")
    bb.add_argument("--repeats", type=int, default=3, help="runs of every configuration (medians reported)")
    bb.add_argument("--seed", type=seed, default=0)
    bb.set_defaults(func=_cmd_bench_backend)

    loop = sub.add_parser("bench-loop", help="the default stack's closed-loop step (reference vs fast encoder) and eval throughput (1 vs N envs)")
    loop.add_argument("--perception", default="checkpoints/streammapnet.pt")
    loop.add_argument("--predictor", default="hivt")
    loop.add_argument("--episodes", type=int, default=4, help="closed-loop episodes per encoder")
    loop.add_argument("--steps", type=int, default=60)
    loop.add_argument("--eval-episodes", type=int, default=8, help="open-loop episodes per throughput run")
    loop.add_argument("--batch-envs", type=int, default=4)
    loop.add_argument("--seed", type=seed, default=2_000_000, help="held-out (test-split) episode seeds")
    loop.add_argument("--out", default="runs/bench_loop.json")
    loop.set_defaults(func=_cmd_bench_loop)

    table = sub.add_parser("paper-table", help="the paper's table: train to convergence and score every row, with paired intervals (resumable)")
    add_paper_table_arguments(table)
    table.set_defaults(func=_cmd_paper_table)

    video = sub.add_parser("video", help="an mp4 of one closed-loop episode: cameras, forecasts and the chosen plan")
    add_video_arguments(video)
    video.set_defaults(func=_cmd_video)
    return parser


def describe(err: BaseException) -> str:
    """One line for an expected failure: the file and what is wrong with it."""
    if isinstance(err, OSError) and err.filename is not None:
        return f"{err.filename}: {err.strerror or err}"
    return str(err)


def main(argv: list[str] | None = None) -> int:
    """Expected failures (bad input, unreadable or wrong files, unwritable output) end in
    one line ``bevenv: error: ...`` and exit status 2; ``--debug`` anywhere on the command
    line shows the traceback instead."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as err:
        if debug:
            raise
        print(f"bevenv: error: {describe(err)}", file=sys.stderr)
        return 2
    except TasksFailed as err:  # the rest of the run was recorded
        print(f"bevenv: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
