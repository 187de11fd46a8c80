"""DenseTNT's training losses: dense goal classification, goal offset, teacher-forced completion.

The positive candidate is the valid one nearest the true end point (cross-entropy over all
candidates of the view); its offset regresses the rest of the way (smooth L1); the
completion, given the true end point as its goal, regresses the whole future (smooth L1 over
the observed steps).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def densetnt_loss(out: dict[str, torch.Tensor], completed: torch.Tensor, future: torch.Tensor,
                  future_valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """out: the model's forward; completed (V, F, 2) the completion to the true goal; future
    (V, F, 2) in each target's frame, its last step observed; future_valid (V, F).
    Returns goal, offset, traj and total."""
    goal = future[:, -1]
    dist = (out["candidates"] - goal[:, None]).norm(dim=-1).masked_fill(~out["candidate_valid"], float("inf"))
    nearest = dist.argmin(-1)
    rows = torch.arange(len(nearest))
    goal_ce = F.cross_entropy(out["logits"], nearest)
    offset = F.smooth_l1_loss(out["offsets"][rows, nearest], goal - out["candidates"][rows, nearest])
    per_step = F.smooth_l1_loss(completed, future, reduction="none").sum(-1)  # (V, F)
    valid = future_valid.float()
    traj = ((per_step * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)).mean()
    return {"goal": goal_ce, "offset": offset, "traj": traj, "total": goal_ce + offset + traj}
