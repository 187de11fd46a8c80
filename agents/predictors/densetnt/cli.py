"""``bevenv train-predictor --model densetnt``: DenseTNT's part of the shared command."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path


def add_train_arguments(parser) -> None:
    parser.add_argument("--paper", action="store_true",
                        help="densetnt only: DenseTNT's sizes and the paper's appendix (dropout 0.2 for the BEV strategies)")


def train_command(args) -> int:
    from dataclasses import replace

    from ..hivt.train import PredictorTrainOptions
    from .config import DenseTntConfig
    from .data import load_setup_samples
    from .train import export_densetnt, train_densetnt

    # --embed-dim is the hidden size, --patch the bev-agents attention's patch; --paper overrides both
    cfg = DenseTntConfig(setup=args.setup, paper=args.paper, hidden=args.embed_dim, patch=tuple(args.patch))
    features = None if args.setup == "gt-map" else args.features
    if features is None and args.setup != "gt-map":
        raise ValueError(f"setup {args.setup!r} reads the map model's outputs: pass --features (a `bevenv cache-features` folder)")
    samples = load_setup_samples(args.data, features, args.setup, progress=not args.quiet)
    if cfg.uses_bev:
        bev = samples[0].bev
        cfg = replace(cfg, bev_channels=int(bev.shape[0]), bev_size=(int(bev.shape[1]), int(bev.shape[2])))
    opts = PredictorTrainOptions(steps=args.steps, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                                 seed=args.seed, threads=args.threads, max_minutes=args.max_minutes)
    command = "bevenv " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    perception = None if features is None else json.loads((Path(features) / "manifest.json").read_text())["config"]
    summary = train_densetnt(cfg, samples, args.out, opts, perception=perception, command=command, progress=not args.quiet)
    print(json.dumps(summary))
    if args.export and not summary["interrupted"]:
        print(f"weights-only checkpoint: {export_densetnt(args.out, args.export)}")
    return 0
