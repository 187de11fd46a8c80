"""HiVT's training losses: Laplace NLL of the best mode plus soft-target mode classification.

The best mode of each agent is the one with the smallest mean displacement over its valid
future steps (winner takes all: only it is regressed). The classifier is trained towards
softmax(-mean displacement) over the modes, so near-best modes are not punished as hard as
wrong ones.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def laplace_nll(loc: torch.Tensor, scale: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Elementwise negative log-likelihood of ``target`` under Laplace(loc, scale)."""
    return torch.log(2 * scale) + (target - loc).abs() / scale


def prediction_loss(out: dict[str, torch.Tensor], future: torch.Tensor, future_valid: torch.Tensor,
                    agents: torch.Tensor) -> dict[str, torch.Tensor]:
    """out: decoder output in agent frames; future (B, N, F, 2) in the same frames;
    future_valid (B, N, F); agents (B, N) bool, which agents count. Returns reg, cls, total."""
    mask = agents & future_valid.any(-1)
    if not mask.any():
        zero = out["loc"].sum() * 0.0
        return {"reg": zero, "cls": zero, "total": zero}
    loc, scale, logits = out["loc"][mask], out["scale"][mask], out["logits"][mask]  # (A, K, F, 2), (A, K)
    gt, valid = future[mask], future_valid[mask].float()  # (A, F, 2), (A, F)
    steps = valid.sum(-1).clamp(min=1.0)
    ade = ((loc - gt[:, None]).norm(dim=-1) * valid[:, None]).sum(-1) / steps[:, None]  # (A, K)
    best = ade.argmin(-1)
    rows = torch.arange(len(best))
    nll = laplace_nll(loc[rows, best], scale[rows, best], gt).sum(-1)  # (A, F)
    reg = ((nll * valid).sum(-1) / steps).mean()
    soft = F.softmax(-ade.detach(), dim=-1)
    cls = -(soft * F.log_softmax(logits, -1)).sum(-1).mean()
    return {"reg": reg, "cls": cls, "total": reg + cls}
