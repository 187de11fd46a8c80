"""The two-stage controller, the trajectory action, and the trajectory planners."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from bevenv import polyline
from bevenv.agents.planners import PDMPlanner, ReferencePlanner, RouteProvider, straight_route
from bevenv.agents.planners.drivable import RoadOutline
from bevenv.agents.planners.pdm import forecast_modes, stopping_trajectory
from bevenv.agents.planners.trajectory import IDMParams, Path, idm_profile
from bevenv.control import (
    BicycleState,
    ControlLimits,
    LQRTracker,
    bicycle_step,
    check_trajectory,
    curvature_of_steering,
    steering_of_curvature,
    trajectory_to_ego,
    trajectory_to_world,
)
from bevenv.env import BevEnv
from bevenv.types import MAP_POINTS, Forecast, MapClass

L = 5.0


def _circle_reference(state: BicycleState, radius: float, speed: float, n: int = 40) -> np.ndarray:
    """World rows along the circle through the origin (centre (0, radius)), from the state's angle on."""
    angle = math.atan2(state.x, radius - state.y)
    a = angle + speed * 0.1 * np.arange(1, n + 1) / radius
    return np.stack([radius * np.sin(a), radius - radius * np.cos(a), a, np.full(n, speed)], -1)


def test_bicycle_step_is_highway_envs_vehicle_step():
    road = Road(RoadNetwork.straight_road_network(1), np_random=np.random.default_rng(0))
    v = Vehicle(road, [3.0, 1.0], heading=0.2, speed=12.0)
    state = BicycleState(3.0, 1.0, 0.2, 12.0)
    for accel, steer in [(1.0, 0.1), (-2.0, -0.3), (0.5, 0.0)]:
        v.act({"acceleration": accel, "steering": steer})
        v.step(0.1)
        state = bicycle_step(state, accel, steer, v.LENGTH)
        assert (state.x, state.y, state.heading, state.speed) == pytest.approx((*v.position, v.heading, v.speed), abs=1e-12)


def test_steering_and_curvature_are_inverse():
    for kappa in (-0.1, -0.01, 0.0, 0.02, 0.15):
        assert curvature_of_steering(steering_of_curvature(kappa, L), L) == pytest.approx(kappa)


def test_tracker_holds_a_circle_and_a_line_within_its_limits():
    tracker, limits = LQRTracker(L), ControlLimits()
    radius, speed = 30.0, 10.0
    state, prev = BicycleState(0.0, 0.0, 0.0, speed), None
    errors = []
    for _ in range(300):
        accel, steer = tracker.control(state, _circle_reference(state, radius, speed))
        assert abs(steer) <= limits.max_steering_angle + 1e-12
        assert abs(steer - state.steering) <= limits.max_steering_rate * 0.1 + 1e-12
        assert abs(accel - state.acceleration) <= limits.max_jerk * 0.1 + 1e-12
        state = bicycle_step(state, accel, steer, L)
        errors.append(math.hypot(state.x, state.y - radius) - radius)
    assert abs(errors[-1]) < 0.1 and max(abs(e) for e in errors) < 0.3
    assert state.steering == pytest.approx(steering_of_curvature(1 / radius, L), abs=0.01)
    # 1 m beside a straight line at 10 m/s, then a speed step to 15 m/s.
    state = BicycleState(0.0, 1.0, 0.0, 10.0)
    for k in range(80):
        target = 15.0 if k >= 20 else 10.0
        line = np.stack([state.x + target * 0.1 * np.arange(1, 41), np.zeros(40), np.zeros(40), np.full(40, target)], -1)
        accel, steer = tracker.control(state, line)
        assert abs(accel) <= limits.max_acceleration
        state = bicycle_step(state, accel, steer, L)
    assert abs(state.y) < 0.05 and state.speed == pytest.approx(15.0, abs=0.3)


def test_tracker_stops_without_reversing():
    tracker = LQRTracker(L)
    state = BicycleState(0.0, 0.0, 0.0, 2.0)
    for _ in range(60):
        stop = np.stack([np.full(40, 3.0), np.zeros(40), np.zeros(40), np.zeros(40)], -1)
        accel, steer = tracker.control(state, stop)
        state = bicycle_step(state, accel, steer, L)
        assert state.speed >= 0.0
    assert state.speed < 0.05


def _standing_plan(x: float = 0.3) -> np.ndarray:
    return np.stack([np.full(40, x), np.zeros(40), np.zeros(40), np.zeros(40)], -1)


def test_tracker_comes_to_a_standstill():
    """Below 0.2 m/s with a standing plan it brakes at 1 m/s^2, ramped at the jerk limit
    (0.2 m/s^2 a step): 0.2 -> 0.18 -> 0.14 -> 0.08 -> 0 m/s (the last step brakes -v / dt)."""
    tracker = LQRTracker(L)
    state, speeds = BicycleState(0.0, 0.0, 0.0, 0.2), []
    for _ in range(6):
        accel, steer = tracker.control(state, _standing_plan())
        state = bicycle_step(state, accel, steer, L)
        speeds.append(state.speed)
    assert speeds == pytest.approx([0.18, 0.14, 0.08, 0.0, 0.0, 0.0], abs=1e-12)
    # From 6 m/s the LQR law alone left 0.05 m/s after 4 s (above nuPlan's 0.005 m/s "stopped"
    # for TTC); now the ego stands still by then, within the jerk limit on the way.
    state, accels, speeds = BicycleState(0.0, 0.0, 0.0, 6.0), [0.0], []
    for _ in range(40):
        accel, steer = tracker.control(state, _standing_plan(10.0))
        state = bicycle_step(state, accel, steer, L)
        accels.append(accel)
        speeds.append(state.speed)
    assert abs(state.speed) < 1e-12
    stop = int(np.argmax(np.abs(speeds) < 1e-12))  # the step that reaches standstill
    assert np.abs(np.diff(accels[: stop + 1])).max() <= ControlLimits().max_jerk * 0.1 + 1e-9


def test_trajectory_frames_round_trip_and_checks():
    rng = np.random.default_rng(0)
    traj = np.c_[rng.normal(size=(40, 2)) * 5, rng.uniform(-3, 3, 40), rng.uniform(0, 20, 40)]
    pose = np.array([10.0, -3.0, 0.7])
    back = trajectory_to_ego(trajectory_to_world(traj, pose), pose)
    assert back[:, :2] == pytest.approx(traj[:, :2])
    assert np.abs(np.angle(np.exp(1j * (back[:, 2] - traj[:, 2])))).max() < 1e-9
    # Straight ahead in the ego frame (heading pi/2) is the ego's world heading.
    ahead = trajectory_to_world(np.array([[0.0, 1.0, math.pi / 2, 5.0]]), pose)
    assert ahead[0, :2] == pytest.approx(pose[:2] + [math.cos(0.7), math.sin(0.7)])
    assert ahead[0, 2] == pytest.approx(0.7)
    with pytest.raises(ValueError, match="N >= 40"):
        check_trajectory(np.zeros((39, 4)))
    with pytest.raises(ValueError, match="shape"):
        check_trajectory(np.zeros((40, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        check_trajectory(np.full((40, 4), np.nan))
    with pytest.raises(ValueError, match="not numeric"):
        check_trajectory("fast")


def _straight_plan(speed: float, n: int = 40) -> np.ndarray:
    y = speed * 0.1 * np.arange(1, n + 1)
    return np.stack([np.zeros(n), y, np.full(n, math.pi / 2), np.full(n, speed)], -1)


def test_env_executes_trajectories_and_rejects_malformed_ones():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = BevEnv("Highway", action="trajectory", cameras=["CAM_FRONT"], image_size=(32, 16))
        obs, _ = env.reset(seed=3)
        v0 = env.simulator.vehicle.speed
        target = v0 + 2.0
        for _ in range(40):
            obs, *_ = env.step(_straight_plan(target, 45))
        assert env.simulator.vehicle.speed == pytest.approx(target, abs=0.2)
        assert abs(env.simulator.vehicle.action["steering"]) < 0.02
        with pytest.raises(ValueError, match="action space is Box"):
            env.step(np.zeros((10, 4)))
        with pytest.raises(ValueError, match="action must be one of"):
            BevEnv("Highway", action="trajectories")
    env.close()


def test_trajectory_env_is_deterministic():
    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = BevEnv("Roundabout", action="trajectory", cameras=["CAM_FRONT"], image_size=(32, 16))
            obs, _ = env.reset(seed=5)
            planner, routes = ReferencePlanner(), RouteProvider()
            poses = []
            for _ in range(15):
                obs, *_ = env.step(planner.act({**obs, "route": routes(env)}, None))
                poses.append(obs["ego_pose"].copy())
            env.close()
            return np.array(poses)

    assert np.array_equal(run(), run())


def test_roundabout_route_stays_on_the_lanes_across_the_gaps():
    # highway-env's roundabout entries end, and its exits begin, ~5.6 m from the ring lane
    # they join; the route bridges along the ring instead of cutting the chord.
    from bevenv import frames
    from bevenv.agents.planners.route import _project

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = BevEnv("Roundabout", action="trajectory", cameras=["CAM_FRONT"], image_size=(32, 16))
        env.reset(seed=0)
        provider = RouteProvider()
        path = provider(env)["paths"][1].astype(np.float64)
        ego = env.simulator.vehicle
        world = frames.apply(frames.ego_to_world_matrix(ego.position, ego.heading), path)
        lanes = list(provider._lanes.values())
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() < 1.05
    off_lane = [min(_project(c, a, p)[1] for c, a in lanes) for p in world]
    assert max(off_lane) < 2.2  # within a lane's half width (2 m) of some lane centre everywhere
    env.close()


# ---------------------------------------------------------------------- planners
def _observation(others: list[tuple[float, float, float]], ego_speed: float = 10.0) -> dict:
    """The ego at ``ego_speed`` heading forward (ego frame), others as (x, y, forward speed)."""
    n, t = 1 + len(others), 20
    xy = np.zeros((n, t, 2))
    velocity = np.zeros((n, t, 2))
    velocity[0, :, 1] = ego_speed
    for i, (x, y, v) in enumerate(others, start=1):
        xy[i, :, 0], xy[i, :, 1] = x, y + v * 0.1 * (np.arange(t) - t + 1)
        velocity[i, :, 1] = v
    agents = {"track_ids": np.arange(n), "xy": xy, "heading": np.full((n, t), math.pi / 2), "velocity": velocity,
              "size": np.tile([5.0, 2.0], (n, 1)), "valid": np.ones((n, t), bool)}
    route = {**straight_route(), "speed_limit": 15.0}
    return {"agents": agents, "ego_pose": np.array([0.0, 0.0, 0.0]), "route": route}


def _cv_forecast(obs: dict) -> Forecast:
    n = len(obs["agents"]["track_ids"]) - 1
    t = 0.1 * np.arange(1, 31)
    traj = obs["agents"]["xy"][1:, -1, None] + t[None, :, None] * obs["agents"]["velocity"][1:, -1, None]
    return Forecast(np.arange(1, n + 1), traj[:, None], np.ones((n, 1)))


def test_idm_profile_stops_behind_a_standing_leader():
    params = IDMParams()
    s, v = idm_profile(10.0, 0.0, 5.0, 15.0, np.array([30.0]), np.array([0.0]), np.array([5.0]), params, steps=200)
    assert v[-1] < 0.05 and 30.0 - 5.0 - s[-1] > params.min_gap_m * 0.9
    assert np.all(np.diff(s) >= -1e-9)
    free_s, free_v = idm_profile(10.0, 0.0, 5.0, 15.0, np.zeros(0), np.zeros(0), np.zeros(0), params, steps=200)
    assert free_v[-1] == pytest.approx(15.0, abs=0.3)


def test_curve_speed_cap_slows_for_a_bend():
    theta = np.linspace(0, math.pi / 2, 40)
    bend = np.r_[np.stack([np.zeros(50), np.arange(-50.0, 0.0)], -1), np.stack([20 - 20 * np.cos(theta), 20 * np.sin(theta)], -1)]
    cap = Path.from_points(bend).curve_speed_cap(2.0, 1.5)
    assert cap[-10] == pytest.approx(math.sqrt(2.0 * 20), rel=0.1)  # v^2 / r = 2 m/s^2 on the 20 m arc
    assert cap[0] > cap[-10]  # reached by braking from the straight before it


def test_reference_follows_the_lane_and_brakes_for_a_stopped_car():
    planner = ReferencePlanner()
    free = planner.act(_observation([]), None)
    assert free.shape == (40, 4) and np.abs(free[:, 0]).max() < 1e-6
    assert free[-1, 3] > 10.0  # accelerating towards the 15 m/s limit
    blocked = planner.act(_observation([(0.0, 25.0, 0.0)]), None)
    assert blocked[-1, 3] < 5.0 and blocked[-1, 1] < 25.0 - 5.0
    # A car in the next lane does not block the ego's.
    beside = planner.act(_observation([(4.0, 25.0, 0.0)]), None)
    assert beside[-1, 3] == pytest.approx(free[-1, 3])


def test_pdm_stops_for_a_forecast_car_and_needs_forecasts_to_see_it():
    obs = _observation([(0.0, 30.0, 0.0)])
    planner = PDMPlanner()
    plan = planner.act(obs, _cv_forecast(obs))
    best = max(planner.proposals, key=lambda p: (p.score, p.speed_factor))
    assert len(planner.proposals) == 16 and plan is best.trajectory  # 15 IDM proposals and the stop
    assert planner.last_plan.trajectory.shape == (30, 2) and planner.last_plan.action is plan
    assert best.scores["no_at_fault_collisions"] == 1.0 and best.lateral_offset == 0.0
    assert plan[-1, 3] < 5.0 and plan[-1, 1] < 30.0 - 5.0
    # The simulated proposal (tracker + bicycle, jerk-limited: it stops later than the plan)
    # still stops short of the car's rear bumper.
    assert best.simulated[-1, 3] < 5.0 and best.simulated[-1, 1] + 2.5 < 30.0 - 2.5
    blind = planner.act(obs, None)  # no forecasts: nothing to stop for, the fastest proposal wins
    assert max(planner.proposals, key=lambda p: p.score).speed_factor == 1.0
    assert blind[-1, 3] > 10.0


def _modes_forecast(track_ids: list[int], modes: list[list[tuple[np.ndarray, float]]]) -> Forecast:
    """A forecast from per-agent lists of (30 x 2 future, probability)."""
    traj = np.stack([np.stack([m for m, _ in agent]) for agent in modes])
    prob = np.array([[p for _, p in agent] for agent in modes])
    return Forecast(np.asarray(track_ids), traj, prob)


def _standing(x: float, y: float) -> np.ndarray:
    return np.tile([x, y], (30, 1)).astype(np.float64)


def test_pdm_modes_keep_every_mode_and_continue_unforecast_agents_at_constant_velocity():
    obs = _observation([(4.0, 20.0, 8.0), (-4.0, 45.0, 5.0)])  # agent 2 is outside the forecast
    forecast = _modes_forecast([1], [[(_standing(4.0, 20.0), 0.25), (_cv_forecast(obs).trajectories[0, 0], 0.75)]])
    modes = forecast_modes(obs, forecast, steps=100)
    assert modes.futures.xy.shape == (3, 101, 2)
    assert list(modes.agent) == [0, 0, 1] and list(modes.probability) == [0.25, 0.75, 1.0]
    assert list(modes.futures.track_ids) == [1, 1, 2]
    # The forecast mode goes on at its last velocity (8 m/s) past its 3 s; agent 2 at its 5 m/s.
    assert modes.futures.xy[1, 100] == pytest.approx([4.0, 20.0 + 8.0 * 10.0])
    assert modes.futures.xy[2, 100] == pytest.approx([-4.0, 45.0 + 5.0 * 10.0])
    likely = modes.most_likely()
    assert list(likely.track_ids) == [1, 2] and likely.xy[0, 30] == pytest.approx([4.0, 44.0])
    assert len(forecast_modes(obs, None).agent) == 0  # no forecasting module: no vehicle


def test_pdm_brakes_for_an_observed_car_outside_the_forecast():
    # A car standing 40 m ahead: outside the 30 m perception range, so no forecaster covers
    # it, but the observation tracks it; PDM continues it at constant velocity (standing).
    obs = _observation([(0.0, 40.0, 0.0)])
    empty = Forecast(np.zeros(0, np.int64), np.zeros((0, 1, 30, 2)), np.zeros((0, 1)))
    plan = PDMPlanner().act(obs, empty)
    assert plan[-1, 3] < 5.0 and plan[-1, 1] < 40.0 - 5.0
    assert PDMPlanner().act(obs, None)[-1, 3] > 10.0  # without a forecasting module it sees none


def test_pdm_scores_a_colliding_mode_by_its_probability_agents_independent():
    # Two cars in the next lanes; each may (probability 0.3) cut in and stand in the ego's
    # lane 30 m ahead. The most likely modes (0.7) stay beside: the IDM proposals follow no
    # one, so the fastest runs into both cut-in modes within 3 s: no at-fault collision with
    # probability 0.7 * 0.7 (a joint-mode expectation would say 0.7).
    obs = _observation([(4.0, 30.0, 0.0), (-4.0, 31.0, 0.0)])
    forecast = _modes_forecast([1, 2], [[(_standing(4.0, 30.0), 0.7), (_standing(0.0, 30.0), 0.3)],
                                        [(_standing(-4.0, 31.0), 0.7), (_standing(0.0, 31.0), 0.3)]])
    planner = PDMPlanner()
    planner.act(obs, forecast)
    fastest = next(p for p in planner.proposals if p.lateral_offset == 0.0 and p.speed_factor == 1.0)
    assert fastest.simulated[30, 1] + 2.5 > 30.0 - 2.5  # it does reach the cut-in car
    assert fastest.scores["no_at_fault_collisions"] == pytest.approx(0.49)
    assert fastest.scores["ttc_within_bound"] == pytest.approx(0.49)
    one = _modes_forecast([1], [[(_standing(4.0, 30.0), 0.7), (_standing(0.0, 30.0), 0.3)]])
    planner.act(_observation([(4.0, 30.0, 0.0)]), one)
    fastest = next(p for p in planner.proposals if p.lateral_offset == 0.0 and p.speed_factor == 1.0)
    assert fastest.scores["no_at_fault_collisions"] == pytest.approx(0.7)


def test_pdm_stops_when_every_moving_proposal_collides():
    # An oncoming car in the ego's lane (2 m/s), arriving within 3 s: every IDM proposal (at
    # least 20 % of the 15 m/s limit) is still moving when it arrives, an at-fault front
    # collision; the stopping proposal stands still by then (not the ego's fault) and is chosen.
    obs = _observation([(0.0, 35.0, -10.0)], ego_speed=2.0)
    planner = PDMPlanner()
    plan = planner.act(obs, _cv_forecast(obs))
    stop = planner.proposals[-1]
    assert (stop.lateral_offset, stop.speed_factor) == (0.0, 0.0) and plan is stop.trajectory
    assert stop.scores["no_at_fault_collisions"] == 1.0
    assert all(p.scores["no_at_fault_collisions"] == 0.0 for p in planner.proposals[:-1])
    # The stopping trajectory: 3 m/s^2 to a standstill, then standing.
    stopping = stopping_trajectory(obs, Path.from_points(obs["route"]["paths"][1]), 3.0)
    assert stopping[:, 3] == pytest.approx(np.maximum(2.0 - 3.0 * 0.1 * np.arange(1, 41), 0.0))
    assert stopping[-1, 1] == pytest.approx(2.0**2 / (2 * 3.0)) and np.abs(stopping[:, 0]).max() < 1e-9


# ---------------------------------------------------------------------- PDM's drivable area
def _map(boundaries: list[np.ndarray], others: list[np.ndarray] = ()) -> dict:
    """An ``obs["map"]`` of BOUNDARY polylines (and CENTERLINE ones, which only widen its range)."""
    elements = [*boundaries, *others]
    classes = [int(MapClass.BOUNDARY)] * len(boundaries) + [int(MapClass.CENTERLINE)] * len(others)
    return {"points": np.stack([polyline.resample(e, MAP_POINTS) for e in elements]).astype(np.float32),
            "classes": np.array(classes), "instance_ids": np.arange(len(elements)), "mask": np.ones(len(elements), bool)}


def test_road_outline_measures_points_off_the_road_and_knows_its_range():
    # Two roads (ego frame), x -2 .. 3 and x 5 .. 9, y -30 .. 30, a 2 m verge between them:
    # four edges, the map's outline.
    edges = [np.array([[x, -30.0], [x, 30.0]]) for x in (-2.0, 3.0, 5.0, 9.0)]
    outline = RoadOutline.from_observation({"map": _map(edges, [np.array([[-15.0, 0.0], [15.0, 0.0]])])})
    points = np.array([[1.0, 5.0], [2.9, -20.0], [3.5, 5.0], [4.5, 5.0], [7.0, 5.0], [-4.0, 0.0], [-20.0, 0.0], [0.0, 31.0]])
    off, known = outline.off_road(points, np.array([0.0, 0.0]))
    assert list(known) == [True] * 6 + [False, False]  # the map spans x -15 .. 15, y -30 .. 30
    # The side is the parity of the edges crossed from the anchor: the verge is off (its
    # distance from the nearer edge), the second road, two edges away, is road again.
    assert off == pytest.approx([0.0, 0.0, 0.5, 0.5, 0.0, 2.0, 0.0, 0.0])
    assert RoadOutline.from_observation({}) is None  # no map: no outline


def _curve_observation(radius: float, half_width: float, outer_half_width: float, yaw_sign: float = 1.0) -> dict:
    """The ego at 6 m/s in a steady left curve of ``radius`` (its lane's centreline, the
    route), the map's road surface from ``half_width`` inside the centreline to
    ``outer_half_width`` outside it (the lane, or the lane and the opposite one), as BOUNDARY polylines."""
    def arc(offset: float, theta: np.ndarray) -> np.ndarray:  # ego frame: x right, y forward; the centre at (-radius, 0)
        return np.stack([-radius + (radius + offset) * np.cos(theta), (radius + offset) * np.sin(theta)], -1)

    paths = np.zeros((3, 128, 2), np.float32)
    paths[1] = arc(0.0, (np.arange(128) * 1.0 - 4.0) / radius)
    edge = np.linspace(-0.5, 1.2, 80)
    obs = _observation([], ego_speed=6.0)
    # the heading history of a 6 m/s turn at this radius: the tracker starts with its steering
    obs["agents"]["heading"][0] = math.pi / 2 + yaw_sign * 6.0 / radius * 0.1 * (np.arange(20) - 19)
    obs["route"] = {**obs["route"], "paths": paths, "valid": np.array([False, True, False]), "speed_limit": 6.0}
    obs["map"] = _map([arc(-half_width, edge), arc(outer_half_width, edge)])
    return obs


def test_pdm_keeps_its_box_on_the_maps_road_in_a_curve():
    # A 3.2 m lane (Town's are 3.1-3.9 m) curving left at 20 m. The inside (+1 m) proposal
    # covers more of the centreline (more progress), but its 2 m-wide box reaches past the
    # lane's inner edge (0.4 m once it holds the offset): on the map's surface it fails PDM's
    # drivable check and loses.
    obs = _curve_observation(20.0, 1.6, 1.6)
    planner = PDMPlanner()
    planner.act(obs, None)
    chosen = planner.proposals[planner.last_plan.chosen]
    inside = [p for p in planner.proposals if p.lateral_offset == 1.0]
    assert chosen.lateral_offset == 0.0 and chosen.scores["drivable_area_compliance"] == 1.0
    assert chosen.scores["off_road_m"] == 0.0
    assert all(p.scores["drivable_area_compliance"] == 0.0 and p.scores["off_road_m"] > 0.0 for p in inside)
    assert max(p.scores["progress"] for p in inside) == 1.0  # it would have been the most progress
    # Without the map PDM reads the road from the route's lane at 4 m wide: the inside
    # proposal passes and wins (the TownTest failures).
    planner.act({k: v for k, v in obs.items() if k != "map"}, None)
    assert planner.proposals[planner.last_plan.chosen].lateral_offset == 1.0
    # With the opposite lane beside it on the map, the outside (-1 m) offset is road.
    planner.act(_curve_observation(20.0, 1.6, 1.6 + 3.2), None)
    outside = [p for p in planner.proposals if p.lateral_offset == -1.0 and p.speed_factor > 0]
    assert all(p.scores["drivable_area_compliance"] == 1.0 for p in outside)
