"""The map-BEV model: image backbone -> PV2BEV (+ temporal) -> BEV neck -> MapTR decoder.

``MapModel.encode`` turns one batch of camera frames into BEV features; temporal configs
take the previous BEV *already aligned* to the current ego frame (:func:`.grid.warp_bev`)
as ``memory`` (None at the start of an episode). ``MapModel.decode`` turns BEV features
into per-layer decoder outputs; :func:`postprocess` into vector maps in metres.

Stage timings (``timings=dict()`` passed in) are wall-clock milliseconds of the backbone,
the PV2BEV (including temporal fusion and the neck) and the decoder.
"""

from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn as nn

from bevenv.types import VectorMap

from .backbone import ImageBackbone
from .bevformer import BevFormerEncoder
from .config import MapModelConfig
from .decoder import MapDecoder
from .grid import BevGrid
from .lss import LiftSplat


class BevNeck(nn.Module):
    """Residual 3x3 conv blocks with GroupNorm on the BEV grid."""

    def __init__(self, c: int, blocks: int):
        super().__init__()
        groups = 8 if c % 8 == 0 else 1
        self.inp = nn.Sequential(nn.Conv2d(c, c, 1), nn.GroupNorm(groups, c))
        self.blocks = nn.ModuleList([
            nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(groups, c), nn.ReLU(inplace=True),
                          nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(groups, c))
            for _ in range(blocks)
        ])

    def forward(self, x):
        x = self.inp(x)
        for blk in self.blocks:
            x = torch.relu(x + blk(x))
        return x


class StreamFusion(nn.Module):
    """StreamMapNet's streaming memory: a convolutional GRU whose hidden state is the
    previous fused BEV warped to the current ego frame (zeros at an episode's start)."""

    def __init__(self, c: int):
        super().__init__()
        self.gates = nn.Conv2d(2 * c, 2 * c, 3, padding=1)
        self.cand = nn.Conv2d(2 * c, c, 3, padding=1)
        self.norm = nn.GroupNorm(8 if c % 8 == 0 else 1, c)

    def forward(self, x: torch.Tensor, h: torch.Tensor | None) -> torch.Tensor:
        if h is None:
            h = torch.zeros_like(x)
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        n = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return self.norm((1 - z) * h + z * n + x)


class _Timer:
    def __init__(self, timings: dict | None, key: str):
        self.timings, self.key = timings, key

    def __enter__(self):
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        if self.timings is not None:
            self.timings[self.key] = self.timings.get(self.key, 0.0) + (time.perf_counter() - self.t0) * 1e3


class MapModel(nn.Module):
    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = BevGrid.from_config(cfg)
        self.backbone = ImageBackbone(cfg)
        self.pv2bev = LiftSplat(cfg) if cfg.pv2bev == "lss" else BevFormerEncoder(cfg)
        self.neck = BevNeck(cfg.channels, cfg.bev_neck_blocks)
        self.stream = StreamFusion(cfg.channels) if cfg.temporal == "stream" else None
        self.seg_head = nn.Conv2d(cfg.channels, cfg.num_classes, 1)
        self.decoder = MapDecoder(cfg)

    def encode(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor,
               memory: torch.Tensor | None = None, memory_valid: torch.Tensor | None = None,
               timings: dict | None = None) -> dict[str, torch.Tensor]:
        """images (B, K, 3, H, W) float; intrinsics (B, K, 3, 3); cam_to_ego (B, K, 4, 4);
        memory (B, C, H, W) aligned previous BEV or None; memory_valid (B,) bool marks the
        items that have memory (None: all of them). Single-frame configs ignore memory.
        Returns ``bev`` and, for LSS, ``depth_logits``. The reference (training) forward:
        :class:`.fast.FastEncoder` is its inference path."""
        b, k = images.shape[:2]
        with _Timer(timings, "backbone"):
            feats = self.backbone(images.flatten(0, 1))
            feats = feats.view(b, k, *feats.shape[1:])
        return self.features_to_bev(feats, intrinsics, cam_to_ego, memory, memory_valid, timings)

    def features_to_bev(self, feats: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor,
                        memory: torch.Tensor | None = None, memory_valid: torch.Tensor | None = None,
                        timings: dict | None = None, sparse: bool = False,
                        neck_and_stream=None) -> dict[str, torch.Tensor]:
        """Image features (B, K, Cf, fh, fw) -> BEV, as :meth:`encode`; ``sparse``: the
        BEVFormer-style spatial cross-attention samples only the cameras that see a cell;
        ``neck_and_stream``: what runs :meth:`neck_and_stream` (default: this module)."""
        out: dict[str, torch.Tensor] = {}
        with _Timer(timings, "pv2bev"):
            if self.cfg.pv2bev == "lss":
                bev, out["depth_logits"] = self.pv2bev(feats, intrinsics, cam_to_ego)
            else:
                tsa = self.cfg.temporal == "tsa"
                bev = self.pv2bev(feats, intrinsics, cam_to_ego, memory if tsa else None, memory_valid if tsa else None, sparse)
            if self.stream is not None and memory is not None and memory_valid is not None:
                memory = memory * memory_valid[:, None, None, None].to(memory.dtype)
            bev = (neck_and_stream or self.neck_and_stream)(bev, memory)  # read only by the stream fusion
        out["bev"] = bev
        return out

    def neck_and_stream(self, bev: torch.Tensor, memory: torch.Tensor | None = None) -> torch.Tensor:
        """The BEV neck, then (StreamMapNet) the streaming fusion with the aligned memory
        (None: an episode's first frame)."""
        bev = self.neck(bev)
        return bev if self.stream is None else self.stream(bev, memory)

    def decode(self, bev: torch.Tensor, timings: dict | None = None) -> list[dict[str, torch.Tensor]]:
        with _Timer(timings, "decoder"):
            return self.decoder(bev)

    def segment(self, bev: torch.Tensor) -> torch.Tensor:
        return self.seg_head(bev)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def class_scores(logits: torch.Tensor, cls_loss: str) -> torch.Tensor:
    """(…, N, classes[+1]) logits -> (…, N, classes) probabilities."""
    if cls_loss == "focal":
        return logits.sigmoid()
    return logits.softmax(-1)[..., :-1]


def postprocess(out: dict[str, torch.Tensor], cfg: MapModelConfig, score_threshold: float = 0.0,
                max_elements: int | None = None) -> list[VectorMap]:
    """Last-layer decoder output -> one VectorMap per batch item, in metres, best first.

    As in MapTR, the top-k (k = num_queries) of all (query, class) pairs are kept, so one
    query may yield two classes; then ``score_threshold`` filters. ``laplace_scale`` is b
    in metres per vertex coordinate.
    """
    grid = BevGrid.from_config(cfg)
    scores = class_scores(out["logits"].detach(), cfg.cls_loss)
    b, n, nc = scores.shape
    k = min(max_elements or n, n * nc)
    top, flat = scores.reshape(b, -1).topk(k, dim=-1)
    q_idx, c_idx = flat // nc, flat % nc
    classes = torch.as_tensor(cfg.classes, dtype=torch.long)
    maps = []
    for i in range(b):
        keep = top[i] >= score_threshold
        q = q_idx[i][keep]
        pts = grid.denormalise(out["points"][i, q].detach().double()).float().numpy()
        scale = torch.exp(out["log_scale"][i, q].detach()).float().numpy()
        maps.append(VectorMap(
            points=pts.astype(np.float32), classes=classes[c_idx[i][keep]].numpy().astype(np.int64),
            instance_ids=np.full(int(keep.sum()), -1, np.int64), scores=top[i][keep].float().numpy(),
            laplace_scale=scale.astype(np.float32),
        ))
    return maps
