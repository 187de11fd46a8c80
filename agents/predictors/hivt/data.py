"""Prediction samples: dataset frames with their futures and, per setup, the map or the BEV.

A sample is one frame of a ``bevenv generate --stride 1`` dataset with a full 2 s history
behind and the full 3 s future ahead (:func:`bevenv.agents.perception.features.sample_steps`),
joined with what the chosen setup reads: the GT map (``gt-map``), or the map model's decoded
map (``baseline``, ``unc``) or BEV grid (``bev``) from ``bevenv cache-features``. Only the
arrays a predictor reads are loaded (no images), so a few thousand samples fit in memory.

Agents: ``train_mask`` marks the agents a model learns from (present now, inside the
perception range, some future observed); ``scored_mask`` the ones every predictor is scored
on (a full history, the full future, inside the perception range), as in the environment's
open-loop scorer and the paper ("we only predict for agents within this perception range").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bevenv.dataset import dataset_shards, shard_scenario
from bevenv.predictor import PredictionInputs
from bevenv.types import AgentHistory, VectorMap

from ...perception.features import feature_shard, read_feature_manifest, sample_steps
from .config import FEATURE_SETUPS, HivtConfig
from .scene import scene_from_arrays

AGENT_KEYS = ("track_ids", "xy", "heading", "velocity", "size", "valid")
GT_MAP_KEYS = ("map_points", "map_classes", "map_instance_ids", "map_mask")
DEFAULT_RANGE = ((-15.0, 15.0), (-30.0, 30.0))  # bevenv.env.EnvConfig's perception range


@dataclass
class Sample:
    scenario: str
    episode: str
    step: int
    agents: dict[str, np.ndarray]  # AGENT_KEYS, (N, ...) with row 0 the ego
    future: np.ndarray  # (N, F, 2) ego frame
    future_valid: np.ndarray  # (N, F)
    vmap: VectorMap | None  # what the setup reads as its map
    bev: np.ndarray | None  # (C, H, W) float16
    train_mask: np.ndarray  # (N,) bool
    scored_mask: np.ndarray  # (N,) bool

    def history(self) -> AgentHistory:
        return AgentHistory(**{k: self.agents[k] for k in AGENT_KEYS})

    def inputs(self, requires: frozenset[str], gt_map: VectorMap | None = None) -> PredictionInputs:
        """A predictor's inputs for the scored agents: the setup's map, or ``gt_map`` instead."""
        vmap = gt_map if gt_map is not None else self.vmap
        wants_map = bool({"vector_map", "map_uncertainty"} & requires)
        if wants_map and vmap is not None and "map_uncertainty" not in requires:
            vmap = VectorMap(vmap.points, vmap.classes, vmap.instance_ids, vmap.scores, None)
        return PredictionInputs(history=self.history(), target_ids=self.agents["track_ids"][self.scored_mask],
                                vector_map=vmap if wants_map else None,
                                bev=self.bev.astype(np.float32) if "bev" in requires and self.bev is not None else None)


def in_range(xy_now: np.ndarray, x_range, y_range) -> np.ndarray:
    x, y = xy_now[..., 0], xy_now[..., 1]
    return (x >= x_range[0]) & (x < x_range[1]) & (y >= y_range[0]) & (y < y_range[1])


def _gt_map(shard, t: int) -> VectorMap:
    m = shard["map_mask"][t]
    return VectorMap(shard["map_points"][t][m], shard["map_classes"][t][m], shard["map_instance_ids"][t][m])


def _decoded_map(feat, s: int) -> VectorMap:
    m = feat["map_mask"][s]
    return VectorMap(feat["map_points"][s][m], feat["map_classes"][s][m], np.full(int(m.sum()), -1, np.int64),
                     feat["map_scores"][s][m], feat["map_scale"][s][m].astype(np.float32))


def load_samples(data_root: str | Path, features: str | Path | None = None, setup: str = "gt-map",
                 sample_stride: int = 2, max_episodes: int | None = None, progress: bool = False,
                 perception_range=DEFAULT_RANGE) -> list[Sample]:
    """Every sample of a dataset for one setup. ``features`` (a cache-features folder) is
    needed for the setups that read the map model (``FEATURE_SETUPS``); when given, its
    sampled frames are used, so all setups (and the training-free baselines) are scored on
    the same frames. ``none`` reads no map and no BEV."""
    root = Path(data_root)
    shards = dataset_shards(root)[:max_episodes]
    if setup in FEATURE_SETUPS and features is None:
        raise ValueError(f"setup {setup!r} reads the map model's outputs: pass features (a `bevenv cache-features` folder)")
    if features is not None:
        feature_manifest = read_feature_manifest(features)
        sample_stride = feature_manifest["sample_stride"]
    keys = [f"agents_{k}" for k in AGENT_KEYS] + ["step", "future_xy", "future_valid"]
    keys += list(GT_MAP_KEYS) if setup == "gt-map" else []
    samples = []
    for file in tqdm(shards, desc="load samples", unit="episode", disable=not progress):
        name = file.path.name
        shard = file.read(keys)
        feat = None
        if features is not None:
            feature_file = feature_shard(features, feature_manifest, name)
            if not feature_file.path.exists():
                raise ValueError(f"{feature_file.path} is missing: run `bevenv cache-features` on {root} first")
            feat = feature_file.read()
            frames = feat["frame"]
        else:
            frames = sample_steps(shard["step"], sample_stride)
        scenario = shard_scenario(name)
        for s, t in enumerate(frames):
            agents = {k: shard[f"agents_{k}"][t] for k in AGENT_KEYS}
            fut, fvalid = shard["future_xy"][t], shard["future_valid"][t]
            inside = in_range(agents["xy"][:, -1], *perception_range) & (agents["track_ids"] >= 0)
            present = agents["valid"][:, -1]
            vmap = _gt_map(shard, t) if setup == "gt-map" else (_decoded_map(feat, s) if setup in ("baseline", "unc") else None)
            samples.append(Sample(
                scenario=scenario, episode=name, step=int(shard["step"][t]), agents=agents, future=fut,
                future_valid=fvalid, vmap=vmap, bev=feat["bev"][s] if setup == "bev" else None,
                train_mask=present & inside & fvalid.any(-1),
                scored_mask=agents["valid"].all(-1) & inside & fvalid.all(-1),
            ))
    return samples


def gt_maps(data_root: str | Path, samples: list[Sample]) -> list[VectorMap]:
    """The GT map of each sample (for privileged baselines scored on the same frames)."""
    files = {file.path.name: file for file in dataset_shards(data_root)}
    cache: dict[str, dict] = {}
    out = []
    for smp in samples:
        if smp.episode not in cache:
            cache = {smp.episode: files[smp.episode].read(("step", *GT_MAP_KEYS))}
        shard = cache[smp.episode]
        out.append(_gt_map(shard, int(np.flatnonzero(shard["step"] == smp.step)[0])))
    return out


def training_scene(sample: Sample, cfg: HivtConfig, agents: np.ndarray | None = None) -> dict:
    """The model-input scene of a sample, with its future; its ``target`` agents are
    ``agents`` (default the ones to learn from, ``train_mask``)."""
    vmap = sample.vmap if cfg.uses_map else None
    return scene_from_arrays(
        sample.agents, vmap.points if vmap else np.zeros((0, 20, 2), np.float32),
        vmap.classes if vmap else np.zeros(0, np.int64),
        vmap.laplace_scale if vmap is not None and cfg.setup == "unc" else None,
        sample.train_mask if agents is None else agents, cfg.lane_points, bev=sample.bev if cfg.uses_bev else None,
        future=sample.future, future_valid=sample.future_valid,
    )
