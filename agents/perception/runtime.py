"""The map model inside the environment loop: a :class:`bevenv.perception.Perception`.

>>> perception = MapPerception("checkpoints/maptrv2.pt")
>>> env = ForecastingWrapper(gym.make("bevenv/Intersection-v0"), "lane_following",
...                          perception=perception, map_source="perception")

``encode`` runs the backbone and the PV2BEV (temporal configs warp their memory, the last
BEV, into the current ego frame with the pose change and fuse it; ``reset`` drops it) and
returns the BEV as numpy (C, H, W); ``decode`` runs the MapTR decoder on it and returns a
:class:`bevenv.types.VectorMap` in metres in the ego frame, with scores and per-vertex
Laplace scales, keeping elements scoring at least ``score_threshold``. ``last_timings``
holds the milliseconds of the last call's stages: backbone, pv2bev, decode. The encoder
runs :class:`.fast.FastEncoder` (the reference forward's outputs to float rounding;
``precision="bfloat16"`` trades that for speed; ``runtime="onnxruntime"`` runs its
convolutions through ONNX Runtime, still to float rounding); ``fast=False`` runs the
reference forward.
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
from .fast import FastEncoder
from .model import postprocess
from .temporal import align_memory


class MapPerception:
    def __init__(self, checkpoint: str | Path | dict, score_threshold: float = 0.4, threads: int | None = None,
                 max_elements: int | None = None, fast: bool = True, precision: str = "float32", runtime: str = "torch"):
        if threads is not None:
            torch.set_num_threads(max(1, threads))
        self.model, self.cfg, self.checkpoint = model_from_checkpoint(checkpoint)
        self.encoder = FastEncoder(self.model, precision, runtime) if fast else self.model
        self.name = self.cfg.name
        self.map_classes = tuple(self.cfg.classes)  # what the decoder can produce
        self._source = checkpoint
        self.score_threshold = float(score_threshold)
        self.max_elements = max_elements
        self.last_timings: dict[str, float] = {"backbone": 0.0, "pv2bev": 0.0, "decode": 0.0}
        self._memories: dict[int, tuple[torch.Tensor, np.ndarray]] = {}  # slot -> (last BEV, its pose)

    def fingerprint(self) -> dict:
        """The checkpoint behind the features (for result fingerprints)."""
        precision = getattr(self.encoder, "precision", "float32")  # float32 results are the reference's to rounding
        return {"score_threshold": self.score_threshold, "max_elements": self.max_elements,
                **({"precision": precision} if precision != "float32" else {}),
                **checkpoint_fingerprint(self._source, self.checkpoint)}

    @property
    def has_memory(self) -> bool:
        return 0 in self._memories

    def reset(self) -> None:
        self._memories.clear()

    def reset_slot(self, slot: int) -> None:
        """Drop one slot's temporal memory (one environment of a batch starts an episode)."""
        self._memories.pop(slot, None)

    def encode(self, cameras: CameraFrame, ego_pose: np.ndarray) -> np.ndarray:
        return self.encode_many([cameras], [ego_pose], [0])[0]

    def decode(self, bev: np.ndarray) -> VectorMap:
        return self.decode_many([bev])[0]

    @torch.inference_mode()
    def encode_many(self, cameras: list[CameraFrame], ego_poses: list[np.ndarray], slots: list[int]) -> list[np.ndarray]:
        """One batched encoder call for several environments; ``slots`` name whose temporal
        memory each item reads and replaces (distinct, one per environment)."""
        if len(set(slots)) != len(slots) or not (len(cameras) == len(ego_poses) == len(slots)):
            raise ValueError(f"encode_many needs one camera frame and pose per distinct slot, got {len(cameras)}, {len(ego_poses)}, slots {slots}")
        for frame in cameras:
            if frame.images.shape[0] != self.cfg.num_cameras:
                raise ValueError(f"{self.name} was trained on {self.cfg.num_cameras} cameras, got {frame.images.shape[0]}")
        resized = [resize_cameras(np.asarray(c.images), np.asarray(c.intrinsics), self.cfg.image_size) for c in cameras]
        poses = np.stack([np.asarray(p, np.float64) for p in ego_poses])
        memory = valid = None
        if self.cfg.temporal_model:
            prev = [self._memories.get(s) for s in slots]
            memory, valid = align_memory([None if m is None else m[0] for m in prev], [None if m is None else m[1] for m in prev],
                                         poses, self.model.grid)
        timings: dict[str, float] = {}
        out = self.encoder.encode(images_to_tensor(np.stack([r[0] for r in resized])),
                                  torch.as_tensor(np.stack([r[1] for r in resized]), dtype=torch.float32),
                                  torch.as_tensor(np.stack([np.asarray(c.cam_to_ego) for c in cameras]), dtype=torch.float32),
                                  memory, valid, timings=timings)
        bev = out["bev"]
        if self.cfg.temporal_model:
            for i, slot in enumerate(slots):
                self._memories[slot] = (bev[i], poses[i])
        self.last_timings = {"backbone": timings.get("backbone", 0.0), "pv2bev": timings.get("pv2bev", 0.0), "decode": 0.0}
        return list(bev.numpy())

    @torch.inference_mode()
    def decode_many(self, bevs: list[np.ndarray]) -> list[VectorMap]:
        """One batched decoder call: a VectorMap per (C, H, W) BEV."""
        start = time.perf_counter()
        out = self.model.decode(torch.as_tensor(np.stack([np.asarray(b, np.float32) for b in bevs])))[-1]
        maps = postprocess(out, self.cfg, self.score_threshold, self.max_elements)
        self.last_timings["decode"] = (time.perf_counter() - start) * 1e3
        return maps
