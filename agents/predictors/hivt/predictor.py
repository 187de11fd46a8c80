"""The trained HiVT-style model as a bevenv :class:`~bevenv.predictor.Predictor`.

>>> predictor = make_predictor("hivt")  # the committed default: checkpoints/hivt-unc-streammapnet.pt
>>> env = ForecastingWrapper(gym.make("bevenv/Intersection-v0"), predictor,
...                          perception=MapPerception("checkpoints/streammapnet.pt"), map_source="perception")

What it ``requires`` follows the checkpoint's setup: ``bev`` the BEV grid, ``unc`` the map
with Laplace scales, ``baseline`` and ``gt-map`` the vector map (which one, GT or decoded,
is the wrapper's ``map_source``). ``last_ms`` holds the milliseconds of the last forward.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from bevenv.predictor import Predictor, PredictionInputs
from bevenv.types import Forecast

from ...training import checkpoint_fingerprint
from .model import to_ego_frame
from .scene import collate, scene_from_inputs
from .train import model_from_checkpoint

REQUIRES = {
    "gt-map": frozenset({"history", "vector_map"}),
    "baseline": frozenset({"history", "vector_map"}),
    "unc": frozenset({"history", "vector_map", "map_uncertainty"}),
    "bev": frozenset({"history", "bev"}),
}


class HivtPredictor(Predictor):
    name = "hivt"

    def __init__(self, checkpoint: str | Path | dict, threads: int | None = None):
        if threads is not None:
            torch.set_num_threads(max(1, threads))
        self.model, self.cfg, self.checkpoint = model_from_checkpoint(checkpoint)
        self.requires = REQUIRES[self.cfg.setup]
        self.last_ms = 0.0
        self._source = checkpoint

    def fingerprint(self) -> dict:
        """The checkpoint behind the forecasts (for result fingerprints)."""
        return checkpoint_fingerprint(self._source, self.checkpoint)

    @torch.no_grad()
    def predict(self, inputs: PredictionInputs) -> Forecast:
        start = time.perf_counter()
        targets = np.asarray(inputs.target_ids, np.int64)
        if self.cfg.uses_bev and inputs.bev is None:
            raise ValueError("this hivt checkpoint (setup 'bev') needs the BEV grid: run it with a perception module")
        scene = scene_from_inputs(inputs.history, targets, inputs.vector_map if self.cfg.uses_map else None,
                                  inputs.bev if self.cfg.uses_bev else None, self.cfg.lane_points)
        batch = collate([scene])
        out = self.model(batch)
        traj = to_ego_frame(out["loc"], batch)[0].numpy()
        prob = torch.softmax(out["logits"][0], -1).double().numpy()
        row_of = {int(t): i for i, t in enumerate(inputs.history.track_ids[scene["rows"]])}
        unseen = [int(t) for t in targets if int(t) not in row_of]
        if unseen:
            raise ValueError(f"target ids {unseen} have no observed history; hivt forecasts observed agents only")
        rows = np.array([row_of[int(t)] for t in targets], np.int64)
        prob = prob[rows]
        self.last_ms = (time.perf_counter() - start) * 1e3
        return Forecast(track_ids=targets, trajectories=traj[rows].astype(np.float32),
                        probabilities=prob / prob.sum(-1, keepdims=True))
