"""Batched perception across environments: per env the same as one env at a time."""

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from bevenv.agents.perception.batch import BatchedPerception
from bevenv.agents.perception.runtime import MapPerception
from bevenv.camera import CameraRig
from bevenv.eval.batched import run_tasks_batched
from bevenv.eval.runner import EpisodeTask, evaluate
from bevenv.types import CameraFrame

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "streammapnet.pt"  # temporal: memory per env matters


def _frames(envs: int, steps: int):
    rig = CameraRig().with_size((160, 96))  # the model's own size: no resizing
    rng = np.random.default_rng(0)
    w, h = rig.image_size
    frames = [[CameraFrame(rng.integers(0, 256, (6, h, w, 3), dtype=np.uint8), rig.intrinsics(), rig.cam_to_ego(), rig.names)
               for _ in range(steps)] for _ in range(envs)]
    poses = [[np.array([3.0 * e, 1.5 * t, 0.1 * e]) for t in range(steps)] for e in range(envs)]
    return frames, poses


def _close(a, b):
    torch.testing.assert_close(torch.as_tensor(a), torch.as_tensor(b), rtol=1e-4, atol=1e-4)


def test_encode_many_keeps_a_memory_per_slot_and_resets_one():
    frames, poses = _frames(3, 3)
    alone = [MapPerception(CHECKPOINT) for _ in range(3)]
    batched = MapPerception(CHECKPOINT)
    for t in range(3):
        if t == 2:  # env 1 starts a new episode
            alone[1].reset()
            batched.reset_slot(1)
        expected = [alone[e].encode(frames[e][t], poses[e][t]) for e in range(3)]
        got = batched.encode_many([frames[e][t] for e in range(3)], [poses[e][t] for e in range(3)], [0, 1, 2])
        for e in range(3):
            _close(got[e], expected[e])
        maps = batched.decode_many(got)
        for e in range(3):
            one = alone[e].decode(expected[e])
            _close(maps[e].points, one.points)
            np.testing.assert_array_equal(maps[e].classes, one.classes)
    # the memory mattered: without it (a fresh slot), the BEV differs
    fresh = MapPerception(CHECKPOINT).encode(frames[0][2], poses[0][2])
    assert np.abs(fresh - got[0]).max() > 1e-2


def test_encode_many_refuses_repeated_slots():
    frames, poses = _frames(2, 1)
    with pytest.raises(ValueError, match="distinct slot"):
        MapPerception(CHECKPOINT).encode_many([frames[0][0], frames[1][0]], [poses[0][0], poses[1][0]], [0, 0])


def test_threads_get_one_batched_call_per_step():
    frames, poses = _frames(2, 3)
    batch = BatchedPerception(MapPerception(CHECKPOINT))
    out = {}

    def run(e):
        view = batch.slot(e)
        view.reset()
        out[e] = [view.decode(view.encode(frames[e][t], poses[e][t])) for t in range(3)]
        batch.leave(e)

    threads = [threading.Thread(target=run, args=(e,)) for e in range(2)]
    for e in range(2):
        batch.join(e)
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert batch.calls == {"encode": 3, "decode": 3} and batch.items == {"encode": 6, "decode": 6}
    alone = MapPerception(CHECKPOINT)
    for e in range(2):
        alone.reset()
        for t in range(3):
            _close(out[e][t].points, alone.decode(alone.encode(frames[e][t], poses[e][t])).points)


def test_a_slot_outside_an_episode_is_refused():
    batch = BatchedPerception(MapPerception(CHECKPOINT))
    frames, poses = _frames(1, 1)
    with pytest.raises(RuntimeError, match="join"):
        batch.slot(0).encode(frames[0][0], poses[0][0])


def test_batched_tasks_need_one_checkpoint():
    tasks = [EpisodeTask("Intersection", 0, 0, ("constant_velocity",), 2, perception=None)] * 2
    with pytest.raises(ValueError, match="one perception checkpoint"):
        next(run_tasks_batched(tasks, {}, 2))


def test_batched_evaluation_gives_the_same_records(tmp_path):
    kwargs = dict(episodes=2, steps=3, perception=str(CHECKPOINT), progress=False)
    one = evaluate(["Intersection"], ["constant_velocity", "hivt"], out=tmp_path / "one", **kwargs)
    two = evaluate(["Intersection"], ["constant_velocity", "hivt"], out=tmp_path / "two", batch_envs=2, **kwargs)
    key = lambda r: (r["seed"], r["predictor"], r["protocol"])
    a = {key(r): json.dumps(r["metrics"], sort_keys=True) for r in one.records}
    b = {key(r): json.dumps(r["metrics"], sort_keys=True) for r in two.records}
    assert len(a) == 2 * 2 * len({r["protocol"] for r in one.records}) and a == b


def test_batch_envs_needs_perception_and_one_process(tmp_path):
    with pytest.raises(ValueError, match="needs a perception checkpoint"):
        evaluate(["Intersection"], ["constant_velocity"], episodes=2, steps=2, out=tmp_path, batch_envs=2, progress=False)
    with pytest.raises(ValueError, match="workers=1"):
        evaluate(["Intersection"], ["constant_velocity"], episodes=2, steps=2, out=tmp_path, batch_envs=2, workers=2,
                 perception=str(CHECKPOINT), progress=False)
