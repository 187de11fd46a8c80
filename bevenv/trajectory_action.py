"""``BevEnv(action="trajectory")``: the ego executes planned trajectories through the tracker.

Each step the env hands the action, an ego-frame trajectory (:mod:`bevenv.control`), to
:class:`TrajectoryDriver`: the LQR tracker turns it into an acceleration and a steering
angle within nuPlan's limits, and highway-env's bicycle integrates them. highway-env's own
controllers never touch the ego: after reset the ego is replaced by a
:class:`TrackedVehicle` in the same state, which executes only the tracker's command and
keeps the route bookkeeping (its lane along the navigation route) that route-reading
planners rely on.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from .control import MIN_TRAJECTORY_STEPS, BicycleState, ControlLimits, LQRTracker, check_trajectory, trajectory_to_world


def trajectory_space() -> spaces.Box:
    """40 rows of ego-frame (x, y, heading, speed); longer trajectories are accepted too."""
    return spaces.Box(-1e4, 1e4, (MIN_TRAJECTORY_STEPS, 4), np.float32)


def next_route_lane(network, key: tuple, route: list | None) -> tuple | None:
    """The lane after ``key`` along ``route`` (the route's next road; the same lane id where
    both roads have as many lanes, else the lane starting nearest this one's end); without
    a route road there, the one straight continuation, if the node has only one."""
    a, b, i = key
    nexts = network.graph.get(b, {})
    road = next((r for r in (route or []) if r[0] == b and r[1] in nexts), None)
    if road is None:
        if len(nexts) != 1:
            return None
        road = (b, next(iter(nexts)), None)
    lanes = nexts[road[1]]
    if road[2] is not None and 0 <= road[2] < len(lanes):
        return (b, road[1], road[2])
    if len(lanes) == len(network.graph[a][b]) and i < len(lanes):
        return (b, road[1], i)
    end = network.get_lane(key).position(network.get_lane(key).length, 0.0)
    return (b, road[1], int(np.argmin([np.linalg.norm(lane.position(0.0, 0.0) - end) for lane in lanes])))


class TrackedVehicle(ControlledVehicle):
    """The ego under bevenv's tracker: runs the stored command, follows its route's lanes."""

    def act(self, action: dict | str | None = None) -> None:
        if isinstance(action, dict):
            Vehicle.act(self, action)
        # The lane the ego drives in is the planner's choice: adopt it within the same road.
        if tuple(self.lane_index[:2]) == tuple(self.target_lane_index[:2]):
            self.target_lane_index = self.lane_index
        self.follow_road()

    def follow_road(self) -> None:
        """Move the target on along the route once the ego has reached the next lane.

        ControlledVehicle switches as soon as the lane is about to end; where the next lane
        starts beside the ego instead of ahead of it (highway-env's roundabout entries and
        exits), that would hand route planners the next lane continued backwards through
        the gap, so the switch waits until the ego is level with the next lane's start.
        The route keeps the current road first, as highway-env's own vehicles keep it.
        """
        road = tuple(self.target_lane_index[:2])
        if self.route and any(tuple(r[:2]) == road for r in self.route):
            while tuple(self.route[0][:2]) != road:  # roads already driven
                self.route.pop(0)
        network = self.road.network
        if not network.get_lane(self.target_lane_index).after_end(self.position):
            return
        nxt = next_route_lane(network, self.target_lane_index, self.route)
        if nxt is not None and network.get_lane(nxt).local_coordinates(self.position)[0] >= 0.0:
            self.target_lane_index = nxt


class TrajectoryDriver:
    """Drives one episode's ego: ``execute(trajectory)`` sets the command for the next step."""

    def __init__(self, vehicle: TrackedVehicle, limits: ControlLimits = ControlLimits()):
        self.vehicle = vehicle
        self.tracker = LQRTracker(float(vehicle.LENGTH), limits)

    def state(self) -> BicycleState:
        v = self.vehicle
        return BicycleState(float(v.position[0]), float(v.position[1]), float(v.heading), float(v.speed),
                            float(v.action["steering"]), float(v.action["acceleration"]))

    def execute(self, trajectory: np.ndarray) -> tuple[float, float]:
        """Track the ego-frame trajectory for one step; returns (acceleration, steering)."""
        v = self.vehicle
        world = trajectory_to_world(trajectory, np.array([v.position[0], v.position[1], v.heading]))
        accel, steering = self.tracker.control(self.state(), world)
        v.act({"acceleration": accel, "steering": steering})
        return accel, steering


def hand_ego_to_tracker(sim, limits: ControlLimits = ControlLimits()) -> TrajectoryDriver:
    """Replace highway-env's ego by a :class:`TrackedVehicle` in the same state and route."""
    ego = sim.vehicle
    tracked = TrackedVehicle(
        ego.road, np.array(ego.position, np.float64), heading=ego.heading, speed=ego.speed,
        target_lane_index=getattr(ego, "target_lane_index", ego.lane_index),
        target_speed=getattr(ego, "target_speed", ego.speed), route=getattr(ego, "route", None),
    )
    tracked.LENGTH, tracked.WIDTH = ego.LENGTH, ego.WIDTH
    sim.road.vehicles[sim.road.vehicles.index(ego)] = tracked
    sim.controlled_vehicles = [tracked]
    sim.action_type.controlled_vehicle = tracked
    return TrajectoryDriver(tracked, limits)


def check_trajectory_action(action, space: spaces.Space) -> np.ndarray:
    """The action as an (N, 4) array, or a ValueError naming the action space."""
    return check_trajectory(action, f"{space} (at least {MIN_TRAJECTORY_STEPS} rows; longer ones are accepted)")
