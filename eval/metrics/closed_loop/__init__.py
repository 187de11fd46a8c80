"""Closed-loop driving metrics per episode, after nuPlan's closed-loop score (CLS).

Waymax-style: one concept per module, each a pure function of arrays; ``EpisodeTrace``
(``trace``) holds the arrays an episode leaves behind. ``closed_loop_metrics(trace,
reference_progress_m)`` computes the whole set; ``make_metric(name)`` returns one of them as
``f(trace, reference_progress_m) -> float``; ``METRICS`` lists their names.

| name | module | nuPlan | role |
|---|---|---|---|
| ``no_at_fault_collisions`` | collision | no_ego_at_fault_collisions | multiplier |
| ``drivable_area_compliance`` | drivable_area | drivable_area_compliance | multiplier |
| ``driving_direction_compliance`` | driving_direction | driving_direction_compliance | multiplier |
| ``making_progress`` | progress | ego_is_making_progress | multiplier |
| ``progress`` | progress | ego_progress_along_expert_route | weight 5 |
| ``ttc_within_bound`` | ttc | time_to_collision_within_bound | weight 5 |
| ``speed_limit_compliance`` | speed_limit | speed_limit_compliance | weight 4 |
| ``comfortable`` | comfort | ego_is_comfortable | weight 2 |
| ``score`` | score | the CLS aggregate | |

Besides these, ``closed_loop_metrics`` reports raw statistics: ``collision`` (any
collision, at fault or not), ``at_fault_collision``, ``progress_m``, ``min_ttc_s``
(capped at the 3 s horizon) and ``max_off_road_m``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .boxes import bearing_angle, box_axes, box_corners, boxes_overlap
from .collision import (
    Collision,
    CollisionType,
    at_fault_steps,
    flagged_contacts,
    collision_type,
    find_collisions,
    is_at_fault,
    no_at_fault_collisions_score,
    overlaps,
)
from .comfort import comfort_signals, comfort_violations, is_comfortable
from .drivable_area import MAX_VIOLATION_M, drivable_area_compliance, max_off_road_distance, off_road_steps
from .driving_direction import driving_direction_compliance, progress_along_lanes, windowed_progress
from .progress import making_progress, progress_ratio, total_progress
from .score import MULTIPLIERS, WEIGHTS, nuplan_score
from .speed_limit import overspeed, speed_limit_compliance
from .trace import EpisodeTrace
from .ttc import TIME_HORIZON_S, projection_times, relevant_tracks, time_to_collision, ttc_within_bound

METRICS: tuple[str, ...] = ("score", *MULTIPLIERS, *WEIGHTS)
STATISTICS: tuple[str, ...] = ("collision", "at_fault_collision", "progress_m", "min_ttc_s", "max_off_road_m")

MetricFn = Callable[[EpisodeTrace, float], float]


def episode_collisions(trace: EpisodeTrace) -> list[Collision]:
    """Every collision of the episode (geometric and simulator-flagged), classified."""
    return _collisions(trace)


def _collisions(trace: EpisodeTrace) -> list[Collision]:
    return find_collisions(
        trace.ego_xy, trace.ego_heading, trace.ego_speed, trace.ego_size, trace.others_xy, trace.others_heading,
        trace.others_speed, trace.others_size, trace.others_present, trace.ego_multi_lane,
        off_road_steps(trace.corner_off_road), trace.others_kind, trace.ego_crashed, trace.others_crashed, trace.dt,
    )


def _ttc(trace: EpisodeTrace, collisions: list[Collision]) -> np.ndarray:
    t, n = trace.others_present.shape
    excluded = np.zeros((t, n), bool)
    for c in collisions:
        excluded[c.step:, c.track] = True
    scope = trace.ego_multi_lane | trace.ego_in_junction | off_road_steps(trace.corner_off_road)
    at_fault = at_fault_steps(collisions, t)
    # The at-fault collision's own step keeps TTC 0, so the collided vehicle is excluded after it.
    return time_to_collision(trace.ego_xy, trace.ego_heading, trace.ego_speed, trace.ego_size, trace.others_xy,
                             trace.others_heading, trace.others_speed, trace.others_size, trace.others_present,
                             scope, excluded, at_fault)


def closed_loop_metrics(trace: EpisodeTrace, reference_progress_m: float | None) -> dict[str, float]:
    """Every metric and statistic of one episode. Without a reference, progress is NaN and
    so are ``making_progress`` and ``score``."""
    collisions = _collisions(trace)
    ttc = _ttc(trace, collisions)
    progress_m = total_progress(trace.progress)
    ratio = progress_ratio(progress_m, reference_progress_m) if reference_progress_m is not None else float("nan")
    out = {
        "no_at_fault_collisions": no_at_fault_collisions_score(collisions),
        "drivable_area_compliance": drivable_area_compliance(trace.corner_off_road),
        "driving_direction_compliance": driving_direction_compliance(trace.lane_id, trace.lane_s, trace.dt),
        "making_progress": making_progress(ratio) if np.isfinite(ratio) else float("nan"),
        "progress": ratio,
        "ttc_within_bound": ttc_within_bound(ttc),
        "speed_limit_compliance": speed_limit_compliance(trace.ego_speed, trace.speed_limit, trace.dt),
        "comfortable": is_comfortable(trace.ego_heading, trace.ego_speed, trace.dt),
    }
    out["score"] = nuplan_score(out) if np.isfinite(ratio) else float("nan")
    out.update(
        collision=float(len(collisions) > 0),
        at_fault_collision=float(any(c.at_fault for c in collisions)),
        progress_m=progress_m,
        min_ttc_s=float(min(ttc.min(), TIME_HORIZON_S)) if ttc.size else TIME_HORIZON_S,
        max_off_road_m=max_off_road_distance(trace.corner_off_road),
    )
    return {k: out[k] for k in (*METRICS, *STATISTICS)}


def make_metric(name: str) -> MetricFn:
    """The metric or statistic called ``name`` as ``f(trace, reference_progress_m) -> float``."""
    if name not in (*METRICS, *STATISTICS):
        raise ValueError(f"unknown closed-loop metric {name!r}; accepted: {', '.join((*METRICS, *STATISTICS))}")

    def metric(trace: EpisodeTrace, reference_progress_m: float | None = None) -> float:
        return closed_loop_metrics(trace, reference_progress_m)[name]

    metric.__name__ = name
    return metric


__all__ = [
    "METRICS", "STATISTICS", "MAX_VIOLATION_M", "MULTIPLIERS", "WEIGHTS", "TIME_HORIZON_S",
    "Collision", "CollisionType", "EpisodeTrace", "MetricFn",
    "at_fault_steps", "bearing_angle", "box_axes", "box_corners", "boxes_overlap", "closed_loop_metrics",
    "collision_type", "comfort_signals", "flagged_contacts", "comfort_violations", "drivable_area_compliance",
    "driving_direction_compliance", "episode_collisions", "find_collisions", "is_at_fault", "is_comfortable", "make_metric", "making_progress",
    "max_off_road_distance", "no_at_fault_collisions_score", "nuplan_score", "off_road_steps", "overlaps",
    "overspeed", "progress_along_lanes", "progress_ratio", "projection_times", "relevant_tracks",
    "speed_limit_compliance", "time_to_collision", "total_progress", "ttc_within_bound", "windowed_progress",
]
