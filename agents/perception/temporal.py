"""Temporal memory bookkeeping shared by training, evaluation and the in-loop runtime.

A memory item is the BEV an item's previous frame produced and the ego pose (world x, y,
heading) it was produced at. :func:`align_memory` warps a batch of them into the current
ego frames with :func:`bevenv.frames.relative_pose` and :func:`.grid.warp_bev`.
"""

from __future__ import annotations

import numpy as np
import torch

from bevenv.frames import relative_pose

from .grid import BevGrid, warp_bev


def align_memory(bevs: list, prev_poses: list, poses: np.ndarray, grid: BevGrid) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``bevs`` (list of (C, H, W) tensors or None), their poses, and the current poses (B, 3)
    -> (memory (B, C, H, W) aligned to the current frames, valid (B,) bool), or (None, None)
    when no item has memory."""
    have = [i for i, b in enumerate(bevs) if b is not None]
    if not have:
        return None, None
    ref = bevs[have[0]]
    prev = torch.stack([bevs[i] for i in have])
    rel = torch.as_tensor(np.stack([relative_pose(np.asarray(prev_poses[i]), np.asarray(poses[i])) for i in have]))
    warped, _ = warp_bev(prev, rel, grid)
    memory = ref.new_zeros((len(bevs),) + tuple(ref.shape))
    memory[have] = warped
    valid = torch.zeros(len(bevs), dtype=torch.bool)
    valid[have] = True
    return memory, valid
