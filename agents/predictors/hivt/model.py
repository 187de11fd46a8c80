"""The HiVT-style predictor: local encoder -> (agent-lane | agent-BEV) -> global interactor -> decoder.

The decoder's trajectories are offsets from a constant-velocity anchor
(:func:`constant_velocity_anchor`). Map setups (:mod:`.config`) change only the agent-map part: ``gt-map``, ``baseline`` and
``unc`` run agent-lane attention over vector-map segments; ``bev`` replaces it with
agent-BEV attention whose output is concatenated with the agent-agent (temporal) embedding
and linearly projected, as in the paper's Sec. 3.1; ``none`` has no agent-map part.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from bevenv.types import FUTURE_STEPS, HISTORY_STEPS, NUM_MODES

from .bev_attention import agent_bev_attention
from .config import HivtConfig
from .decoder import MultimodalDecoder
from .embedding import to_ego, to_local
from .global_interactor import GlobalInteractor
from .local_encoder import AgentAgentEncoder, AgentLaneEncoder, TemporalEncoder
from .packed import pack
from .scene import Scene


class HivtModel(nn.Module):
    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.cfg = cfg
        self.agent_agent = AgentAgentEncoder(cfg)
        self.temporal = TemporalEncoder(cfg, HISTORY_STEPS)
        if cfg.uses_bev:
            self.agent_bev = agent_bev_attention(cfg)
            self.fuse_bev = nn.Linear(2 * cfg.embed_dim, cfg.embed_dim)
        elif cfg.uses_map:
            self.agent_lane = AgentLaneEncoder(cfg)
        self.interactor = GlobalInteractor(cfg)
        self.decoder = MultimodalDecoder(cfg, NUM_MODES, FUTURE_STEPS)

    def forward(self, scene: Scene) -> dict[str, torch.Tensor]:
        """Decoder outputs in each agent's frame (see :func:`to_ego_frame`); zeros on padding rows."""
        agents = pack(scene)
        local = self.temporal(self.agent_agent(agents), agents.valid)
        if self.cfg.uses_bev:
            if scene.bev is None:
                raise ValueError("the bev setup needs scene.bev (the map model's BEV grid)")
            cos, sin = torch.cos(scene.heading), torch.sin(scene.heading)
            bev = self.agent_bev(scene.bev, scene.xy[:, :, -1], cos, sin, (agents.scene, agents.row))
            local = self.fuse_bev(torch.cat([local, bev], -1))
        elif self.cfg.uses_map:
            local = self.agent_lane(local, agents, scene)
        glob = self.interactor(local, agents)
        out = {k: agents.unpack(v[0]) for k, v in self.decoder(local[None], glob[None]).items()}
        cos, sin = torch.cos(scene.heading), torch.sin(scene.heading)
        out["loc"] = out["loc"] + constant_velocity_anchor(scene, cos, sin)[:, :, None]
        return out

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def constant_velocity_anchor(scene: Scene, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """(B, N, F, 2) each agent's last displacement continued over the future, in its frame.

    The decoder predicts offsets from this anchor rather than absolute positions: a
    departure from HiVT that lets the small CPU budget go into learning turns, lanes and
    interactions instead of first learning to extrapolate the speed.
    """
    disp = scene.xy[:, :, -1] - scene.xy[:, :, -2]
    disp = disp * (scene.valid[:, :, -1] & scene.valid[:, :, -2])[..., None]
    steps = torch.arange(1, FUTURE_STEPS + 1, dtype=disp.dtype)
    return to_local(disp, cos, sin)[:, :, None, :] * steps[None, None, :, None]


def future_in_agent_frame(scene: Scene) -> torch.Tensor:
    """(B, N, F, 2) ground-truth futures relative to each agent's position and heading now."""
    cos, sin = torch.cos(scene.heading), torch.sin(scene.heading)
    rel = scene.future - scene.xy[:, :, -1:, :]
    return to_local(rel, cos[:, :, None], sin[:, :, None])


def to_ego_frame(loc: torch.Tensor, scene: Scene) -> torch.Tensor:
    """(B, N, K, F, 2) agent-frame trajectories -> the ego frame."""
    cos, sin = torch.cos(scene.heading)[:, :, None, None], torch.sin(scene.heading)[:, :, None, None]
    return to_ego(loc, cos, sin) + scene.xy[:, :, None, -1:, :]
