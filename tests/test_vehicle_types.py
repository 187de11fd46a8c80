"""Cars, vans, trucks and buses: sizes, categories, and colours that never look like road."""

import numpy as np
import pytest

from bevenv import vehicle_types
from bevenv.env import BevEnv
from bevenv.render import palette


def _env(**kw):
    return BevEnv("Highway", cameras=["CAM_FRONT"], image_size=(32, 32), ego="autopilot", **kw)


def test_mixed_traffic_has_every_category_in_its_ranges():
    env = _env(vehicle_mix="mixed", highway_config={"vehicles_count": 40})
    cats, crashed_at_start = [], 0
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        s = env.world_state
        crashed_at_start += int(s.crashed.sum())
        assert s.category[0] == vehicle_types.CAR and tuple(s.size[0]) == (5.0, 2.0)  # the ego stays highway-env's car
        for k, (length, width), height in zip(s.category[1:], s.size[1:], s.height[1:]):
            c = vehicle_types.CATEGORIES[k]
            assert c.length[0] <= length <= c.length[1] and c.width[0] <= width <= c.width[1] and c.height[0] <= height <= c.height[1]
        cats += s.category.tolist()
        # The observation's agents carry the same category as the world state.
        a = obs["agents"]
        present = a["track_ids"] >= 0
        np.testing.assert_array_equal(a["category"][present], s.category[s.index_of(a["track_ids"][present])])
    assert set(cats) == {0, 1, 2, 3}
    assert crashed_at_start == 0  # a long vehicle never appears on top of another


def test_cars_only_by_default():
    env = _env()
    env.reset(seed=0)
    s = env.world_state
    assert (s.category == vehicle_types.CAR).all() and (s.size == (5.0, 2.0)).all() and (s.height == 1.5).all()


def test_categories_repeat_with_the_seed():
    def draw():
        env = _env(vehicle_mix="mixed")
        env.reset(seed=11)
        for _ in range(5):
            env.step(1)
        s = env.world_state
        return np.c_[s.track_ids, s.category, s.size, s.height]

    np.testing.assert_array_equal(draw(), draw())


def test_bad_mix_is_named():
    with pytest.raises(ValueError, match=r"vehicle_mix must be one of \['cars', 'mixed'\]"):
        _env(vehicle_mix="trucks")


def test_body_colours_never_match_the_ground():
    for colour in palette.VEHICLES:
        for ground in (palette.ASPHALT, palette.GRASS):
            assert np.abs(np.subtract(colour, ground)).max() >= 40, (colour, ground)
