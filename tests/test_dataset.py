import json

import gymnasium as gym
import numpy as np
import pytest

from bevenv import frames
from bevenv.dataset import DatasetSpec, FrameDataset, future_trajectories, generate, shard_name
from bevenv.world import WorldState

SPEC = DatasetSpec(("Roundabout",), episodes=2, max_steps=40, env_options={"ego": "autopilot"})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    generate(root, SPEC, progress=False)
    return root


def test_frames_match_the_env(dataset):
    ds = FrameDataset(dataset)
    assert len(ds) == 80
    env = gym.make("bevenv/Roundabout-v0", ego="autopilot")
    obs, info = env.reset(seed=SPEC.shards()[0][1])
    states = [WorldState.from_dict(info["world_state"])]
    observations = [obs]
    for _ in range(39):
        obs, *_, info = env.step(1)
        observations.append(obs)
        states.append(WorldState.from_dict(info["world_state"]))
    for t in (0, 7, 39):
        frame = ds[t]
        np.testing.assert_array_equal(frame["images"], observations[t]["cameras"]["images"])  # PNG is lossless
        np.testing.assert_array_equal(frame["agents_xy"], observations[t]["agents"]["xy"])
        np.testing.assert_array_equal(frame["map_points"], observations[t]["map"]["points"])
        np.testing.assert_allclose(frame["ego_pose"], observations[t]["ego_pose"])
        # The intent ground truth of each agent row is the world state's for that track.
        ids = frame["agents_track_ids"]
        rows = states[t].index_of(ids[ids >= 0])
        for cue in ("signal", "indicator_lit", "braking", "next_turn"):
            np.testing.assert_array_equal(frame[f"agents_{cue}"][ids >= 0], getattr(states[t], cue)[rows])
            assert not frame[f"agents_{cue}"][ids < 0].any()
    # Futures: the ego's next position, seen from the frame at t; padding rows never valid.
    frame = ds[5]
    assert frame["future_valid"][0].all()
    to_ego = frames.world_to_ego_matrix(states[5].xy[0], states[5].heading[0])
    np.testing.assert_allclose(frame["future_xy"][0, 0], frames.apply(to_ego, states[6].xy[0]), atol=1e-4)
    assert not frame["future_valid"][frame["agents_track_ids"] < 0].any()
    env.close()


def test_future_trajectories_hand_worked():
    def state(step, xy):
        return WorldState(step, np.array([0, 5]), np.array(xy, float), np.zeros(2), np.zeros((2, 2)), np.ones((2, 2)), np.zeros(2, bool))

    # Ego at the origin heading +x; track 5 two metres to its right (world +y), moving ahead.
    states = [state(0, [[0, 0], [0, 2]]), state(1, [[0, 0], [1, 2]]), state(2, [[0, 0], [2, 2]])]
    states.append(WorldState(3, np.array([0]), np.zeros((1, 2)), np.zeros(1), np.zeros((1, 2)), np.ones((1, 2)), np.zeros(1, bool)))
    xy, valid = future_trajectories(states, 0, np.array([5, -1]), steps=3)
    np.testing.assert_allclose(xy[0, :2], [[2.0, 1.0], [2.0, 2.0]])  # ego frame: x right, y forward
    assert valid[0].tolist() == [True, True, False]  # track 5 is gone at step 3
    assert not valid[1].any()


def test_resume_after_interrupt_and_spec_guard(dataset, tmp_path):
    root = tmp_path / "ds"
    generate(root, SPEC, progress=False)
    first = root / shard_name(*SPEC.shards()[0])
    before = first.read_bytes()
    second = root / shard_name(*SPEC.shards()[1])
    second.unlink()  # an interrupted run: one shard missing, a partial temp file left
    (root / (second.name + ".tmp")).write_bytes(b"partial")
    mtime = first.stat().st_mtime_ns
    generate(root, SPEC, progress=False)
    assert second.exists() and not list(root.glob("*.tmp"))
    assert first.stat().st_mtime_ns == mtime and first.read_bytes() == before  # left alone
    assert (dataset / second.name).read_bytes() == second.read_bytes()  # deterministic
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["spec"]["split"] == "train" and "highway-env" in manifest["packages"]
    with pytest.raises(ValueError, match="another spec"):
        generate(root, DatasetSpec(("Roundabout",), episodes=3, max_steps=40), progress=False)


def test_splits_are_disjoint_and_bad_specs_refused():
    seeds = {split: {s for _, s in DatasetSpec(("Highway",), episodes=50, split=split).shards()} for split in ("train", "val", "test")}
    assert not (seeds["train"] & seeds["val"]) and not (seeds["val"] & seeds["test"]) and not (seeds["train"] & seeds["test"])
    with pytest.raises(ValueError, match="split"):
        DatasetSpec(("Highway",), episodes=1, split="holdout")
    with pytest.raises(ValueError, match="Roundabout"):
        DatasetSpec(("Parking",), episodes=1)


TINY = {"ego": "autopilot", "image_size": [32, 16]}


def test_town_datasets_draw_disjoint_maps_from_their_own_split(tmp_path):
    from bevenv.town.splits import split_of

    scenario = {"train": "Town", "val": "TownVal", "test": "TownTest"}
    made = {}
    for split, name in scenario.items():
        spec = DatasetSpec((name,), episodes=2, split=split, max_steps=2, env_options=TINY)
        manifest = generate(tmp_path / split, spec, progress=False)
        made[split] = manifest["shards"]
        assert all(split_of(e["map_seed"]) == split for e in manifest["shards"])
        # the manifest names the map each episode ran on
        shard_maps = [int(s.read(("map_seed",))["map_seed"]) for s in FrameDataset(tmp_path / split)._shards]
        assert shard_maps == [e["map_seed"] for e in manifest["shards"]]
    maps = {split: {e["map_seed"] for e in shards} for split, shards in made.items()}
    seeds = {split: {e["seed"] for e in shards} for split, shards in made.items()}
    assert all(len(m) == 2 for m in maps.values())  # a new map every episode
    for a, b in (("train", "val"), ("val", "test"), ("train", "test")):
        assert not maps[a] & maps[b] and not seeds[a] & seeds[b]
    assert maps["train"] == {0, 1} and maps["val"] == {8, 18} and maps["test"] == {9, 19}


@pytest.mark.parametrize("scenario, split, other", [("Town", "test", "train"), ("Town", "val", "train"),
                                                     ("TownTest", "train", "test"), ("TownVal", "test", "val")])
def test_a_dataset_refuses_town_maps_of_another_split(scenario, split, other):
    with pytest.raises(ValueError, match=f"a {split} dataset may not hold {scenario}: .* of the {other} split"):
        DatasetSpec(("Roundabout", scenario), episodes=1, split=split)
    # a fixed map seed of another split is refused too
    with pytest.raises(ValueError, match="map 19 of the test split"):
        DatasetSpec(("Town",), episodes=1, env_options={"highway_config": {"map_seed": 19}})


def test_per_scenario_counts_and_only_some_scenarios_now(tmp_path):
    spec = DatasetSpec(("Roundabout", "Town"), episodes=(1, 2), max_steps=2, env_options=TINY)
    assert spec.shards() == [("Roundabout", 0), ("Town", 0), ("Town", 1)]
    generate(tmp_path, spec, progress=False, only=["Roundabout"])
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == ["Roundabout-00000000.npz"]
    manifest = generate(tmp_path, spec, progress=False)  # the rest, same manifest
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == sorted(e["file"] for e in manifest["shards"])
    assert json.loads((tmp_path / "manifest.json").read_text())["spec"]["episodes"] == [1, 2]
    with pytest.raises(ValueError, match="not scenarios of this dataset"):
        generate(tmp_path, spec, progress=False, only=["Intersection"])
    for bad in ((1,), (1, 0)):
        with pytest.raises(ValueError, match="episodes"):
            DatasetSpec(("Roundabout", "Town"), episodes=bad)


def test_a_resume_refuses_shards_made_on_other_maps(tmp_path):
    spec = DatasetSpec(("Town",), episodes=1, max_steps=2, env_options=TINY)
    generate(tmp_path, spec, progress=False)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["shards"][0].pop("map_seed")  # as written before Town drew its maps from the split
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="other maps"):
        generate(tmp_path, spec, progress=False)
