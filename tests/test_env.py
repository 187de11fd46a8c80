import hashlib
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import bevenv
from bevenv.camera import NUSCENES_CAMERAS, CameraRig
from bevenv.types import HISTORY_STEPS


@pytest.mark.parametrize("env_id", bevenv.ENV_IDS)
def test_check_env(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    env.close()


_DIGEST = """
import hashlib, sys, gymnasium as gym, numpy as np, bevenv
env = gym.make(sys.argv[1], depth=True)
obs, _ = env.reset(seed=7, options=eval(sys.argv[2]))
h = hashlib.sha256()
def add(o):
    for k in sorted(o):
        add(o[k]) if isinstance(o[k], dict) else h.update(np.ascontiguousarray(o[k]).tobytes())
add(obs)
for _ in range(15):
    obs, *_ = env.step(1)
    add(obs)
print(h.hexdigest())
"""


@pytest.mark.parametrize("env_id, options", [("bevenv/Intersection-v0", None), ("bevenv/Town-v0", {"map_seed": 19})])
def test_same_seed_same_bytes_in_fresh_processes(env_id, options):
    digests = set()
    for hash_seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        out = subprocess.run([sys.executable, "-c", _DIGEST, env_id, repr(options)], capture_output=True, text=True, env=env, check=True)
        digests.add(out.stdout.strip().splitlines()[-1])
    assert len(digests) == 1


def test_ten_hertz_timestamps_and_stable_track_ids():
    env = gym.make("bevenv/Intersection-v0")
    obs, info = env.reset(seed=3)
    seen = {}
    for t in range(1, 40):
        obs, _, terminated, truncated, info = env.step(1)
        assert info["step"] == t and np.isclose(obs["timestamp"], 0.1 * t)
        ws = bevenv.world.WorldState.from_dict(info["world_state"])
        assert ws.track_ids[0] == 0 and len(set(ws.track_ids)) == len(ws.track_ids)
        for tid, xy in zip(ws.track_ids, ws.xy):
            if tid in seen:  # the same id is the same vehicle: it moved less than 3 m in 0.1 s
                assert np.linalg.norm(xy - seen[tid]) < 3.0
            seen[tid] = xy
        if terminated or truncated:
            break
    sim = env.unwrapped.simulator.config
    assert sim["policy_frequency"] == sim["simulation_frequency"] == 10
    env.close()


def test_history_masks_for_late_agents():
    env = gym.make("bevenv/Intersection-v0")
    obs, _ = env.reset(seed=0)
    a = obs["agents"]
    assert a["track_ids"][0] == 0
    assert a["valid"][0, -1] and not a["valid"][0, :-1].any()  # one step seen so far
    for _ in range(25):
        obs, *_ = env.step(1)
    a = obs["agents"]
    present = a["track_ids"] >= 0
    assert a["valid"][0].all()
    np.testing.assert_allclose(a["xy"][0, -1], 0.0, atol=1e-5)
    np.testing.assert_allclose(a["heading"][0, -1], np.pi / 2, atol=1e-5)
    assert (a["valid"][present, -1]).all() and not a["valid"][~present].any()
    # Valid steps are contiguous up to now: a track is seen from its first step on.
    for row in a["valid"][present]:
        first = np.argmax(row)
        assert row[first:].all()
    env.close()


def test_options_gt_map_depth_cameras_action():
    env = gym.make("bevenv/Highway-v0", gt_map=False, depth=True, cameras=["CAM_FRONT", "CAM_BACK"],
                   image_size=(64, 32), action="continuous")
    obs, _ = env.reset(seed=0)
    assert "map" not in obs
    assert obs["cameras"]["images"].shape == (2, 32, 64, 3) and obs["cameras"]["depth"].shape == (2, 32, 64)
    assert isinstance(env.action_space, gym.spaces.Box)
    env.step(np.zeros(env.action_space.shape, np.float32))
    env.close()
    rig = CameraRig((NUSCENES_CAMERAS[0],), image_size=(40, 20))
    env = gym.make("bevenv/Highway-v0", cameras=rig, image_size=(48, 24))
    assert env.observation_space["cameras"]["images"].shape == (1, 24, 48, 3)
    env.close()


def test_highway_options_pass_through():
    env = gym.make("bevenv/Highway-v0", highway_config={"vehicles_count": 3, "lanes_count": 2})
    env.reset(seed=0)
    assert len(env.unwrapped.world_state.track_ids) <= 4
    assert len(env.unwrapped.geometry.lanes) == 2
    env.close()


def test_bad_input_errors_list_what_is_accepted():
    with pytest.raises(ValueError, match="Roundabout"):
        bevenv.env.BevEnv("Parking")
    with pytest.raises(ValueError, match="CAM_FRONT"):
        gym.make("bevenv/Highway-v0", cameras=["CAM_TOP"])
    with pytest.raises(ValueError, match="nuscenes"):
        gym.make("bevenv/Highway-v0", cameras=42)
    with pytest.raises(ValueError, match="accepted: .*image_size"):
        gym.make("bevenv/Highway-v0", camera_count=3)
    with pytest.raises(ValueError, match="vehicles_count"):
        gym.make("bevenv/Highway-v0", highway_config={"vehicle_count": 3})
    with pytest.raises(ValueError, match="10 Hz"):
        gym.make("bevenv/Highway-v0", highway_config={"policy_frequency": 5})
    with pytest.raises(ValueError, match="discrete"):
        gym.make("bevenv/Highway-v0", action="joystick")
    with pytest.raises(ValueError, match="image_size"):
        gym.make("bevenv/Highway-v0", image_size=(3, 3))
    bad_options = {"depth": "yes", "gt_map": "no", "agent_radius": -5, "image_size": "160x96", "max_agents": 2.5,
                   "x_range": (5, 10), "y_range": "wide", "max_world_vehicles": 0, "substeps": True}
    for name, value in bad_options.items():
        with pytest.raises(ValueError, match=name):
            gym.make("bevenv/Highway-v0", **{name: value})
    env = gym.make("bevenv/Highway-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Discrete"):
        env.unwrapped.step(17)
    with pytest.raises(ValueError, match="Discrete"):
        env.unwrapped.step("left")
    env.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("env_id", bevenv.ENV_IDS)
def test_make_vec_stacks_world_states_of_different_sizes(env_id, mode):
    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode, image_size=(32, 16), max_world_vehicles=64)
    obs, info = envs.reset(seed=[0, 5])
    assert obs["cameras"]["images"].shape == (2, 6, 16, 32, 3)
    for _ in range(3):
        obs, reward, terminated, truncated, info = envs.step(np.ones(2, np.int64) if envs.single_action_space.shape == ()
                                                              else np.zeros((2, *envs.single_action_space.shape), np.float32))
    ws = info["world_state"]
    assert reward.shape == (2,) and ws["track_ids"].shape == (2, 64)
    for i in range(2):
        state = bevenv.world.WorldState.from_dict({k: v[i] for k, v in ws.items() if not k.startswith("_")})
        assert len(state.track_ids) == ws["count"][i] and state.track_ids[0] == 0 and (ws["track_ids"][i, ws["count"][i]:] == -1).all()
    envs.close()


def test_world_state_padding_round_trip():
    env = gym.make("bevenv/Highway-v0", max_world_vehicles=30)
    _, info = env.reset(seed=0)
    state = env.unwrapped.world_state
    assert info["world_state"]["xy"].shape == (30, 2) and info["world_state"]["count"] == state.num_vehicles
    back = bevenv.world.WorldState.from_dict(info["world_state"])
    for name in ("track_ids", "xy", "heading", "velocity", "size", "crashed"):
        np.testing.assert_array_equal(getattr(back, name), getattr(state, name))
    with pytest.raises(ValueError, match="max_world_vehicles"):
        state.as_dict(pad_to=3)
    env.close()


def test_record_video_writes_the_mosaic(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(gym.make("bevenv/Roundabout-v0", render_mode="rgb_array"), str(tmp_path),
                      episode_trigger=lambda _: True, disable_logger=True)
    env.reset(seed=0)
    for _ in range(12):
        env.step(1)
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 10_000


def test_autopilot_drives_the_ego_whatever_the_action():
    runs = []
    for action in (0, 4):  # LANE_LEFT vs SLOWER: ignored under the autopilot
        env = gym.make("bevenv/Highway-v0", ego="autopilot")
        env.reset(seed=1)
        for _ in range(30):
            obs, *_ = env.step(action)
        runs.append(obs["ego_pose"].copy())
        assert obs["agents"]["track_ids"][0] == 0
        env.close()
    np.testing.assert_array_equal(runs[0], runs[1])
    with pytest.raises(ValueError, match="autopilot"):
        gym.make("bevenv/Highway-v0", ego="robot")
