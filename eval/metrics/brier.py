"""Brier-minFDE (Argoverse 2): minFDE plus a penalty for low confidence in the best mode.

brierFDE_K = FDE(j) + (1 - p_j)^2, with j the FDE-best of the k most probable modes and p_j
its probability as given (not renormalised over the k kept modes). Ties in FDE go to the
more probable mode, which is the lower score.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .displacement import DEFAULT_K, FloatArray, _fde_per_mode, _prepared


def _brier_from(fde: FloatArray, prob: FloatArray) -> FloatArray:
    """(N,) brier-minFDE from per-mode FDE (N, k) and probabilities sorted most probable first."""
    best = np.argmin(fde, axis=1)[:, None]
    best_fde = np.take_along_axis(fde, best, axis=1)[:, 0]
    best_prob = np.take_along_axis(prob, best, axis=1)[:, 0]
    return best_fde + (1.0 - best_prob) ** 2


def brier_min_fde(
    trajectories: NDArray,
    probabilities: NDArray,
    truth: NDArray,
    valid: NDArray | None = None,
    *,
    k: int = DEFAULT_K,
) -> FloatArray:
    """(N,) brier-minFDE_k: rewards a forecast that is both close and confident."""
    err, prob, mask = _prepared(trajectories, probabilities, truth, valid, k)
    return _brier_from(_fde_per_mode(err, mask), prob)
