"""Progress along the route, relative to a reference driver, after nuPlan's
``ego_progress_along_expert_route`` and ``ego_is_making_progress``.

nuPlan divides the ego's progress along the expert's route by the expert's own progress.
bevenv has no logged expert: the reference is highway-env's IDM/MOBIL driver taking the
ego's place in the same scenario and seed (``ReferencePlanner``). Progress is the distance
driven along the lanes in their driving direction (the runner sums per-step arc-length
increments on the lane the ego is on). The ratio is clipped to [0, 1], with the
denominator at least 2 m (nuPlan's ``score_progress_threshold``), so a reference that
barely moves does not blow the ratio up. The ego makes progress when the ratio is at
least 0.2 (nuPlan's ``min_progress_threshold``), a multiplier of the score.
"""

from __future__ import annotations

import numpy as np

SCORE_PROGRESS_THRESHOLD_M = 2.0  # nuPlan ego_progress_along_expert_route.score_progress_threshold
MIN_PROGRESS_RATIO = 0.2  # nuPlan ego_is_making_progress.min_progress_threshold


def total_progress(increments: np.ndarray) -> float:
    """Metres driven along the lanes over the episode (the per-step increments summed)."""
    return float(np.sum(np.asarray(increments, np.float64)))


def progress_ratio(ego_progress_m: float, reference_progress_m: float,
                   threshold_m: float = SCORE_PROGRESS_THRESHOLD_M) -> float:
    """min(1, max(0, ego / max(reference, threshold)))."""
    return float(min(1.0, max(0.0, ego_progress_m / max(reference_progress_m, threshold_m))))


def making_progress(ratio: float, min_ratio: float = MIN_PROGRESS_RATIO) -> float:
    """1.0 if the progress ratio is at least ``min_ratio``, else 0.0."""
    return float(ratio >= min_ratio)
