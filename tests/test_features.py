"""cache-features decodes each frame as the model reaches it, never the episode's images at once."""

import weakref

import numpy as np
import pytest
import torch

from bevenv.agents.perception.features import FeatureSpec, episode_features, sample_steps
from bevenv.agents.perception.model import MapModel
from bevenv.agents.perception.runtime import MapPerception
from bevenv.dataset import DatasetSpec, FrameDataset, generate
from perception_tiny import one_thread, tiny  # noqa: F401  (one_thread: autouse fixture)


class CountingFrames:
    """A FrameDataset that records which frames were decoded, and how many frames' images
    were alive at once."""

    def __init__(self, frames: FrameDataset):
        self.frames, self.decoded, self.alive, self.most_alive = frames, [], 0, 0

    def step_of(self, i: int) -> int:
        return self.frames.step_of(i)

    def __getitem__(self, i: int) -> dict:
        frame = self.frames[i]
        self.decoded.append(i)
        self.alive += 1
        self.most_alive = max(self.most_alive, self.alive)
        weakref.finalize(frame["images"], self._dropped)
        return frame

    def _dropped(self) -> None:
        self.alive -= 1


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    root = tmp_path_factory.mktemp("featds")
    generate(root, DatasetSpec(("Intersection",), episodes=1, max_steps=52,
                               env_options={"image_size": [64, 32], "ego": "autopilot"}), progress=False)
    frames = FrameDataset(root, cache_shards=1)
    (_, rows), = frames.episodes()
    return frames, rows


@pytest.mark.parametrize("name", ["maptr", "maptrv2"])  # temporal, single-frame
def test_frames_are_decoded_once_in_order_and_one_at_a_time(episode, name):
    frames, rows = episode
    torch.manual_seed(0)
    cfg = tiny(name)
    perception = MapPerception({"config": cfg.to_dict(), "model": MapModel(cfg).state_dict(), "step": 0}, threads=1)
    counting = CountingFrames(frames)
    out = episode_features(perception, counting, rows, FeatureSpec("unused.pt"))
    keep = sample_steps(np.array([frames.step_of(i) for i in rows]), 2)
    assert out["frame"].tolist() == keep.tolist() and len(out["bev"]) == len(keep) == 2
    # temporal models encode every frame in order up to the last sample; single-frame ones only the samples
    expected = rows[: keep[-1] + 1] if cfg.temporal_model else [rows[j] for j in keep]
    assert len(rows) == 52 and keep.tolist() == [19, 21]
    assert counting.decoded == list(expected)
    assert counting.most_alive <= 2  # the frame being encoded (and the previous, until it is dropped)
