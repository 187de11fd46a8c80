"""tracks="visible": histories hold only what the cameras show, optionally noisy."""

import numpy as np
import pytest

from bevenv.detections import observed_state, visible_vehicles
from bevenv.env import BevEnv
from bevenv.world import WorldState


def _state(n):
    return WorldState(4, np.arange(n), np.arange(2 * n, dtype=float).reshape(n, 2), np.zeros(n), np.zeros((n, 2)),
                      np.tile([5.0, 2.0], (n, 1)), np.zeros(n, bool))


def test_hidden_vehicles_are_dropped_and_the_ego_kept():
    s = _state(4)
    kept = observed_state(s, np.array([False, True, False, True]), 0.0, 0.0, np.random.default_rng(0))
    np.testing.assert_array_equal(kept.track_ids, [0, 1, 3])
    np.testing.assert_array_equal(kept.xy, s.xy[[0, 1, 3]])
    assert kept.category.shape == (3,)


def test_noise_spares_the_ego_and_has_the_asked_spread():
    s = _state(2001)
    noisy = observed_state(s, np.ones(2001, bool), 0.5, 0.1, np.random.default_rng(0))
    np.testing.assert_array_equal(noisy.xy[0], s.xy[0])
    err = noisy.xy[1:] - s.xy[1:]
    assert abs(err.std() - 0.5) < 0.03 and abs((noisy.heading[1:] - s.heading[1:]).std() - 0.1) < 0.006


def test_visibility_takes_the_best_camera():
    counts = np.array([[0, 12, 3], [9, 0, 4]])  # 2 cameras x 3 boxes (vehicles 1-2, then an obstacle)
    np.testing.assert_array_equal(visible_vehicles(counts, 3, 10), [True, False, True])  # best 9 and 12 pixels


def test_visible_tracks_drop_hidden_steps_but_score_the_truth():
    kw = dict(ego="autopilot", highway_config={"vehicles_count": 30})
    gt, vis = BevEnv("Highway", **kw), BevEnv("Highway", tracks="visible", visible_pixels=10, **kw)
    obs_gt, info_gt = gt.reset(seed=1)
    obs_vis, info_vis = vis.reset(seed=1)
    for _ in range(5):
        obs_gt, *_, info_gt = gt.step(1)
        obs_vis, *_, info_vis = vis.step(1)
    np.testing.assert_array_equal(info_gt["world_state"]["xy"], info_vis["world_state"]["xy"])  # the truth is untouched
    valid_gt, valid_vis = obs_gt["agents"]["valid"], obs_vis["agents"]["valid"]
    np.testing.assert_array_equal(valid_vis[0], valid_gt[0])  # the ego: every step since the reset
    assert valid_vis.sum() < valid_gt.sum()  # some vehicles are hidden behind others or out of view
    # Every valid step left is a real position of that vehicle (no noise asked for).
    ids_gt = list(obs_gt["agents"]["track_ids"])
    for row, tid in enumerate(obs_vis["agents"]["track_ids"]):
        if tid >= 0 and valid_vis[row, -1]:
            np.testing.assert_allclose(obs_vis["agents"]["xy"][row, -1], obs_gt["agents"]["xy"][ids_gt.index(tid), -1], atol=1e-5)


@pytest.mark.parametrize("option, value, words", [
    ("tracks", "seen", "tracks must be one of"), ("visible_pixels", 0, "visible_pixels must be a positive integer"),
    ("detection_sigma", -0.1, "detection_sigma must be a finite number >= 0"),
])
def test_bad_track_options_are_named(option, value, words):
    with pytest.raises(ValueError, match=words):
        BevEnv("Highway", **{option: value})
