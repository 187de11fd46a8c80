"""``bevenv train-predictor --model densetnt``: HiVT's trainer (:func:`..hivt.train.fit`) on DenseTNT.

Deterministic and resumable as HiVT's: the same loop, schedule, batches, checkpoint and log,
with this model's losses (goal, offset, traj) and its own checkpoint format, so a DenseTNT
checkpoint is never read as a HiVT one. With ``val_samples`` the same convergence rule as
HiVT's: validated by minFDE_6 over the scored agents (:mod:`.validation`), ``<out>/best.pt``
the best so far (loadable as ``densetnt:PATH``), stopped by patience.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ...perception.checkpoint import build_model, read_checkpoint
from ...training import start_run
from ..hivt.data import Sample
from ..hivt.scene import Scene, StackedScenes
from ..hivt.train import PredictorTrainOptions, data_fingerprint, export, fit, run_summary
from .config import DenseTntConfig
from .data import training_scene, training_targets
from .losses import densetnt_loss
from .model import DenseTntModel
from .validation import val_min_fde
from .views import target_views

FORMAT = "bevenv-densetnt/1"


def batch_loss(model: DenseTntModel, batch: Scene) -> dict[str, torch.Tensor]:
    """The losses of one batch: every target agent a view, completed to its true end point."""
    views = target_views(batch)
    out = model(batch, views)
    future = views.local(batch.future[views.scene, views.agent])
    completed = model.completion(out["target"], future[:, None, -1])[:, 0]
    return densetnt_loss(out, completed, future, batch.future_valid[views.scene, views.agent])


def train_densetnt(cfg: DenseTntConfig, samples: list[Sample], out_dir: str | Path,
                   options: PredictorTrainOptions = PredictorTrainOptions(), *, perception: str | None = None,
                   command: str = "", progress: bool = True, val_samples: list[Sample] | None = None) -> dict:
    """Train on the samples with at least one agent whose end point is observed, validating on
    ``val_samples`` if given (the convergence rule); returns a summary (also ``<out>/summary.json``)."""
    pool = [s for s in samples if training_targets(s).any()]
    if not pool:
        raise ValueError("no sample has an agent to train on (present now, in range, its end point observed)")
    run = start_run(out_dir, options.threads, options.seed)
    model = DenseTntModel(cfg)
    scenes = StackedScenes.of([training_scene(s, cfg) for s in pool])
    validate = None if val_samples is None else val_min_fde(model, cfg, val_samples)
    state, val = fit(model, cfg.to_dict(), lambda idx: batch_loss(model, scenes.batch(idx)), len(scenes),
                     run, options, fmt=FORMAT, loss_parts=("goal", "offset", "traj"),
                     meta={"perception": perception, "command": command, "num_samples": len(pool),
                           "data": data_fingerprint(pool, val_samples)},
                     desc=f"train-predictor densetnt {cfg.setup}", progress=progress, validate=validate)
    summary = run_summary(state, model, options, len(pool), val, run[0], predictor="densetnt", setup=cfg.setup,
                          perception=perception, num_samples=len(pool),
                          num_val_samples=None if val_samples is None else len(val_samples))
    (run[0] / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def export_densetnt(out_dir: str | Path, dst: str | Path, half: bool = True) -> Path:
    return export(out_dir, dst, half, fmt=FORMAT)


def model_from_checkpoint(path_or_ckpt) -> tuple[DenseTntModel, DenseTntConfig, dict]:
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, dict) else read_checkpoint(path_or_ckpt, FORMAT, "densetnt predictor")
    return (*build_model(ckpt, DenseTntConfig.from_dict, DenseTntModel), ckpt)
