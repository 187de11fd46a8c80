"""``bevenv train-predictor --model densetnt``: DenseTNT's part of the shared command."""

from __future__ import annotations


def add_train_arguments(parser) -> None:
    parser.add_argument("--paper", action="store_true",
                        help="densetnt only: DenseTNT's sizes and the paper's appendix (dropout 0.2 for the BEV strategies; "
                             "its learning rate and weight decay for the setup and map model, replacing --lr and --weight-decay)")


def train_command(args) -> int:
    from ...perception.features import read_feature_manifest
    from ..hivt.cli import load_val_samples, train_and_export, with_bev_grid
    from .config import DenseTntConfig, paper_training
    from .data import load_setup_samples
    from .train import export_densetnt, train_densetnt

    # --embed-dim is the hidden size, --patch the bev-agents attention's patch; --paper overrides both
    cfg = DenseTntConfig(setup=args.setup, paper=args.paper, hidden=args.embed_dim, patch=tuple(args.patch))
    features = None if args.setup == "gt-map" else args.features
    if features is None and args.setup != "gt-map":
        raise ValueError(f"setup {args.setup!r} reads the map model's outputs: pass --features (a `bevenv cache-features` folder)")
    if args.paper:
        map_model = None if features is None else read_feature_manifest(features)["config"]
        args.lr, args.weight_decay = paper_training(args.setup, map_model)
    samples = load_setup_samples(args.data, features, args.setup, progress=not args.quiet)
    if cfg.uses_bev:
        cfg = with_bev_grid(cfg, samples)
    val_samples = load_val_samples(args, features, load_setup_samples)
    return train_and_export(args, cfg, samples, features, train_densetnt, export_densetnt, val_samples=val_samples)
