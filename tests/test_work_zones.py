"""Work zones: off by default in the stock scenarios (bit-identical to before), on in Town,
seen by traffic, drawn by the cameras, listed in the world state, never in the GT map."""

import hashlib
import json
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import bevenv  # noqa: F401
from bevenv import work_zones as zoning
from bevenv.env import BevEnv
from bevenv.town.traffic import TownIDM, TownRoad
from bevenv.world import WorldState

SMALL = (32, 16)


def _episode_digest(scenario: str, seed: int, steps: int, reset_options=None, **options) -> str:
    """sha256 of the world states (track ids, poses, velocities, cues) of every step and the
    images and GT map of every tenth."""
    env = gym.make(f"bevenv/{scenario}-v0", ego="autopilot", image_size=(64, 32), **options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, info = env.reset(seed=seed, options=reset_options)
        h = hashlib.sha256()
        for t in range(steps):
            ws = info["world_state"]
            for k in ("track_ids", "xy", "heading", "velocity", "signal", "braking"):
                h.update(np.ascontiguousarray(ws[k]).tobytes())
            if t % 10 == 0:
                h.update(obs["cameras"]["images"].tobytes())
                h.update(obs["map"]["points"].tobytes())
            obs, _, term, trunc, info = env.step(1)
            if term or trunc:
                break
    return h.hexdigest()[:16]


# Digests of 40 steps of episode seed 3 written by the code before work zones existed
# (commit b07474d, /tmp/wt12_digest.py), with highway-env 1.10's traffic. Merge's is of its
# 30 m/s lanes (issue 15; merge-v0's 20 m/s gave 048375f57aea6cf1): highway-env's IDM caps
# its desired speed at the lane's limit, so the traffic no longer brakes from 30 to 20 m/s.
BEFORE_WORK_ZONES = {"Highway": "8d61526898960fde", "Merge": "78d97d134e904653", "Exit": "0878177add0f4361",
                     "Town": "3151312074dcb3c5"}


@pytest.mark.parametrize("scenario", ["Highway", "Merge", "Exit"])
def test_stock_scenarios_are_unchanged_by_default(scenario):
    assert _episode_digest(scenario, 3, 40) == BEFORE_WORK_ZONES[scenario]


def test_town_without_work_zones_is_unchanged():
    # On map seed 0, the one every Town episode drove before Town drew its maps from the train split.
    assert _episode_digest("Town", 3, 40, {"map_seed": 0}, work_zones=0.0) == BEFORE_WORK_ZONES["Town"]


def test_defaults_off_in_stock_on_in_town():
    for name in ("Highway", "Merge", "Exit", "Roundabout"):
        assert BevEnv(name, image_size=SMALL)._zone_rate == 0.0
    for name in ("Town", "TownTest"):
        assert BevEnv(name, image_size=SMALL)._zone_rate == zoning.TOWN_RATE
    counts = []
    env = BevEnv("TownTest", image_size=SMALL)
    for seed in range(3):
        _, info = env.reset(seed=seed)
        counts.append(int(info["world_state"]["zone_count"]))
    assert sum(counts) > 0, counts


def test_zones_draw_from_their_own_stream():
    """Placing zones consumes neither bevenv's generator nor highway-env's."""
    states = []
    for rate in (0.0, 5.0):
        env = BevEnv("Highway", image_size=SMALL, work_zones=rate)
        env.reset(seed=1)
        states.append((env.np_random.bit_generator.state, env.simulator.np_random.bit_generator.state,
                       env.simulator.road.np_random.bit_generator.state, len(env.work_zones)))
    assert states[0][3] == 0 and states[1][3] > 0
    assert states[0][:3] == states[1][:3]


def test_bad_rates_are_refused():
    for bad in (-1.0, "many", float("inf"), True):
        with pytest.raises(ValueError, match="work_zones"):
            BevEnv("Highway", work_zones=bad)
    with pytest.raises(ValueError, match="max_work_zones"):
        BevEnv("Highway", max_work_zones=0)


def _highway_with_zones(seed: int = 1, **highway):
    env = BevEnv("Highway", ego="autopilot", image_size=SMALL, work_zones=5.0, highway_config=highway)
    env.reset(seed=seed)
    return env


def test_traffic_leaves_the_closed_lane_and_never_enters_the_closure():
    """Dense two-lane traffic: nobody drives into a closed stretch or crashes; drivers that
    had to stop behind a closure get out and pass it."""
    env = _highway_with_zones(seed=1, lanes_count=2, vehicles_density=2.0, vehicles_count=30)
    chains = [zoning.LaneChain(env.simulator.road.network, z.lanes) for z in env.work_zones]
    assert chains
    stood, passed, upstream = set(), set(), set()
    for _ in range(400):
        env.step(1)
        for v in env.simulator.road.vehicles:
            assert not v.crashed
            for zone, chain in zip(env.work_zones, chains):
                s, r = chain.lanes[0].local_coordinates(v.position)
                beside = abs(r) < chain.width / 2
                assert not (beside and zone.start + zoning.TAPER / 2 - v.LENGTH / 2 < s < zone.end + v.LENGTH / 2 and abs(r) < 0.5 + v.WIDTH / 2), \
                    f"a vehicle at {v.position} overlaps the closure {zone}"
                if beside and s < zone.start:
                    upstream.add((v, zone))
                elif s > zone.end and (v, zone) in upstream:
                    passed.add(v)
            gap = zoning.closure_gap(v)
            if gap is not None and gap < 15 and v.speed < 0.5:
                stood.add(v)
    assert stood, "nobody had to stop: the test does not test stopping"
    assert stood & passed, "nobody who had to stop got past the closure"
    assert all(hasattr(v, "zone_aware") for v in env.simulator.road.vehicles)


def test_town_traffic_sees_the_closure():
    """Town's own neighbour search (TownRoad) finds the closure ahead of a driver on the
    closed lane, and a zone-aware Town driver brakes for it."""
    env = BevEnv("Town", image_size=SMALL)
    for seed in range(10):
        env.reset(seed=seed, options={"map_seed": seed})
        if env.work_zones:
            break
    road = env.simulator.road
    assert isinstance(road, TownRoad) and env.work_zones
    zone = env.work_zones[0]
    chain = zoning.LaneChain(road.network, zone.lanes)
    s = zone.start - 10.0
    driver = TownIDM(road, chain.position(s, 0.0), chain.heading_at(s), 10.0)
    driver.route = [(*driver.lane_index[:2], None)]
    road.vehicles.append(driver)
    zoning.make_zone_aware(road.vehicles)
    road.act()
    front, _ = road.neighbour_vehicles(driver, driver.lane_index)
    assert driver.lane_index == zone.lanes[0] and isinstance(front, zoning.ClosureBlock)
    assert driver.action["acceleration"] < -1.0


def test_world_state_lists_zones_with_padding():
    env = _highway_with_zones(seed=1)
    _, info = env.reset(seed=1)
    ws = info["world_state"]
    n = int(ws["zone_count"])
    assert n == len(env.work_zones) > 0
    assert ws["zone_start"].shape == (zoning.MAX_ZONES, 2) and ws["zone_outline"].shape == (zoning.MAX_ZONES, 2 * zoning.OUTLINE_POINTS, 2)
    assert not ws["zone_start"][n:].any()
    state = WorldState.from_dict(ws)
    assert state.num_zones == n
    for k, zone in enumerate(env.work_zones):
        lane = env.simulator.road.network.get_lane(zone.lanes[0])
        np.testing.assert_allclose(state.zone_start[k], lane.position(zone.start, 0.0))
        assert state.zone_length[k] == pytest.approx(zone.end - zone.start)
        assert state.zone_lane[k] == zone.lanes[0][2] and state.zone_width[k] == lane.width
        # the outline spans the lane's width: its first and last points lie on the two edges at the start
        assert np.linalg.norm(state.zone_outline[k, 0] - state.zone_outline[k, -1]) == pytest.approx(lane.width)
    # a state without zones keeps the old shape of the vehicle rows and has none
    assert WorldState.from_dict({k: v for k, v in ws.items() if not k.startswith("zone")}).num_zones == 0
    with pytest.raises(ValueError, match="max_work_zones"):
        state.as_dict(pad_to=256, zones_pad_to=n - 1)


def test_gt_map_does_not_hold_zones():
    maps = []
    for rate in (0.0, 5.0):
        env = BevEnv("Highway", image_size=SMALL, work_zones=rate)
        obs, _ = env.reset(seed=1)
        maps.append(obs["map"])
    for key in maps[0]:
        np.testing.assert_array_equal(maps[0][key], maps[1][key])


def _orange_pixels(images: np.ndarray) -> int:
    """Pixels of the cones' hue (shaded faces included): red well over green, green well over blue."""
    r, g, b = images.reshape(-1, 3).astype(int).T
    return int(((r > 100) & (r > 1.6 * g) & (g > 1.8 * b) & (g > 30)).sum())


def test_cameras_draw_zones_at_the_default_size():
    """The front camera sees the cones of a zone 20-40 m ahead at 160 x 96; without zones
    there is no orange in the images."""
    env = BevEnv("Highway", ego="autopilot", work_zones=5.0, highway_config={"vehicles_count": 1})
    obs, _ = env.reset(seed=1)
    ego = env.simulator.vehicle
    zone = min(env.work_zones, key=lambda z: z.start)
    lane = env.simulator.road.network.get_lane(zone.lanes[0])
    ego.position = np.array(lane.position(zone.start - 25.0, 0.0))
    ego.target_lane_index = zone.lanes[0]
    ego.on_state_update()
    obs, *_ = env.step(1)
    front = env.rig.names.index("CAM_FRONT")
    assert _orange_pixels(obs["cameras"]["images"][front]) >= 8
    plain = BevEnv("Highway", ego="autopilot", highway_config={"vehicles_count": 1})
    obs, _ = plain.reset(seed=1)
    assert _orange_pixels(obs["cameras"]["images"]) == 0


def test_zones_repeat_in_a_fresh_process():
    code = ("import warnings; warnings.simplefilter('ignore'); import json; from bevenv.env import BevEnv;"
            "e = BevEnv('Town', image_size=(32, 16)); out = []\n"
            "for s in range(4):\n    e.reset(seed=s); out.append([[list(map(list, z.lanes)), z.start, z.end, z.kind] for z in e.work_zones])\n"
            "print(json.dumps(out))")
    runs = [json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout) for _ in range(2)]
    assert runs[0] == runs[1] and any(runs[0])


def test_lane_chain_positions_run_on_across_roads():
    env = BevEnv("Merge", image_size=SMALL)
    env.reset(seed=0)
    network = env.simulator.road.network
    chain = zoning.LaneChain(network, (("a", "b", 0), ("b", "c", 0)))
    assert chain.length == pytest.approx(230.0 + 80.0)
    np.testing.assert_allclose(chain.position(10.0, 0.0), [10.0, 0.0])
    np.testing.assert_allclose(chain.position(240.0, 1.0), network.get_lane(("b", "c", 0)).position(10.0, 1.0))
    assert chain.covers(np.array([240.0, 0.5]), 200.0, 250.0) and not chain.covers(np.array([240.0, 0.5]), 0.0, 200.0)
    assert not chain.covers(np.array([240.0, 4.0]), 200.0, 250.0)  # the next lane over


def test_datasets_hold_the_zones_in_each_frame_s_ego_frame():
    from bevenv.dataset import DatasetSpec, rollout_shard

    spec = DatasetSpec(("Highway",), 1, max_steps=3, env_options={"image_size": SMALL, "work_zones": 5.0, "max_work_zones": 8})
    shard = rollout_shard(spec, "Highway", 1)
    env = BevEnv("Highway", image_size=SMALL, work_zones=5.0)
    obs, info = env.reset(seed=1)
    state = WorldState.from_dict(info["world_state"])
    n = state.num_zones
    assert shard["zone_mask"].shape == (3, 8) and shard["zone_mask"][0].sum() == n > 0
    assert shard["zone_outline"].shape == (3, 8, 2 * zoning.OUTLINE_POINTS, 2)
    from bevenv import frames
    to_ego = frames.world_to_ego_matrix(state.xy[0], state.heading[0])
    np.testing.assert_allclose(shard["zone_start"][0, :n], frames.apply(to_ego, state.zone_start), atol=1e-4)
    np.testing.assert_array_equal(shard["zone_lane"][0, :n], state.zone_lane)


def test_reference_planner_stops_behind_a_closure_on_its_lane():
    from bevenv.agents.planners import RouteProvider, make_planner
    from bevenv.planner import ActionSpec

    env = BevEnv("Highway", action="trajectory", image_size=SMALL, work_zones=5.0, highway_config={"vehicles_count": 1})
    env.reset(seed=1)
    zone = min(env.work_zones, key=lambda z: z.start)
    chain = zoning.LaneChain(env.simulator.road.network, zone.lanes)
    ego = env.simulator.vehicle
    # 150 m before the zone at 15 m/s (the reference looks 124 m along its lane)
    ego.position, ego.heading = np.array(chain.position(zone.start - 150.0, 0.0)), chain.heading_at(zone.start)
    ego.speed = ego.target_speed = 15.0
    ego.on_state_update()
    obs = env.unwrapped._observe({})[0]
    planner, routes = make_planner("reference"), RouteProvider()
    planner.setup(ActionSpec.from_env(env))
    planner.reset()
    assert len(routes(env)["closures"]) > 0
    for _ in range(180):
        obs, *_ = env.step(planner.act({**obs, "route": routes(env)}, None))
        assert not ego.crashed
    s, _ = chain.lanes[0].local_coordinates(ego.position)
    assert ego.speed < 0.5 and zone.start - 15.0 < s + ego.LENGTH / 2 < zone.start + zoning.TAPER / 2


def test_check_env_with_work_zones():
    from gymnasium.utils.env_checker import check_env

    check_env(BevEnv("Highway", image_size=SMALL, work_zones=5.0), skip_render_check=True)


def test_render_bench_times_every_variant_on_the_same_frames():
    from bevenv.eval.bench_sim import RENDER_VARIANTS, format_render_bench, run_render_bench

    rows = run_render_bench(steps=3)
    assert [r.variant for r in rows] == list(RENDER_VARIANTS)
    assert all(r.frames == 3 and r.median_ms > 0 and r.cpu_ms > 0 for r in rows)
    assert "load average" in format_render_bench(rows)
