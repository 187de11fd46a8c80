"""The nuPlan closed-loop score: multipliers times a weighted mean.

``score = no_at_fault_collisions * drivable_area_compliance * driving_direction_compliance
* making_progress * (5 progress + 5 ttc_within_bound + 4 speed_limit_compliance
+ 2 comfortable) / 16`` (nuPlan's CLS weights). Every input is a per-episode score in [0, 1].
"""

from __future__ import annotations

from typing import Mapping

MULTIPLIERS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance", "making_progress")
WEIGHTS = {"progress": 5.0, "ttc_within_bound": 5.0, "speed_limit_compliance": 4.0, "comfortable": 2.0}


def nuplan_score(scores: Mapping[str, float]) -> float:
    """Aggregate per-episode metric scores; ``scores`` must hold every multiplier and weighted key."""
    missing = [k for k in (*MULTIPLIERS, *WEIGHTS) if k not in scores]
    if missing:
        raise ValueError(f"nuplan_score needs {missing}; got {sorted(scores)}")
    product = 1.0
    for k in MULTIPLIERS:
        product *= float(scores[k])
    weighted = sum(w * float(scores[k]) for k, w in WEIGHTS.items()) / sum(WEIGHTS.values())
    return product * weighted
