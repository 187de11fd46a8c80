"""Lift-Splat (Philion & Fidler, ECCV 2020) PV2BEV, as MapTRv2 uses it.

Lift: every image-feature pixel gets a categorical distribution over depth bins and a
context vector; their outer product places the context along the pixel's ray. Splat: each
frustum point (camera, depth bin, pixel) falls in one BEV cell, and the points of a cell
are summed (sum pooling). The rig is fixed, so the frustum point -> BEV cell index is
computed once per calibration with :func:`bevenv.camera.unproject` and cached; a step is
then one gather, one multiply and one ``index_add_``.

Depth bins are z-depth (the camera frame's z, as the renderer's depth is), bin k covering
``[lo + k step, lo + (k + 1) step)`` with its centre used for the point. Frustum points
outside the BEV range or the height band ``lss_z_range`` are dropped.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bevenv.camera import unproject

from .config import MapModelConfig
from .grid import BevGrid


def depth_bin_centres(cfg: MapModelConfig) -> np.ndarray:
    lo, _, step = cfg.depth_range
    return lo + (np.arange(cfg.num_depth_bins) + 0.5) * step


def feature_pixel_centres(cfg: MapModelConfig) -> np.ndarray:
    """(fh, fw, 2) image-pixel (u, v) of each feature cell's centre."""
    s = cfg.feat_stride
    fh, fw = cfg.feat_size
    u = np.arange(fw) * s + (s - 1) / 2.0
    v = np.arange(fh) * s + (s - 1) / 2.0
    return np.stack(np.meshgrid(u, v, indexing="xy"), axis=-1)


def frustum_cells(cfg: MapModelConfig, intrinsics: np.ndarray, cam_to_ego: np.ndarray) -> dict[str, np.ndarray]:
    """For one rig: the kept frustum points and their BEV cells.

    Returns ``prob_index`` (flat index into (K, D, fh, fw)), ``feat_index`` (flat index into
    (K, fh, fw)) and ``cell`` (flat index row * W + col), all (Nv,) int64, and ``points``
    (Nv, 3) ego coordinates (for tests and figures).
    """
    grid = BevGrid.from_config(cfg)
    pix = feature_pixel_centres(cfg)  # (fh, fw, 2)
    depths = depth_bin_centres(cfg)  # (D,)
    k_cams = len(intrinsics)
    d, (fh, fw) = len(depths), cfg.feat_size
    pts = np.empty((k_cams, d, fh, fw, 3))
    for k in range(k_cams):
        pix_d = np.broadcast_to(pix[None], (d, fh, fw, 2))
        dep = np.broadcast_to(depths[:, None, None], (d, fh, fw))
        pts[k] = unproject(pix_d, dep, intrinsics[k], cam_to_ego[k])
    row, col, inside = grid.cell_index(pts[..., 0], pts[..., 1])
    keep = inside & (pts[..., 2] >= cfg.lss_z_range[0]) & (pts[..., 2] < cfg.lss_z_range[1])
    kk, dd, aa, bb = np.nonzero(keep)
    return {
        "prob_index": ((kk * d + dd) * fh + aa) * fw + bb,
        "feat_index": (kk * fh + aa) * fw + bb,
        "cell": row[keep] * grid.w + col[keep],
        "points": pts[keep],
    }


class LiftSplat(nn.Module):
    def __init__(self, cfg: MapModelConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = BevGrid.from_config(cfg)
        self.num_bins = cfg.num_depth_bins
        self.depthnet = nn.Sequential(
            nn.Conv2d(cfg.feat_channels, cfg.feat_channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.feat_channels, self.num_bins + cfg.channels, 1),
        )
        self._cache: dict[bytes, dict[str, torch.Tensor]] = {}

    def _index(self, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> dict[str, torch.Tensor]:
        key = intrinsics.detach().cpu().numpy().astype(np.float32).tobytes() + cam_to_ego.detach().cpu().numpy().astype(np.float32).tobytes()
        if key not in self._cache:
            if len(self._cache) > 16:
                self._cache.clear()
            idx = frustum_cells(self.cfg, intrinsics.detach().cpu().numpy(), cam_to_ego.detach().cpu().numpy())
            self._cache[key] = {k: torch.as_tensor(idx[k]) for k in ("prob_index", "feat_index", "cell")}
        return {k: v.to(intrinsics.device) for k, v in self._cache[key].items()}

    def forward(self, feats: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (B, K, Cf, fh, fw) -> (bev (B, C, H, W), depth logits (B, K, D, fh, fw))."""
        b, k, cf, fh, fw = feats.shape
        out = self.depthnet(feats.reshape(b * k, cf, fh, fw))
        depth_logits = out[:, : self.num_bins].reshape(b, k, self.num_bins, fh, fw)
        context = out[:, self.num_bins :].reshape(b, k, -1, fh, fw)
        prob = depth_logits.softmax(dim=2)
        c = context.shape[2]
        ctx = context.permute(0, 2, 1, 3, 4).reshape(b, c, k * fh * fw)
        prob = prob.reshape(b, -1)
        bev = feats.new_zeros(b, c, self.grid.h * self.grid.w)
        same_rig = all(torch.equal(intrinsics[0], intrinsics[i]) and torch.equal(cam_to_ego[0], cam_to_ego[i]) for i in range(1, b))
        groups = [list(range(b))] if same_rig else [[i] for i in range(b)]
        # Without autograd (inference), bound the (B, C, points) intermediate by chunking:
        # paper-sized rigs have millions of frustum points.
        chunk = None if torch.is_grad_enabled() else max(1, (1 << 24) // max(1, c * b))
        for sel in groups:
            idx = self._index(intrinsics[sel[0]], cam_to_ego[sel[0]])
            n = len(idx["cell"])
            for lo in range(0, n, chunk or n) if n else ():
                hi = n if chunk is None else min(n, lo + chunk)
                vals = ctx[sel][:, :, idx["feat_index"][lo:hi]] * prob[sel][:, None, idx["prob_index"][lo:hi]]
                if same_rig:
                    bev.index_add_(2, idx["cell"][lo:hi], vals)
                else:
                    bev[sel[0]].index_add_(1, idx["cell"][lo:hi], vals[0])
        return bev.reshape(b, c, self.grid.h, self.grid.w), depth_logits


# ---------------------------------------------------------------------- depth supervision
def depth_targets(depth: torch.Tensor, cfg: MapModelConfig) -> torch.Tensor:
    """Soft depth-bin targets (B, K, D, fh, fw) from per-pixel z-depth (B, K, H, W).

    Each feature cell's target is the histogram of its s x s pixels' bins. Sky (depth 0)
    and anything beyond the last bin go to the last bin, which lies outside the BEV range,
    so the network learns to send those pixels nowhere that matters.
    """
    lo, _, step = cfg.depth_range
    nb, s = cfg.num_depth_bins, cfg.feat_stride
    b, k, h, w = depth.shape
    d = depth.float()
    bins = torch.floor((d - lo) / step).clamp(0, nb - 1).long()
    bins = torch.where(d <= 0, torch.full_like(bins, nb - 1), bins)
    fh, fw = h // s, w // s
    bins = bins[..., : fh * s, : fw * s]
    rows = torch.arange(fh * s, device=d.device) // s
    cols = torch.arange(fw * s, device=d.device) // s
    cell = (rows[:, None] * fw + cols[None, :])  # (fh s, fw s)
    img = torch.arange(b * k, device=d.device).reshape(b, k, 1, 1)
    flat = ((img * fh * fw + cell) * nb + bins).reshape(-1)
    hist = torch.bincount(flat, minlength=b * k * fh * fw * nb).float() / (s * s)
    return hist.reshape(b, k, fh, fw, nb).permute(0, 1, 4, 2, 3)


def depth_loss(depth_logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the depth distribution against soft targets, mean over pixels."""
    logp = F.log_softmax(depth_logits, dim=2)
    return -(targets * logp).sum(dim=2).mean()
