"""The DenseTNT-style predictor: VectorNet encoder -> dense goal probability -> NMS goal set -> completion.

Per target agent (a :class:`~.views.Views` row), in its frame: agent nodes (history
subgraphs, or for ``bev-agents`` HiVT's agent-BEV attention at each agent's current pose),
map nodes (polyline subgraphs over the map's vectors, for ``bev-vertices`` each vertex
carrying the BEV features under it), one global graph over all nodes, then the target's
node scores every goal candidate and completes a trajectory to each selected goal.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from bevenv.types import FUTURE_STEPS, NUM_MODES

from ...perception.grid import BevGrid
from ..hivt.bev_attention import AgentBevAttention
from ..hivt.embedding import FeatureEmbedding
from ..hivt.scene import Scene
from .config import DenseTntConfig
from .decoder import GoalScorer, TrajectoryCompletion
from .goals import goal_candidates, select_goals
from .vectornet import GlobalGraph, PolylineSubgraph
from .views import Views, agent_vectors, kinematic_goal, map_vectors

AGENT_FEATURES = 6  # start, end, is-target, time (views.agent_vectors)


def sample_bev(bev: torch.Tensor, xy: torch.Tensor, cfg: DenseTntConfig) -> torch.Tensor:
    """Bilinear BEV features (B, C, H, W) at ego-frame points (B, ..., 2) -> (B, ..., C); zeros off the grid."""
    grid = BevGrid(cfg.x_range, cfg.y_range, *cfg.bev_size).normalise(xy) * 2 - 1
    b, lead = xy.shape[0], xy.shape[1:-1]
    out = F.grid_sample(bev, grid.reshape(b, -1, 1, 2), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[..., 0].transpose(1, 2).reshape(b, *lead, bev.shape[1])


class DenseTntModel(nn.Module):
    def __init__(self, cfg: DenseTntConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.hidden
        if cfg.uses_history:
            self.agent_subgraph = PolylineSubgraph(AGENT_FEATURES, d, cfg.subgraph_layers, d)
        else:  # strategy 3: the agent subgraphs replaced by agent-BEV attention
            self.agent_bev = AgentBevAttention(cfg.bev_attention_config())
            self.agent_pose = FeatureEmbedding(5, d)  # position and heading now relative to the target, is-target
        if cfg.setup == "bev-vertices":  # strategy 2: per-vertex channel reduction (a 1x1 convolution)
            self.vertex_bev = nn.Linear(cfg.bev_channels, cfg.bev_vertex_channels)
        self.map_subgraph = PolylineSubgraph(cfg.map_features, cfg.map_hidden, cfg.subgraph_layers, d)
        self.global_graph = GlobalGraph(d, cfg.heads, cfg.dropout, cfg.global_layers)
        self.goal_scorer = GoalScorer(cfg)
        self.completion = TrajectoryCompletion(cfg, FUTURE_STEPS)

    def _agent_nodes(self, scene: Scene, views: Views) -> tuple[torch.Tensor, torch.Tensor]:
        if self.cfg.uses_history:
            vectors, ok = agent_vectors(scene, views)
            return self.agent_subgraph(vectors, ok)
        if scene.bev is None:
            raise ValueError("the bev-agents setup needs scene.bev (the map model's BEV grid)")
        now, heading = scene.xy[:, :, -1], scene.heading
        bev_nodes = self.agent_bev(scene.bev, now, torch.cos(heading), torch.sin(heading))[views.scene]  # (V, N, D)
        dh = heading[views.scene] - heading[views.scene, views.agent][:, None]
        is_target = F.one_hot(views.agent, now.shape[1]).to(now.dtype)
        pose = torch.cat([views.local(now[views.scene]), torch.cos(dh)[..., None], torch.sin(dh)[..., None],
                          is_target[..., None]], -1)
        return bev_nodes + self.agent_pose(pose), scene.present[views.scene]

    def _vertex_features(self, scene: Scene) -> torch.Tensor | None:
        if self.cfg.setup != "bev-vertices":
            return None
        if scene.bev is None:
            raise ValueError("the bev-vertices setup needs scene.bev (the map model's BEV grid)")
        return self.vertex_bev(sample_bev(scene.bev, scene.lanes, self.cfg))  # (B, L, P, C')

    def forward(self, scene: Scene, views: Views) -> dict[str, torch.Tensor]:
        """The target nodes (V, D) and the dense goal probability: candidates (V, C, 2), their
        validity, logits (-inf where invalid) and offsets, all in each target's frame."""
        agents, agent_valid = self._agent_nodes(scene, views)
        vectors, lane_valid = map_vectors(scene, views, self.cfg.map_points, self.cfg.setup == "unc",
                                          self._vertex_features(scene))
        lanes, lane_valid = self.map_subgraph(vectors, lane_valid[:, :, None].expand(vectors.shape[:3]))
        valid = torch.cat([agent_valid, lane_valid], 1)
        nodes = self.global_graph(torch.cat([agents, lanes], 1), valid)
        target = nodes[torch.arange(len(views.agent)), views.agent]
        candidates, candidate_valid = goal_candidates(views.local(scene.lanes[views.scene]), scene.lane_valid[views.scene], self.cfg)
        kinematic = (kinematic_goal(scene, views, FUTURE_STEPS) if self.cfg.uses_history
                     else torch.zeros_like(views.origin))  # bev-agents: no history, no velocity
        logits, offsets = self.goal_scorer(candidates, kinematic, target, nodes, valid)
        return {"target": target, "candidates": candidates, "candidate_valid": candidate_valid,
                "logits": logits.masked_fill(~candidate_valid, float("-inf")), "offsets": offsets}

    def decode(self, out: dict[str, torch.Tensor], modes: int = NUM_MODES) -> tuple[torch.Tensor, torch.Tensor]:
        """K goals by NMS over the dense probability, a completion to each: (V, K, F, 2) in each
        target's frame, and (V, K) probabilities (the goals' own, renormalised)."""
        idx = select_goals(out["candidates"], out["logits"], out["candidate_valid"], modes, self.cfg.nms_radius)
        moved = out["candidates"] + out["offsets"]
        goals = moved.gather(1, idx[..., None].expand(-1, -1, 2))
        prob = torch.softmax(out["logits"], -1).gather(1, idx)
        return self.completion(out["target"], goals), prob / prob.sum(-1, keepdim=True).clamp(min=1e-12)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
