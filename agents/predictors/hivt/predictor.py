"""The trained HiVT-style model as a bevenv :class:`~bevenv.predictor.Predictor`.

>>> predictor = make_predictor("hivt")  # the committed default: checkpoints/hivt-unc-streammapnet.pt
>>> env = ForecastingWrapper(gym.make("bevenv/Intersection-v0"), predictor,
...                          perception=MapPerception("checkpoints/streammapnet.pt"), map_source="perception")

What it ``requires`` follows the checkpoint's setup: ``bev`` the BEV grid, ``unc`` the map
with Laplace scales, ``baseline`` and ``gt-map`` the vector map (which one, GT or decoded,
is the wrapper's ``map_source``). ``last_ms`` holds the milliseconds of the last forward.
"""

from __future__ import annotations

import numpy as np
import torch

from bevenv.predictor import PredictionInputs

from ..checkpoint_predictor import CheckpointPredictor
from .model import to_ego_frame
from .scene import collate, scene_from_inputs
from .train import model_from_checkpoint

REQUIRES = {
    "gt-map": frozenset({"history", "vector_map"}),
    "baseline": frozenset({"history", "vector_map"}),
    "unc": frozenset({"history", "vector_map", "map_uncertainty"}),
    "bev": frozenset({"history", "bev"}),
    "none": frozenset({"history"}),
}


class HivtPredictor(CheckpointPredictor):
    name = "hivt"
    REQUIRES = REQUIRES
    load = staticmethod(model_from_checkpoint)

    def forecast(self, inputs: PredictionInputs, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        scene = scene_from_inputs(inputs.history, targets, inputs.vector_map if self.cfg.uses_map else None,
                                  inputs.bev if self.cfg.uses_bev else None, self.cfg.lane_points)
        rows = self.target_rows(inputs, scene, targets)
        batch = collate([scene])
        out = self.model(batch)
        traj = to_ego_frame(out["loc"], batch)[0].numpy()
        prob = torch.softmax(out["logits"][0], -1).double().numpy()
        return traj[rows], prob[rows]
