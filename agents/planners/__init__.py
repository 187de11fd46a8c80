"""Planners that close the loop; importing this package registers them by name.

- ``forecast``: :class:`ForecastPlanner`, scores candidate ego maneuvers against the
  forecast modes (collision risk, time-to-collision proxy, progress, comfort, speed limit);
- ``reference``: :class:`ReferencePlanner`, the privileged IDM trajectory planner along the
  route on the true present (the progress normaliser of the closed-loop metrics);
- ``pdm``: :class:`PDMPlanner`, PDM-Closed after Dauner et al. (2023): IDM proposals at
  lateral offsets and speed factors, simulated through the tracker, scored on the forecasts
  with the nuPlan metrics;
- ``autopilot``: :class:`AutopilotPlanner`, highway-env's IDM/MOBIL driving the ego.

:class:`LatencyBuffer` delays forecasts by the stack's latency; :class:`RouteProvider`
builds ``obs["route"]``, the lanes ahead that planners ride.
"""

from ...planner import ActionSpec, Planner, available_planners, make_planner, register_planner
from .forecast_planner import ForecastPlanner, Plan, PlannerConfig, lateral_residual, steering_to_path
from .latency import LatencyBuffer, age_forecast, latency_steps, parse_latency
from .pdm import PDMConfig, PDMPlanner
from .reference import AutopilotPlanner, ReferencePlanner
from .route import RouteProvider, route_observation, straight_route

__all__ = [
    "ActionSpec", "AutopilotPlanner", "ForecastPlanner", "PDMConfig", "PDMPlanner", "LatencyBuffer", "Plan", "Planner", "PlannerConfig", "ReferencePlanner",
    "RouteProvider", "age_forecast", "available_planners", "lateral_residual", "latency_steps", "make_planner",
    "parse_latency", "register_planner", "route_observation", "steering_to_path", "straight_route",
]
