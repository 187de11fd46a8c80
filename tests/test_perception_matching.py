import math

import numpy as np
import torch

from bevenv.agents.perception.losses import laplace_nll
from bevenv.agents.perception.matching import gt_permutations, hungarian_match, point_cost
from bevenv.types import MapClass

from perception_tiny import one_thread  # noqa: F401  (autouse fixture)


def _polyline():
    t = torch.linspace(0, 1, 20)
    return torch.stack([0.2 + 0.5 * t, 0.1 + 0.3 * t**2], -1)


def _crossing():
    ang = torch.linspace(0, 2 * math.pi, 20)[:-1]
    ring = torch.stack([0.5 + 0.1 * ang.cos(), 0.5 + 0.05 * ang.sin()], -1)
    return torch.cat([ring, ring[:1]])  # closed: first == last


def test_reversed_polyline_matches_at_zero_cost():
    gt = _polyline()[None]
    perm = gt_permutations(gt, torch.tensor([int(MapClass.DIVIDER)]))
    cost, best = point_cost(gt.flip(1), perm)
    assert float(cost) == 0.0 and int(best) == 1
    directed = gt_permutations(gt, torch.tensor([int(MapClass.CENTERLINE)]), undirected_classes=(0, 1))
    assert float(point_cost(gt.flip(1), directed)[0]) > 0.1


def test_shifted_and_reversed_crossing_matches_at_zero_cost():
    gt = _crossing()
    perm = gt_permutations(gt[None], torch.tensor([int(MapClass.PED_CROSSING)]))
    assert perm.shape == (1, 38, 20, 2)
    ring = gt[:-1]
    for pred_ring in (ring.roll(7, 0), ring.flip(0).roll(3, 0)):
        pred = torch.cat([pred_ring, pred_ring[:1]])[None]
        cost, _ = point_cost(pred, perm)
        assert float(cost) < 1e-6
    assert float(point_cost(_polyline()[None], perm)[0]) > 0.05


def test_hungarian_assignment_with_permutations():
    line, cross = _polyline(), _crossing()
    gt = torch.stack([line, cross])
    cls = torch.tensor([int(MapClass.DIVIDER), int(MapClass.PED_CROSSING)])
    perm = gt_permutations(gt, cls)
    ring = cross[:-1].roll(5, 0)
    preds = torch.stack([torch.cat([ring, ring[:1]]), line + 0.3, line.flip(0)])
    logits = torch.zeros(3, 3)
    rows, cols, chosen = hungarian_match(logits, preds, cls, perm, torch.tensor([0, 2]), w_cls=2.0, w_pts=5.0)
    got = dict(zip(rows.tolist(), cols.tolist()))
    assert got == {2: 0, 0: 1}
    for r, c, s in zip(rows.tolist(), cols.tolist(), chosen.tolist()):
        assert torch.allclose(perm[c, s], preds[r], atol=1e-6)


def test_laplace_nll_hand_worked():
    mu, x, b = torch.tensor(1.0), torch.tensor(3.0), torch.tensor(2.0)
    nll = laplace_nll(mu, torch.log(b), x)
    assert math.isclose(float(nll), math.log(4.0) + 1.0, rel_tol=1e-6)  # log(2b) + |x - mu| / b
    ref = -torch.distributions.Laplace(mu, b).log_prob(x)
    assert math.isclose(float(nll), float(ref), rel_tol=1e-6)
    assert np.isclose(float(laplace_nll(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0))), math.log(2.0))
