"""One prediction scene as arrays, and a batch of them as padded tensors.

A scene is everything a HiVT-style forward pass reads, in the ego frame at prediction time:
agent histories (row 0 the ego), the map as lane polylines (GT or decoded, with Laplace
scales for ``unc``), the BEV grid (``bev``), and, for training, the futures. Scenes are
built from bevenv's own containers (:func:`scene_from_inputs`) or from dataset arrays
(:func:`scene_from_arrays`), so training and the in-loop predictor see the same thing.
Batches pad agents and lanes to the batch's largest scene; for training, a dataset's scenes
are stacked once (:class:`StackedScenes`) and a batch is an index into them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bevenv.types import AgentHistory, VectorMap


def resample_polylines(points: np.ndarray, num: int) -> np.ndarray:
    """(M, P, 2) polylines with evenly spaced vertices -> (M, num, 2), by index interpolation."""
    p = points.shape[1]
    if p == num:
        return points.astype(np.float32)
    s = np.linspace(0.0, p - 1, num)
    lo = np.floor(s).astype(int)
    hi = np.minimum(lo + 1, p - 1)
    w = (s - lo)[None, :, None]
    return ((1 - w) * points[:, lo] + w * points[:, hi]).astype(np.float32)


@dataclass
class Scene:
    """Tensors of a batch of B scenes (or numpy arrays of one, without the batch axis)."""

    xy: torch.Tensor  # (B, N, T, 2)
    valid: torch.Tensor  # (B, N, T) bool
    heading: torch.Tensor  # (B, N) yaw now, ego frame
    target: torch.Tensor  # (B, N) bool: agents to forecast (and to train on)
    lanes: torch.Tensor  # (B, L, P, 2)
    lane_class: torch.Tensor  # (B, L) long
    lane_valid: torch.Tensor  # (B, L) bool
    lane_scale: torch.Tensor  # (B, L, P, 2) Laplace scales (zeros when unknown)
    bev: torch.Tensor | None = None  # (B, C, H, W)
    future: torch.Tensor | None = None  # (B, N, F, 2)
    future_valid: torch.Tensor | None = None  # (B, N, F) bool

    @property
    def present(self) -> torch.Tensor:
        return self.valid[..., -1]


def _scene(xy, valid, heading, target, vmap_points, vmap_classes, vmap_scale, lane_points, bev, future, future_valid) -> dict:
    seen = np.asarray(valid).any(-1)  # padding rows never are: drop them (attention cost grows with N^2)
    seen[0] = True  # the ego stays row 0
    xy, valid, heading, target = xy[seen], valid[seen], heading[seen], target[seen]
    if future is not None:
        future, future_valid = future[seen], future_valid[seen]
    lanes = resample_polylines(np.asarray(vmap_points, np.float32), lane_points) if len(vmap_points) else np.zeros((0, lane_points, 2), np.float32)
    scale = (resample_polylines(np.asarray(vmap_scale, np.float32), lane_points) if vmap_scale is not None and len(vmap_scale)
             else np.zeros_like(lanes))
    return dict(rows=np.flatnonzero(seen), xy=np.asarray(xy, np.float32), valid=np.asarray(valid, bool), heading=np.asarray(heading, np.float32),
                target=np.asarray(target, bool), lanes=lanes, lane_class=np.asarray(vmap_classes, np.int64),
                lane_valid=np.ones(len(lanes), bool), lane_scale=scale,
                bev=None if bev is None else np.asarray(bev), future=future, future_valid=future_valid)


def scene_from_inputs(history: AgentHistory, target_ids: np.ndarray, vmap: VectorMap | None, bev: np.ndarray | None,
                      lane_points: int) -> dict:
    """A scene from a predictor's inputs (in the loop); agents never observed are dropped, so
    use ``scene["rows"]`` to map the scene's agents back to ``history`` rows."""
    target = np.isin(history.track_ids, target_ids) & (history.track_ids >= 0)
    vmap = vmap if vmap is not None else VectorMap.empty()
    return _scene(history.xy, history.valid, history.heading[:, -1], target, vmap.points, vmap.classes,
                  vmap.laplace_scale, lane_points, bev, None, None)


def scene_from_arrays(agents: dict, map_points, map_classes, map_scale, target, lane_points: int,
                      bev=None, future=None, future_valid=None) -> dict:
    """A scene from one dataset frame: ``agents`` holds xy, valid, heading (N, T) arrays."""
    return _scene(agents["xy"], agents["valid"], agents["heading"][:, -1], target, map_points, map_classes,
                  map_scale, lane_points, bev, future, future_valid)


AGENT_FIELDS = ("xy", "valid", "heading", "target")  # the Scene fields with agents on axis 1 (and the futures)
LANE_FIELDS = ("lanes", "lane_class", "lane_valid", "lane_scale")  # those with lanes on axis 1


def collate(scenes: list[dict]) -> Scene:
    """Pad agents and lanes to the largest scene and stack into tensors."""
    b = len(scenes)
    n = max(1, max(s["xy"].shape[0] for s in scenes))
    lanes = max(1, max(s["lanes"].shape[0] for s in scenes))
    first = scenes[0]
    t, p = first["xy"].shape[1], first["lanes"].shape[1]
    out = {
        "xy": np.zeros((b, n, t, 2), np.float32), "valid": np.zeros((b, n, t), bool),
        "heading": np.zeros((b, n), np.float32), "target": np.zeros((b, n), bool),
        "lanes": np.zeros((b, lanes, p, 2), np.float32), "lane_class": np.zeros((b, lanes), np.int64),
        "lane_valid": np.zeros((b, lanes), bool), "lane_scale": np.zeros((b, lanes, p, 2), np.float32),
    }
    for i, s in enumerate(scenes):
        k, m = s["xy"].shape[0], s["lanes"].shape[0]
        for key in AGENT_FIELDS:
            out[key][i, :k] = s[key]
        for key in LANE_FIELDS:
            out[key][i, :m] = s[key]
    tensors = {k: torch.from_numpy(v) for k, v in out.items()}
    if first["bev"] is not None:
        tensors["bev"] = torch.from_numpy(np.stack([s["bev"] for s in scenes]).astype(np.float32))
    if first["future"] is not None:
        f = first["future"].shape[1]
        future = np.zeros((b, n, f, 2), np.float32)
        fvalid = np.zeros((b, n, f), bool)
        for i, s in enumerate(scenes):
            future[i, : len(s["future"])] = s["future"]
            fvalid[i, : len(s["future"])] = s["future_valid"]
        tensors["future"], tensors["future_valid"] = torch.from_numpy(future), torch.from_numpy(fvalid)
    return Scene(**tensors)


@dataclass
class StackedScenes:
    """Every scene of a dataset padded into one :class:`Scene`, built once; a batch is an index into it.

    ``batch(indices)`` equals ``collate`` of those scenes (padded to the batch's largest scene,
    not the dataset's) without any per-scene work. BEV grids stay one array per scene (the
    samples' own): stacking them would copy the largest array of the dataset.
    """

    scenes: Scene  # (S, N, ...) with N, L the dataset's largest; bev None
    num_agents: torch.Tensor  # (S,)
    num_lanes: torch.Tensor  # (S,)
    bev: list[np.ndarray] | None  # (C, H, W) per scene

    @classmethod
    def of(cls, scenes: list[dict]) -> StackedScenes:
        if not scenes:
            raise ValueError("no scenes to stack")
        stacked = collate([{**s, "bev": None} for s in scenes])
        return cls(stacked, torch.tensor([s["xy"].shape[0] for s in scenes]), torch.tensor([s["lanes"].shape[0] for s in scenes]),
                   None if scenes[0]["bev"] is None else [s["bev"] for s in scenes])

    def __len__(self) -> int:
        return len(self.num_agents)

    def batch(self, indices) -> Scene:
        idx = torch.as_tensor(indices, dtype=torch.long)
        n, lanes = max(1, int(self.num_agents[idx].max())), max(1, int(self.num_lanes[idx].max()))
        take = {**{k: getattr(self.scenes, k)[idx, :n] for k in (*AGENT_FIELDS, "future", "future_valid")
                   if getattr(self.scenes, k) is not None},
                **{k: getattr(self.scenes, k)[idx, :lanes] for k in LANE_FIELDS}}
        if self.bev is not None:
            take["bev"] = torch.from_numpy(np.stack([self.bev[i] for i in idx.tolist()]).astype(np.float32))
        return Scene(**take)
