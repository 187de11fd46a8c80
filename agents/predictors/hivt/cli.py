"""CLI commands of the HiVT-style predictor: ``train-predictor`` and ``prediction-figure``."""

from __future__ import annotations

import json
import shlex
import sys

from bevenv.argtypes import comma_list
from bevenv.argtypes import seed as seed_arg

from .config import SETUPS


def _cmd_train(args) -> int:
    from dataclasses import replace

    from .config import HivtConfig
    from ...perception.features import read_feature_manifest
    from .data import load_samples
    from .train import PredictorTrainOptions, export, train_predictor

    features = None if args.setup == "gt-map" else args.features
    samples = load_samples(args.data, features, args.setup, progress=not args.quiet)
    cfg = HivtConfig(setup=args.setup, embed_dim=args.embed_dim, patch=tuple(args.patch))
    if args.setup == "bev":
        bev = samples[0].bev
        cfg = replace(cfg, bev_channels=int(bev.shape[0]), bev_size=(int(bev.shape[1]), int(bev.shape[2])))
    opts = PredictorTrainOptions(steps=args.steps, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                                 seed=args.seed, threads=args.threads, max_minutes=args.max_minutes)
    command = "bevenv " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    perception = None if features is None else read_feature_manifest(features)["config"]
    summary = train_predictor(cfg, samples, args.out, opts, perception=perception, command=command, progress=not args.quiet)
    print(json.dumps(summary))
    if args.export and not summary["interrupted"]:
        print(f"weights-only checkpoint: {export(args.out, args.export)}")
    return 0


def _cmd_figure(args) -> int:
    from .figure import prediction_figure

    print(f"figure: {prediction_figure(args.checkpoints, args.data, args.features, args.scenes, args.out)}")
    return 0


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def add_commands(sub) -> None:
    tr = sub.add_parser("train-predictor", help="train the HiVT-style predictor for one map setup on a prediction dataset")
    tr.add_argument("--setup", choices=SETUPS, required=True)
    tr.add_argument("--data", required=True, help="a `bevenv generate --stride 1` dataset folder")
    tr.add_argument("--features", default=None, help="its `bevenv cache-features` folder (every setup but gt-map)")
    tr.add_argument("--out", required=True, help="run folder: checkpoint.pt, log.csv, summary.json")
    tr.add_argument("--steps", type=int, default=1000)
    tr.add_argument("--batch-size", type=int, default=16)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--weight-decay", type=float, default=1e-4)
    tr.add_argument("--embed-dim", type=int, default=64)
    tr.add_argument("--patch", type=int, nargs=2, default=(6, 3), metavar=("ROWS", "COLS"), help="bev setup: BEV cells per patch")
    tr.add_argument("--seed", type=seed_arg, default=0)
    tr.add_argument("--threads", type=int, default=1)
    tr.add_argument("--max-minutes", type=float, default=None)
    tr.add_argument("--export", default=None, help="also write a small weights-only (fp16) checkpoint here")
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=_cmd_train)

    fi = sub.add_parser("prediction-figure", help="the paper's prediction picture: BEV PCA, map, history, GT future, 6 modes")
    fi.add_argument("--checkpoints", type=comma_list, required=True, help="hivt checkpoints, one panel each")
    fi.add_argument("--data", default="data/pred_test")
    fi.add_argument("--features", default="data/pred_test/features/maptr", help="the BEV background (and decoded maps)")
    fi.add_argument("--scenes", type=_ints, default=[0, 120, 300], help="indices among the scenes with scored agents")
    fi.add_argument("--out", default="docs/figures/prediction.png")
    fi.set_defaults(func=_cmd_figure)
