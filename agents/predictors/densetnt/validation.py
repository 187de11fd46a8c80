"""DenseTNT's validation metric for the convergence rule: HiVT's (:func:`..hivt.validation.mean_min_fde`,
minFDE_6 over the scored agents, as paper-table scores) on this model's decoded goal set."""

from __future__ import annotations

from typing import Callable

import torch

from ..hivt.data import Sample
from ..hivt.scene import Scene
from ..hivt.validation import mean_min_fde, scored_scenes
from .config import DenseTntConfig
from .data import training_scene
from .model import DenseTntModel
from .views import target_views


def val_min_fde(model: DenseTntModel, cfg: DenseTntConfig, samples: list[Sample]) -> Callable[[], float]:
    def forecast(batch: Scene) -> tuple[torch.Tensor, torch.Tensor]:
        views = target_views(batch)  # (scene, row) order, as the batch's target mask
        loc, prob = model.decode(model(batch, views))
        return views.ego(loc), prob

    return mean_min_fde(scored_scenes(samples, lambda s: training_scene(s, cfg, agents=s.scored_mask)), forecast)
