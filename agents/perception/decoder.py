"""MapTR-style vector map decoder with per-vertex Laplace uncertainty.

Hierarchical queries (MapTR): ``num_queries`` instance queries plus ``num_points`` point
queries, summed into N x P point-level queries, each with a learned position embedding
and a reference point. Each decoder layer runs MapTRv2's decoupled self-attention (across
instances for each point slot, then across the points of each instance), cross-attention
to the BEV, and an FFN. Cross-attention is either a simplified deformable attention (learned
offsets and weights around the query's reference point, sampled with ``F.grid_sample``;
MapTR's choice and the default) or standard ``nn.MultiheadAttention`` over the flattened
BEV with a sine position encoding (``decoder_attn="global"``).

After every layer, heads predict (deep supervision, iterative refinement as in Deformable
DETR): class logits from the instance's mean point feature, a refinement of the reference
points (normalised (u, v) in [0, 1], see :mod:`.grid`), and the log Laplace scale
``log b`` (metres) of each vertex coordinate (Gu et al., CVPR 2024).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .bevformer import _ring_bias
from .config import MapModelConfig


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def sine_position_2d(c: int, h: int, w: int, device=None) -> torch.Tensor:
    """(c, h, w) DETR sine position encoding of the BEV grid."""
    half = c // 2
    dim_t = 10000.0 ** (2 * (torch.arange(half // 2, device=device, dtype=torch.float32)) / half)
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) / h * 2 * math.pi
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) / w * 2 * math.pi
    py = ys[:, None] / dim_t
    px = xs[:, None] / dim_t
    py = torch.cat([py.sin(), py.cos()], -1)  # (h, half)
    px = torch.cat([px.sin(), px.cos()], -1)  # (w, half)
    pos = torch.cat([py[:, None].expand(h, w, half), px[None].expand(h, w, half)], -1)
    if pos.shape[-1] < c:
        pos = F.pad(pos, (0, c - pos.shape[-1]))
    return pos.permute(2, 0, 1)


def mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, cout))


class DeformableBevAttention(nn.Module):
    def __init__(self, c: int, heads: int, points: int):
        super().__init__()
        self.heads, self.points = heads, points
        self.offsets = nn.Linear(c, heads * points * 2)
        self.weights = nn.Linear(c, heads * points)
        self.out = nn.Linear(c, c)
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():
            self.offsets.bias.copy_(_ring_bias(heads, 1, points, 0.5))
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, q: torch.Tensor, ref: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """q (B, M, C); ref (B, M, 2) normalised in [0, 1]; value (B, C, H, W)."""
        b, m, c = q.shape
        h, w = value.shape[-2:]
        hd, p = self.heads, self.points
        off = self.offsets(q).reshape(b, m, hd, p, 2) * q.new_tensor([2.0 / w, 2.0 / h])
        wts = self.weights(q).reshape(b, m, hd, p).softmax(-1)
        grid = (ref * 2.0 - 1.0)[:, :, None, None, :] + off  # (B, M, hd, P, 2)
        grid = grid.permute(0, 2, 1, 3, 4).reshape(b * hd, 1, m * p, 2)  # one row: CPU grid_sample is slow on few columns
        v = value.reshape(b * hd, c // hd, h, w)
        sampled = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B hd, C/hd, 1, M P)
        sampled = sampled.reshape(b, hd, c // hd, m, p)
        agg = (sampled * wts.permute(0, 2, 1, 3)[:, :, None]).sum(-1)  # (B, hd, C/hd, M)
        return self.out(agg.reshape(b, c, m).transpose(1, 2))


class DecoderLayer(nn.Module):
    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        c, hd = cfg.channels, cfg.attn_heads
        self.inter = nn.MultiheadAttention(c, hd, batch_first=True)
        self.intra = nn.MultiheadAttention(c, hd, batch_first=True)
        self.global_attn = cfg.decoder_attn == "global"
        self.cross = nn.MultiheadAttention(c, hd, batch_first=True) if self.global_attn else DeformableBevAttention(c, hd, cfg.decoder_points)
        self.ffn = nn.Sequential(nn.Linear(c, cfg.ffn_channels), nn.ReLU(inplace=True), nn.Linear(cfg.ffn_channels, c))
        self.norms = nn.ModuleList([nn.LayerNorm(c) for _ in range(4)])

    def forward(self, x, pos, ref, value, bev_flat=None, bev_pos=None):
        """x, pos (B, N, P, C); ref (B, N, P, 2); value (B, C, H, W)."""
        b, n, p, c = x.shape
        # inter-instance: the N instances attend to each other, separately for each point slot
        xi = (x + pos).transpose(1, 2).reshape(b * p, n, c)
        vi = x.transpose(1, 2).reshape(b * p, n, c)
        x = self.norms[0](x + self.inter(xi, xi, vi, need_weights=False)[0].reshape(b, p, n, c).transpose(1, 2))
        # intra-instance: the P points of one instance attend to each other
        xq = (x + pos).reshape(b * n, p, c)
        x = self.norms[1](x + self.intra(xq, xq, x.reshape(b * n, p, c), need_weights=False)[0].reshape(b, n, p, c))
        q = (x + pos).reshape(b, n * p, c)
        if self.global_attn:
            y = self.cross(q, bev_flat + bev_pos, bev_flat, need_weights=False)[0]
        else:
            y = self.cross(q, ref.reshape(b, n * p, 2), value)
        x = self.norms[2](x + y.reshape(b, n, p, c))
        return self.norms[3](x + self.ffn(x))


class MapDecoder(nn.Module):
    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        c = cfg.channels
        self.cfg = cfg
        self.n, self.p = cfg.num_queries, cfg.num_points
        self.inst = nn.Embedding(self.n, 2 * c)
        self.pts = nn.Embedding(self.p, 2 * c)
        self.ref = nn.Linear(c, 2)
        self.value = nn.Conv2d(c, c, 1)
        self.layers = nn.ModuleList([DecoderLayer(cfg) for _ in range(cfg.decoder_layers)])
        n_logits = cfg.num_classes + (1 if cfg.cls_loss == "ce" else 0)
        self.cls_heads = nn.ModuleList([mlp(c, c, n_logits) for _ in self.layers])
        self.reg_heads = nn.ModuleList([mlp(c, c, 2) for _ in self.layers])
        self.scale_heads = nn.ModuleList([mlp(c, c, 2) for _ in self.layers])
        prior = -math.log((1 - 0.01) / 0.01)  # focal-loss prior: p = 0.01 at the start
        for head in self.cls_heads:
            nn.init.constant_(head[-1].bias, prior if cfg.cls_loss == "focal" else 0.0)
        for head in self.reg_heads:
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        for head in self.scale_heads:
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        self._bev_pos: torch.Tensor | None = None

    def forward(self, bev: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        """BEV (B, C, H, W) -> one dict per layer: ``logits`` (B, N, classes[+1]), ``points``
        (B, N, P, 2) normalised, ``log_scale`` (B, N, P, 2) log of the Laplace b in metres."""
        b, c, h, w = bev.shape
        q = self.inst.weight[:, None] + self.pts.weight[None]  # (N, P, 2C)
        pos, x = q.split(c, dim=-1)
        pos = pos[None].expand(b, -1, -1, -1)
        x = x[None].expand(b, -1, -1, -1)
        ref = self.ref(pos).sigmoid()
        value = self.value(bev)
        bev_flat = bev_pos = None
        if self.cfg.decoder_attn == "global":
            if self._bev_pos is None or self._bev_pos.shape[-2:] != (h, w):
                self._bev_pos = sine_position_2d(c, h, w, bev.device)
            bev_flat = value.flatten(2).transpose(1, 2)
            bev_pos = self._bev_pos.to(bev.dtype).flatten(1).t()[None]
        lo, hi = self.cfg.log_scale_range
        outputs = []
        for layer, cls_h, reg_h, scale_h in zip(self.layers, self.cls_heads, self.reg_heads, self.scale_heads):
            x = layer(x, pos, ref, value, bev_flat, bev_pos)
            points = (inverse_sigmoid(ref) + reg_h(x)).sigmoid()
            outputs.append({
                "logits": cls_h(x.mean(dim=2)),
                "points": points,
                "log_scale": scale_h(x).clamp(lo, hi),
            })
            ref = points.detach()
        return outputs
