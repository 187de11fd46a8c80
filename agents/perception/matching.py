"""Permutation-equivalent Hungarian matching (MapTR's hierarchical bipartite matching).

A map element's point order is not unique: a polyline reads the same in both directions
and a ped crossing (a closed polygon whose first vertex repeats as its last) reads the same
from any vertex, either way round. Every ground-truth element is expanded to its
equivalent point orders (:func:`gt_permutations`, padded to one count S with copies of the
given order); the point cost of a prediction is its L1 distance to the *closest*
permutation, and the Hungarian assignment (``scipy.optimize.linear_sum_assignment``) runs
on class cost + point cost. The loss then uses the permutation each match chose.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from bevenv.types import MapClass


def num_permutations(num_points: int) -> int:
    """S: the padded number of equivalent orders (a closed polygon has 2 (P - 1))."""
    return 2 * (num_points - 1)


def gt_permutations(points: torch.Tensor, classes: torch.Tensor, undirected_classes=(0, 1, 3)) -> torch.Tensor:
    """(G, P, 2) points and (G,) classes -> (G, S, P, 2) equivalent point orders.

    Ped crossings: all P - 1 cyclic shifts of the unique vertices, each both ways round
    (closed again by repeating the first vertex). Classes in ``undirected_classes``: the
    given and the reversed order. Others: only the given order. Rows are padded with the
    given order so every element has S = 2 (P - 1) rows.
    """
    g, p, _ = points.shape
    s = num_permutations(p)
    out = points[:, None].expand(g, s, p, 2).clone()
    if g == 0:
        return out
    undirected = torch.zeros(g, dtype=torch.bool, device=points.device)
    for c in undirected_classes:
        undirected |= classes == int(c)
    ped = classes == int(MapClass.PED_CROSSING)
    line = undirected & ~ped
    if line.any():
        out[line, 1] = points[line].flip(1)
    if ped.any():
        uniq = points[ped, :-1]  # (g_ped, P - 1, 2)
        shifts = torch.arange(p - 1, device=points.device)
        idx = (shifts[:, None] + torch.arange(p - 1, device=points.device)[None]) % (p - 1)  # (P-1, P-1)
        fwd = uniq[:, idx]  # (g_ped, P-1 shifts, P-1, 2)
        rev = uniq.flip(1)[:, idx]
        both = torch.cat([fwd, rev], 1)  # (g_ped, S, P - 1, 2)
        out[ped] = torch.cat([both, both[:, :, :1]], 2)
    return out


def focal_cost(logits: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0, eps: float = 1e-8) -> torch.Tensor:
    """(N, C) logits -> (N, C) cost of labelling each query with each class (Deformable DETR)."""
    p = logits.sigmoid()
    neg = (1 - alpha) * p.pow(gamma) * (-(1 - p + eps).log())
    pos = alpha * (1 - p).pow(gamma) * (-(p + eps).log())
    return pos - neg


def point_cost(pred: torch.Tensor, gt_perm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """pred (N, P, 2), gt_perm (G, S, P, 2) -> (cost (N, G), best permutation (N, G)).

    Cost: the L1 distance over both coordinates, averaged over the P points, to the
    closest permutation.
    """
    d = (pred[:, None, None] - gt_perm[None]).abs().sum(-1).mean(-1)  # (N, G, S)
    cost, best = d.min(-1)
    return cost, best


@torch.no_grad()
def hungarian_match(logits: torch.Tensor, points: torch.Tensor, gt_classes: torch.Tensor, gt_perm: torch.Tensor,
                    class_index: torch.Tensor, w_cls: float, w_pts: float, cls_loss: str = "focal",
                    alpha: float = 0.25, gamma: float = 2.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One frame. ``class_index`` (G,) is each GT's index among the model's classes.

    Returns (query index (M,), gt index (M,), chosen permutation (M,)), M = min(N, G).
    """
    n, g = points.shape[0], gt_perm.shape[0]
    empty = torch.zeros(0, dtype=torch.long)
    if g == 0 or n == 0:
        return empty, empty, empty
    if cls_loss == "focal":
        c_cls = focal_cost(logits.float(), alpha, gamma)[:, class_index]
    else:
        c_cls = -logits.float().softmax(-1)[:, class_index]
    c_pts, best = point_cost(points.float(), gt_perm.float())
    cost = (w_cls * c_cls + w_pts * c_pts).cpu().numpy()
    rows, cols = linear_sum_assignment(np.nan_to_num(cost, nan=1e6, posinf=1e6))
    rows_t, cols_t = torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)
    return rows_t, cols_t, best[rows_t, cols_t].cpu()
