"""Planners that close the loop; importing this package registers them by name.

- ``forecast``: :class:`ForecastPlanner`, scores candidate ego maneuvers against the
  forecast modes (collision risk, time-to-collision proxy, progress, comfort, speed limit);
- ``reference``: :class:`ReferencePlanner`, highway-env's privileged IDM/MOBIL driving the
  ego (the progress normaliser of the closed-loop metrics).

:class:`LatencyBuffer` delays forecasts by the stack's latency; :class:`RouteProvider`
builds ``obs["route"]``, the lanes ahead that planners ride.
"""

from ...planner import ActionSpec, Planner, available_planners, make_planner, register_planner
from .forecast_planner import ForecastPlanner, Plan, PlannerConfig, lateral_residual, steering_to_path
from .latency import LatencyBuffer, age_forecast, latency_steps, parse_latency
from .reference import ReferencePlanner
from .route import RouteProvider, route_observation, straight_route

__all__ = [
    "ActionSpec", "ForecastPlanner", "LatencyBuffer", "Plan", "Planner", "PlannerConfig", "ReferencePlanner",
    "RouteProvider", "age_forecast", "available_planners", "lateral_residual", "latency_steps", "make_planner",
    "parse_latency", "register_planner", "route_observation", "steering_to_path", "straight_route",
]
