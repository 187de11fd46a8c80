"""Miss rate MR_K: share of agents whose best mode ends too far from the truth.

A miss is minFDE_K > threshold (Argoverse's 2.0 m by default), so MR always agrees with
minFDE. The per-agent miss flags are returned; MR_K is their mean over agents.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .displacement import DEFAULT_K, BoolArray, _fde_per_mode, _prepared

MISS_THRESHOLD_M = 2.0


def _check_threshold(threshold: float) -> float:
    if not np.isfinite(threshold) or threshold < 0:
        raise ValueError(f"miss threshold must be a finite distance >= 0 m; got {threshold!r}")
    return float(threshold)


def misses(
    trajectories: NDArray,
    probabilities: NDArray,
    truth: NDArray,
    valid: NDArray | None = None,
    *,
    k: int = DEFAULT_K,
    threshold: float = MISS_THRESHOLD_M,
) -> BoolArray:
    """(N,) bool: True where none of the k most probable modes ends within ``threshold`` m."""
    threshold = _check_threshold(threshold)
    err, _, mask = _prepared(trajectories, probabilities, truth, valid, k)
    return _fde_per_mode(err, mask).min(axis=1) > threshold
