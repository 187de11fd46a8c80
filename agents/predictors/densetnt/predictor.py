"""The trained DenseTNT-style model as a bevenv :class:`~bevenv.predictor.Predictor`.

>>> predictor = make_predictor("densetnt", checkpoint="runs/densetnt/gt-map.pt")

What it ``requires`` follows the checkpoint's setup: the vector map always (DenseTNT samples
its goals on it), its Laplace scales for ``unc``, the BEV grid for both BEV strategies (and
for ``bev-agents`` only the agents' current poses out of ``history``). ``last_ms`` holds the
milliseconds of the last forward.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from bevenv.predictor import PredictionInputs, Predictor
from bevenv.types import Forecast

from ...training import checkpoint_fingerprint
from ..hivt.scene import collate, scene_from_inputs
from .train import model_from_checkpoint
from .views import target_views

REQUIRES = {
    "gt-map": frozenset({"history", "vector_map"}),
    "baseline": frozenset({"history", "vector_map"}),
    "unc": frozenset({"history", "vector_map", "map_uncertainty"}),
    "bev-vertices": frozenset({"history", "vector_map", "bev"}),
    "bev-agents": frozenset({"history", "vector_map", "bev"}),
}


class DenseTntPredictor(Predictor):
    name = "densetnt"

    def __init__(self, checkpoint: str | Path | dict, threads: int | None = None):
        if threads is not None:
            torch.set_num_threads(max(1, threads))
        self.model, self.cfg, self.checkpoint = model_from_checkpoint(checkpoint)
        self.requires = REQUIRES[self.cfg.setup]
        self.last_ms = 0.0
        self._source = checkpoint

    def fingerprint(self) -> dict:
        """The checkpoint behind the forecasts (for result fingerprints)."""
        return checkpoint_fingerprint(self._source, self.model)

    @torch.no_grad()
    def predict(self, inputs: PredictionInputs) -> Forecast:
        start = time.perf_counter()
        targets = np.asarray(inputs.target_ids, np.int64)
        if self.cfg.uses_bev and inputs.bev is None:
            raise ValueError(f"this densetnt checkpoint (setup {self.cfg.setup!r}) needs the BEV grid: run it with a perception module")
        if inputs.vector_map is None:
            raise ValueError("densetnt needs a vector map (its goal candidates lie on it)")
        scene = scene_from_inputs(inputs.history, targets, inputs.vector_map, inputs.bev if self.cfg.uses_bev else None,
                                  self.cfg.goal_points)
        row_of = {int(t): i for i, t in enumerate(inputs.history.track_ids[scene["rows"]])}
        unseen = [int(t) for t in targets if int(t) not in row_of]
        if unseen:
            raise ValueError(f"target ids {unseen} have no observed history; densetnt forecasts observed agents only")
        batch = collate([scene])
        views = target_views(batch)  # in row order
        loc, prob = self.model.decode(self.model(batch, views))
        traj = views.ego(loc).numpy()
        order = {int(r): v for v, r in enumerate(views.agent.tolist())}
        picks = np.array([order[row_of[int(t)]] for t in targets], np.int64)
        prob = prob.double().numpy()[picks]
        self.last_ms = (time.perf_counter() - start) * 1e3
        return Forecast(track_ids=targets, trajectories=traj[picks].astype(np.float32),
                        probabilities=prob / prob.sum(-1, keepdims=True))
