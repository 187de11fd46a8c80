"""Speed-limit compliance, after nuPlan's ``speed_limit_compliance``.

Per step the over-speed is ``max(0, speed - limit)`` on the ego's lane (steps with an
unknown limit count as 0, as nuPlan does off the map). The score is
``max(0, 1 - sum(over-speed) * dt / (2.23 m/s * duration))``: driving 2.23 m/s (5 mph,
nuPlan's ``max_overspeed_value_threshold``) too fast for the whole episode scores 0.
Weight 4 in the score.
"""

from __future__ import annotations

import numpy as np

MAX_OVERSPEED_MPS = 2.23  # nuPlan speed_limit_compliance.max_overspeed_value_threshold


def overspeed(speed: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """(T,) m/s above the limit (0 where below it or unknown)."""
    excess = np.asarray(speed, np.float64) - np.asarray(limit, np.float64)
    return np.where(np.isfinite(excess), np.maximum(excess, 0.0), 0.0)


def speed_limit_compliance(speed: np.ndarray, limit: np.ndarray, dt: float = 0.1,
                           max_overspeed: float = MAX_OVERSPEED_MPS) -> float:
    """nuPlan's score in [0, 1]; 1.0 for an episode shorter than two steps."""
    over = overspeed(speed, limit)
    duration = (len(over) - 1) * dt
    if duration <= 0:
        return 1.0
    loss = over.sum() * dt / (max(max_overspeed, 1e-3) * duration)
    return float(max(0.0, 1.0 - loss))
