"""Strategy 1 of the paper: agent-BEV attention, over the ego-frame grid or each agent's own window.

``bev_frame="ego"`` (the paper's): the BEV grid (C, H, W) is cut into (ph, pw)-cell patches,
each flattened and linearly embedded, plus a learned position embedding: N = HW / (ph pw)
tokens. Each agent's query is the token of the patch it stands in; it attends to every
patch (M x N operations for M agents). The BEV is in the ego frame while HiVT reasons in
each agent's frame, so the query also carries the agent's heading (cos, sin) and its offset
inside the patch: without them the output could not be turned into the agent's frame.

``bev_frame="agent"``: each agent reads a window of ``bev_window`` cells centred on it and
turned to its heading (rows along the heading from the front, columns from its left),
sampled bilinearly from the grid with ``grid_sample``; the window is patched and embedded
the same way, so a token's position embedding is a place in the agent's frame, and the
query is the BEV feature under the agent. Everything it sees is then in its own frame, as
HiVT's other encoders: rotating the scene and the BEV together changes nothing. Window
cells outside the grid read zeros and patches wholly outside are masked.

Agents outside the grid get zeros in both.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import HivtConfig
from .embedding import AttentionBlock, FeatureEmbedding, to_ego

Agents = tuple[torch.Tensor, torch.Tensor]  # (scene, row) indices of the agents to compute, (A,) each


def patch_index(xy: torch.Tensor, cfg: HivtConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 2) ego-frame positions -> patch index, offset inside the patch in [-1, 1]^2, inside-grid mask.

    Rows run along y from the front (``y_range[1]``), columns along x from the left.
    """
    rows, cols = cfg.bev_size
    (x0, x1), (y0, y1) = cfg.x_range, cfg.y_range
    col = (xy[..., 0] - x0) / (x1 - x0) * cols
    row = (y1 - xy[..., 1]) / (y1 - y0) * rows
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    pr, pc = row / cfg.patch[0], col / cfg.patch[1]
    n_cols = cols // cfg.patch[1]
    n_rows = rows // cfg.patch[0]
    ir = pr.floor().clamp(0, n_rows - 1)
    ic = pc.floor().clamp(0, n_cols - 1)
    offset = torch.stack([pc - ic, pr - ir], -1) * 2 - 1
    return (ir * n_cols + ic).long(), offset, inside


def patchify(grid: torch.Tensor, patch: tuple[int, int]) -> torch.Tensor:
    """(..., C, H, W) -> (..., P, C ph pw): row-major patches, each flattened channel-first."""
    *lead, c, h, w = grid.shape
    ph, pw = patch
    x = grid.reshape(*lead, c, h // ph, ph, w // pw, pw)
    x = x.permute(*range(len(lead)), -4, -2, -5, -3, -1)
    return x.reshape(*lead, (h // ph) * (w // pw), c * ph * pw)


def window_points(now_xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, cfg: HivtConfig) -> torch.Tensor:
    """(B, N, Hw, Ww, 2) ego-frame centres of each agent's window cells.

    Cell (r, c) lies ``(Hw/2 - r - 1/2)`` cells ahead of the agent and ``(Ww/2 - c - 1/2)``
    cells to its left; cells have the grid's size (rows: its y size, columns: its x size).
    """
    rows, cols = cfg.bev_window
    cell_x = (cfg.x_range[1] - cfg.x_range[0]) / cfg.bev_size[1]
    cell_y = (cfg.y_range[1] - cfg.y_range[0]) / cfg.bev_size[0]
    ahead = (rows / 2 - torch.arange(rows, dtype=now_xy.dtype) - 0.5) * cell_y
    left = (cols / 2 - torch.arange(cols, dtype=now_xy.dtype) - 0.5) * cell_x
    local = torch.stack(torch.meshgrid(ahead, left, indexing="ij"), -1)  # (Hw, Ww, 2), agent frame
    c, s = cos[:, :, None, None], sin[:, :, None, None]
    return to_ego(local, c, s) + now_xy[:, :, None, None, :]


def grid_coords(xy: torch.Tensor, cfg: HivtConfig) -> torch.Tensor:
    """(..., 2) ego-frame points -> ``grid_sample`` coordinates (align_corners=False): -1 and
    +1 are the grid's outer edges, x along columns (left to right), y along rows (front to back)."""
    (x0, x1), (y0, y1) = cfg.x_range, cfg.y_range
    return torch.stack([2 * (xy[..., 0] - x0) / (x1 - x0) - 1, 2 * (y1 - xy[..., 1]) / (y1 - y0) - 1], -1)


def sample_windows(bev: torch.Tensor, now_xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                   cfg: HivtConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """bev (B, C, H, W) -> each agent's window (B, N, C, Hw, Ww) and which of its cells lie
    inside the grid (B, N, Hw, Ww)."""
    b, n = now_xy.shape[:2]
    rows, cols = cfg.bev_window
    where = grid_coords(window_points(now_xy, cos, sin, cfg), cfg)  # (B, N, Hw, Ww, 2)
    out = F.grid_sample(bev, where.reshape(b, n * rows, cols, 2), align_corners=False)  # bilinear, zeros outside: (B, C, N Hw, Ww)
    windows = out.view(b, -1, n, rows, cols).permute(0, 2, 1, 3, 4)
    return windows, (where.abs() < 1).all(-1)


class BevPatchEmbedding(nn.Module):
    """(..., C, H, W) -> (..., P, D) patch tokens with position embeddings."""

    def __init__(self, cfg: HivtConfig, num_patches: int):
        super().__init__()
        self.patch = cfg.patch
        self.proj = nn.Linear(cfg.bev_channels * cfg.patch[0] * cfg.patch[1], cfg.embed_dim)
        self.position = nn.Parameter(torch.randn(1, num_patches, cfg.embed_dim) * 0.02)  # broadcasts over (B[, N])
        self.norm = nn.LayerNorm(cfg.embed_dim)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(patchify(grid, self.patch))) + self.position


def _blocks(cfg: HivtConfig) -> nn.ModuleList:
    head_dim = cfg.embed_dim // cfg.bev_heads
    return nn.ModuleList([AttentionBlock(cfg.embed_dim, cfg.bev_heads, cfg.dropout, cfg.bev_mlp_dim, head_dim)
                          for _ in range(cfg.bev_depth)])


class AgentBevAttention(nn.Module):
    """``bev_frame="ego"``: queries over the patches of the whole ego-frame grid."""

    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.cfg = cfg
        self.patches = BevPatchEmbedding(cfg, cfg.num_patches)
        self.pose = FeatureEmbedding(4, cfg.embed_dim)  # cos, sin of heading; offset inside the patch
        self.blocks = _blocks(cfg)

    def forward(self, bev: torch.Tensor, now_xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                which: Agents | None = None) -> torch.Tensor:
        """bev (B, C, H, W); agents' positions (B, N, 2) and heading now -> (B, N, D), or (A, D)
        for the agents ``which`` (their scene and row indices) alone."""
        tokens = self.patches(bev)  # (B, P, D)
        idx, offset, inside = patch_index(now_xy, self.cfg)
        query = torch.gather(tokens, 1, idx[..., None].expand(-1, -1, tokens.shape[-1]))
        query = query + self.pose(torch.cat([cos[..., None], sin[..., None], offset], -1))
        everywhere = torch.ones(tokens.shape[:2], dtype=torch.bool)
        for block in self.blocks:
            query = block(query, tokens, everywhere)
        out = query * inside[..., None]
        return out if which is None else out[which]


class AgentFrameBevAttention(nn.Module):
    """``bev_frame="agent"``: each agent's query over the patches of its own window."""

    def __init__(self, cfg: HivtConfig):
        super().__init__()
        self.cfg = cfg
        self.patches = BevPatchEmbedding(cfg, cfg.num_window_patches)
        self.here = nn.Sequential(nn.Linear(cfg.bev_channels, cfg.embed_dim), nn.LayerNorm(cfg.embed_dim))
        self.blocks = _blocks(cfg)

    def forward(self, bev: torch.Tensor, now_xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                which: Agents | None = None) -> torch.Tensor:
        """As :meth:`AgentBevAttention.forward`; only the agents ``which`` are embedded and attend."""
        b, n = now_xy.shape[:2]
        windows, cells_inside = sample_windows(bev, now_xy, cos, sin, self.cfg)
        here = grid_coords(now_xy, self.cfg)
        under = F.grid_sample(bev, here[:, :, None], align_corners=False)[..., 0].transpose(1, 2)  # (B, N, C)
        pick = (lambda x: x.flatten(0, 1)) if which is None else (lambda x: x[which])  # -> one axis of agents
        windows, cells_inside, here, under = (pick(x) for x in (windows, cells_inside, here, under))
        tokens = self.patches(windows)  # (A, P, D): each agent its own keys
        seen = patchify(cells_inside[:, None].float(), self.cfg.patch).amax(-1) > 0  # (A, P)
        query = self.here(under)[:, None]  # (A, 1, D): one query per agent
        for block in self.blocks:
            query = block(query, tokens, seen)
        out = query[:, 0] * (here.abs() < 1).all(-1)[:, None]
        return out if which is not None else out.view(b, n, -1)


def agent_bev_attention(cfg: HivtConfig) -> nn.Module:
    """The agent-BEV attention of ``cfg.bev_frame``."""
    return AgentFrameBevAttention(cfg) if cfg.bev_frame == "agent" else AgentBevAttention(cfg)
