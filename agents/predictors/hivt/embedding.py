"""Building blocks: rotations into agent frames, feature embeddings, masked attention.

HiVT's rotation invariance comes from expressing everything an agent looks at in that
agent's own frame (x along its heading now, origin at its position now): :func:`to_local`
rotates ego-frame vectors there. Attention takes either keys shared by every query
(``kv`` of shape (B, Lk, D), :meth:`MaskedAttention.forward`) or one key per edge of a graph
(``kv`` of shape (E, D) with each edge's query, :meth:`MaskedAttention.attend_edges`: HiVT's
edge messages, made from relative geometry, only for the pairs that exist); a query with no
valid key gets a zero update, not NaN.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn


def to_local(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) ego-frame vectors by -heading (``cos``/``sin`` broadcast over ...)."""
    x, y = v[..., 0], v[..., 1]
    return torch.stack([cos * x + sin * y, -sin * x + cos * y], -1)


def to_ego(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_local`."""
    x, y = v[..., 0], v[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], -1)


class FeatureEmbedding(nn.Sequential):
    """Linear -> LayerNorm -> ReLU -> Linear -> LayerNorm, HiVT's single-input embedding."""

    def __init__(self, in_dim: int, dim: int):
        super().__init__(nn.Linear(in_dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                         nn.Linear(dim, dim), nn.LayerNorm(dim))


class MaskedAttention(nn.Module):
    """Multi-head attention of queries over shared keys or over one key per graph edge."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, head_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.head_dim = head_dim or dim // heads
        inner = self.heads * self.head_dim
        self.q = nn.Linear(dim, inner)
        self.kv = nn.Linear(dim, 2 * inner)
        self.out = nn.Linear(inner, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Keys (B, Lk, D) shared by the queries; ``mask`` (B, Lk) or (B, Lq, Lk), True where a key may be attended to."""
        b, lq, _ = query.shape
        h, d = self.heads, self.head_dim
        q = self.q(query).view(b, lq, h, d)
        k, v = self.kv(kv).chunk(2, -1)
        k, v = k.view(b, -1, h, d), v.view(b, -1, h, d)
        scores = torch.einsum("bqhd,bkhd->bhqk", q, k)
        if mask.dim() == 2:
            mask = mask[:, None, :].expand(b, lq, -1)
        scores = scores / math.sqrt(d)
        scores = scores.masked_fill(~mask[:, None], float("-inf"))
        weights = torch.softmax(scores, -1).nan_to_num(0.0)  # rows with no valid key -> zeros
        weights = self.drop(weights)
        out = torch.einsum("bhqk,bkhd->bqhd", weights, v)
        return self.out(out.reshape(b, lq, h * d))

    def attend_edges(self, query: torch.Tensor, kv: torch.Tensor, edge_query: torch.Tensor) -> torch.Tensor:
        """Queries (Q, D) over one key per edge (E, D); ``edge_query`` (E,) the query of each edge."""
        h, d = self.heads, self.head_dim
        q = self.q(query).view(-1, h, d)
        k, v = self.kv(kv).view(-1, 2, h, d).unbind(1)  # the halves chunk(2, -1) gives
        scores = (q[edge_query] * k).sum(-1) / math.sqrt(d)  # (E, h)
        weights = self.drop(segment_softmax(scores, edge_query, len(q)))
        out = torch.zeros_like(q).index_add_(0, edge_query, weights[..., None] * v)
        return self.out(out.reshape(-1, h * d))


def segment_softmax(scores: torch.Tensor, segment: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Softmax of (E, H) ``scores`` over the edges of each segment (``segment`` (E,) in [0, num_segments))."""
    index = segment[:, None].expand_as(scores)
    peak = scores.new_full((num_segments, scores.shape[1]), float("-inf"))
    peak = peak.scatter_reduce(0, index, scores.detach(), "amax")  # a constant per segment: no gradient needed
    e = (scores - peak[segment]).exp()
    total = torch.zeros_like(peak).index_add_(0, segment, e)
    return e / total[segment]


class AttentionBlock(nn.Module):
    """Pre-norm cross-attention then a feed-forward layer, both residual."""

    def __init__(self, dim: int, heads: int, dropout: float, mlp_dim: int | None = None, head_dim: int | None = None):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MaskedAttention(dim, heads, dropout, head_dim)
        self.norm_ff = nn.LayerNorm(dim)
        mlp_dim = mlp_dim or 4 * dim
        self.ff = nn.Sequential(nn.Linear(dim, mlp_dim), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(mlp_dim, dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self._feed_forward(x + self.drop(self.attn(self.norm_q(x), self.norm_kv(kv), mask)))

    def forward_edges(self, x: torch.Tensor, kv: torch.Tensor, edge_query: torch.Tensor) -> torch.Tensor:
        """:meth:`MaskedAttention.attend_edges` in the block: x (Q, D), kv (E, D), edge_query (E,)."""
        return self._feed_forward(x + self.drop(self.attn.attend_edges(self.norm_q(x), self.norm_kv(kv), edge_query)))

    def _feed_forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.drop(self.ff(self.norm_ff(x)))
