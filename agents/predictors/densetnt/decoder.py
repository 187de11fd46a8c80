"""DenseTNT's heads: dense goal probability over the candidates, and goal-conditioned completion.

:class:`GoalScorer`: each candidate (its position embedded, plus the target's node) attends
to the view's global-graph nodes; its logit over all candidates of the view is the dense
goal probability. Each candidate's position is embedded with its offset from the target's
kinematic goal (its last velocity held for 3 s; zero for ``bev-agents``, which sees no
history): a prior in the spirit of HiVT's constant-velocity anchor here, so a few CPU
minutes go into where agents turn and stop rather than into learning to extrapolate
(``kinematic_prior=False`` leaves it out); and a small offset moves it towards the true end point (TNT's offset, so
the candidates' spacing is not the floor of the end-point error).

:class:`TrajectoryCompletion`: given the target's node and a goal, the F future positions,
read out as offsets from the constant-speed straight line to the goal (trained with the
true goal, teacher forcing, as DenseTNT).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..hivt.embedding import FeatureEmbedding, MaskedAttention
from .config import DenseTntConfig


def candidate_attention(attn: MaskedAttention, query: torch.Tensor, nodes: torch.Tensor, node_valid: torch.Tensor) -> torch.Tensor:
    """``attn(query, nodes, node_valid)`` (no dropout) through PyTorch's fused
    ``scaled_dot_product_attention``: the same weights and outputs to float rounding, without
    materialising the (V, heads, C, S) scores and masks of thousands of candidates. A view with no valid node attends to nothing, as in ``attn``."""
    v, c, _ = query.shape
    h, d = attn.heads, attn.head_dim
    some = node_valid.any(-1)
    q = attn.q(query).view(v, c, h, d).transpose(1, 2)
    k, val = attn.kv(nodes).view(v, -1, 2, h, d).unbind(2)  # the halves chunk(2, -1) gives
    mask = (node_valid | ~some[:, None])[:, None, None, :]  # an all-masked row would be NaN: zeroed below
    out = F.scaled_dot_product_attention(q, k.transpose(1, 2), val.transpose(1, 2), attn_mask=mask)
    out = out.transpose(1, 2).reshape(v, c, h * d) * some[:, None, None]
    return attn.out(out)


def _head(dim: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, out))


class GoalScorer(nn.Module):
    def __init__(self, cfg: DenseTntConfig):
        super().__init__()
        d = cfg.hidden
        self.kinematic = cfg.kinematic_prior
        self.position = FeatureEmbedding(4 if self.kinematic else 2, d)  # candidate (, candidate - kinematic goal)
        self.attn = MaskedAttention(d, cfg.heads)  # no dropout on thousands of candidates x nodes weights: costly, and the heads are small
        self.norm = nn.LayerNorm(d)
        self.out = _head(d, 3)  # logit, offset (2)

    def forward(self, candidates: torch.Tensor, kinematic: torch.Tensor, target: torch.Tensor, nodes: torch.Tensor,
                node_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(V, C, 2), (V, 2), (V, D), (V, S, D), (V, S) -> logits (V, C), offsets (V, C, 2)."""
        where = torch.cat([candidates, candidates - kinematic[:, None]], -1) if self.kinematic else candidates
        query = self.position(where) + target[:, None]
        h = self.norm(query + candidate_attention(self.attn, query, nodes, node_valid))
        out = self.out(h)
        return out[..., 0], out[..., 1:]


class TrajectoryCompletion(nn.Module):
    def __init__(self, cfg: DenseTntConfig, future_steps: int):
        super().__init__()
        d = cfg.hidden
        self.future_steps = future_steps
        self.goal = FeatureEmbedding(2, d)
        self.out = _head(2 * d, 2 * future_steps)

    def forward(self, target: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """(V, D) target nodes, (V, K, 2) goals -> (V, K, F, 2) trajectories in the target's frame."""
        v, k, _ = goals.shape
        f = self.future_steps
        line = goals[:, :, None] * (torch.arange(1, f + 1, dtype=goals.dtype) / f)[None, None, :, None]
        h = torch.cat([target[:, None].expand(v, k, -1), self.goal(goals)], -1)
        return line + self.out(h).view(v, k, f, 2)
