"""CLI commands of the map-BEV models: ``train-map``, ``eval-map``, ``bench-map``, ``bev-figure``.

``add_commands(subparsers)`` registers them on bevenv's argparse sub-parsers (bevenv/cli.py
calls it); ``python -m bevenv.agents.perception.cli ...`` runs them stand-alone.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from bevenv.argtypes import comma_list, positive_int
from bevenv.argtypes import seed as seed_arg
from bevenv.atomic import check_writable, write_json_atomic
from bevenv.eval.backend import add_backend_arguments

from .config import CONFIG_NAMES, RUNTIMES


def _names(text: str) -> list[str]:
    names = comma_list(text)
    bad = [n for n in names if n not in CONFIG_NAMES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown config(s) {bad}; accepted: {list(CONFIG_NAMES)}")
    return names


def _overrides(pairs: list[str] | None) -> dict:
    """``--set key=value`` (value parsed as JSON when it can be, e.g. bev_h=100, classes=[0,1])."""
    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--set needs key=value, got {pair!r}")
        k, v = pair.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
        if isinstance(out[k], list):
            out[k] = tuple(out[k])
    return out


def _command_line() -> str:
    return "bevenv " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def _cmd_train(args) -> int:
    from .config import get_config
    from .train import TrainOptions, export, train

    cfg = get_config(args.config, paper=args.paper, **_overrides(args.set))
    opts = TrainOptions(steps=args.steps, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                        warmup=args.warmup, seed=args.seed, threads=args.threads, ckpt_every=args.ckpt_every,
                        log_every=args.log_every, max_minutes=args.max_minutes, clip_len=args.clip_len,
                        ped_repeat=args.ped_repeat)
    summary = train(cfg, args.data, args.out, opts, val_root=args.val, val_frames=args.val_frames, resume=args.resume,
                    progress=not args.quiet, tensorboard=args.tensorboard, command=_command_line(), init=args.init,
                    init_prefixes=tuple(args.init_prefix) if args.init_prefix else None)
    print(json.dumps({k: v for k, v in summary.items() if k != "val"}, default=float))
    if "val" in summary:
        from .evaluate import format_metrics

        print(format_metrics(summary["val"], cfg.classes))
    if args.export and not summary.get("interrupted"):
        path = export(args.out, args.export, half=args.half, metrics=summary.get("val", {}), command=_command_line())
        print(f"weights-only checkpoint: {path}")
    return 0


def _cmd_eval(args) -> int:
    import torch

    from .checkpoint import model_from_checkpoint
    from .data import MapFrames
    from .evaluate import evaluate_map, format_metrics

    torch.set_num_threads(max(1, args.threads))
    if args.out:
        check_writable(args.out)
    model, cfg, ckpt = model_from_checkpoint(args.checkpoint)
    frames = MapFrames(args.data, progress=not args.quiet)
    metrics = evaluate_map(model, cfg, frames, score_threshold=args.score_threshold, max_frames=args.max_frames,
                           progress=not args.quiet, ap_variants=_ap_variants(args.ap_variant),
                           fast=not args.reference_encoder, memory_horizon=args.memory_horizon)
    print(f"{cfg.name}: {args.checkpoint} (step {ckpt.get('step', '?')}, {ckpt.get('train_seconds', 0) / 60:.1f} training minutes)")
    print(format_metrics(metrics, cfg.classes))
    if args.out:
        record = {"config": cfg.name, "checkpoint": str(args.checkpoint), "data": args.data, "step": ckpt.get("step"),
                  "train_minutes": ckpt.get("train_seconds", 0) / 60, "command": _command_line(), "metrics": metrics}
        write_json_atomic(args.out, record, default=float)
        print(f"metrics written to {args.out}")
    return 0


def _ap_variants(choice: str) -> tuple[str, ...]:
    """``--ap-variant``'s value as the AP variants to keep: one, or all for ``both``."""
    from bevenv.eval.metrics.map_ap import AP_VARIANTS

    return AP_VARIANTS if choice == "both" else (choice,)


def _cmd_bench(args) -> int:
    from .bench import format_ablation, format_bench, run_bench

    if args.out:
        check_writable(args.out)
    rows = run_bench(args.configs, paper=args.paper, warmup=args.warmup, iters=args.iters, threads=args.threads,
                     checkpoints=args.checkpoints, ablation=args.ablation)
    print(format_ablation(rows) if args.ablation else format_bench(rows))
    if args.out:
        write_json_atomic(args.out, rows)
    return 0


def _cmd_features(args) -> int:
    from .features import FeatureSpec, cache_features

    if args.out is not None and len(args.data) > 1:
        raise ValueError("--out takes one --data folder; leave it out to write DATA/features/<checkpoint name>")
    for data in args.data:
        out = Path(data) / "features" / Path(args.checkpoint).stem if args.out is None else Path(args.out)
        spec = FeatureSpec(checkpoint=str(args.checkpoint), sample_stride=args.sample_stride,
                           score_threshold=args.score_threshold, max_elements=args.max_elements)
        path = cache_features(data, out, spec, threads=args.threads, progress=not args.quiet, workers=args.workers,
                              backend=args.backend, ray_address=args.ray_address, runtime=args.runtime)
        print(f"features: {path}")
    return 0


def _cmd_figure(args) -> int:
    from .figure import bev_figure

    path = bev_figure(args.checkpoints, args.out, data=args.data, frame=args.frame, scenario=args.scenario,
                      seed=args.seed, steps=args.steps, predictions=not args.no_predictions)
    print(f"figure: {path}")
    return 0


def add_commands(sub) -> None:
    """Register train-map, eval-map, bench-map, cache-features and bev-figure on an argparse sub-parser set."""
    from bevenv.eval.metrics.map_ap import AP_VARIANTS

    names = ",".join(CONFIG_NAMES)
    tr = sub.add_parser("train-map", help="train a map-BEV model (MapTR / MapTRv2 / StreamMapNet style) on a generated dataset")
    tr.add_argument("--config", choices=CONFIG_NAMES, required=True)
    tr.add_argument("--paper", action="store_true", help="the paper's sizes (200x100 / 100x50 BEV, 256 channels, 6 layers)")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field (repeatable)")
    tr.add_argument("--data", type=comma_list, required=True, help="dataset folder(s) from `bevenv generate`, comma-separated")
    tr.add_argument("--val", type=comma_list, default=None, help="held-out dataset folder(s): evaluated at the end")
    tr.add_argument("--val-frames", type=int, default=300)
    tr.add_argument("--out", required=True, help="run folder: checkpoint.pt, log.csv, config.json, summary.json")
    tr.add_argument("--steps", type=int, default=4000)
    tr.add_argument("--batch-size", type=int, default=4)
    tr.add_argument("--lr", type=float, default=5e-4)
    tr.add_argument("--weight-decay", type=float, default=0.01)
    tr.add_argument("--warmup", type=int, default=200)
    tr.add_argument("--clip-len", type=int, default=2, help="frames per clip for temporal configs")
    tr.add_argument("--ped-repeat", type=int, default=1, help="show frames with a ped crossing this many times per epoch")
    tr.add_argument("--seed", type=seed_arg, default=0)
    tr.add_argument("--threads", type=int, default=2)
    tr.add_argument("--ckpt-every", type=int, default=200)
    tr.add_argument("--log-every", type=int, default=10)
    tr.add_argument("--max-minutes", type=float, default=None, help="stop once this much training time is spent (resumes count)")
    tr.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                    help="continue <out>/checkpoint.pt when it exists (default); --no-resume refuses to")
    tr.add_argument("--tensorboard", action="store_true", help="also log to <out>/tb (needs the tensorboard package)")
    tr.add_argument("--init", default=None, help="seed a fresh run from this checkpoint's weights where names and shapes match")
    tr.add_argument("--init-prefix", action="append", default=None, help="with --init: only these modules (e.g. backbone.), repeatable")
    tr.add_argument("--export", default=None, help="also write a small weights-only checkpoint here")
    tr.add_argument("--half", action="store_true", help="store the exported weights as float16")
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("eval-map", help="Chamfer AP / mAP of a map-model checkpoint on held-out episodes")
    ev.add_argument("--checkpoint", required=True)
    ev.add_argument("--data", type=comma_list, required=True)
    ev.add_argument("--max-frames", type=int, default=None)
    ev.add_argument("--score-threshold", type=float, default=0.0)
    ev.add_argument("--threads", type=int, default=2)
    ev.add_argument("--out", default=None, help="write the metrics as JSON here")
    ev.add_argument("--ap-variant", choices=(*AP_VARIANTS, "both"), default=AP_VARIANTS[0],
                    help="maptr: MapTR's headline AP (only pairs whose 2 m-radius buffers intersect are "
                         "scored; classes without GT count 0), the default; all-pairs: every pair scored, "
                         "classes without GT left out; both: the two from one forward pass")
    ev.add_argument("--memory-horizon", type=positive_int, default=None, metavar="N",
                    help="temporal models: drop the memory every N frames of an episode (1: every frame alone); "
                         "default: carried through whole episodes, as the loop runs them")
    ev.add_argument("--reference-encoder", action="store_true",
                    help="encode with the reference forward instead of the inference path (same outputs to "
                         "float rounding, about 1.8x slower)")
    ev.add_argument("--quiet", action="store_true")
    ev.set_defaults(func=_cmd_eval)

    be = sub.add_parser("bench-map", help="per-stage CPU latency (backbone, PV2BEV, decoder) at batch 1 for each config")
    be.add_argument("--configs", type=_names, default=list(CONFIG_NAMES), help=f"comma-separated, default all: {names}")
    be.add_argument("--paper", action="store_true", help="paper sizes instead of the CPU defaults")
    be.add_argument("--checkpoints", type=comma_list, default=None, help="time these checkpoints instead of fresh models")
    be.add_argument("--warmup", type=int, default=5)
    be.add_argument("--iters", type=int, default=20)
    be.add_argument("--threads", type=int, default=2)
    be.add_argument("--ablation", action="store_true", help="instead: the encoder after each cumulative step of the fast path")
    be.add_argument("--out", default=None, help="write the rows as JSON here")
    be.set_defaults(func=_cmd_bench)

    fe = sub.add_parser("cache-features", help="run a map model over a prediction dataset and save its BEV and decoded map per sampled frame")
    fe.add_argument("--checkpoint", required=True)
    fe.add_argument("--data", type=comma_list, required=True, help="dataset folder(s) from `bevenv generate --stride 1`")
    fe.add_argument("--out", default=None, help="default: DATA/features/<checkpoint name> (one --data only)")
    fe.add_argument("--sample-stride", type=int, default=2, help="keep every n-th frame with full history and future")
    fe.add_argument("--score-threshold", type=float, default=0.3)
    fe.add_argument("--max-elements", type=int, default=40)
    fe.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    fe.add_argument("--runtime", choices=RUNTIMES, default="torch",
                    help="onnxruntime: the encoder's convolutions through ONNX Runtime (pip install 'bevenv[onnx]'); "
                         "the same features to float rounding, so a cache may mix both")
    fe.add_argument("--workers", type=int, default=1, help="processes, each running whole episodes")
    fe.add_argument("--quiet", action="store_true")
    add_backend_arguments(fe)
    fe.set_defaults(func=_cmd_features)

    fi = sub.add_parser("bev-figure", help="the paper's BEV picture: PCA of the BEV features, GT map drawn over")
    fi.add_argument("--checkpoints", type=comma_list, required=True, help="one panel per checkpoint")
    fi.add_argument("--data", type=comma_list, default=None, help="take the frame from this dataset (else roll out the env)")
    fi.add_argument("--frame", type=int, default=0, help="frame index in --data")
    fi.add_argument("--scenario", default="Intersection", help="without --data: the scenario to roll out")
    fi.add_argument("--seed", type=seed_arg, default=0)
    fi.add_argument("--steps", type=int, default=20, help="without --data: env steps before the picture (temporal memory warms up)")
    fi.add_argument("--no-predictions", action="store_true", help="draw only the GT map")
    fi.add_argument("--out", default="docs/figures/bev_pca.png")
    fi.set_defaults(func=_cmd_figure)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m bevenv.agents.perception.cli``)."""
    parser = argparse.ArgumentParser(prog="bevenv", description=__doc__)
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:
        print(f"bevenv: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
