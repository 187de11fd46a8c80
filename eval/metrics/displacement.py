"""Displacement metrics: minADE_K, minFDE_K and their short-horizon variants.

Shapes follow ``bevenv.types.Forecast``: trajectories (N, K, T, 2), probabilities (N, K),
ground truth (N, T, 2), optional validity mask (N, T) bool. Every metric returns one value
per agent, shape (N,), so callers can average over agents and episodes themselves.

Validity mask. ADE averages only over valid steps. FDE is taken at each agent's *last valid
step* (the final step when the whole future is valid), which keeps FDE defined for tracks
that leave the scene early and makes a horizon variant equal the metric on the truncated
arrays. Callers that want "final step must be valid" filter agents on ``valid[:, -1]``.
An agent with no valid step at all cannot be scored and raises ValueError. Ground truth at
invalid steps is ignored and may hold anything, NaN included.

minADE and minFDE are each minimised over the K modes on their own (as in nuScenes, Waymo
and Argoverse 2), so the ADE-best and FDE-best modes may differ.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

STEP_SECONDS = 0.1  # 10 Hz, as bevenv.types.STEP_SECONDS
DEFAULT_K = 6  # as bevenv.types.NUM_MODES

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def validate_inputs(
    trajectories: NDArray,
    probabilities: NDArray | None,
    truth: NDArray,
    valid: NDArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """Check shapes and values once, so every metric can trust its inputs.

    Returns float64 arrays and a (N, T) bool mask (all True when ``valid`` is None);
    ``probabilities=None`` means uniform. Raises ValueError saying what was wrong and what
    is accepted.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    gt = np.asarray(truth, dtype=np.float64)
    if traj.ndim != 4 or traj.shape[-1] != 2 or traj.shape[1] < 1 or traj.shape[2] < 1:
        raise ValueError(
            f"trajectories must have shape (N, K, T, 2) with K, T >= 1; got {traj.shape}"
        )
    n, k, t, _ = traj.shape
    if probabilities is None:
        probabilities = np.full((n, k), 1.0 / k)
    prob = np.asarray(probabilities, dtype=np.float64)
    if prob.shape != (n, k):
        raise ValueError(
            f"probabilities must have shape (N, K) = {(n, k)} to match trajectories "
            f"{traj.shape}; got {prob.shape}"
        )
    if gt.shape != (n, t, 2):
        raise ValueError(
            f"truth must have shape (N, T, 2) = {(n, t, 2)} to match trajectories "
            f"{traj.shape}; got {gt.shape}"
        )
    if valid is None:
        mask = np.ones((n, t), dtype=bool)
    else:
        mask = np.asarray(valid)
        if mask.dtype != np.bool_:
            raise ValueError(f"valid must be a bool array of shape (N, T); got dtype {mask.dtype}")
        if mask.shape != (n, t):
            raise ValueError(
                f"valid must have shape (N, T) = {(n, t)} to match truth; got {mask.shape}"
            )
    if not np.isfinite(traj).all():
        raise ValueError("trajectories must be finite; found NaN or inf")
    if not np.isfinite(prob).all():
        raise ValueError("probabilities must be finite; found NaN or inf")
    if not np.isfinite(gt[mask]).all():
        raise ValueError("truth must be finite at valid steps; found NaN or inf")
    if (prob < 0).any() or not np.allclose(prob.sum(axis=1), 1.0, atol=1e-3):
        raise ValueError("probabilities must be non-negative and each row must sum to 1")
    return traj, prob, gt, mask


def top_k(
    trajectories: NDArray, probabilities: NDArray, k: int
) -> tuple[FloatArray, FloatArray]:
    """Keep each agent's k most probable modes, most probable first.

    K=1 is then the argmax mode. Ties keep the given mode order. Probabilities are returned
    as given, not renormalised, so brier-minFDE still sees the model's own confidence.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    prob = np.asarray(probabilities, dtype=np.float64)
    if prob.ndim != 2 or traj.ndim != 4 or traj.shape[:2] != prob.shape:
        raise ValueError(
            f"top_k needs trajectories (N, K, T, 2) and probabilities (N, K) with matching "
            f"N, K; got {traj.shape} and {prob.shape}"
        )
    available = prob.shape[1]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= available:
        raise ValueError(f"k must be an integer in [1, {available}] (the modes given); got {k!r}")
    order = np.argsort(-prob, axis=1, kind="stable")[:, :k]
    return (
        np.take_along_axis(traj, order[:, :, None, None], axis=1),
        np.take_along_axis(prob, order, axis=1),
    )


def horizon_steps(horizon_s: float, num_steps: int, step_seconds: float = STEP_SECONDS) -> int:
    """Number of leading steps covering ``horizon_s`` seconds (1 s -> 10 steps at 10 Hz)."""
    steps = int(round(horizon_s / step_seconds))
    if not np.isclose(steps * step_seconds, horizon_s) or not 1 <= steps <= num_steps:
        raise ValueError(
            f"horizon {horizon_s!r} s must be a whole number of {step_seconds} s steps between "
            f"{step_seconds} and {num_steps * step_seconds:g} s (T = {num_steps} steps)"
        )
    return steps


def _errors(traj: FloatArray, truth: FloatArray) -> FloatArray:
    """(N, K, T) L2 distance between each mode and the truth."""
    return np.linalg.norm(traj - truth[:, None], axis=-1)


def _ade_per_mode(err: FloatArray, valid: BoolArray) -> FloatArray:
    """(N, K) mean error over valid steps; NaN for agents with no valid step."""
    count = valid.sum(axis=1)[:, None]
    total = np.where(valid[:, None], err, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def _fde_per_mode(err: FloatArray, valid: BoolArray) -> FloatArray:
    """(N, K) error at each agent's last valid step; NaN for agents with no valid step."""
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    fde = np.take_along_axis(err, last[:, None, None], axis=-1)[..., 0]
    return np.where(valid.any(axis=1)[:, None], fde, np.nan)


def _require_scorable(valid: BoolArray) -> None:
    empty = np.flatnonzero(~valid.any(axis=1))
    if empty.size:
        raise ValueError(
            f"agents {empty.tolist()} have no valid ground-truth step; every scored agent "
            f"needs at least one (filter them out first)"
        )


def _prepared(trajectories, probabilities, truth, valid, k):
    """Validate, keep the top-k modes and return (errors (N, k, T), probs (N, k), valid)."""
    traj, prob, gt, mask = validate_inputs(trajectories, probabilities, truth, valid)
    _require_scorable(mask)
    traj, prob = top_k(traj, prob, k)
    return _errors(traj, gt), prob, mask


def ade_per_mode(
    trajectories: NDArray, truth: NDArray, valid: NDArray | None = None
) -> FloatArray:
    """(N, K) ADE of every mode, for comparisons against the minimum."""
    traj, _, gt, mask = validate_inputs(trajectories, None, truth, valid)
    _require_scorable(mask)
    return _ade_per_mode(_errors(traj, gt), mask)


def fde_per_mode(
    trajectories: NDArray, truth: NDArray, valid: NDArray | None = None
) -> FloatArray:
    """(N, K) FDE of every mode (at the last valid step), for comparisons."""
    traj, _, gt, mask = validate_inputs(trajectories, None, truth, valid)
    _require_scorable(mask)
    return _fde_per_mode(_errors(traj, gt), mask)


def min_ade(
    trajectories: NDArray,
    probabilities: NDArray,
    truth: NDArray,
    valid: NDArray | None = None,
    *,
    k: int = DEFAULT_K,
) -> FloatArray:
    """(N,) minADE_k: the smallest mean displacement among the k most probable modes."""
    err, _, mask = _prepared(trajectories, probabilities, truth, valid, k)
    return _ade_per_mode(err, mask).min(axis=1)


def min_fde(
    trajectories: NDArray,
    probabilities: NDArray,
    truth: NDArray,
    valid: NDArray | None = None,
    *,
    k: int = DEFAULT_K,
) -> FloatArray:
    """(N,) minFDE_k: the smallest final displacement among the k most probable modes."""
    err, _, mask = _prepared(trajectories, probabilities, truth, valid, k)
    return _fde_per_mode(err, mask).min(axis=1)


def _truncate(trajectories, probabilities, truth, valid, horizon_s, step_seconds):
    """Validate, then keep the first ``horizon_s`` seconds of forecast, truth and mask."""
    traj, prob, gt, mask = validate_inputs(trajectories, probabilities, truth, valid)
    steps = horizon_steps(horizon_s, traj.shape[2], step_seconds)
    return traj[:, :, :steps], prob, gt[:, :steps], mask[:, :steps]


def min_ade_at(
    trajectories: NDArray,
    probabilities: NDArray,
    truth: NDArray,
    horizon_s: float,
    valid: NDArray | None = None,
    *,
    k: int = DEFAULT_K,
    step_seconds: float = STEP_SECONDS,
) -> FloatArray:
    """(N,) minADE_k over the first ``horizon_s`` seconds (short-term accuracy)."""
    traj, prob, gt, mask = _truncate(
        trajectories, probabilities, truth, valid, horizon_s, step_seconds
    )
    return min_ade(traj, prob, gt, mask, k=k)


def min_fde_at(
    trajectories: NDArray,
    probabilities: NDArray,
    truth: NDArray,
    horizon_s: float,
    valid: NDArray | None = None,
    *,
    k: int = DEFAULT_K,
    step_seconds: float = STEP_SECONDS,
) -> FloatArray:
    """(N,) minFDE_k at ``horizon_s`` seconds (last valid step within that prefix)."""
    traj, prob, gt, mask = _truncate(
        trajectories, probabilities, truth, valid, horizon_s, step_seconds
    )
    return min_fde(traj, prob, gt, mask, k=k)
