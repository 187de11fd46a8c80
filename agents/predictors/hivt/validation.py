"""The validation metric of the convergence rule: minFDE_6 over the scored agents, as the table scores.

The same quantity as ``bevenv paper-table``'s score of a split (``score_episodes`` in
eval/prediction_table.py: every scored agent of every sample, the open-loop scorer's
minFDE_6, summed per episode; here the mean over agents), computed on batches of the stacked validation scenes instead of
one predictor call per sample; tests/test_hivt.py checks that the two agree. Every predictor
trained here shares :func:`mean_min_fde`; only its forward (:data:`Forecast`) differs.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from bevenv.eval.metrics import open_loop_metrics

from .config import HivtConfig
from .data import Sample, training_scene
from .model import HivtModel, to_ego_frame
from .scene import Scene, StackedScenes

VAL_BATCH = 64  # scenes per forward: outputs do not depend on it (padding changes nothing)

# a batch -> the ego-frame trajectories (A, K, F, 2) and probabilities (A, K) of its target agents, in (scene, row) order
Forecast = Callable[[Scene], tuple[torch.Tensor, torch.Tensor]]


def scored_scenes(samples: list[Sample], scene_of: Callable[[Sample], dict]) -> StackedScenes:
    """The validation scenes: ``scene_of(sample)`` (its scored agents the targets) of every sample with one."""
    scored = [s for s in samples if s.scored_mask.any()]
    if not scored:
        raise ValueError("no validation sample has a scored agent (full history and future, inside the perception range)")
    return StackedScenes.of([scene_of(s) for s in scored])


def mean_min_fde(scenes: StackedScenes, forecast: Forecast) -> Callable[[], float]:
    """A function scoring ``forecast`` (the model as it is when called) on ``scenes``: mean minFDE_6 (m)."""

    @torch.no_grad()
    def validate() -> float:
        values = []
        for start in range(0, len(scenes), VAL_BATCH):
            batch = scenes.batch(range(start, min(start + VAL_BATCH, len(scenes))))
            trajectories, probabilities = forecast(batch)
            metrics = open_loop_metrics(trajectories.numpy(), probabilities.double().numpy(),
                                        batch.future[batch.target].numpy(), ks=(6,), horizons_s=())
            values.append(metrics["minFDE_6"])
        return float(np.concatenate(values).mean())

    return validate


def val_min_fde(model: HivtModel, cfg: HivtConfig, samples: list[Sample]) -> Callable[[], float]:
    """HiVT's validation on ``samples``: :func:`mean_min_fde` of its forward."""

    def forecast(batch: Scene) -> tuple[torch.Tensor, torch.Tensor]:
        out = model(batch)
        return to_ego_frame(out["loc"], batch)[batch.target], torch.softmax(out["logits"], -1)[batch.target]

    return mean_min_fde(scored_scenes(samples, lambda s: training_scene(s, cfg, agents=s.scored_mask)), forecast)
