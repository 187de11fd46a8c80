"""HiVT's global interaction module: agents attend to each other across the whole scene.

Each pair (i, j) carries j's position and heading relative to i's frame, embedded and added
to j's local embedding to form i's key; so long-range interactions stay rotation-invariant.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import HivtConfig
from .embedding import AttentionBlock, FeatureEmbedding, to_local


class GlobalInteractor(nn.Module):
    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.edge = FeatureEmbedding(4, cfg.embed_dim)
        self.blocks = nn.ModuleList([AttentionBlock(cfg.embed_dim, cfg.heads, cfg.dropout) for _ in range(cfg.global_layers)])

    def forward(self, local: torch.Tensor, now_xy: torch.Tensor, heading: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """local (B, N, D); positions (B, N, 2), heading (B, N) now; present (B, N) -> (B, N, D)."""
        cos, sin = torch.cos(heading), torch.sin(heading)
        rel = to_local(now_xy[:, None] - now_xy[:, :, None], cos[:, :, None], sin[:, :, None])  # (B, i, j, 2)
        dh = heading[:, None] - heading[:, :, None]
        edges = self.edge(torch.cat([rel, torch.cos(dh)[..., None], torch.sin(dh)[..., None]], -1))
        mask = present[:, :, None] & present[:, None, :]
        x = local
        for block in self.blocks:
            x = block(x, x[:, None] + edges, mask)
        return x
