"""Training-free predictors: constant velocity, CTRA, lane following; hand-worked geometry."""

from __future__ import annotations

import numpy as np
import pytest

from bevenv.agents.predictors import ConstantVelocityPredictor, CTRAPredictor, LaneFollowingPredictor
from bevenv.agents.predictors.kinematic import CTRA_MODES, CV_MODES
from bevenv.agents.predictors.lane_following import LaneGraph
from bevenv.predictor import PredictionInputs, available_predictors, make_predictor, validate_forecast
from bevenv.types import FUTURE_STEPS, HISTORY_STEPS, NUM_MODES, STEP_SECONDS, AgentHistory, MapClass, VectorMap

DT = STEP_SECONDS
T_HIST = (np.arange(HISTORY_STEPS) - (HISTORY_STEPS - 1)) * DT  # -1.9 .. 0 s
T_FUT = np.arange(1, FUTURE_STEPS + 1) * DT  # 0.1 .. 3.0 s


def make_history(xy, heading, speed, valid=None, track_ids=None) -> AgentHistory:
    """AgentHistory from (N, T, 2) positions, (N, T) headings and speeds (velocity along the heading)."""
    xy = np.asarray(xy, np.float32)
    heading = np.asarray(heading, np.float32)
    speed = np.asarray(speed, np.float32)
    n = xy.shape[0]
    velocity = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    valid = np.ones((n, HISTORY_STEPS), bool) if valid is None else np.asarray(valid, bool)
    ids = np.arange(n, dtype=np.int64) if track_ids is None else np.asarray(track_ids, np.int64)
    return AgentHistory(ids, xy, heading, velocity.astype(np.float32), np.tile([[4.5, 2.0]], (n, 1)).astype(np.float32), valid)


def straight_history(start_now=(1.0, 2.0), speed=10.0, heading=np.pi / 2, accel=0.0) -> AgentHistory:
    """One agent on a straight line, now at ``start_now``; speed ``speed`` now, constant ``accel``."""
    d = np.array([np.cos(heading), np.sin(heading)])
    s = speed * T_HIST + 0.5 * accel * T_HIST**2  # arc position, 0 now
    xy = np.asarray(start_now) + s[:, None] * d
    v = speed + accel * T_HIST
    return make_history(xy[None], np.full((1, HISTORY_STEPS), heading), v[None])


def circle_history(radius=20.0, speed=10.0) -> AgentHistory:
    """One agent driving counter-clockwise on a circle about the origin, now at (0, -R) heading +x."""
    omega = speed / radius
    phi = -np.pi / 2 + omega * T_HIST
    xy = radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    return make_history(xy[None], (phi + np.pi / 2)[None], np.full((1, HISTORY_STEPS), speed))


def lane(points) -> np.ndarray:
    """Resample a polyline to 20 points evenly spaced by arc length."""
    points = np.asarray(points, np.float64)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
    q = np.linspace(0.0, s[-1], 20)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], axis=1)


def make_map(*lanes, others=()) -> VectorMap:
    pts = list(lanes) + [p for _, p in others]
    classes = [int(MapClass.CENTERLINE)] * len(lanes) + [int(c) for c, _ in others]
    return VectorMap(np.stack(pts).astype(np.float32), np.array(classes, np.int64), np.arange(len(pts), dtype=np.int64))


def predict(predictor, history, vmap=None, targets=None):
    targets = history.track_ids if targets is None else np.asarray(targets, np.int64)
    forecast = predictor.predict(PredictionInputs(history, targets, vector_map=vmap))
    return validate_forecast(forecast, predictor.name, targets)


def assert_multimodal(forecast, min_separation=0.5):
    """Every pair of modes differs by at least ``min_separation`` metres at the last step."""
    end = forecast.trajectories[:, :, -1]  # (N, K, 2)
    gap = np.linalg.norm(end[:, :, None] - end[:, None], axis=-1)
    off_diagonal = gap[:, ~np.eye(NUM_MODES, dtype=bool)]
    assert off_diagonal.min() >= min_separation, f"modes not distinct: min end-point separation {off_diagonal.min():.3f} m"


# ---------------------------------------------------------------------- constant velocity
def test_constant_velocity_straight_line_nominal_mode_exact():
    f = predict(ConstantVelocityPredictor(), straight_history(start_now=(1.0, 2.0), speed=10.0))
    expected = np.stack([np.full(FUTURE_STEPS, 1.0), 2.0 + 10.0 * T_FUT], axis=1)  # (1, 2) + 10 m/s up +y
    np.testing.assert_allclose(f.trajectories[0, 0], expected, atol=1e-4)
    assert f.trajectories.shape == (1, NUM_MODES, FUTURE_STEPS, 2) and f.trajectories.dtype == np.float32
    np.testing.assert_allclose(f.probabilities.sum(axis=1), 1.0, atol=1e-6)
    assert np.argmax(f.probabilities[0]) == 0  # most mass on the nominal mode
    assert_multimodal(f)


def test_constant_velocity_spread_follows_the_documented_modes():
    f = predict(ConstantVelocityPredictor(), straight_history(start_now=(0.0, 0.0), speed=10.0, heading=0.0))
    for k, (factor, yaw_offset, prob) in enumerate(CV_MODES):
        if yaw_offset == 0.0:  # straight along +x at factor * 10 m/s
            np.testing.assert_allclose(f.trajectories[0, k, -1], [30.0 * factor, 0.0], atol=1e-4)
        else:  # an arc: turning left (CCW, +y) for a positive offset
            assert np.sign(f.trajectories[0, k, -1, 1]) == np.sign(yaw_offset)
        assert f.probabilities[0, k] == pytest.approx(prob / sum(m[2] for m in CV_MODES), abs=1e-6)


def test_constant_velocity_vectorised_over_agents_and_short_histories():
    # Agent 0: full history; agent 1: only "now" valid (velocity from the velocity field);
    # agent 2: the last two steps valid.
    xy = np.zeros((3, HISTORY_STEPS, 2), np.float32)
    xy[0] = np.stack([np.zeros(HISTORY_STEPS), 5.0 * T_HIST], axis=1)
    xy[1, -1] = (3.0, -4.0)
    xy[2, -2:] = [(-2.0, 0.0), (-2.5, 0.0)]
    heading = np.array([np.full(HISTORY_STEPS, np.pi / 2), np.zeros(HISTORY_STEPS), np.full(HISTORY_STEPS, np.pi)])
    speed = np.array([np.full(HISTORY_STEPS, 5.0), np.full(HISTORY_STEPS, 2.0), np.full(HISTORY_STEPS, 5.0)])
    valid = np.zeros((3, HISTORY_STEPS), bool)
    valid[0] = True
    valid[1, -1] = True
    valid[2, -2:] = True
    h = make_history(xy, heading, speed, valid, track_ids=[7, 3, 9])
    for predictor in (ConstantVelocityPredictor(), CTRAPredictor()):
        f = predict(predictor, h, targets=[9, 7, 3])  # any order of targets
        assert f.track_ids.tolist() == [9, 7, 3]
        np.testing.assert_allclose(f.trajectories[0, 0, -1], [-2.5 - 15.0, 0.0], atol=1e-3)
        np.testing.assert_allclose(f.trajectories[1, 0, -1], [0.0, 15.0], atol=1e-3)
        np.testing.assert_allclose(f.trajectories[2, 0, -1], [3.0 + 6.0, -4.0], atol=1e-3)


def test_unknown_target_raises():
    with pytest.raises(ValueError, match="42"):
        ConstantVelocityPredictor().predict(PredictionInputs(straight_history(), np.array([42])))


def test_no_targets_gives_an_empty_forecast():
    for name in ("constant_velocity", "ctra", "lane_following"):
        f = predict(make_predictor(name), straight_history(), VectorMap.empty(), targets=np.zeros(0, np.int64))
        assert f.trajectories.shape == (0, NUM_MODES, FUTURE_STEPS, 2)


# ---------------------------------------------------------------------- CTRA
def test_ctra_follows_a_constant_turn_circle():
    # R = 20 m, v = 10 m/s, omega = 0.5 rad/s, counter-clockwise from (0, -20) heading +x.
    # After t seconds the agent is at 20 (sin(0.5 t), -cos(0.5 t)):
    #   t = 1 s: (9.5885, -17.5517);  t = 3 s: (19.9499, -1.4147).
    f = predict(CTRAPredictor(), circle_history(radius=20.0, speed=10.0))
    nominal = f.trajectories[0, 0]
    np.testing.assert_allclose(nominal[9], [9.5885, -17.5517], atol=2e-3)
    np.testing.assert_allclose(nominal[29], [19.9499, -1.4147], atol=2e-3)
    radius = np.linalg.norm(nominal, axis=1)
    np.testing.assert_allclose(radius, 20.0, atol=2e-3)  # on the circle the whole way
    assert_multimodal(f)
    np.testing.assert_allclose(f.probabilities.sum(), 1.0, atol=1e-6)
    assert np.argmax(f.probabilities[0]) == 0
    # CV on the same history goes straight along the tangent: 30 m along +x.
    cv = predict(ConstantVelocityPredictor(), circle_history(radius=20.0, speed=10.0))
    np.testing.assert_allclose(cv.trajectories[0, 0, -1], [30.0, -20.0], atol=1e-3)


def test_ctra_integrates_acceleration_and_stops_at_zero_speed():
    # Straight along +y at 10 m/s now, accelerating at 1 m/s^2: 10 * 3 + 0.5 * 1 * 9 = 34.5 m.
    f = predict(CTRAPredictor(), straight_history(start_now=(0.0, 0.0), speed=10.0, accel=1.0))
    np.testing.assert_allclose(f.trajectories[0, 0, -1], [0.0, 34.5], atol=1e-3)
    # Mode with acceleration offset -2 (net -1 m/s^2) ...
    k = next(i for i, m in enumerate(CTRA_MODES) if m[3] < 0)
    net = 1.0 + CTRA_MODES[k][3]
    np.testing.assert_allclose(f.trajectories[0, k, -1], [0.0, 30.0 + 0.5 * net * 9.0], atol=1e-3)
    # Braking at 4 m/s^2 from 2 m/s stops after 0.5 s and 0.5 m, and never reverses.
    f = predict(CTRAPredictor(), straight_history(start_now=(0.0, 0.0), speed=2.0, accel=-4.0))
    np.testing.assert_allclose(f.trajectories[0, 0, -1], [0.0, 0.5], atol=1e-3)
    assert (np.diff(f.trajectories[0, 0, :, 1]) >= -1e-6).all()


# ---------------------------------------------------------------------- lane following
# A straight lane A up the y axis, then a fork at (0, 10): B1 straight on, B2 a right-hand
# quarter circle of radius 20 about (20, 10) (x is to the right in the ego frame).
LANE_A = lane([(0.0, -10.0), (0.0, 10.0)])
LANE_B1 = lane([(0.0, 10.0), (0.0, 40.0)])
_THETA = np.linspace(0.0, np.pi / 2, 200)
LANE_B2 = lane(np.stack([20.0 - 20.0 * np.cos(_THETA), 10.0 + 20.0 * np.sin(_THETA)], axis=1))


def test_lane_graph_links_touching_and_gapped_lanes_only_forward():
    far = lane([(0.0, 25.0), (0.0, 40.0)])  # starts 15 m beyond A's end: too far to link
    beside = lane([(4.0, 10.0), (4.0, 40.0)])  # parallel lane 4 m to the right
    gapped = lane([(0.3, 15.0), (0.3, 30.0)])  # starts 5 m beyond A's end, nearly in line
    backwards = lane([(0.0, 8.0), (0.0, -10.0)])  # oncoming
    g = LaneGraph.from_map(make_map(LANE_A, LANE_B1, LANE_B2, beside, gapped, backwards, far))
    assert set(g.successors[0]) == {1, 2, 4}  # B1, B2 touch; the gapped lane is ahead in line
    assert g.successors[3] == () and g.successors[5] == ()  # nothing continues beside or behind


def test_lane_following_gives_one_mode_per_branch_at_a_fork():
    # Agent at (0, 0) heading +y at 10 m/s: 30 m in 3 s, 10 m to the fork, then 20 m along
    # each branch: B1 -> (0, 30); B2 -> 20 m of a radius-20 arc, angle 1 rad:
    # (20 - 20 cos 1, 10 + 20 sin 1) = (9.1940, 26.8294).
    h = straight_history(start_now=(0.0, 0.0), speed=10.0)
    vmap = make_map(LANE_A, LANE_B1, LANE_B2)
    f = predict(LaneFollowingPredictor(), h, vmap)
    ends = f.trajectories[0, :, -1]
    for target in ([0.0, 30.0], [9.1940, 26.8294]):
        err = np.linalg.norm(ends - np.array(target), axis=1)
        assert err.min() < 0.1, f"no mode ends at {target}: closest {err.min():.3f} m"
    # The two branch modes are the two most likely ones, equally likely (same lane match).
    top2 = np.argsort(-f.probabilities[0])[:2]
    top_ends = ends[top2]
    assert {tuple(np.round(e, 0)) for e in top_ends} == {(0.0, 30.0), (9.0, 27.0)}
    assert f.probabilities[0, top2[0]] == pytest.approx(f.probabilities[0, top2[1]], rel=1e-2)
    # B2's mode follows the arc the whole way (within the 20-point chords).
    b2 = f.trajectories[0, top2[np.argmax(top_ends[:, 0])]]
    on_arc = b2[b2[:, 1] > 10.5]
    np.testing.assert_allclose(np.linalg.norm(on_arc - [20.0, 10.0], axis=1), 20.0, atol=0.05)
    assert_multimodal(f, min_separation=0.3)


def test_lane_following_uses_only_centerlines_and_ignores_oncoming_lanes():
    h = straight_history(start_now=(0.0, 0.0), speed=10.0)
    divider = (MapClass.DIVIDER, lane([(2.0, -10.0), (40.0, 40.0)]))  # would be a bad "lane"
    oncoming = lane([(-1.0, 40.0), (-1.0, -10.0)])
    f = predict(LaneFollowingPredictor(), h, make_map(LANE_A, LANE_B1, oncoming, others=[divider]))
    best = f.trajectories[0, np.argmax(f.probabilities[0])]
    np.testing.assert_allclose(best[-1], [0.0, 30.0], atol=0.05)


def test_lane_following_lateral_offset_decays_onto_the_lane():
    # Agent 1 m left of lane A (x = -1), parallel: after 2 s it rides the centerline.
    h = straight_history(start_now=(-1.0, 0.0), speed=5.0)
    f = predict(LaneFollowingPredictor(), h, make_map(LANE_A, LANE_B1))
    best = f.trajectories[0, np.argmax(f.probabilities[0])]
    np.testing.assert_allclose(best[4], [-0.75, 2.5], atol=0.02)  # t = 0.5 s: offset 1 - 0.5/2
    np.testing.assert_allclose(best[19:, 0], 0.0, atol=0.02)  # t >= 2 s: on the lane
    np.testing.assert_allclose(best[-1, 1], 15.0, atol=0.05)


def test_lane_following_continues_a_clipped_bend_along_its_curvature():
    # Only a piece of a radius-20 ring (about the origin, counter-clockwise) is on the map,
    # 10.5 m of it ahead of the agent; the agent rides it at 10 m/s for 30 m (1.5 rad), so
    # two thirds of its future lies past the map's end.
    theta = np.linspace(-np.pi / 2 - 0.2, -np.pi / 2 + np.pi / 6, 200)
    ring = lane(20.0 * np.stack([np.cos(theta), np.sin(theta)], axis=1))
    h = circle_history(radius=20.0, speed=10.0)
    f = predict(LaneFollowingPredictor(), h, make_map(ring))
    best = f.trajectories[0, np.argmax(f.probabilities[0])]
    np.testing.assert_allclose(best[-1], [19.9499, -1.4147], atol=0.05)
    straight = predict(LaneFollowingPredictor(extension="straight"), h, make_map(ring))
    end = straight.trajectories[0, np.argmax(straight.probabilities[0]), -1]
    assert np.linalg.norm(end - [19.9499, -1.4147]) > 3.0  # straight off the map's end
    with pytest.raises(ValueError, match="extension"):
        LaneFollowingPredictor(extension="spline")


def test_lane_following_falls_back_to_constant_velocity_without_a_lane():
    h = straight_history(start_now=(0.0, 0.0), speed=10.0)
    cv = predict(ConstantVelocityPredictor(), h)
    for vmap in (VectorMap.empty(), None, make_map(lane([(20.0, -10.0), (20.0, 30.0)]))):  # no lane / far away
        f = predict(LaneFollowingPredictor(), h, vmap)
        np.testing.assert_allclose(f.trajectories, cv.trajectories, atol=1e-5)
        np.testing.assert_allclose(f.probabilities, cv.probabilities, atol=1e-6)


def test_lane_following_standing_agent_and_short_history_are_valid():
    xy = np.zeros((2, HISTORY_STEPS, 2), np.float32)
    xy[1, -1] = (0.0, 5.0)
    valid = np.zeros((2, HISTORY_STEPS), bool)
    valid[0] = True
    valid[1, -1] = True
    h = make_history(xy, np.full((2, HISTORY_STEPS), np.pi / 2), np.array([np.zeros(HISTORY_STEPS), np.full(HISTORY_STEPS, 8.0)]), valid)
    f = predict(LaneFollowingPredictor(), h, make_map(LANE_A, LANE_B1, LANE_B2))
    assert np.isfinite(f.trajectories).all()
    # The standing agent still gets some modes that start to move (acceleration variants).
    assert np.linalg.norm(f.trajectories[0, :, -1], axis=-1).max() > 1.0


# ---------------------------------------------------------------------- registry
def test_registry_lists_and_makes_all_three():
    names = available_predictors()
    for name, cls in (("constant_velocity", ConstantVelocityPredictor), ("ctra", CTRAPredictor), ("lane_following", LaneFollowingPredictor)):
        assert name in names
        p = make_predictor(name)
        assert isinstance(p, cls) and p.name == name
    assert make_predictor("lane_following").requires == {"history", "vector_map"}
    assert make_predictor("ctra").requires == {"history"}
    assert make_predictor("lane_following", extension="straight").extension == "straight"


def test_unknown_predictor_name_lists_the_available_ones():
    with pytest.raises(ValueError, match="unknown predictor 'nope'.*constant_velocity.*ctra.*lane_following"):
        make_predictor("nope")
