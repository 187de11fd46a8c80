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
calibration and cached, together with a :class:`SamplingPlan`: the inference path
(``sparse=True``) samples each cell only in the cameras that see it (at most two of the
nuScenes six; 20 % of the dense samples) with one ``grid_sample`` per layer, and gives the
dense path's outputs to float rounding (the sum runs in another order).
"""

from __future__ import annotations

from dataclasses import dataclass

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


def softmax_short(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax over a short axis, written out: torch.softmax over a last axis of 4 to 8 is
    about 6x slower on this CPU. Equal to it to float rounding."""
    e = (x - x.amax(dim, keepdim=True)).exp()
    return e / e.sum(dim, keepdim=True)


OUTSIDE = -10.0  # a grid_sample coordinate far outside the image: samples exactly zero


@dataclass(frozen=True)
class SamplingPlan:
    """The (camera, cell, pillar point) triples of one rig that land inside an image, in
    chunks of ``S`` slots of one camera each, so one ``grid_sample`` call samples them all
    with each camera's own feature map (a chunk's unused tail is padding)."""

    camera: torch.Tensor  # (G,) long: the camera of each chunk
    point: torch.Tensor  # (G*S,) long: cell * Z + z of each slot
    cell: torch.Tensor  # (G*S,) long: the cell of each slot
    ref: torch.Tensor  # (G, S, 2) grid_sample coordinates; OUTSIDE for padding
    used: torch.Tensor  # (G*S,) float: 1 for a real slot, 0 for padding
    hits: torch.Tensor  # (N,) float: cameras that see each cell, at least 1 (the dense path's divisor)


def chunk_size(counts: np.ndarray) -> int:
    """Slots per chunk: the smallest camera's count, but at least a quarter of the largest,
    so padding stays under one chunk per camera and the biggest camera takes at most 4."""
    nonzero = counts[counts > 0]
    if not len(nonzero):
        return 1
    return int(max(nonzero.min(), -(-nonzero.max() // 4)))


def sampling_plan(ref: np.ndarray, valid: np.ndarray) -> SamplingPlan:
    """The plan of :func:`pillar_projections`' (K, N, Z, 2) coordinates and (K, N, Z) mask."""
    k_cams, n, z = valid.shape
    counts = valid.reshape(k_cams, -1).sum(1)
    s = chunk_size(counts)
    camera, point, grid, used = [], [], [], []
    for k in range(k_cams):
        idx = np.flatnonzero(valid[k].reshape(-1))
        chunks = -(-len(idx) // s)
        pad = chunks * s - len(idx)
        camera += [k] * chunks
        point.append(np.concatenate([idx, np.zeros(pad, np.int64)]))
        grid.append(np.concatenate([ref[k].reshape(-1, 2)[idx], np.full((pad, 2), OUTSIDE, np.float32)]))
        used.append(np.r_[np.ones(len(idx)), np.zeros(pad)])
    point_t = torch.as_tensor(np.concatenate(point), dtype=torch.long)
    return SamplingPlan(
        camera=torch.as_tensor(camera, dtype=torch.long), point=point_t, cell=point_t // z,
        ref=torch.as_tensor(np.concatenate(grid), dtype=torch.float32).reshape(len(camera), s, 2),
        used=torch.as_tensor(np.concatenate(used), dtype=torch.float32),
        hits=torch.as_tensor(valid.any(-1).sum(0), dtype=torch.float32).clamp(min=1.0),
    )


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

    def _offsets_weights(self, q: torch.Tensor, fh: int, fw: int, softmax=torch.softmax) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampling offsets (B, N, hd, Z, P, 2) in grid units and weights (B, N, hd, Z*P)."""
        b, n, _ = q.shape
        off = self.offsets(q).reshape(b, n, self.heads, self.z, self.p, 2) * q.new_tensor([2.0 / fw, 2.0 / fh])
        return off, softmax(self.weights(q).reshape(b, n, self.heads, self.z * self.p), -1)

    def forward(self, q: torch.Tensor, feats: torch.Tensor, ref: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """q (B, N, C); feats (B, K, Cf, fh, fw); ref (K, N, Z, 2); valid (K, N, Z) float."""
        b, n, c = q.shape
        k, fh, fw = feats.shape[1], feats.shape[3], feats.shape[4]
        hd, z, p = self.heads, self.z, self.p
        off, w = self._offsets_weights(q, fh, fw)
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

    def forward_sparse(self, q: torch.Tensor, feats: torch.Tensor, plan: SamplingPlan) -> torch.Tensor:
        """:meth:`forward` sampling only the plan's slots (the masked-out samples of the dense
        path are multiplied by zero there, so skipping them changes only the summation order)."""
        b, n, c = q.shape
        k, fh, fw = feats.shape[1], feats.shape[3], feats.shape[4]
        hd, z, p = self.heads, self.z, self.p
        g, s = plan.ref.shape[:2]
        off, w = self._offsets_weights(q, fh, fw, softmax_short)
        value = self.value(feats.flatten(0, 1)).reshape(b, k, hd, c // hd, fh, fw)[:, plan.camera]  # (B, G, hd, C/hd, fh, fw)
        # points along grid_sample's output rows, slots along its columns: the weighted sum
        # over points then adds whole contiguous planes
        off = off.permute(0, 2, 4, 1, 3, 5).reshape(b, hd, p, n * z, 2)[:, :, :, plan.point]  # (B, hd, P, G*S, 2)
        grid = plan.ref[None, :, None, None] + off.reshape(b, hd, p, g, s, 2).permute(0, 3, 1, 2, 4, 5)  # (B, G, hd, P, S, 2)
        sampled = F.grid_sample(value.reshape(b * g * hd, c // hd, fh, fw), grid.reshape(b * g * hd, p, s, 2),
                                mode="bilinear", padding_mode="zeros", align_corners=False)  # (B G hd, C/hd, P, S)
        w = w.reshape(b, n, hd, z, p).permute(0, 2, 4, 1, 3).reshape(b, hd, p, n * z)[:, :, :, plan.point] * plan.used
        w = w.reshape(b, hd, p, g, s).permute(0, 3, 1, 2, 4)  # (B, G, hd, P, S)
        per_slot = (sampled.reshape(b, g, hd, c // hd, p, s) * w[:, :, :, None]).sum(4)  # (B, G, hd, C/hd, S)
        per_slot = per_slot.permute(1, 4, 0, 2, 3).reshape(g * s, b * c)
        agg = q.new_zeros(n, b * c).index_add_(0, plan.cell, per_slot).reshape(n, b, c) / plan.hits[:, None, None]
        return self.out(agg.transpose(0, 1))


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
                prev_valid: torch.Tensor | None = None, softmax=torch.softmax) -> torch.Tensor:
        """q (B, N, C) with position; prev (B, N, C) aligned previous BEV or None; ref (N, 2);
        prev_valid (B,) bool: which items have a previous BEV (the others use q, as on a
        first frame); ``softmax``: :func:`softmax_short` on the inference path."""
        b, n, c = q.shape
        h, w_ = hw
        hd, p = self.heads, self.p
        if prev is None:
            prev = q
        elif prev_valid is not None:
            prev = torch.where(prev_valid[:, None, None], prev, q)
        off = self.offsets(torch.cat([q, prev], -1)).reshape(b, n, hd, 2, p, 2) * q.new_tensor([2.0 / w_, 2.0 / h])
        wts = softmax(self.weights(torch.cat([q, prev], -1)).reshape(b, n, hd, 2, p), -1)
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

    def forward(self, q, pos, prev, feats, ref_bev, hw, ref_cam, valid, prev_valid=None, plan: SamplingPlan | None = None):
        """``plan`` given: the inference path (sparse spatial cross-attention, short softmax)."""
        if self.tsa is not None:
            q = self.norms[0](q + self.tsa(q + pos, prev, ref_bev, hw, prev_valid, torch.softmax if plan is None else softmax_short))
        sca = self.sca(q + pos, feats, ref_cam, valid) if plan is None else self.sca.forward_sparse(q + pos, feats, plan)
        q = self.norms[1](q + sca)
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
        self._cache: dict[bytes, tuple[torch.Tensor, torch.Tensor, SamplingPlan]] = {}

    def _projections(self, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, SamplingPlan]:
        key = intrinsics.detach().cpu().numpy().astype(np.float32).tobytes() + cam_to_ego.detach().cpu().numpy().astype(np.float32).tobytes()
        if key not in self._cache:
            if len(self._cache) > 16:
                self._cache.clear()
            ref, valid = pillar_projections(self.cfg, intrinsics.detach().cpu().numpy(), cam_to_ego.detach().cpu().numpy())
            plan = sampling_plan(ref, valid)
            self._cache[key] = (torch.as_tensor(ref), torch.as_tensor(valid, dtype=torch.float32), plan)
        ref, valid, plan = self._cache[key]
        device = intrinsics.device
        plan = SamplingPlan(**{f: getattr(plan, f).to(device) for f in plan.__dataclass_fields__})
        return ref.to(device), valid.to(device), plan

    def forward(self, feats: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, prev: torch.Tensor | None = None,
                prev_valid: torch.Tensor | None = None, sparse: bool = False) -> torch.Tensor:
        """feats (B, K, Cf, fh, fw) -> BEV (B, C, H, W); ``prev`` (B, C, H, W) aligned, or None;
        ``prev_valid`` (B,) bool marks the items that have one; ``sparse``: the inference path."""
        b = feats.shape[0]
        h, w = self.grid.h, self.grid.w
        same_rig = all(torch.equal(intrinsics[0], intrinsics[i]) and torch.equal(cam_to_ego[0], cam_to_ego[i]) for i in range(1, b))
        prev_q = None if prev is None else prev.flatten(2).transpose(1, 2)
        if same_rig:
            outs = [self._run(feats, *self._projections(intrinsics[0], cam_to_ego[0]), prev_q, prev_valid, sparse)]
        else:
            sl = lambda t, i: None if t is None else t[i : i + 1]
            outs = [self._run(feats[i : i + 1], *self._projections(intrinsics[i], cam_to_ego[i]), sl(prev_q, i), sl(prev_valid, i), sparse)
                    for i in range(b)]
        q = torch.cat(outs, 0)
        return q.transpose(1, 2).reshape(b, -1, h, w)

    def _run(self, feats, ref_cam, valid, plan, prev_q, prev_valid, sparse):
        b = feats.shape[0]
        q = self.queries[None].expand(b, -1, -1)
        pos = self.pos[None]
        for layer in self.layers:
            q = layer(q, pos, prev_q, feats, self.ref_bev, (self.grid.h, self.grid.w), ref_cam, valid, prev_valid, plan if sparse else None)
        return q
