"""The privileged reference: nuPlan's IDM planner along the route, on the true present.

:class:`ReferencePlanner` (``"reference"``) is a trajectory planner: every step it follows
the centerline of the ego's lane on its navigation route (``obs["route"]``) with an IDM
speed profile up to the lane's speed limit (and the lower limits of the lanes ahead), behind
the vehicles that block the lane now or will enter it before the ego passes (waiting before a
junction rather than inside it), read from the true current state of every observed
vehicle continued at constant velocity for 10 s (privileged: no perception, no forecaster), and
behind work-zone closures on the lane (``obs["route"]["closures"]``). It
keeps its lane, as nuPlan's IDM planner does. Its rollout of each scenario and seed gives
the progress that the closed-loop ``progress`` metric is normalised by (nuPlan normalises
by the logged expert).

:class:`AutopilotPlanner` (``"autopilot"``) is the former reference: highway-env's own
IDM/MOBIL driving the ego (``BevEnv(ego="autopilot")``), through highway-env's controller.
"""

from __future__ import annotations

import numpy as np

from ...planner import Planner, register_planner
from ...types import Forecast
from .trajectory import (JUNCTION_HORIZON_STEPS, IDMParams, constant_velocity_futures, idm_trajectory, route_path,
                         speed_limit, with_standing)


@register_planner("reference")
class ReferencePlanner(Planner):
    name = "reference"
    action_mode = "trajectory"
    uses_forecasts = False

    def __init__(self, params: IDMParams = IDMParams()):
        self.params = params

    def act(self, observation: dict, forecast: Forecast | None) -> np.ndarray:
        """The ego-frame IDM trajectory (40 rows of x, y, heading, speed); ``forecast`` is unused."""
        futures = with_standing(constant_velocity_futures(observation, JUNCTION_HORIZON_STEPS),
                                observation["route"].get("closures"))
        return idm_trajectory(observation, route_path(observation), futures, speed_limit(observation), self.params)


@register_planner("autopilot")
class AutopilotPlanner(Planner):
    name = "autopilot"
    autopilot = True
    uses_forecasts = False

    def act(self, observation: dict, forecast: Forecast | None):
        """Ignored by an ``ego="autopilot"`` env; returns the idle action for the action space."""
        return self.spec.idle() if self.spec is not None else 1
