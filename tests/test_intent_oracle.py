"""intent_oracle: lane following's signalled branch first, timed by the brake lights, from the true lamps."""

import numpy as np
import pytest

from bevenv.env import BevEnv
from bevenv.predictor import make_predictor
from bevenv.signals import LEFT, NONE, RIGHT
from bevenv.types import FUTURE_STEPS, Forecast
from bevenv.world import WorldState
from bevenv.wrappers import ForecastingModule
from bevenv.agents.predictors.intent_oracle import (BRAKING_DECELERATION, PROMOTED_PROBABILITY, cue_distances, first_mode_retimed,
                                                   leftward_shift, promote_signalled, retime)
from bevenv.predictor import PredictionInputs, validate_forecast
from test_predictors import lane, make_map, straight_history


def _three_branches() -> Forecast:
    """One target at the origin heading +y (ego frame): modes ending straight ahead (0, 30),
    on the right (5, 28) and on the left (-5, 28), lane following's order straight first."""
    t = np.linspace(0, 1, FUTURE_STEPS)[:, None]
    ends = np.array([[0.0, 30.0], [5.0, 28.0], [-5.0, 28.0], [0.0, 20.0], [0.0, 25.0], [0.5, 30.0]])
    traj = (t[None] * ends[:, None])[None]
    return Forecast(np.array([7]), traj, np.array([[0.5, 0.2, 0.1, 0.1, 0.05, 0.05]]))


def test_left_of_the_heading_line_is_positive():
    f = _three_branches()
    np.testing.assert_allclose(leftward_shift(f.trajectories, np.zeros((1, 2)), np.array([np.pi / 2]))[0, :3], [0.0, -5.0, 5.0], atol=1e-9)


@pytest.mark.parametrize("signal, first", [(LEFT, [-5.0, 28.0]), (RIGHT, [5.0, 28.0])])
def test_the_signalled_branch_comes_first(signal, first):
    f = promote_signalled(_three_branches(), np.array([signal]), np.zeros((1, 2)), np.array([np.pi / 2]))
    np.testing.assert_allclose(f.trajectories[0, 0, -1], first)
    assert f.probabilities[0, 0] == PROMOTED_PROBABILITY and abs(f.probabilities.sum() - 1) < 1e-9
    np.testing.assert_allclose(f.trajectories[0, 1, -1], [0.0, 30.0])  # the rest keep their order


def test_a_branch_that_only_curves_less_the_other_way_is_not_promoted():
    """Roundabout seed 2000000, step 45, track 3 (ego frame, rounded): signalling its exit
    (right) on the ring, lane following's modes curve left around the ring (leftward
    shifts 29.3, 23.8, 22.9) or take the exit (-17.1, and -17.9 at probability 0) or go
    straight (0.0). The exit comes first, not the ring mode that curves least."""
    t = np.linspace(0, 1, FUTURE_STEPS)[:, None]
    ends = np.array([[-29.3, 15.0], [17.1, 34.0], [0.0, 40.0], [-23.8, 21.0], [17.9, 34.5], [-22.9, 17.0]])
    probs = np.array([[0.554, 0.139, 0.03, 0.0, 0.0, 0.277]])
    f = promote_signalled(Forecast(np.array([3]), (t[None] * ends[:, None])[None], probs), np.array([RIGHT]), np.zeros((1, 2)), np.array([np.pi / 2]))
    np.testing.assert_allclose(f.trajectories[0, 0, -1], [17.1, 34.0])


def test_an_exit_straight_ahead_beats_a_ring_mode_curving_less():
    """Roundabout seed 2000011, step 63, track 4: signalling right at its exit, which runs on
    straight ahead (leftward shift 0.0) while the ring curves left (28.2, 21.5)."""
    t = np.linspace(0, 1, FUTURE_STEPS)[:, None]
    ends = np.array([[-28.2, 20.0], [0.0, 40.0], [-30.1, 18.0], [-26.8, 21.0], [-21.5, 25.0], [-23.4, 24.0]])
    probs = np.array([[0.452, 0.322, 0.0, 0.0, 0.226, 0.0]])
    f = promote_signalled(Forecast(np.array([4]), (t[None] * ends[:, None])[None], probs), np.array([RIGHT]), np.zeros((1, 2)), np.array([np.pi / 2]))
    np.testing.assert_allclose(f.trajectories[0, 0, -1], [0.0, 40.0])


def test_a_first_choice_already_going_the_signalled_way_stays():
    f = _three_branches()
    right_first = Forecast(f.track_ids, f.trajectories[:, [1, 0, 2, 3, 4, 5]], f.probabilities)
    after = promote_signalled(right_first, np.array([RIGHT]), np.zeros((1, 2)), np.array([np.pi / 2]))
    np.testing.assert_array_equal(after.trajectories, right_first.trajectories)


def test_no_signal_leaves_lane_following_alone():
    before = _three_branches()
    after = promote_signalled(before, np.array([NONE]), np.zeros((1, 2)), np.array([np.pi / 2]))
    np.testing.assert_array_equal(after.trajectories, before.trajectories)
    np.testing.assert_array_equal(after.probabilities, before.probabilities)


def test_the_module_needs_the_world_state_for_it():
    env = BevEnv("Roundabout", cameras=["CAM_FRONT"], image_size=(32, 32), ego="autopilot")
    module = ForecastingModule.for_env(env, {"oracle": make_predictor("intent_oracle")})
    obs, info = env.reset(seed=0)
    with pytest.raises(ValueError, match="requires the privileged signals"):
        module(obs)
    out = module(obs, WorldState.from_dict(info["world_state"]))
    assert out.forecasts["oracle"].trajectories.shape[1:] == (6, FUTURE_STEPS, 2)


def test_cue_distances_hand_worked():
    """10 m/s braking at 2 m/s^2: 10 t - t^2 (21 m after 3 s); 2 m/s braking stands after 1 s
    (1 m); 5 m/s with dark brake lights holds its speed (15 m)."""
    d = cue_distances(np.array([10.0, 2.0, 5.0]), np.array([True, True, False]), np.zeros(3, np.int64))
    t = np.arange(1, FUTURE_STEPS + 1) * 0.1
    np.testing.assert_allclose(d[0], 10 * t - t ** 2)
    np.testing.assert_allclose(d[1, -1], 1.0)
    np.testing.assert_allclose(d[2], 5 * t)
    assert BRAKING_DECELERATION == 2.0


def test_retime_follows_the_path_then_goes_straight():
    """A path 10 m up +y then 10 m along +x: 5 m -> (0, 5); 15 m -> (5, 10); 25 m, past its
    end, straight on along +x -> (15, 10). A path that never leaves the start goes along yaw."""
    path = np.array([[0.0, 5.0], [0.0, 10.0], [5.0, 10.0], [10.0, 10.0]])
    np.testing.assert_allclose(retime(path, np.zeros(2), 0.0, np.array([5.0, 15.0, 25.0])), [[0, 5], [5, 10], [15, 10]], atol=1e-12)
    np.testing.assert_allclose(retime(np.zeros((4, 2)), np.zeros(2), np.pi / 2, np.array([0.0, 2.0])), [[0, 0], [0, 2]], atol=1e-12)


def test_the_retimed_mode_goes_first_and_the_untimed_ones_follow():
    f = _three_branches()
    distances = np.full((1, FUTURE_STEPS), 3.0)  # stands 3 m up its path after the first step
    out = first_mode_retimed(f, np.zeros((1, 2)), np.array([np.pi / 2]), distances)
    np.testing.assert_allclose(out.trajectories[0, 0, -1], [0.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(out.trajectories[0, 1:], f.trajectories[0, :-1])  # the last mode dropped
    np.testing.assert_allclose(out.probabilities[0], [0.5, 0.5 * 0.5 / 0.95, 0.5 * 0.2 / 0.95, 0.5 * 0.1 / 0.95, 0.5 * 0.1 / 0.95, 0.5 * 0.05 / 0.95])


@pytest.mark.parametrize("speed, accel, braking, ahead", [
    (10.0, -2.0, True, 21.0),  # brake lights on: 10 t - t^2 after 3 s
    (10.0, -2.0, False, 30.0),  # lights off: it holds 10 m/s, whatever the history's slowing says
    (0.0, 0.0, True, 0.0),  # standing (lights on): it stays, even signalling a turn
])
def test_the_first_mode_is_timed_by_the_brake_lights(speed, accel, braking, ahead):
    """A target at (1, 2) heading +y on a straight lane x = 1 (ego frame), with a branch to
    the right; signalling right."""
    history = straight_history(speed=speed, accel=accel)
    vmap = make_map(lane([[1.0, -40.0], [1.0, 60.0]]), lane([[1.0, 2.0], [6.0, 12.0], [20.0, 14.0]]))
    inputs = PredictionInputs(history, history.track_ids, vector_map=vmap, signals=np.array([RIGHT], np.int8), braking=np.array([braking]))
    forecast = validate_forecast(make_predictor("intent_oracle").predict(inputs), "intent_oracle", history.track_ids)
    end = forecast.trajectories[0, 0, -1]
    travelled = np.linalg.norm(np.diff(np.vstack([[1.0, 2.0], forecast.trajectories[0, 0]]), axis=0), axis=1).sum()
    assert abs(travelled - ahead) < 0.05 and (ahead > 0 or np.abs(end - [1.0, 2.0]).max() < 1e-3)
