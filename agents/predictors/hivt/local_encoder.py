"""HiVT's local encoder: agent-agent attention per step, a temporal transformer, agent-lane attention.

Everything an agent attends to is expressed in its own frame (x along its heading now), so
the encoder is invariant to rotating and translating the whole scene.

- :class:`AgentAgentEncoder`: at each history step, each agent's motion (its displacement
  since the previous step) queries its neighbours within ``local_radius`` (their motion
  and position relative to it), one edge per (pair, step) where both are observed.
- :class:`TemporalEncoder`: a transformer over the 2 s of those per-step embeddings, read
  out through a learned summary token; missing steps are masked; its last layer is computed
  at the summary token only (:func:`summary_only`).
- :class:`AgentLaneEncoder`: the summary queries the ``lane_neighbors`` nearest lane
  segments within ``local_radius`` (segment vector, position relative to the agent, class,
  and for ``unc`` the Laplace scales of both ends).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import NUM_MAP_CLASSES, HivtConfig
from .embedding import AttentionBlock, FeatureEmbedding, to_local
from .packed import PackedAgents
from .scene import Scene


def displacements(xy: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., T, 2) motion since the previous step (zero at the first) and where it is defined."""
    disp = torch.zeros_like(xy)
    disp[..., 1:, :] = xy[..., 1:, :] - xy[..., :-1, :]
    ok = torch.zeros_like(valid)
    ok[..., 1:] = valid[..., 1:] & valid[..., :-1]
    return disp * ok[..., None], ok


class AgentAgentEncoder(nn.Module):
    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.radius = cfg.local_radius
        self.center = FeatureEmbedding(2, cfg.embed_dim)
        self.neighbor = FeatureEmbedding(4, cfg.embed_dim)
        self.block = AttentionBlock(cfg.embed_dim, cfg.heads, cfg.dropout)

    def forward(self, agents: PackedAgents) -> torch.Tensor:
        """(A, T, D) per-step embeddings: each (agent i, step t) attends to the agents j of its
        scene observed at t (and i at t) within ``local_radius``."""
        xy, valid = agents.xy, agents.valid
        a, t, _ = xy.shape
        disp, _ = displacements(xy, valid)
        center = self.center(to_local(disp, agents.cos[:, None], agents.sin[:, None]))  # (A, T, D)
        i, j = agents.pair_query, agents.pair_key
        rel = xy[j] - xy[i]  # (P, T, 2): j relative to i
        pair, step = (valid[i] & valid[j] & (rel.norm(dim=-1) < self.radius)).nonzero(as_tuple=True)
        i, j, rel = i[pair], j[pair], rel[pair, step]
        c, s = agents.cos[i], agents.sin[i]
        feats = torch.cat([to_local(disp[j, step], c, s), to_local(rel, c, s)], -1)
        out = self.block.forward_edges(center.reshape(a * t, -1), self.neighbor(feats), i * t + step)
        return out.view(a, t, -1)


class TemporalEncoder(nn.Module):
    def __init__(self, cfg: HivtConfig, history_steps: int):
        super().__init__()
        d = cfg.embed_dim
        self.summary = nn.Parameter(torch.zeros(1, 1, d))
        self.position = nn.Parameter(torch.randn(1, history_steps + 1, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, cfg.heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True)
        self.layers = nn.TransformerEncoder(layer, cfg.temporal_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)

    def forward(self, steps: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(A, T, D) step embeddings, (A, T) validity -> (A, D)."""
        a, _, d = steps.shape
        x = torch.cat([steps, self.summary.expand(a, 1, d)], 1) + self.position
        pad = torch.cat([~valid, torch.zeros(a, 1, dtype=torch.bool)], 1)
        *early, last = self.layers.layers
        for layer in early:
            x = layer(x, src_key_padding_mask=pad)
        return self.norm(summary_only(last, x, pad))


def summary_only(layer: nn.TransformerEncoderLayer, x: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """The (pre-norm) layer's output at the last token (the summary) alone: (A, L, D) -> (A, D).

    Equal to ``layer(x, src_key_padding_mask=pad)[:, -1]``, without the attention queries and
    the feed-forward of the other tokens, which nothing reads after the last layer.
    """
    h = layer.norm1(x)
    s = x[:, -1:] + layer.dropout1(layer.self_attn(h[:, -1:], h, h, key_padding_mask=pad, need_weights=False)[0])
    s = s + layer.dropout2(layer.linear2(layer.dropout(layer.activation(layer.linear1(layer.norm2(s))))))
    return s[:, 0]


def lane_segments(scene: Scene) -> dict[str, torch.Tensor]:
    """Lane polylines -> segments (B, S, ...): start, vector, midpoint, class, scales of both ends, valid."""
    start, end = scene.lanes[:, :, :-1], scene.lanes[:, :, 1:]
    b, l, p1, _ = start.shape
    flat = lambda x: x.reshape(b, l * p1, *x.shape[3:])
    return {
        "vector": flat(end - start), "mid": flat((start + end) / 2),
        "scale": flat(torch.cat([scene.lane_scale[:, :, :-1], scene.lane_scale[:, :, 1:]], -1)),
        "cls": scene.lane_class[:, :, None].expand(b, l, p1).reshape(b, l * p1),
        "valid": scene.lane_valid[:, :, None].expand(b, l, p1).reshape(b, l * p1),
    }


class AgentLaneEncoder(nn.Module):
    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.radius, self.k, self.with_scale = cfg.local_radius, cfg.lane_neighbors, cfg.setup == "unc"
        self.lane = FeatureEmbedding(cfg.lane_features, cfg.embed_dim)
        self.cls = nn.Embedding(NUM_MAP_CLASSES, cfg.embed_dim)
        self.block = AttentionBlock(cfg.embed_dim, cfg.heads, cfg.dropout)

    def forward(self, local: torch.Tensor, agents: PackedAgents, scene: Scene) -> torch.Tensor:
        """(A, D) -> (A, D): each agent attends to its scene's nearest segments within ``local_radius``."""
        seg = lane_segments(scene)
        now = agents.xy[:, -1]  # (A, 2)
        dist = (seg["mid"][agents.scene] - now[:, None]).norm(dim=-1)  # (A, S)
        dist = dist.masked_fill(~seg["valid"][agents.scene], float("inf"))
        near, nearest = dist.topk(min(self.k, dist.shape[-1]), dim=-1, largest=False)  # (A, k)
        agent, slot = (near < self.radius).nonzero(as_tuple=True)
        at = (agents.scene[agent], nearest[agent, slot])  # each edge's segment
        c, s = agents.cos[agent], agents.sin[agent]
        feats = [to_local(seg["vector"][at], c, s), to_local(seg["mid"][at] - now[agent], c, s)]
        if self.with_scale:
            feats.append(seg["scale"][at])
        kv = self.lane(torch.cat(feats, -1)) + self.cls(seg["cls"][at])
        return self.block.forward_edges(local, kv, agent)
