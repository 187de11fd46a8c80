"""ForecastingWrapper: targets, declared inputs only, map sources, timings, refused forecasts."""

from __future__ import annotations

import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import bevenv  # noqa: F401  (registers the env ids)
from bevenv.observation import vector_map
from bevenv.predictor import ForecastError, PredictionInputs, Predictor
from bevenv.types import FUTURE_STEPS, NUM_MODES, STEP_SECONDS, Forecast, VectorMap
from bevenv.wrappers import ForecastingWrapper

STAGES = {"sim", "history", "map", "render", "encode", "decode", "predict"}


def constant_velocity(inputs: PredictionInputs) -> Forecast:
    h = inputs.history
    rows = np.array([list(h.track_ids).index(i) for i in inputs.target_ids], np.int64)
    t = np.arange(1, FUTURE_STEPS + 1) * STEP_SECONDS
    traj = h.xy[rows, -1][:, None, None] + h.velocity[rows, -1][:, None, None] * t[:, None]
    traj = np.repeat(traj, NUM_MODES, axis=1).astype(np.float32)
    return Forecast(inputs.target_ids.copy(), traj, np.full((len(rows), NUM_MODES), 1 / NUM_MODES, np.float32))


class Recording(Predictor):
    """Constant velocity that keeps every PredictionInputs it was handed."""

    name = "recording"
    requires = frozenset({"history"})

    def __init__(self):
        self.seen: list[PredictionInputs] = []
        self.resets = 0

    def reset(self):
        self.resets += 1

    def predict(self, inputs):
        self.seen.append(inputs)
        return constant_velocity(inputs)


class MapRecording(Recording):
    name = "map_recording"
    requires = frozenset({"history", "vector_map"})


class EverythingRecording(Recording):
    name = "everything"
    requires = frozenset({"history", "vector_map", "map_uncertainty", "bev", "cameras"})


class FakePerception:
    """Zero BEV features and a one-element map with Laplace scales; counts its calls."""

    def __init__(self):
        self.resets = self.encodes = 0

    def reset(self):
        self.resets += 1

    def encode(self, cameras, ego_pose):
        assert cameras.images.ndim == 4 and ego_pose.shape == (3,)
        self.encodes += 1
        return np.zeros((8, 10, 5), np.float32)

    def decode(self, bev):
        pts = np.zeros((1, 20, 2), np.float32)
        return VectorMap(pts, np.array([0]), np.array([7]), scores=np.ones(1, np.float32), laplace_scale=np.ones_like(pts))


def make_env():
    return gym.make("bevenv/Roundabout-v0")


def rollout(env, steps: int = 5):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, info = env.reset(seed=0)
        out = [(obs, info)]
        for _ in range(steps):
            obs, _, _, _, info = env.step(1)
            out.append((obs, info))
    return out


def test_forecast_and_timings_in_info():
    predictor = Recording()
    env = ForecastingWrapper(make_env(), predictor)
    obs, info = env.reset(seed=0)
    steps = [(obs, info)]
    for _ in range(3):
        obs, _, _, _, info = env.step(1)
        steps.append((obs, info))
        assert set(env.last_timings) == STAGES and all(v >= 0 for v in env.last_timings.values())
        assert env.last_timings["encode"] == env.last_timings["decode"] == 0.0  # no perception
    assert predictor.resets == 1
    for obs, info in steps:
        f = info["forecast"]
        assert isinstance(f, Forecast) and f.trajectories.shape == (len(f.track_ids), NUM_MODES, FUTURE_STEPS, 2)
        assert 0 in f.track_ids
        assert "timings" not in info  # wall-clock: on the wrapper, so info stays deterministic
    # The target set: exactly the agents present now inside the 30 m x 60 m range.
    obs, info = steps[-1]
    a = obs["agents"]
    xy, keep = a["xy"][:, -1], (a["track_ids"] >= 0) & a["valid"][:, -1]
    inside = keep & (np.abs(xy[:, 0]) < 15) & (np.abs(xy[:, 1]) < 30)
    assert sorted(info["forecast"].track_ids) == sorted(a["track_ids"][inside])


def test_only_declared_inputs_are_passed():
    history_only, with_map = Recording(), MapRecording()
    rollout(ForecastingWrapper(make_env(), history_only), steps=2)
    steps = rollout(ForecastingWrapper(make_env(), with_map), steps=2)
    for seen in history_only.seen:
        assert seen.vector_map is None and seen.bev is None and seen.cameras is None
    for (obs, _), seen in zip(steps, with_map.seen):
        gt = vector_map(obs)
        assert seen.bev is None and seen.cameras is None and seen.vector_map.laplace_scale is None
        np.testing.assert_array_equal(seen.vector_map.points, gt.points)
        np.testing.assert_array_equal(seen.vector_map.classes, gt.classes)


def test_perception_feeds_bev_and_its_map():
    perception, predictor = FakePerception(), EverythingRecording()
    env = ForecastingWrapper(make_env(), predictor, perception=perception, map_source="perception")
    steps = rollout(env, steps=2)
    assert perception.resets == 1 and perception.encodes == 3
    seen = predictor.seen[-1]
    assert seen.bev.shape == (8, 10, 5) and seen.cameras.images.shape[0] == 6
    assert seen.vector_map.instance_ids.tolist() == [7] and seen.vector_map.laplace_scale is not None
    assert env.last_timings["encode"] > 0 and env.last_timings["decode"] > 0


def test_map_uncertainty_is_stripped_unless_asked_and_zero_on_gt():
    perception, with_map = FakePerception(), MapRecording()
    rollout(ForecastingWrapper(make_env(), with_map, perception=perception, map_source="perception"), steps=1)
    assert with_map.seen[-1].vector_map.laplace_scale is None

    class Uncertain(Recording):
        requires = frozenset({"history", "map_uncertainty"})

    uncertain = Uncertain()
    rollout(ForecastingWrapper(make_env(), uncertain), steps=1)
    vmap = uncertain.seen[-1].vector_map
    assert vmap.laplace_scale.shape == vmap.points.shape and not vmap.laplace_scale.any()


def test_configuration_errors():
    with pytest.raises(ValueError, match="map_source"):
        ForecastingWrapper(make_env(), Recording(), map_source="lidar")
    with pytest.raises(ValueError, match="needs a perception module"):
        ForecastingWrapper(make_env(), Recording(), map_source="perception")
    with pytest.raises(ValueError, match="BEV features"):
        ForecastingWrapper(make_env(), EverythingRecording())
    with pytest.raises(ValueError, match="gt_map=False"):
        ForecastingWrapper(gym.make("bevenv/Roundabout-v0", gt_map=False), MapRecording())


def _broken(fault):
    def predict(self, inputs):
        return fault(constant_velocity(inputs))

    return type("Broken", (Predictor,), {"name": "broken_stub", "predict": predict})()


@pytest.mark.parametrize("fault, message", [
    (lambda f: replace(f, probabilities=f.probabilities * 2), "sum to"),
    (lambda f: replace(f, track_ids=f.track_ids + 100), "do not match"),
    (lambda f: replace(f, trajectories=np.full_like(f.trajectories, np.nan)), "non-finite"),
])
def test_bad_forecast_is_refused_naming_the_predictor(fault, message):
    env = ForecastingWrapper(make_env(), _broken(fault))
    with pytest.raises(ForecastError, match=f"'broken_stub'.*{message}"):
        rollout(env, steps=1)


@pytest.mark.parametrize("env_id", bevenv.ENV_IDS)
def test_check_env_passes_on_the_wrapped_env_and_its_spec_rebuilds_it(env_id):
    from gymnasium.utils.env_checker import check_env

    env = ForecastingWrapper(gym.make(env_id, image_size=(32, 16)), "constant_velocity")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
        rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, ForecastingWrapper) and rebuilt.predictor_name == "constant_velocity"
    _, info = rebuilt.reset(seed=0)
    assert isinstance(info["forecast"], Forecast)
    env.close()
    rebuilt.close()


def test_lane_following_is_refused_behind_a_map_model_without_centerlines():
    three_classes = FakePerception()
    three_classes.map_classes = (0, 1, 2)
    with pytest.raises(ValueError, match="lane_following.*centerline.*decodes only divider, boundary, ped_crossing"):
        ForecastingWrapper(make_env(), "lane_following", perception=three_classes, map_source="perception")
    ForecastingWrapper(make_env(), "lane_following", perception=three_classes, map_source="gt")  # the GT map has them
    three_classes.map_classes = (0, 1, 2, 3)
    ForecastingWrapper(make_env(), "lane_following", perception=three_classes, map_source="perception")
