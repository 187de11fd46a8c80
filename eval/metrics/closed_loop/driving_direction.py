"""Driving-direction compliance, after nuPlan's ``driving_direction_compliance``.

Per step, the ego's progress along the baseline (centerline) of the lane it is assigned to
is the change of its arc length on that lane since the previous step, and 0 on the step it
enters a new lane or when it has none (nuPlan resets there too). Progress is summed over
the last second (nuPlan's ``time_horizon`` = 1 s: the current step and the 10 before it,
as nuPlan's slice ``[ind - n_horizon, ind]`` does). With ``m`` the largest backwards
movement over any such window: score 1 if ``m`` < 2 m, 0.5 if ``m`` < 6 m, else 0
(nuPlan's compliance and violation thresholds). A multiplier of the score.
"""

from __future__ import annotations

import numpy as np

COMPLIANCE_THRESHOLD_M = 2.0  # nuPlan driving_direction_compliance_threshold
VIOLATION_THRESHOLD_M = 6.0  # nuPlan driving_direction_violation_threshold
TIME_HORIZON_S = 1.0  # nuPlan time_horizon


def progress_along_lanes(lane_id: np.ndarray, lane_s: np.ndarray) -> np.ndarray:
    """(T,) per-step arc-length change on an unchanged lane; 0 where the lane changed or is -1."""
    lane_id, lane_s = np.asarray(lane_id), np.asarray(lane_s, np.float64)
    out = np.zeros(len(lane_id))
    if len(lane_id) > 1:
        same = (lane_id[1:] == lane_id[:-1]) & (lane_id[1:] >= 0)
        out[1:] = np.where(same, np.diff(lane_s), 0.0)
    return out


def windowed_progress(lane_id: np.ndarray, lane_s: np.ndarray, dt: float = 0.1,
                      horizon_s: float = TIME_HORIZON_S) -> np.ndarray:
    """(T,) progress summed over each step and the ``horizon_s / dt`` steps before it."""
    step = progress_along_lanes(lane_id, lane_s)
    n = int(round(horizon_s / dt))
    csum = np.r_[0.0, np.cumsum(step)]
    idx = np.arange(len(step))
    return csum[idx + 1] - csum[np.maximum(0, idx - n)]


def driving_direction_compliance(lane_id: np.ndarray, lane_s: np.ndarray, dt: float = 0.1,
                                 horizon_s: float = TIME_HORIZON_S) -> float:
    """1.0, 0.5 or 0.0 by the largest backwards movement along the lanes within one second."""
    if len(lane_id) == 0:
        return 1.0
    backwards = max(0.0, -float(windowed_progress(lane_id, lane_s, dt, horizon_s).min()))
    if backwards < COMPLIANCE_THRESHOLD_M:
        return 1.0
    return 0.5 if backwards < VIOLATION_THRESHOLD_M else 0.0
