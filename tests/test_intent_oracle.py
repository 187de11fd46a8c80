"""intent_oracle: lane following's signalled branch first, from the true indicators."""

import numpy as np
import pytest

from bevenv.env import BevEnv
from bevenv.predictor import make_predictor
from bevenv.signals import LEFT, NONE, RIGHT
from bevenv.types import FUTURE_STEPS, Forecast
from bevenv.world import WorldState
from bevenv.wrappers import ForecastingModule
from bevenv.agents.predictors.intent_oracle import PROMOTED_PROBABILITY, leftward_shift, promote_signalled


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
