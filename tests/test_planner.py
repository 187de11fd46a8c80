"""The forecast planner, the reference planner, routes and the latency buffer."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from bevenv import frames
from bevenv.agents.planners import (
    ActionSpec,
    ForecastPlanner,
    LatencyBuffer,
    ReferencePlanner,
    RouteProvider,
    age_forecast,
    available_planners,
    lateral_residual,
    latency_steps,
    make_planner,
    parse_latency,
    register_planner,
    steering_to_path,
    straight_route,
)
from bevenv.agents.planners.forecast_planner import _project_origin
from bevenv.env import BevEnv
from bevenv.types import FUTURE_STEPS, Forecast

HIGHWAY = ActionSpec("discrete", {0: "LANE_LEFT", 1: "IDLE", 2: "LANE_RIGHT", 3: "FASTER", 4: "SLOWER"}, (20.0, 25.0, 30.0))
LONGITUDINAL = ActionSpec("discrete", {0: "SLOWER", 1: "IDLE", 2: "FASTER"}, (0.0, 4.5, 9.0))


def observation(speed: float, others: list[tuple[int, float, float, float]] = ()) -> dict:
    """The ego at the origin heading +y at ``speed``; others (id, x, y, speed along +y)."""
    n, t = 1 + len(others), 20
    ids = np.array([0] + [o[0] for o in others], np.int64)
    xy = np.zeros((n, t, 2), np.float32)
    vel = np.zeros((n, t, 2), np.float32)
    vel[0, :, 1] = speed
    for i, (_, x, y, v) in enumerate(others, 1):
        xy[i, :, 0], xy[i, :, 1], vel[i, :, 1] = x, y, v
    return {"agents": {"track_ids": ids, "xy": xy, "heading": np.full((n, t), np.pi / 2, np.float32), "velocity": vel,
                       "size": np.tile(np.float32([5.0, 2.0]), (n, 1)), "valid": np.ones((n, t), bool)},
            "route": straight_route()}


def cv_forecast(obs: dict, modes: int = 6) -> Forecast:
    """Every other agent at constant velocity, all modes equal."""
    a = obs["agents"]
    ids = a["track_ids"]
    k = np.arange(1, FUTURE_STEPS + 1) * 0.1
    traj = a["xy"][:, -1, None, :] + a["velocity"][:, -1, None, :] * k[None, :, None]
    traj = np.repeat(traj[:, None], modes, axis=1).astype(np.float32)
    return Forecast(ids, traj, np.full((len(ids), modes), 1.0 / modes, np.float32))


def planner(spec=HIGHWAY, **kw) -> ForecastPlanner:
    p = ForecastPlanner(**kw)
    p.setup(spec)
    p.reset()
    return p


def label(p: ForecastPlanner) -> str:
    return p.last_plan.labels[p.last_plan.chosen].split(">")[0]


# ---------------------------------------------------------------------- the forecast planner
def test_free_road_speeds_up_and_a_stopped_car_is_avoided():
    obs = observation(20.0)
    p = planner()
    assert HIGHWAY.actions[p.act(obs, cv_forecast(obs))] == "FASTER"  # progress, nothing in the way
    blocked = observation(25.0, [(7, 0.0, 25.0, 0.0)])  # a stopped car 25 m ahead in the ego's lane
    p = planner()
    action = HIGHWAY.actions[p.act(blocked, cv_forecast(blocked))]
    assert action in ("LANE_LEFT", "LANE_RIGHT", "SLOWER")
    chosen = p.last_plan.trajectory
    assert chosen.shape == (FUTURE_STEPS, 2)
    # Ignoring the forecast, it would drive on: forecasts are what made it act.
    assert HIGHWAY.actions[planner().act(blocked, None)] in ("FASTER", "IDLE")


def test_lane_change_goes_where_there_is_room():
    # Stopped car ahead in the ego's lane, another alongside on the left: go right.
    obs = observation(25.0, [(7, 0.0, 25.0, 0.0), (8, -4.0, 0.0, 25.0)])
    p = planner()
    assert HIGHWAY.actions[p.act(obs, cv_forecast(obs))] in ("LANE_RIGHT", "SLOWER")
    assert label(p) != "LANE_LEFT"


def test_longitudinal_only_action_set_and_any_mode_count():
    obs = observation(9.0, [(3, 0.0, 12.0, 0.0)])
    p = planner(LONGITUDINAL)
    action = p.act(obs, cv_forecast(obs, modes=3))
    assert LONGITUDINAL.actions[action] == "SLOWER"
    assert not any(l.startswith("LANE") for l in p.last_plan.labels)


def test_ego_row_empty_and_non_finite_forecasts_are_ignored():
    obs = observation(20.0)
    p = planner()
    empty = Forecast(np.zeros(0, np.int64), np.zeros((0, 6, 30, 2), np.float32), np.zeros((0, 6), np.float32))
    # The ego's own row is not an obstacle (fresh planners: a planner remembers its set point).
    assert p.act(obs, empty) == planner().act(obs, cv_forecast(obs)) == 3
    bad = cv_forecast(observation(20.0, [(5, 0.0, 10.0, 0.0)]))
    bad.trajectories[1] = np.nan
    p.act(observation(20.0, [(5, 0.0, 10.0, 0.0)]), bad)
    assert np.isfinite(p.last_plan.costs).all()


def test_planner_tracks_mdp_target_speeds():
    p = planner()
    obs = observation(25.0)
    p.act(obs, None)  # FASTER from 25: set point 30
    assert p._target == 30.0
    rollout = p.last_plan.candidates[p.last_plan.labels.index("FASTER>IDLE")]
    # a = (30 - v) / 0.6 s: the first 0.1 s covers 2.5 m, the speed then rises to 25.83.
    assert rollout[0, 1] == pytest.approx(2.5, abs=1e-6)
    assert rollout[1, 1] - rollout[0, 1] == pytest.approx(0.1 * (25 + 5 / 6), abs=1e-6)


def test_lateral_model_and_steering():
    r = lateral_residual(25.0)
    assert r.shape == (30,) and np.all(np.diff(r) <= 0) and r[0] == pytest.approx(0.916) and r[-1] < 0.01
    assert np.all(lateral_residual(0.0) == 1.0)  # a stopped car cannot move sideways
    right = _project_origin(straight_route()["paths"][2])  # the lane 4 m to the right
    assert right.d0 == pytest.approx(-4.0)  # the ego is 4 m left of it
    assert steering_to_path(right, 20.0) > 0  # highway-env's convention: positive steers right
    left = _project_origin(straight_route()["paths"][0])
    assert steering_to_path(left, 20.0) < 0
    assert steering_to_path(_project_origin(straight_route()["paths"][1]), 20.0) == pytest.approx(0.0, abs=1e-9)


def test_registry_and_setup_errors():
    assert {"forecast", "reference"} <= set(available_planners())
    assert isinstance(make_planner("reference"), ReferencePlanner) and ReferencePlanner.action_mode == "trajectory"
    assert make_planner("autopilot").autopilot
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_planner("forecast", lambda: None)
    with pytest.raises(ValueError, match="IDLE"):
        ForecastPlanner().setup(ActionSpec("discrete", {0: "FASTER"}, (1.0,)))
    with pytest.raises(RuntimeError, match="setup"):
        ForecastPlanner().act(observation(1.0), None)


# ---------------------------------------------------------------------- with the env
def test_action_specs_and_routes_from_the_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        highway = BevEnv("Highway", highway_config={"lanes_count": 3, "vehicles_count": 5})
        highway.reset(seed=0)
        crossing = BevEnv("Intersection")
        crossing.reset(seed=0)
    assert ActionSpec.from_env(highway).actions == HIGHWAY.actions
    assert ActionSpec.from_env(crossing).actions == LONGITUDINAL.actions
    route = RouteProvider()(highway)
    lane = highway.simulator.vehicle.lane_index[2]
    assert route["valid"].tolist() == [lane > 0, True, lane < 2]
    assert route["speed_limit"] == 30.0
    centre = route["paths"][1]
    assert centre[0, 1] == pytest.approx(-3.5, abs=0.6) and np.abs(centre[:, 0]).max() < 0.5  # straight ahead
    assert np.allclose(np.linalg.norm(np.diff(centre, axis=0), axis=1), 1.0, atol=1e-4)
    for i in np.flatnonzero(route["valid"]):
        if i != 1:
            assert np.abs(route["paths"][i][:, 0]).mean() == pytest.approx(4.0, abs=0.1)
            assert np.sign(route["paths"][i][0, 0]) == (-1 if i == 0 else 1)  # LANE_LEFT's lane is on the left
    turn = RouteProvider()(crossing)
    assert turn["valid"].tolist() == [False, True, False] and turn["speed_limit"] == 10.0


def test_continuous_control_returns_a_normalised_action():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = BevEnv("Highway", action="continuous", highway_config={"vehicles_count": 5})
        obs, _ = env.reset(seed=0)
        spec = ActionSpec.from_env(env)
        assert spec.kind == "continuous" and spec.longitudinal and spec.lateral
        p = planner(spec)
        routes = RouteProvider()
        for _ in range(5):
            action = p.act({**obs, "route": routes(env)}, None)
            assert action.shape == (2,) and np.all(np.abs(action) <= 1)
            obs, *_ = env.step(action)


# ---------------------------------------------------------------------- latency
def test_latency_parsing_and_rounding():
    assert parse_latency("none") == parse_latency(0) == "none"
    assert parse_latency(300) == parse_latency("300") == parse_latency("300ms") == "300ms"
    assert parse_latency("measured") == "measured"
    with pytest.raises(ValueError, match="latency"):
        parse_latency("fast")
    assert [latency_steps(ms) for ms in (0, 0.4, 100, 100.5, 300)] == [0, 1, 1, 2, 3]


def test_latency_buffer_releases_after_the_latency():
    f = lambda step: Forecast(np.array([5]), np.full((1, 6, 30, 2), float(step), np.float32), np.full((1, 6), 1 / 6, np.float32))
    pose = np.zeros(3)
    buf = LatencyBuffer(300)
    got = []
    for step in range(6):
        buf.push(step, f(step), pose)
        out = buf.latest(step, pose)
        got.append(None if out is None else (buf.last_age, float(out.trajectories[0, 0, 0, 0])))
    assert got[:3] == [None, None, None]  # 300 ms: nothing before step 3
    assert got[3:] == [(3, 0.0), (3, 1.0), (3, 2.0)]  # then always 3 steps old
    none = LatencyBuffer("none")
    none.push(0, f(0), pose)
    assert none.latest(0, pose) is not None and none.last_age == 0
    measured = LatencyBuffer("measured")
    measured.push(0, f(0), pose, measured_ms=150.0)
    assert measured.latest(1, pose) is None and measured.latest(2, pose) is not None
    sequential = LatencyBuffer(300, sequential=True)
    sequential.push(0, f(0), pose)
    assert not sequential.ready(1) and sequential.ready(3)


def test_aged_forecast_is_moved_into_the_current_frame():
    # Made with the ego at the world origin heading +x; 2 steps later the ego is 2 m further on.
    # A point 10 m ahead (ego frame (0, 10)) is then 8 m ahead; the first 2 steps are dropped
    # and the tail continues at the last velocity.
    traj = np.zeros((1, 1, 30, 2), np.float32)
    traj[0, 0, :, 1] = 10.0 + np.arange(30)  # 1 m per step forward
    fc = Forecast(np.array([3]), traj, np.ones((1, 1), np.float32))
    out = age_forecast(fc, np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]), age=2)
    assert out.trajectories.shape == (1, 1, 30, 2)
    np.testing.assert_allclose(out.trajectories[0, 0, :, 1], 10.0 + np.arange(2, 32) - 2.0, atol=1e-5)
    np.testing.assert_allclose(out.trajectories[0, 0, :, 0], 0.0, atol=1e-5)
    # The transform is bevenv.frames' relative pose.
    m = frames.relative_pose(np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]))
    np.testing.assert_allclose(frames.apply(m, np.array([0.0, 10.0])), [0.0, 8.0])
    assert age_forecast(fc, np.zeros(3), np.zeros(3), age=30) is None  # older than its horizon


def test_a_vehicle_crossing_the_path_blocks_it_by_half_its_length():
    from bevenv.agents.planners.trajectory import AgentFutures, IDMParams, Path, blocking_leaders, extents_on_path

    path = Path.from_points(np.stack([np.zeros(61), np.arange(61.0)], 1))  # straight ahead (+y), 60 m
    t = np.arange(31)[:, None] * 0.1
    crossing = np.array([-27.0, 20.0]) + t * [8.0, 0.0]  # across the path 20 m ahead, +x at 8 m/s: x = -3 m at 3 s
    aligned = np.array([0.0, 30.0]) + t * [0.0, 5.0]  # ahead in the lane at 5 m/s
    parked = np.repeat([[3.4, 40.0]], 31, axis=0)  # standing beside the lane
    futures = AgentFutures(np.stack([crossing, aligned, parked]), np.array([[5.0, 2.0]] * 3), np.array([1, 2, 3]))
    s, _ = path.project(futures.xy)
    across, along = extents_on_path(path, futures, s)
    np.testing.assert_allclose(across[:, 5], [2.5, 1.0, 1.0], atol=1e-9)  # crossing: L/2; aligned and still: W/2
    np.testing.assert_allclose(along[:, 5], [2.0, 5.0, 5.0], atol=1e-9)
    # Within the 3 s horizon the crossing car's centre comes to 3 m from the path: its nose is in the ego's
    # corridor (1 + 2.5 + 0.3 m), though its centre never comes within the old centre-and-width rule's 2.3 m.
    lead_s, lead_v, lead_len = blocking_leaders(path, futures, 0.0, 0.0, 2.0, IDMParams())
    np.testing.assert_allclose(lead_s, [20.0, 30.0])
    np.testing.assert_allclose(lead_len, [2.0, 5.0])
    np.testing.assert_allclose(lead_v, [0.0, 5.0], atol=1e-9)
