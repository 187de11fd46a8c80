"""VectorNet (Gao et al., CVPR 2020): polyline subgraphs, then a global interaction graph.

A subgraph layer encodes every vector of a polyline with a shared MLP and concatenates it
with the max over the polyline's vectors; after the last layer a max over the vectors is the
polyline's node. The global graph is self-attention among all nodes (agents and map
elements) of a view. Masked vectors never win a max; a polyline with none is an invalid node.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ..hivt.embedding import AttentionBlock


def _mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.ReLU(inplace=True))


def masked_max(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(..., S, D) max over S where ``mask`` (..., S); zeros where nothing is valid."""
    out = x.masked_fill(~mask[..., None], float("-inf")).max(-2).values
    return torch.where(mask.any(-1, keepdim=True), out, torch.zeros_like(out))


class PolylineSubgraph(nn.Module):
    def __init__(self, in_dim: int, hidden: int, layers: int, out_dim: int):
        super().__init__()
        if hidden % 2:
            raise ValueError(f"the subgraph width must be even (encoding + max-pool halves), got {hidden}")
        self.layers = nn.ModuleList([_mlp(in_dim if i == 0 else hidden, hidden // 2) for i in range(layers)])
        self.out = nn.Linear(hidden, out_dim)

    def forward(self, vectors: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., S, F) vectors, (..., S) mask -> (..., out_dim) polyline nodes and (...) validity."""
        x = vectors
        for layer in self.layers:
            h = layer(x)
            x = torch.cat([h, masked_max(h, mask)[..., None, :].expand_as(h)], -1)
        return self.out(masked_max(x, mask)), mask.any(-1)


class GlobalGraph(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float, layers: int):
        super().__init__()
        self.blocks = nn.ModuleList([AttentionBlock(dim, heads, dropout) for _ in range(layers)])

    def forward(self, nodes: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(V, S, D) nodes, (V, S) validity -> (V, S, D)."""
        for block in self.blocks:
            nodes = block(nodes, nodes, valid)
        return nodes
