"""Time to collision within bound, after nuPlan's ``time_to_collision_within_bound``.

At every step the ego and the relevant other vehicles are projected forward at constant
velocity (their current speed along their current heading) in 0.1 s steps up to 3 s
(nuPlan's ``np.arange(0.1, 3.0, 0.1)``: 0.1 ... 2.9 s); the step's TTC is the first
projected time at which the ego's box intersects one of them, and infinity if none does.
As in nuPlan:

- relevant are the vehicles ahead (within 30 degrees of the ego's heading), plus, while the
  ego straddles lanes, is off the drivable area or is inside a junction, every vehicle that
  is not behind (more than 150 degrees off its heading);
- a vehicle the ego has collided with is dropped from that step on;
- TTC is 0 at a step where an at-fault collision begins, and not computed (infinite) while
  the ego is stopped (speed <= 0.005 m/s).

The episode passes when the smallest TTC is at least 0.95 s (nuPlan's ``least_min_ttc``).
Binary, weight 5 in the score. Bearings are taken from the ego's box centre (nuPlan: rear
axle).
"""

from __future__ import annotations

import numpy as np

from .boxes import bearing_angle, boxes_overlap

TIME_STEP_S = 0.1  # nuPlan time_step_size
TIME_HORIZON_S = 3.0  # nuPlan time_horizon
LEAST_MIN_TTC_S = 0.95  # nuPlan least_min_ttc
STOPPED_SPEED = 5e-3  # nuPlan's stopped_speed_threshold for TTC
AHEAD_ANGLE = np.deg2rad(30.0)  # nuPlan is_agent_ahead
BEHIND_ANGLE = np.deg2rad(150.0)  # nuPlan is_agent_behind


def projection_times(step_s: float = TIME_STEP_S, horizon_s: float = TIME_HORIZON_S) -> np.ndarray:
    """nuPlan's ``np.arange(step, horizon, step)``, rounded so 3.0 / 0.1 gives 0.1 ... 2.9."""
    n = int(np.ceil(round(horizon_s / step_s, 9))) - 1
    return step_s * np.arange(1, n + 1)


def relevant_tracks(ego_xy, ego_heading, others_xy, others_present, lateral_scope) -> np.ndarray:
    """(T, N) bool: the vehicles nuPlan's TTC considers at each step."""
    angle = bearing_angle(np.asarray(ego_xy, np.float64)[:, None], np.asarray(ego_heading)[:, None], others_xy)
    scope = np.asarray(lateral_scope, bool)[:, None]
    return np.asarray(others_present, bool) & ((angle < AHEAD_ANGLE) | (scope & (angle <= BEHIND_ANGLE)))


def time_to_collision(ego_xy, ego_heading, ego_speed, ego_size, others_xy, others_heading, others_speed, others_size,
                      others_present, lateral_scope=None, excluded=None, at_fault=None,
                      step_s: float = TIME_STEP_S, horizon_s: float = TIME_HORIZON_S) -> np.ndarray:
    """(T,) seconds: the constant-velocity TTC at each step (inf where none within the horizon).

    ``excluded`` (T, N) marks vehicles already collided with; ``at_fault`` (T,) the steps
    where an at-fault collision begins (TTC 0 there).
    """
    ego_xy, others_xy = np.asarray(ego_xy, np.float64), np.asarray(others_xy, np.float64)
    ego_heading, others_heading = np.asarray(ego_heading, np.float64), np.asarray(others_heading, np.float64)
    ego_speed, others_speed = np.asarray(ego_speed, np.float64), np.asarray(others_speed, np.float64)
    t_steps = len(ego_xy)
    lateral_scope = np.zeros(t_steps, bool) if lateral_scope is None else lateral_scope
    relevant = relevant_tracks(ego_xy, ego_heading, others_xy, others_present, lateral_scope)
    if excluded is not None:
        relevant &= ~np.asarray(excluded, bool)
    relevant &= (ego_speed > STOPPED_SPEED)[:, None]
    ttc = np.full(t_steps, np.inf)
    times = projection_times(step_s, horizon_s)
    size = np.asarray(others_size, np.float64).reshape(-1, 2)
    rows, cols = np.nonzero(relevant)
    if len(rows):
        ego_v = ego_speed[rows, None] * np.stack([np.cos(ego_heading[rows]), np.sin(ego_heading[rows])], -1)
        oth_v = others_speed[rows, cols, None] * np.stack([np.cos(others_heading[rows, cols]), np.sin(others_heading[rows, cols])], -1)
        ego_c = ego_xy[rows, None] + times[None, :, None] * ego_v[:, None]  # (P, S, 2)
        oth_c = others_xy[rows, cols, None] + times[None, :, None] * oth_v[:, None]
        hit = boxes_overlap(ego_c, ego_heading[rows, None], ego_size[0], ego_size[1],
                            oth_c, others_heading[rows, cols, None], size[cols, 0, None], size[cols, 1, None])
        first = np.where(hit.any(axis=1), times[np.argmax(hit, axis=1)], np.inf)
        np.minimum.at(ttc, rows, first)
    if at_fault is not None:
        ttc[np.asarray(at_fault, bool)] = 0.0
    return ttc


def ttc_within_bound(ttc: np.ndarray, least_min_ttc: float = LEAST_MIN_TTC_S) -> float:
    """1.0 if the episode's smallest TTC is at least ``least_min_ttc`` seconds, else 0.0."""
    ttc = np.asarray(ttc, np.float64)
    return float(ttc.min() >= least_min_ttc) if ttc.size else 1.0
