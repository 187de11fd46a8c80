"""What every trained predictor here shares: a model from a checkpoint, inputs by its setup.

A subclass sets ``REQUIRES`` (setup -> the inputs it needs) and ``load`` (checkpoint ->
model, config, checkpoint dict) and implements ``forecast``; this base loads the model, sets
``requires`` from the checkpoint's setup, refuses a BEV setup without the BEV, times each
forecast (``last_ms``) and fingerprints the checkpoint for result records.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, ClassVar

import numpy as np
import torch

from bevenv.predictor import PredictionInputs, Predictor
from bevenv.types import Forecast

from ..training import checkpoint_fingerprint


class CheckpointPredictor(Predictor):
    REQUIRES: ClassVar[dict[str, frozenset[str]]]
    load: ClassVar[Callable]

    def __init__(self, checkpoint: str | Path | dict, threads: int | None = None):
        if threads is not None:
            torch.set_num_threads(max(1, threads))
        self.model, self.cfg, self.checkpoint = type(self).load(checkpoint)
        self.requires = self.REQUIRES[self.cfg.setup]
        self.last_ms = 0.0  # milliseconds of the last forward
        self._source = checkpoint

    def fingerprint(self) -> dict:
        """The checkpoint behind the forecasts (for result fingerprints)."""
        return checkpoint_fingerprint(self._source, self.checkpoint)

    def forecast(self, inputs: PredictionInputs, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, K, F, 2) ego-frame trajectories and (N, K) probabilities of ``targets``, in order."""
        raise NotImplementedError

    @torch.no_grad()
    def predict(self, inputs: PredictionInputs) -> Forecast:
        start = time.perf_counter()
        targets = np.asarray(inputs.target_ids, np.int64)
        if self.cfg.uses_bev and inputs.bev is None:
            raise ValueError(f"this {self.name} checkpoint (setup {self.cfg.setup!r}) needs the BEV grid: "
                             "run it with a perception module")
        trajectories, probabilities = self.forecast(inputs, targets)
        self.last_ms = (time.perf_counter() - start) * 1e3
        return Forecast(track_ids=targets, trajectories=trajectories.astype(np.float32),
                        probabilities=probabilities / probabilities.sum(-1, keepdims=True))

    def target_rows(self, inputs: PredictionInputs, scene: dict, targets: np.ndarray) -> np.ndarray:
        """Each target's row among a scene's agents (``scene["rows"]``: the observed history rows)."""
        row_of = {int(t): i for i, t in enumerate(inputs.history.track_ids[scene["rows"]])}
        unseen = [int(t) for t in targets if int(t) not in row_of]
        if unseen:
            raise ValueError(f"target ids {unseen} have no observed history; {self.name} forecasts observed agents only")
        return np.array([row_of[int(t)] for t in targets], np.int64)
