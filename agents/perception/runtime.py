"""The map model inside the environment loop: a :class:`bevenv.perception.Perception`.

>>> perception = MapPerception("checkpoints/maptrv2.pt")
>>> env = ForecastingWrapper(gym.make("bevenv/Intersection-v0"), "lane_following",
...                          perception=perception, map_source="perception")

``encode`` runs the backbone and the PV2BEV (temporal configs warp their memory, the last
BEV, into the current ego frame with the pose change and fuse it; ``reset`` drops it) and
returns the BEV as numpy (C, H, W); ``decode`` runs the MapTR decoder on it and returns a
:class:`bevenv.types.VectorMap` in metres in the ego frame, with scores and per-vertex
Laplace scales, keeping elements scoring at least ``score_threshold``. ``last_timings``
holds the milliseconds of the last call's stages: backbone, pv2bev, decode.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from bevenv.types import CameraFrame, VectorMap

from ..training import checkpoint_fingerprint
from .backbone import images_to_tensor
from .checkpoint import model_from_checkpoint
from .data import resize_cameras
from .model import postprocess
from .temporal import align_memory


class MapPerception:
    def __init__(self, checkpoint: str | Path | dict, score_threshold: float = 0.4, threads: int | None = None,
                 max_elements: int | None = None):
        if threads is not None:
            torch.set_num_threads(max(1, threads))
        self.model, self.cfg, self.checkpoint = model_from_checkpoint(checkpoint)
        self.name = self.cfg.name
        self.map_classes = tuple(self.cfg.classes)  # what the decoder can produce
        self._source = checkpoint
        self.score_threshold = float(score_threshold)
        self.max_elements = max_elements
        self.last_timings: dict[str, float] = {"backbone": 0.0, "pv2bev": 0.0, "decode": 0.0}
        self._memory: torch.Tensor | None = None
        self._memory_pose: np.ndarray | None = None
        self._bev_np: np.ndarray | None = None
        self._bev_t: torch.Tensor | None = None

    def fingerprint(self) -> dict:
        """The checkpoint behind the features (for result fingerprints)."""
        return {"score_threshold": self.score_threshold, "max_elements": self.max_elements,
                **checkpoint_fingerprint(self._source, self.checkpoint)}

    @property
    def has_memory(self) -> bool:
        return self._memory is not None

    def reset(self) -> None:
        self._memory, self._memory_pose = None, None
        self._bev_np = self._bev_t = None

    @torch.no_grad()
    def encode(self, cameras: CameraFrame, ego_pose: np.ndarray) -> np.ndarray:
        if cameras.images.shape[0] != self.cfg.num_cameras:
            raise ValueError(f"{self.name} was trained on {self.cfg.num_cameras} cameras, got {cameras.images.shape[0]}")
        images, intrinsics = resize_cameras(np.asarray(cameras.images), np.asarray(cameras.intrinsics), self.cfg.image_size)
        pose = np.asarray(ego_pose, np.float64)
        memory = valid = None
        if self.cfg.temporal_model and self._memory is not None:
            memory, valid = align_memory([self._memory], [self._memory_pose], pose[None], self.model.grid)
        timings: dict[str, float] = {}
        out = self.model.encode(images_to_tensor(images[None]), torch.as_tensor(intrinsics[None], dtype=torch.float32),
                                torch.as_tensor(np.asarray(cameras.cam_to_ego)[None], dtype=torch.float32),
                                memory, valid, timings=timings)
        bev = out["bev"]
        if self.cfg.temporal_model:
            self._memory, self._memory_pose = bev[0], pose
        self._bev_t = bev
        self._bev_np = bev[0].numpy()
        self.last_timings = {"backbone": timings.get("backbone", 0.0), "pv2bev": timings.get("pv2bev", 0.0), "decode": 0.0}
        return self._bev_np

    @torch.no_grad()
    def decode(self, bev: np.ndarray) -> VectorMap:
        start = time.perf_counter()
        t = self._bev_t if bev is self._bev_np and self._bev_t is not None else torch.as_tensor(np.asarray(bev, np.float32))[None]
        out = self.model.decode(t)[-1]
        vmap = postprocess(out, self.cfg, self.score_threshold, self.max_elements)[0]
        self.last_timings["decode"] = (time.perf_counter() - start) * 1e3
        return vmap
