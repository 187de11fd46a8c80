"""CLI commands of the HiVT-style predictor: ``train-predictor`` and ``prediction-figure``."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from bevenv.argtypes import comma_list
from bevenv.argtypes import seed as seed_arg

from ..densetnt.cli import add_train_arguments as add_densetnt_arguments
from ..densetnt.config import SETUPS as DENSETNT_SETUPS
from .config import BEV_FRAMES, FEATURE_SETUPS, MAX_EPOCHS, PATIENCE, SETUPS

TRAIN_HELP = """Train the HiVT- or DenseTNT-style predictor for one map setup on a prediction dataset.

The progress bar and <out>/log.csv report samples/s (training steps only). With --val-data
(either model) the run follows the convergence rule: it is scored on the validation split every
--eval-every steps (default: once per epoch) by minFDE_6 over the scored agents, as
paper-table scores; <out>/best.pt is the best-by-validation checkpoint (loadable as
hivt:PATH or densetnt:PATH); it stops after --patience validations without a new best, or at --max-epochs
(the cosine schedule's length; without it, --steps). <out>/summary.json records epochs,
best_step, best_epoch, best_val_minFDE6, stopped_early and samples_per_second.
"""


def with_bev_grid(cfg, samples):
    """``cfg`` sized to the samples' BEV grid (channels, rows, columns)."""
    from dataclasses import replace

    channels, rows, cols = samples[0].bev.shape
    return replace(cfg, bev_channels=int(channels), bev_size=(int(rows), int(cols)))


def train_and_export(args, cfg, samples, features, train, export, **train_kwargs) -> int:
    """The rest of every ``train-predictor``: options from ``args``, ``train``, the summary, ``export``."""
    from ...perception.features import read_feature_manifest
    from .train import PredictorTrainOptions

    opts = PredictorTrainOptions(steps=args.steps, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                                 seed=args.seed, threads=args.threads, max_minutes=args.max_minutes,
                                 max_epochs=args.max_epochs or (MAX_EPOCHS if args.val_data else None),
                                 patience=args.patience if args.val_data else None,
                                 eval_every=args.eval_every)
    command = "bevenv " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    perception = None if features is None else read_feature_manifest(features)["config"]
    summary = train(cfg, samples, args.out, opts, perception=perception, command=command, progress=not args.quiet,
                    **train_kwargs)
    print(json.dumps(summary))
    if args.export and not summary["interrupted"]:
        print(f"weights-only checkpoint: {export(args.out, args.export)}")
    return 0


def load_val_samples(args, features, load) -> list | None:
    """``--val-data``'s samples by ``load`` (a model's loader), its features DIR/features/<the --features folder's name>."""
    if not args.val_data:
        return None
    val_features = Path(args.val_data) / "features" / Path(features).name if features is not None else None
    return load(args.val_data, val_features, args.setup, progress=not args.quiet)


def _cmd_train(args) -> int:
    if args.model == "densetnt":
        from ..densetnt.cli import train_command

        return train_command(args)
    from .config import HivtConfig
    from .data import load_samples
    from .train import export, train_predictor

    features = args.features if args.setup in FEATURE_SETUPS else None
    samples = load_samples(args.data, features, args.setup, progress=not args.quiet)
    val_samples = load_val_samples(args, features, load_samples)
    cfg = HivtConfig(setup=args.setup, embed_dim=args.embed_dim, patch=tuple(args.patch), bev_frame=args.bev_frame)
    if args.setup == "bev":
        cfg = with_bev_grid(cfg, samples)
    return train_and_export(args, cfg, samples, features, train_predictor, export, val_samples=val_samples)


def _cmd_bench_train(args) -> int:
    from .bench import bench_train

    r = bench_train(args.data, args.steps, args.batch_size, args.rounds, args.episodes)
    print(f"train-predictor gt-map, batch {r['batch_size']}, {r['steps']} steps, one thread "
          f"(load average {r['load_average'][0]:.2f}); samples/s per round:")
    print(f"  per-sample (commit {r['baseline_commit'][:7]}): {', '.join(f'{v:.0f}' for v in r['baseline'])}")
    print(f"  batched (this tree):          {', '.join(f'{v:.0f}' for v in r['batched'])}")
    print(f"  median {r['median']['batched']:.0f} vs {r['median']['baseline']:.0f} samples/s: {r['speedup']:.2f}x")
    return 0


def _cmd_figure(args) -> int:
    from .figure import prediction_figure

    print(f"figure: {prediction_figure(args.checkpoints, args.data, args.features, args.scenes, args.out)}")
    return 0


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def add_commands(sub) -> None:
    tr = sub.add_parser("train-predictor", help="train the HiVT- or DenseTNT-style predictor for one map setup on a prediction dataset",
                        description=TRAIN_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    tr.add_argument("--model", choices=("hivt", "densetnt"), default="hivt")
    tr.add_argument("--setup", choices=sorted(set(SETUPS) | set(DENSETNT_SETUPS)), required=True,
                    help=f"hivt: {', '.join(SETUPS)}; densetnt: {', '.join(DENSETNT_SETUPS)}")
    tr.add_argument("--data", required=True, help="a `bevenv generate --stride 1` dataset folder")
    tr.add_argument("--features", default=None, help=f"its `bevenv cache-features` folder (setups {', '.join(FEATURE_SETUPS)})")
    tr.add_argument("--val-data", default=None, metavar="DIR",
                    help="a validation dataset (the convergence rule; its features are read from DIR/features/<model>, <model> the --features folder's name)")
    tr.add_argument("--out", required=True, help="run folder: checkpoint.pt, best.pt (with --val-data), log.csv, summary.json")
    tr.add_argument("--steps", type=int, default=1000, help="the run's length when --max-epochs is not given")
    tr.add_argument("--max-epochs", type=float, default=None,
                    help=f"the run's length in epochs of the training samples (default with --val-data: {MAX_EPOCHS})")
    tr.add_argument("--patience", type=int, default=PATIENCE,
                    help="with --val-data: stop after this many validations in a row without a new best minFDE_6")
    tr.add_argument("--eval-every", type=int, default=None, help="with --val-data: steps between validations (default one epoch)")
    tr.add_argument("--batch-size", type=int, default=16)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--weight-decay", type=float, default=1e-4)
    tr.add_argument("--embed-dim", type=int, default=64)
    tr.add_argument("--patch", type=int, nargs=2, default=(6, 3), metavar=("ROWS", "COLS"), help="bev setup: BEV cells per patch")
    tr.add_argument("--bev-frame", choices=BEV_FRAMES, default="ego",
                    help="bev setup: attend over patches of the ego-frame grid, or of a window turned to each agent's heading")
    tr.add_argument("--seed", type=seed_arg, default=0)
    tr.add_argument("--threads", type=int, default=1)
    tr.add_argument("--max-minutes", type=float, default=None)
    tr.add_argument("--export", default=None,
                    help="also write a small weights-only (fp16) checkpoint here (of best.pt with --val-data)")
    tr.add_argument("--quiet", action="store_true")
    add_densetnt_arguments(tr)
    tr.set_defaults(func=_cmd_train)

    be = sub.add_parser("bench-train", help="training samples/s of train-predictor beside the per-sample trainer it replaced, side by side")
    be.add_argument("--data", default="data/pred_test", help="a `bevenv generate --stride 1` dataset (gt-map setup)")
    be.add_argument("--steps", type=int, default=60)
    be.add_argument("--batch-size", type=int, default=16)
    be.add_argument("--rounds", type=int, default=3, help="alternating runs of each trainer (the medians are compared)")
    be.add_argument("--episodes", type=int, default=None, help="use only the first episodes of --data")
    be.set_defaults(func=_cmd_bench_train)

    fi = sub.add_parser("prediction-figure", help="the paper's prediction picture: BEV PCA, map, history, GT future, 6 modes")
    fi.add_argument("--checkpoints", type=comma_list, required=True, help="hivt checkpoints, one panel each")
    fi.add_argument("--data", default="data/pred_test")
    fi.add_argument("--features", default="data/pred_test/features/maptr", help="the BEV background (and decoded maps)")
    fi.add_argument("--scenes", type=_ints, default=[0, 120, 300], help="indices among the scenes with scored agents")
    fi.add_argument("--out", default="docs/figures/prediction.png")
    fi.set_defaults(func=_cmd_figure)
