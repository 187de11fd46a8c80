"""HiVT's local encoder: agent-agent attention per step, a temporal transformer, agent-lane attention.

Everything an agent attends to is expressed in its own frame (x along its heading now), so
the encoder is invariant to rotating and translating the whole scene.

- :class:`AgentAgentEncoder`: at each history step, each agent's motion (its displacement
  since the previous step) queries its neighbours within ``local_radius`` (their motion
  and position relative to it).
- :class:`TemporalEncoder`: a transformer over the 2 s of those per-step embeddings, read
  out through a learned summary token; missing steps are masked.
- :class:`AgentLaneEncoder`: the summary queries the ``lane_neighbors`` nearest lane
  segments within ``local_radius`` (segment vector, position relative to the agent, class,
  and for ``unc`` the Laplace scales of both ends).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import NUM_MAP_CLASSES, HivtConfig
from .embedding import AttentionBlock, FeatureEmbedding, to_local
from .scene import Scene


def displacements(xy: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, T, 2) motion since the previous step (zero at the first) and where it is defined."""
    disp = torch.zeros_like(xy)
    disp[:, :, 1:] = xy[:, :, 1:] - xy[:, :, :-1]
    ok = torch.zeros_like(valid)
    ok[:, :, 1:] = valid[:, :, 1:] & valid[:, :, :-1]
    return disp * ok[..., None], ok


class AgentAgentEncoder(nn.Module):
    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.radius = cfg.local_radius
        self.center = FeatureEmbedding(2, cfg.embed_dim)
        self.neighbor = FeatureEmbedding(4, cfg.embed_dim)
        self.block = AttentionBlock(cfg.embed_dim, cfg.heads, cfg.dropout)

    def forward(self, scene: Scene, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """(B, N, T, D) per-step embeddings."""
        xy, valid = scene.xy, scene.valid
        b, n, t, _ = xy.shape
        disp, _ = displacements(xy, valid)
        c, s = cos[:, :, None], sin[:, :, None]
        center = self.center(to_local(disp, c, s))  # (B, N, T, D)
        c4, s4 = cos[:, :, None, None], sin[:, :, None, None]
        rel = xy[:, None, :, :] - xy[:, :, None, :]  # (B, i, j, T, 2): j relative to i
        nbr_disp = disp[:, None].expand(b, n, n, t, 2)
        feats = torch.cat([to_local(nbr_disp, c4, s4), to_local(rel, c4, s4)], -1)
        mask = valid[:, :, None, :] & valid[:, None, :, :] & (rel.norm(dim=-1) < self.radius)  # (B, i, j, T)
        # one attention per (scene, step): queries are agents i, per-query keys neighbours j
        query = center.permute(0, 2, 1, 3).reshape(b * t, n, -1)
        kv = self.neighbor(feats).permute(0, 3, 1, 2, 4).reshape(b * t, n, n, -1)
        out = self.block(query, kv, mask.permute(0, 3, 1, 2).reshape(b * t, n, n))
        return out.view(b, t, n, -1).permute(0, 2, 1, 3)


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
        """(B, N, T, D) step embeddings, (B, N, T) validity -> (B, N, D)."""
        b, n, t, d = steps.shape
        x = torch.cat([steps.reshape(b * n, t, d), self.summary.expand(b * n, 1, d)], 1) + self.position
        pad = torch.cat([~valid.reshape(b * n, t), torch.zeros(b * n, 1, dtype=torch.bool)], 1)
        return self.norm(self.layers(x, src_key_padding_mask=pad)[:, -1]).view(b, n, d)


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

    def forward(self, agents: torch.Tensor, scene: Scene, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        seg = lane_segments(scene)
        now = scene.xy[:, :, -1]  # (B, N, 2)
        dist = (seg["mid"][:, None] - now[:, :, None]).norm(dim=-1)  # (B, N, S)
        dist = dist.masked_fill(~seg["valid"][:, None], float("inf"))
        k = min(self.k, dist.shape[-1])
        near, idx = dist.topk(k, dim=-1, largest=False)  # (B, N, k)
        pick = lambda x: torch.gather(x[:, None].expand(-1, idx.shape[1], *x.shape[1:]), 2,
                                      idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(*idx.shape, *x.shape[2:]))
        c, s = cos[:, :, None], sin[:, :, None]
        feats = [to_local(pick(seg["vector"]), c, s), to_local(pick(seg["mid"]) - now[:, :, None], c, s)]
        if self.with_scale:
            feats.append(pick(seg["scale"]))
        kv = self.lane(torch.cat(feats, -1)) + self.cls(pick(seg["cls"]))
        return self.block(agents, kv, near < self.radius)
