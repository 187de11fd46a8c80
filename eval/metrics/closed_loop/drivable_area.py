"""Drivable-area compliance, after nuPlan's ``drivable_area_compliance``.

The ego complies when no corner of its box is ever more than 0.3 m (nuPlan's
``max_violation_threshold``) outside the drivable area. The runner precomputes each corner's
distance from the drivable area (0 on the road) from the episode's road raster; this
module only thresholds it. Binary, a multiplier of the score.
"""

from __future__ import annotations

import numpy as np

MAX_VIOLATION_M = 0.3  # nuPlan drivable_area_compliance.max_violation_threshold


def max_off_road_distance(corner_off_road: np.ndarray) -> float:
    """The largest distance (m) any corner was off the drivable area; 0 for an empty episode."""
    d = np.asarray(corner_off_road, np.float64)
    return float(d.max()) if d.size else 0.0


def off_road_steps(corner_off_road: np.ndarray, threshold: float = MAX_VIOLATION_M) -> np.ndarray:
    """(T,) bool: some corner is more than ``threshold`` m off the drivable area."""
    return (np.asarray(corner_off_road, np.float64) > threshold).any(axis=-1)


def drivable_area_compliance(corner_off_road: np.ndarray, threshold: float = MAX_VIOLATION_M) -> float:
    """1.0 if no corner is ever more than ``threshold`` m off the drivable area, else 0.0."""
    return float(max_off_road_distance(corner_off_road) <= threshold)
