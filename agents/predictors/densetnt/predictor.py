"""The trained DenseTNT-style model as a bevenv :class:`~bevenv.predictor.Predictor`.

>>> predictor = make_predictor("densetnt", checkpoint="runs/densetnt/gt-map.pt")

What it ``requires`` follows the checkpoint's setup: the vector map always (DenseTNT samples
its goals on it), its Laplace scales for ``unc``, the BEV grid for both BEV strategies (and
for ``bev-agents`` only the agents' current poses out of ``history``). ``last_ms`` holds the
milliseconds of the last forward.
"""

from __future__ import annotations

import numpy as np

from bevenv.predictor import PredictionInputs

from ..checkpoint_predictor import CheckpointPredictor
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


class DenseTntPredictor(CheckpointPredictor):
    name = "densetnt"
    REQUIRES = REQUIRES
    load = staticmethod(model_from_checkpoint)

    def forecast(self, inputs: PredictionInputs, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if inputs.vector_map is None:
            raise ValueError("densetnt needs a vector map (its goal candidates lie on it)")
        scene = scene_from_inputs(inputs.history, targets, inputs.vector_map, inputs.bev if self.cfg.uses_bev else None,
                                  self.cfg.goal_points)
        rows = self.target_rows(inputs, scene, targets)
        batch = collate([scene])
        views = target_views(batch)  # one per target, in row order
        loc, prob = self.model.decode(self.model(batch, views))
        view_of = {row: v for v, row in enumerate(views.agent.tolist())}
        picks = np.array([view_of[int(r)] for r in rows], np.int64)
        return views.ego(loc).numpy()[picks], prob.double().numpy()[picks]
