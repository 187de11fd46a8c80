"""Dense goal candidates and DenseTNT's NMS-style goal-set selection.

Candidates (in the target agent's frame): every vertex of every map element, moved along the
element's normal by each of ``goal_lateral`` ("along and around the lanes": the decoded maps
of MapTR-style models carry dividers and boundaries, not always centerlines, and lane
centres lie half a lane from a divider), within ``goal_radius`` of the agent; plus, with
``free_goals``, a fixed agent-centric grid, because the map covers only the ego's perception
range and an agent near its edge ends its future off the map.

Selection: candidates in decreasing probability, each taken unless it lies within
``nms_radius`` of one already taken, until K; if fewer survive, the most probable of the
rest fill the set (so K goals always come back).
"""

from __future__ import annotations

import torch

from .config import DenseTntConfig


def lane_normals(lanes: torch.Tensor) -> torch.Tensor:
    """(..., P, 2) polylines -> unit left normals at each vertex (from the neighbouring vertices)."""
    tangent = torch.zeros_like(lanes)
    tangent[..., 1:-1, :] = lanes[..., 2:, :] - lanes[..., :-2, :]
    tangent[..., 0, :] = lanes[..., 1, :] - lanes[..., 0, :]
    tangent[..., -1, :] = lanes[..., -1, :] - lanes[..., -2, :]
    tangent = tangent / tangent.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    return torch.stack([-tangent[..., 1], tangent[..., 0]], -1)


def free_grid(cfg: DenseTntConfig) -> torch.Tensor:
    """(G, 2) the agent-centric grid of ``cfg.free_grid`` (x0, x1, y0, y1, step), ends included."""
    x0, x1, y0, y1, step = cfg.free_grid
    xs = torch.arange(x0, x1 + 1e-6, step)
    ys = torch.arange(y0, y1 + 1e-6, step)
    return torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)


def goal_candidates(lanes: torch.Tensor, lane_valid: torch.Tensor, cfg: DenseTntConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """lanes (V, L, P, 2) in each target's frame, (V, L) validity -> candidates (V, C, 2) and validity (V, C)."""
    v, l, p, _ = lanes.shape
    offsets = torch.tensor(cfg.goal_lateral, dtype=lanes.dtype)
    points = lanes[:, :, :, None] + lane_normals(lanes)[:, :, :, None] * offsets[:, None]  # (V, L, P, O, 2)
    points = points.reshape(v, -1, 2)
    valid = lane_valid[:, :, None].expand(v, l, p * len(offsets)).reshape(v, -1) & (points.norm(dim=-1) <= cfg.goal_radius)
    if cfg.free_goals:
        grid = free_grid(cfg).to(lanes.dtype)
        points = torch.cat([points, grid[None].expand(v, -1, 2)], 1)
        valid = torch.cat([valid, torch.ones(v, len(grid), dtype=torch.bool)], 1)
    return points, valid


def select_goals(points: torch.Tensor, scores: torch.Tensor, valid: torch.Tensor, k: int, radius: float) -> torch.Tensor:
    """(V, C, 2) candidates, (V, C) scores and validity -> (V, k) indices of the selected goals, best first."""
    if not valid.any(-1).all():
        raise ValueError("every view needs at least one valid goal candidate")
    neg = torch.tensor(float("-inf"), dtype=scores.dtype)
    ranked = torch.where(valid, scores, neg)  # what is left to fill with: valid and not yet taken
    open_ = ranked.clone()  # what NMS still allows
    picked = []
    for _ in range(k):
        exhausted = torch.isinf(open_.max(-1).values)
        fill = torch.where(torch.isinf(ranked.max(-1).values), picked[0] if picked else ranked.argmax(-1), ranked.argmax(-1))
        choice = torch.where(exhausted, fill, open_.argmax(-1))
        picked.append(choice)
        at = points.gather(1, choice[:, None, None].expand(-1, 1, 2))
        open_ = open_.masked_fill((points - at).norm(dim=-1) < radius, neg).scatter(1, choice[:, None], float("-inf"))
        ranked = ranked.scatter(1, choice[:, None], float("-inf"))
    return torch.stack(picked, -1)
