"""The BEV grid: metres <-> normalised <-> cells, ego-motion warping, GT rasterisation.

Convention (DESIGN.md): rows along y with row 0 at the front (``y_range[1]``), columns along
x with column 0 at the left (``x_range[0]``). *Normalised* coordinates (u, v) in [0, 1] run
with the columns and rows: ``u = (x - x0) / (x1 - x0)``, ``v = (y1 - y) / (y1 - y0)``, so
``F.grid_sample`` coordinates are ``2u - 1, 2v - 1`` with ``align_corners=False`` (-1 is the
outer edge of the first cell, +1 of the last). The decoder regresses points in (u, v).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .config import MapModelConfig


class BevGrid:
    def __init__(self, x_range, y_range, bev_h: int, bev_w: int):
        self.x0, self.x1 = float(x_range[0]), float(x_range[1])
        self.y0, self.y1 = float(y_range[0]), float(y_range[1])
        self.h, self.w = int(bev_h), int(bev_w)
        self.dx = (self.x1 - self.x0) / self.w
        self.dy = (self.y1 - self.y0) / self.h

    @staticmethod
    def from_config(cfg: MapModelConfig) -> "BevGrid":
        return BevGrid(cfg.x_range, cfg.y_range, cfg.bev_h, cfg.bev_w)

    # ---- metres <-> normalised (works on numpy arrays and torch tensors)
    def normalise(self, xy):
        u = (xy[..., 0] - self.x0) / (self.x1 - self.x0)
        v = (self.y1 - xy[..., 1]) / (self.y1 - self.y0)
        return _stack(u, v, xy)

    def denormalise(self, uv):
        x = self.x0 + uv[..., 0] * (self.x1 - self.x0)
        y = self.y1 - uv[..., 1] * (self.y1 - self.y0)
        return _stack(x, y, uv)

    def metres_per_unit(self) -> tuple[float, float]:
        """How many metres one normalised unit is along u (x) and v (y)."""
        return self.x1 - self.x0, self.y1 - self.y0

    # ---- cells
    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) ego-frame (x, y) of every cell centre."""
        xs = self.x0 + (np.arange(self.w) + 0.5) * self.dx
        ys = self.y1 - (np.arange(self.h) + 0.5) * self.dy
        return np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1)

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, inside) of ego points; ``inside`` is the half-open range test."""
        col = np.floor((x - self.x0) / self.dx).astype(np.int64)
        row = np.floor((self.y1 - y) / self.dy).astype(np.int64)
        inside = (x >= self.x0) & (x < self.x1) & (y >= self.y0) & (y < self.y1)
        return np.clip(row, 0, self.h - 1), np.clip(col, 0, self.w - 1), inside


def _stack(a, b, like):
    if isinstance(like, torch.Tensor):
        return torch.stack([a, b], dim=-1)
    return np.stack([a, b], axis=-1)


# ---------------------------------------------------------------------- ego motion
def warp_bev(prev: torch.Tensor, prev_to_cur: torch.Tensor, grid: BevGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp the previous BEV (B, C, H, W) into the current ego frame.

    ``prev_to_cur`` (B, 3, 3) maps previous-ego points to current-ego points
    (:func:`bevenv.frames.relative_pose`). Each current cell centre is taken back to the
    previous frame and bilinearly sampled there; cells that were outside the previous grid
    get zeros. Returns (warped (B, C, H, W), valid (B, 1, H, W) float in {0, 1}).
    """
    b = prev.shape[0]
    dtype, device = prev.dtype, prev.device
    centres = torch.as_tensor(grid.cell_centres(), dtype=torch.float64, device=device).reshape(-1, 2)
    cur_to_prev = torch.linalg.inv(prev_to_cur.to(torch.float64))  # (B, 3, 3)
    pts = centres @ cur_to_prev[:, :2, :2].transpose(1, 2) + cur_to_prev[:, None, :2, 2]  # (B, HW, 2)
    uv = grid.normalise(pts)
    g = (uv * 2.0 - 1.0).to(dtype).reshape(b, grid.h, grid.w, 2)
    warped = F.grid_sample(prev, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    valid = ((g.abs() <= 1.0).all(dim=-1)).to(dtype)[:, None]
    return warped, valid


# ---------------------------------------------------------------------- rasterising the GT
def rasterise(points: np.ndarray, classes: np.ndarray, class_list: tuple[int, ...], grid: BevGrid,
              thickness: int = 1) -> np.ndarray:
    """(num_classes, H, W) uint8 masks: every element drawn as a polyline of its class.

    Drawn with cv2 at 4x sub-pixel precision; ped crossings are drawn as their (closed)
    outline, as MapTRv2's auxiliary segmentation does.
    """
    out = np.zeros((len(class_list), grid.h, grid.w), np.uint8)
    if len(points) == 0:
        return out
    shift = 2
    cols = (points[..., 0] - grid.x0) / grid.dx - 0.5
    rows = (grid.y1 - points[..., 1]) / grid.dy - 0.5
    pix = np.round(np.stack([cols, rows], -1) * (1 << shift)).astype(np.int32)
    for k, c in enumerate(class_list):
        sel = pix[classes == c]
        if len(sel):
            cv2.polylines(out[k], list(sel), False, 1, thickness=thickness, lineType=cv2.LINE_8, shift=shift)
    return out
