"""The validation metric of the convergence rule: minFDE_6 over the scored agents, as the table scores.

The same quantity as ``bevenv paper-table``'s score of a split (``score_episodes`` in
eval/prediction_table.py: every scored agent of every sample, the open-loop scorer's
minFDE_6, summed per episode; here the mean over agents), computed on batches of the stacked validation scenes instead of
one predictor call per sample; tests/test_hivt.py checks that the two agree.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from bevenv.eval.metrics import open_loop_metrics

from .config import HivtConfig
from .data import Sample, training_scene
from .model import HivtModel, to_ego_frame
from .scene import StackedScenes

VAL_BATCH = 64  # scenes per forward: outputs do not depend on it (padding changes nothing)


def val_min_fde(model: HivtModel, cfg: HivtConfig, samples: list[Sample]) -> Callable[[], float]:
    """A function scoring ``model`` (as it is when called) on ``samples``: mean minFDE_6 (m)."""
    scored = [s for s in samples if s.scored_mask.any()]
    if not scored:
        raise ValueError("no validation sample has a scored agent (full history and future, inside the perception range)")
    scenes = StackedScenes.of([training_scene(s, cfg, agents=s.scored_mask) for s in scored])

    @torch.no_grad()
    def validate() -> float:
        values = []
        for start in range(0, len(scenes), VAL_BATCH):
            batch = scenes.batch(range(start, min(start + VAL_BATCH, len(scenes))))
            out = model(batch)
            scored_agents = batch.target
            trajectories = to_ego_frame(out["loc"], batch)[scored_agents].numpy()
            probabilities = torch.softmax(out["logits"], -1)[scored_agents].double().numpy()
            metrics = open_loop_metrics(trajectories, probabilities, batch.future[scored_agents].numpy(), ks=(6,), horizons_s=())
            values.append(metrics["minFDE_6"])
        return float(np.concatenate(values).mean())

    return validate
