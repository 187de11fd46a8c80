"""The whole open-loop metric set for one batch, as per-agent arrays.

Returning per-agent values (not means) lets the caller pool agents across episodes before
averaging, so an episode with many agents weighs more than one with few.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .brier import _brier_from
from .displacement import (
    STEP_SECONDS,
    FloatArray,
    _ade_per_mode,
    _errors,
    _fde_per_mode,
    _require_scorable,
    horizon_steps,
    top_k,
    validate_inputs,
)
from .miss_rate import MISS_THRESHOLD_M, _check_threshold

DEFAULT_KS = (1, 6)
DEFAULT_HORIZONS_S = (1.0, 2.0, 3.0)


def metric_name(base: str, k: int, horizon_s: float | None = None) -> str:
    """Key for a metric: ``minADE_6``, ``MR_1``, ``minFDE_6@2s``."""
    return f"{base}_{k}" if horizon_s is None else f"{base}_{k}@{horizon_s:g}s"


def open_loop_metrics(
    trajectories: NDArray,
    probabilities: NDArray,
    truth: NDArray,
    valid: NDArray | None = None,
    *,
    ks: Sequence[int] = DEFAULT_KS,
    horizons_s: Sequence[float] = DEFAULT_HORIZONS_S,
    miss_threshold: float = MISS_THRESHOLD_M,
    step_seconds: float = STEP_SECONDS,
) -> dict[str, FloatArray]:
    """Every open-loop metric for a batch: name -> (N,) float64 array, one value per agent.

    For each k in ``ks``: minADE_k, minFDE_k, MR_k (1.0 = miss), brierFDE_k, and
    minADE_k@{h}s, minFDE_k@{h}s for each horizon h. Same definitions and validity-mask
    rules as the single-metric functions. An agent with no valid step at all raises; an agent
    with no valid step inside a horizon's prefix gets NaN for that horizon's two keys
    (average with ``np.nanmean``).
    """
    miss_threshold = _check_threshold(miss_threshold)
    traj, prob, gt, mask = validate_inputs(trajectories, probabilities, truth, valid)
    _require_scorable(mask)
    steps = {h: horizon_steps(h, traj.shape[2], step_seconds) for h in horizons_s}
    out: dict[str, FloatArray] = {}
    for k in ks:
        traj_k, prob_k = top_k(traj, prob, k)
        err = _errors(traj_k, gt)
        fde = _fde_per_mode(err, mask)
        out[metric_name("minADE", k)] = _ade_per_mode(err, mask).min(axis=1)
        out[metric_name("minFDE", k)] = fde.min(axis=1)
        out[metric_name("MR", k)] = (fde.min(axis=1) > miss_threshold).astype(np.float64)
        out[metric_name("brierFDE", k)] = _brier_from(fde, prob_k)
        for h, n in steps.items():
            err_h, mask_h = err[..., :n], mask[:, :n]
            out[metric_name("minADE", k, h)] = _ade_per_mode(err_h, mask_h).min(axis=1)
            out[metric_name("minFDE", k, h)] = _fde_per_mode(err_h, mask_h).min(axis=1)
    return out
