"""Training losses: set prediction (MapTR + Laplace NLL), BEV segmentation, depth.

Set loss per decoder layer (deep supervision), each frame matched on its own
(:func:`.matching.hungarian_match`), normalised by the number of GT elements in the batch:

- classification: sigmoid focal loss (MapTR; unmatched queries are background, i.e. every
  class low) or softmax CE with a down-weighted no-object class (``cls_loss="ce"``);
- points: L1 on normalised coordinates against the matched permutation;
- direction: 1 - cosine between predicted and GT edge vectors (MapTR's edge loss);
- Laplace NLL of each vertex coordinate in metres, ``log(2b) + |x - mu| / b`` (Gu et al.,
  CVPR 2024); with ``nll_detach_mean`` the NLL trains only the scale head and the L1 the points.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import MapModelConfig
from .grid import BevGrid
from .matching import gt_permutations, hungarian_match


def laplace_nll(mu: torch.Tensor, log_b: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Elementwise negative log-likelihood of ``target`` under Laplace(mu, b = exp(log_b))."""
    return log_b + torch.log(torch.tensor(2.0, dtype=mu.dtype)) + (target - mu).abs() * torch.exp(-log_b)


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t).pow(gamma)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (a_t * loss).sum()


class SetCriterion:
    def __init__(self, cfg: MapModelConfig):
        self.cfg = cfg
        self.grid = BevGrid.from_config(cfg)
        self.class_to_index = {int(c): i for i, c in enumerate(cfg.classes)}
        mx, my = self.grid.metres_per_unit()
        self.metres = torch.tensor([mx, my])

    def targets(self, gt_points: list, gt_classes: list) -> list[dict[str, torch.Tensor]]:
        """Per frame: normalised GT points, class indices and their permutations.

        GT elements of classes the model does not predict are dropped.
        """
        out = []
        for pts, cls in zip(gt_points, gt_classes):
            pts = torch.as_tensor(pts, dtype=torch.float32)
            cls = torch.as_tensor(cls, dtype=torch.long)
            keep = torch.tensor([int(c) in self.class_to_index for c in cls.tolist()], dtype=torch.bool)
            pts, cls = pts[keep], cls[keep]
            uv = self.grid.normalise(pts)
            idx = torch.tensor([self.class_to_index[int(c)] for c in cls.tolist()], dtype=torch.long)
            out.append({"points": uv, "classes": cls, "index": idx,
                        "perm": gt_permutations(uv, cls, self.cfg.undirected_classes)})
        return out

    def layer_loss(self, out: dict[str, torch.Tensor], targets: list[dict]) -> dict[str, torch.Tensor]:
        cfg, w = self.cfg, self.cfg.loss
        logits, points, log_scale = out["logits"], out["points"], out["log_scale"]
        b, n, _ = logits.shape
        num_gt = max(sum(len(t["index"]) for t in targets), 1)
        q_idx, b_idx, gt_pts, gt_cls = [], [], [], []
        for i, t in enumerate(targets):
            rows, cols, perm = hungarian_match(logits[i].detach(), points[i].detach(), t["classes"], t["perm"], t["index"],
                                               w.cls, w.pts, cfg.cls_loss, cfg.focal_alpha, cfg.focal_gamma)
            q_idx.append(rows)
            b_idx.append(torch.full_like(rows, i))
            gt_pts.append(t["perm"][cols, perm])
            gt_cls.append(t["index"][cols])
        q_idx, b_idx = torch.cat(q_idx), torch.cat(b_idx)
        gt_pts, gt_cls = torch.cat(gt_pts), torch.cat(gt_cls)
        # classification
        if cfg.cls_loss == "focal":
            target = torch.zeros_like(logits)
            target[b_idx, q_idx, gt_cls] = 1.0
            loss_cls = sigmoid_focal_loss(logits, target, cfg.focal_alpha, cfg.focal_gamma) / num_gt
        else:
            nc = cfg.num_classes
            target = torch.full((b, n), nc, dtype=torch.long)
            target[b_idx, q_idx] = gt_cls
            weight = torch.ones(nc + 1)
            weight[nc] = cfg.no_object_weight
            loss_cls = F.cross_entropy(logits.reshape(b * n, -1), target.reshape(-1), weight=weight)
        # points, direction, NLL on matched queries
        pred = points[b_idx, q_idx]  # (M, P, 2)
        zero = logits.sum() * 0.0
        if len(pred) == 0:
            return {"cls": loss_cls, "pts": zero, "dir": zero, "nll": zero}
        loss_pts = (pred - gt_pts).abs().sum(-1).mean(-1).sum() / num_gt
        metres = self.metres.to(pred.dtype)
        pe, ge = (pred[:, 1:] - pred[:, :-1]) * metres, (gt_pts[:, 1:] - gt_pts[:, :-1]) * metres
        cos = F.cosine_similarity(pe, ge, dim=-1, eps=1e-6)
        loss_dir = (1 - cos).mean(-1).sum() / num_gt
        mu = pred.detach() if cfg.nll_detach_mean else pred
        nll = laplace_nll(mu * metres, log_scale[b_idx, q_idx], gt_pts * metres)
        loss_nll = nll.mean((-1, -2)).sum() / num_gt
        return {"cls": loss_cls, "pts": loss_pts, "dir": loss_dir, "nll": loss_nll}

    def __call__(self, outputs: list[dict[str, torch.Tensor]], targets: list[dict]) -> tuple[torch.Tensor, dict[str, float]]:
        w = self.cfg.loss
        total = 0.0
        logs: dict[str, float] = {}
        for layer, out in enumerate(outputs):
            parts = self.layer_loss(out, targets)
            total = total + w.cls * parts["cls"] + w.pts * parts["pts"] + w.dir * parts["dir"] + w.nll * parts["nll"]
            if layer == len(outputs) - 1:
                logs.update({k: float(v.detach()) for k, v in parts.items()})
        return total, logs


def seg_loss(logits: torch.Tensor, masks: torch.Tensor, pos_weight: float = 4.0) -> torch.Tensor:
    """BCE (positives up-weighted) + dice, for the auxiliary BEV segmentation (MapTRv2)."""
    masks = masks.to(logits.dtype)
    bce = F.binary_cross_entropy_with_logits(logits, masks, pos_weight=logits.new_tensor(pos_weight))
    p = logits.sigmoid()
    inter = (p * masks).sum((-1, -2))
    dice = 1 - (2 * inter + 1) / (p.sum((-1, -2)) + masks.sum((-1, -2)) + 1)
    return bce + dice.mean()
