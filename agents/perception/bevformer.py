"""BEVFormer-style PV2BEV (Li et al., ECCV 2022), kept small.

BEV queries (one per cell, learned) gather image features by *spatial cross-attention*:
each cell's pillar of reference points (``pillar_heights``) is projected into every camera
with its calibration, and a simplified deformable attention samples the image features with
``F.grid_sample`` at the projected points plus learned offsets, weighted by learned,
query-dependent weights; the cameras that see the cell are averaged (BEVFormer's
V_hit). *Temporal self-attention* lets each query sample, the same way, both the current
queries and the previous BEV aligned to the current ego frame by ego motion (the current
queries stand in for it on the first frame of an episode), averaging the two.

The reference-point projections depend only on the rig, so they are computed once per
calibration and cached.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bevenv.camera import NEAR_PLANE, project

from .config import MapModelConfig
from .grid import BevGrid


def pillar_projections(cfg: MapModelConfig, intrinsics: np.ndarray, cam_to_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, H*W, Z, 2) grid_sample coordinates of every cell's pillar points in every camera
    and (K, H*W, Z) bool: the point is in front of the camera and inside its image."""
    grid = BevGrid.from_config(cfg)
    centres = grid.cell_centres().reshape(-1, 2)
    z = np.asarray(cfg.pillar_heights, np.float64)
    pts = np.concatenate([np.repeat(centres[:, None], len(z), 1), np.broadcast_to(z[None, :, None], (len(centres), len(z), 1))], -1)
    w, h = cfg.image_size
    out = np.zeros((len(intrinsics), len(centres), len(z), 2), np.float32)
    valid = np.zeros((len(intrinsics), len(centres), len(z)), bool)
    for k in range(len(intrinsics)):
        pix, depth = project(pts, intrinsics[k], cam_to_ego[k])
        ok = depth > NEAR_PLANE
        pix = np.where(ok[..., None], pix, -10.0 * max(w, h))
        # pixel centres run 0..w-1; grid_sample (align_corners=False) spans -0.5..w-0.5
        gx = (pix[..., 0] + 0.5) / w * 2.0 - 1.0
        gy = (pix[..., 1] + 0.5) / h * 2.0 - 1.0
        out[k] = np.stack([gx, gy], -1)
        valid[k] = ok & (np.abs(gx) <= 1.0) & (np.abs(gy) <= 1.0)
    return out, valid


def _ring_bias(heads: int, groups: int, points: int, radius: float = 1.0) -> torch.Tensor:
    """Deformable-DETR style offset init: each head looks in its own direction."""
    theta = torch.arange(heads, dtype=torch.float32) * (2.0 * np.pi / heads)
    dirs = torch.stack([theta.cos(), theta.sin()], -1)  # (heads, 2)
    scale = torch.arange(1, points + 1, dtype=torch.float32) * radius  # (points,)
    b = dirs[:, None, None, :] * scale[None, None, :, None]
    return b.expand(heads, groups, points, 2).reshape(-1)


class SpatialCrossAttention(nn.Module):
    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        c = cfg.channels
        self.heads, self.z, self.p = cfg.attn_heads, len(cfg.pillar_heights), cfg.sca_points
        self.offsets = nn.Linear(c, self.heads * self.z * self.p * 2)
        self.weights = nn.Linear(c, self.heads * self.z * self.p)
        self.value = nn.Conv2d(cfg.feat_channels, c, 1)
        self.out = nn.Linear(c, c)
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():
            self.offsets.bias.copy_(_ring_bias(self.heads, self.z, self.p, 0.5))
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, q: torch.Tensor, feats: torch.Tensor, ref: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """q (B, N, C); feats (B, K, Cf, fh, fw); ref (K, N, Z, 2); valid (K, N, Z) float."""
        b, n, c = q.shape
        k, fh, fw = feats.shape[1], feats.shape[3], feats.shape[4]
        hd, z, p = self.heads, self.z, self.p
        off = self.offsets(q).reshape(b, n, hd, z, p, 2) * q.new_tensor([2.0 / fw, 2.0 / fh])
        w = self.weights(q).reshape(b, n, hd, z * p).softmax(-1)
        value = self.value(feats.flatten(0, 1)).reshape(b * k * hd, c // hd, fh, fw)
        grid = ref[None, :, :, None, :, None, :] + off[:, None]  # (B, K, N, hd, Z, P, 2)
        grid = grid.permute(0, 1, 3, 2, 4, 5, 6).reshape(b * k * hd, n, z * p, 2)
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.reshape(b, k, hd, c // hd, n, z * p)
        mask = valid[:, :, :, None].expand(k, n, z, p).reshape(k, n, z * p)  # (K, N, ZP)
        wk = w.permute(0, 2, 1, 3)[:, None] * mask[None, :, None]  # (B, K, hd, N, ZP)
        agg = (sampled * wk[:, :, :, None]).sum(-1)  # (B, K, hd, C/hd, N)
        hits = (valid.amax(-1).sum(0)).clamp(min=1.0)  # (N,)
        agg = agg.sum(1).reshape(b, c, n) / hits
        return self.out(agg.transpose(1, 2))


class TemporalSelfAttention(nn.Module):
    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        c = cfg.channels
        self.heads, self.p = cfg.attn_heads, cfg.tsa_points
        self.offsets = nn.Linear(2 * c, self.heads * 2 * self.p * 2)
        self.weights = nn.Linear(2 * c, self.heads * 2 * self.p)
        self.value = nn.Linear(c, c)
        self.out = nn.Linear(c, c)
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():
            self.offsets.bias.copy_(_ring_bias(self.heads, 2, self.p, 1.0))
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, q: torch.Tensor, prev: torch.Tensor | None, ref: torch.Tensor, hw: tuple[int, int],
                prev_valid: torch.Tensor | None = None) -> torch.Tensor:
        """q (B, N, C) with position; prev (B, N, C) aligned previous BEV or None; ref (N, 2);
        prev_valid (B,) bool: which items have a previous BEV (the others use q, as on a
        first frame)."""
        b, n, c = q.shape
        h, w_ = hw
        hd, p = self.heads, self.p
        if prev is None:
            prev = q
        elif prev_valid is not None:
            prev = torch.where(prev_valid[:, None, None], prev, q)
        off = self.offsets(torch.cat([q, prev], -1)).reshape(b, n, hd, 2, p, 2) * q.new_tensor([2.0 / w_, 2.0 / h])
        wts = self.weights(torch.cat([q, prev], -1)).reshape(b, n, hd, 2, p).softmax(-1)
        values = self.value(torch.stack([q, prev], 1))  # (B, 2, N, C)
        values = values.reshape(b, 2, h, w_, hd, c // hd).permute(0, 1, 4, 5, 2, 3).reshape(b * 2 * hd, c // hd, h, w_)
        grid = ref[None, :, None, None, None, :] + off  # (B, N, hd, 2, P, 2)
        grid = grid.permute(0, 3, 2, 1, 4, 5).reshape(b * 2 * hd, n, p, 2)
        sampled = F.grid_sample(values, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.reshape(b, 2, hd, c // hd, n, p)
        wts = wts.permute(0, 3, 2, 1, 4)[:, :, :, None]  # (B, 2, hd, 1, N, P)
        agg = (sampled * wts).sum(-1).mean(1)  # (B, hd, C/hd, N)
        return self.out(agg.reshape(b, c, n).transpose(1, 2))


class BevFormerLayer(nn.Module):
    def __init__(self, cfg: MapModelConfig, temporal: bool):
        super().__init__()
        c = cfg.channels
        self.tsa = TemporalSelfAttention(cfg) if temporal else None
        self.sca = SpatialCrossAttention(cfg)
        self.ffn = nn.Sequential(nn.Linear(c, cfg.ffn_channels), nn.ReLU(inplace=True), nn.Linear(cfg.ffn_channels, c))
        self.norms = nn.ModuleList([nn.LayerNorm(c) for _ in range(3)])

    def forward(self, q, pos, prev, feats, ref_bev, hw, ref_cam, valid, prev_valid=None):
        if self.tsa is not None:
            q = self.norms[0](q + self.tsa(q + pos, prev, ref_bev, hw, prev_valid))
        q = self.norms[1](q + self.sca(q + pos, feats, ref_cam, valid))
        return self.norms[2](q + self.ffn(q))


class BevFormerEncoder(nn.Module):
    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = BevGrid.from_config(cfg)
        n = cfg.bev_h * cfg.bev_w
        self.temporal = cfg.temporal == "tsa"
        self.queries = nn.Parameter(torch.randn(n, cfg.channels) * 0.02)
        self.pos = nn.Parameter(torch.randn(n, cfg.channels) * 0.02)
        self.layers = nn.ModuleList([BevFormerLayer(cfg, self.temporal) for _ in range(cfg.bevformer_layers)])
        uv = self.grid.normalise(self.grid.cell_centres().reshape(-1, 2)) * 2.0 - 1.0
        self.register_buffer("ref_bev", torch.as_tensor(uv, dtype=torch.float32), persistent=False)
        self._cache: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}

    def _projections(self, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor):
        key = intrinsics.detach().cpu().numpy().astype(np.float32).tobytes() + cam_to_ego.detach().cpu().numpy().astype(np.float32).tobytes()
        if key not in self._cache:
            if len(self._cache) > 16:
                self._cache.clear()
            ref, valid = pillar_projections(self.cfg, intrinsics.detach().cpu().numpy(), cam_to_ego.detach().cpu().numpy())
            self._cache[key] = (torch.as_tensor(ref), torch.as_tensor(valid, dtype=torch.float32))
        ref, valid = self._cache[key]
        return ref.to(intrinsics.device), valid.to(intrinsics.device)

    def forward(self, feats: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, prev: torch.Tensor | None = None,
                prev_valid: torch.Tensor | None = None) -> torch.Tensor:
        """feats (B, K, Cf, fh, fw) -> BEV (B, C, H, W); ``prev`` (B, C, H, W) aligned, or None;
        ``prev_valid`` (B,) bool marks the items that have one."""
        b = feats.shape[0]
        h, w = self.grid.h, self.grid.w
        same_rig = all(torch.equal(intrinsics[0], intrinsics[i]) and torch.equal(cam_to_ego[0], cam_to_ego[i]) for i in range(1, b))
        prev_q = None if prev is None else prev.flatten(2).transpose(1, 2)
        if same_rig:
            outs = [self._run(feats, *self._projections(intrinsics[0], cam_to_ego[0]), prev_q, prev_valid)]
        else:
            sl = lambda t, i: None if t is None else t[i : i + 1]
            outs = [self._run(feats[i : i + 1], *self._projections(intrinsics[i], cam_to_ego[i]), sl(prev_q, i), sl(prev_valid, i)) for i in range(b)]
        q = torch.cat(outs, 0)
        return q.transpose(1, 2).reshape(b, -1, h, w)

    def _run(self, feats, ref_cam, valid, prev_q, prev_valid):
        b = feats.shape[0]
        q = self.queries[None].expand(b, -1, -1)
        pos = self.pos[None]
        for layer in self.layers:
            q = layer(q, pos, prev_q, feats, self.ref_bev, (self.grid.h, self.grid.w), ref_cam, valid, prev_valid)
        return q
