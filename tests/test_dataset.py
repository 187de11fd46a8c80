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
