"""Prediction samples for each DenseTNT setup, on HiVT's loader, and their training scenes.

The map each setup reads is :attr:`DenseTntConfig.map_source` (the GT map, or the map
model's decoded map from ``bevenv cache-features``); the two BEV strategies also read the
BEV grid of the same frames. A training view is an agent with its end point observed (the
goal DenseTNT learns to find), present now and inside the perception range.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..hivt.data import Sample, load_samples
from ..hivt.scene import scene_from_arrays
from .config import BEV_SETUPS, SETUPS, DenseTntConfig


def load_setup_samples(data_root: str | Path, features: str | Path | None, setup: str,
                       progress: bool = False) -> list[Sample]:
    """Every sample of a dataset with what ``setup`` reads: its map and, for the BEV setups, the BEV."""
    if setup not in SETUPS:
        raise ValueError(f"setup must be one of {list(SETUPS)}, got {setup!r}")
    source = DenseTntConfig(setup=setup).map_source
    samples = load_samples(data_root, None if setup == "gt-map" else features, source, progress=progress)
    if setup not in BEV_SETUPS:
        return samples
    grids = load_samples(data_root, features, "bev", progress=progress)
    return [replace(s, bev=g.bev) for s, g in zip(samples, grids, strict=True)]


def training_targets(sample: Sample) -> np.ndarray:
    """(N,) the agents a model learns from: HiVT's training agents whose end point is observed."""
    return sample.train_mask & sample.future_valid[:, -1]


def training_scene(sample: Sample, cfg: DenseTntConfig, agents: np.ndarray | None = None) -> dict:
    """The scene of a sample, its targets ``agents`` (default: :func:`training_targets`)."""
    vmap = sample.vmap
    return scene_from_arrays(
        sample.agents, vmap.points, vmap.classes, vmap.laplace_scale if cfg.setup == "unc" else None,
        training_targets(sample) if agents is None else agents, cfg.goal_points, bev=sample.bev if cfg.uses_bev else None,
        future=sample.future, future_valid=sample.future_valid,
    )
