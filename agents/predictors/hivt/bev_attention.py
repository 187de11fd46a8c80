"""Strategy 1 of the paper: agent-BEV attention over ViT-style BEV patches.

The BEV grid (C, H, W) is cut into (ph, pw)-cell patches, each flattened and linearly
embedded, plus a learned position embedding: N = HW / (ph pw) tokens. Each agent's query
is the token of the patch it stands in; it attends to every patch (M x N operations for M
agents). The BEV is in the ego frame while HiVT reasons in each agent's frame, so the query
also carries the agent's heading (cos, sin) and its offset inside the patch: without them
the output could not be turned into the agent's frame. Agents outside the grid get zeros.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import HivtConfig
from .embedding import AttentionBlock, FeatureEmbedding


def patch_index(xy: torch.Tensor, cfg: HivtConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 2) ego-frame positions -> patch index, offset inside the patch in [-1, 1]^2, inside-grid mask.

    Rows run along y from the front (``y_range[1]``), columns along x from the left.
    """
    rows, cols = cfg.bev_size
    (x0, x1), (y0, y1) = cfg.x_range, cfg.y_range
    col = (xy[..., 0] - x0) / (x1 - x0) * cols
    row = (y1 - xy[..., 1]) / (y1 - y0) * rows
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    pr, pc = row / cfg.patch[0], col / cfg.patch[1]
    n_cols = cols // cfg.patch[1]
    n_rows = rows // cfg.patch[0]
    ir = pr.floor().clamp(0, n_rows - 1)
    ic = pc.floor().clamp(0, n_cols - 1)
    offset = torch.stack([pc - ic, pr - ir], -1) * 2 - 1
    return (ir * n_cols + ic).long(), offset, inside


class BevPatchEmbedding(nn.Module):
    """(B, C, H, W) -> (B, N, D) patch tokens with position embeddings."""

    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.patch = cfg.patch
        self.proj = nn.Linear(cfg.bev_channels * cfg.patch[0] * cfg.patch[1], cfg.embed_dim)
        self.position = nn.Parameter(torch.randn(1, cfg.num_patches, cfg.embed_dim) * 0.02)
        self.norm = nn.LayerNorm(cfg.embed_dim)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        b, c, h, w = bev.shape
        ph, pw = self.patch
        patches = bev.view(b, c, h // ph, ph, w // pw, pw).permute(0, 2, 4, 1, 3, 5).reshape(b, -1, c * ph * pw)
        return self.norm(self.proj(patches)) + self.position


class AgentBevAttention(nn.Module):
    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.cfg = cfg
        self.patches = BevPatchEmbedding(cfg)
        self.pose = FeatureEmbedding(4, cfg.embed_dim)  # cos, sin of heading; offset inside the patch
        head_dim = cfg.embed_dim // cfg.bev_heads
        self.blocks = nn.ModuleList([AttentionBlock(cfg.embed_dim, cfg.bev_heads, cfg.dropout, cfg.bev_mlp_dim, head_dim)
                                     for _ in range(cfg.bev_depth)])

    def forward(self, bev: torch.Tensor, now_xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """bev (B, C, H, W); agents' positions (B, N, 2) and heading now -> (B, N, D)."""
        tokens = self.patches(bev)  # (B, P, D)
        idx, offset, inside = patch_index(now_xy, self.cfg)
        query = torch.gather(tokens, 1, idx[..., None].expand(-1, -1, tokens.shape[-1]))
        query = query + self.pose(torch.cat([cos[..., None], sin[..., None], offset], -1))
        everywhere = torch.ones(tokens.shape[:2], dtype=torch.bool)
        for block in self.blocks:
            query = block(query, tokens, everywhere)
        return query * inside[..., None]
