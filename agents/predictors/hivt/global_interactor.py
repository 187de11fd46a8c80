"""HiVT's global interaction module: agents attend to each other across the whole scene.

Each pair (i, j) carries j's position and heading relative to i's frame, embedded and added
to j's local embedding to form i's key; so long-range interactions stay rotation-invariant.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import HivtConfig
from .embedding import AttentionBlock, FeatureEmbedding, to_local
from .packed import PackedAgents


class GlobalInteractor(nn.Module):
    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.edge = FeatureEmbedding(4, cfg.embed_dim)
        self.blocks = nn.ModuleList([AttentionBlock(cfg.embed_dim, cfg.heads, cfg.dropout) for _ in range(cfg.global_layers)])

    def forward(self, local: torch.Tensor, agents: PackedAgents) -> torch.Tensor:
        """(A, D) -> (A, D): each agent present now attends to the agents present now in its scene."""
        i, j = agents.pair_query, agents.pair_key
        both = agents.present[i] & agents.present[j]
        i, j = i[both], j[both]
        now = agents.xy[:, -1]
        rel = to_local(now[j] - now[i], agents.cos[i], agents.sin[i])
        dh = agents.heading[j] - agents.heading[i]
        edges = self.edge(torch.cat([rel, torch.cos(dh)[:, None], torch.sin(dh)[:, None]], -1))
        x = local
        for block in self.blocks:
            x = block.forward_edges(x, x[j] + edges, i)
        return x
