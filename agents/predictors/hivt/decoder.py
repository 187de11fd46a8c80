"""HiVT's multimodal decoder: K Laplace trajectories and their probabilities per agent.

The global embedding is projected into one embedding per mode, fused with the agent's local
embedding, and read out as K future positions with per-step Laplace scales, in the agent's
frame (origin at its position now, x along its heading); mode logits come from the same
fused embeddings. Positions are read out as per-step offsets and accumulated, so a head of
unit-scale outputs reaches the tens of metres a 3 s future spans without first growing its
weights (HiVT reads positions out directly and trains far longer than a CPU budget allows).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import HivtConfig

MIN_SCALE = 1e-3  # m, keeps the Laplace NLL finite


def _head(dim: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, out))


class MultimodalDecoder(nn.Module):
    def __init__(self, cfg: HivtConfig, modes: int, future_steps: int):
        super().__init__()
        d = cfg.embed_dim
        self.modes, self.future_steps = modes, future_steps
        self.per_mode = nn.Linear(d, modes * d)
        self.fuse = nn.Sequential(nn.Linear(2 * d, d), nn.LayerNorm(d), nn.ReLU(inplace=True))
        self.loc = _head(d, future_steps * 2)
        self.scale = _head(d, future_steps * 2)
        self.pi = _head(d, 1)

    def forward(self, local: torch.Tensor, glob: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, N, D) each -> loc, scale (B, N, K, F, 2) and logits (B, N, K)."""
        b, n, d = local.shape
        modes = self.per_mode(glob).view(b, n, self.modes, d)
        h = self.fuse(torch.cat([local[:, :, None].expand(-1, -1, self.modes, -1), modes], -1))
        loc = self.loc(h).view(b, n, self.modes, self.future_steps, 2).cumsum(-2)  # per-step offsets, accumulated
        scale = F.elu(self.scale(h), alpha=1.0).view_as(loc) + 1.0 + MIN_SCALE
        return {"loc": loc, "scale": scale, "logits": self.pi(h).squeeze(-1)}
