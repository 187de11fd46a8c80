import dataclasses
import hashlib
import os
import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from bevenv.camera import project
from bevenv.env import BevEnv
from bevenv.gt_map import RoadGeometry
from bevenv.observation import vector_map
from bevenv.render import palette
from bevenv.scenarios import Scenario
from bevenv.town import InvalidMapError, TownConfig, check_map, generate_network, map_seeds, split_of
from bevenv.town.gallery import draw_gallery
from bevenv.town.sim import TownSimEnv
from bevenv.town.validity import lane_successors
from bevenv.types import MapClass

TOWN = Scenario("Town", "bevenv.town.sim:TownSimEnv", {"duration": 60})
_RAW = {"observation": {"type": "AttributesObservation", "attributes": []}}


def map_digest(town) -> str:
    h = hashlib.sha256()
    for a, targets in town.network.graph.items():
        for b, lanes in targets.items():
            for i, lane in enumerate(lanes):
                h.update(f"{a}|{b}|{i}|{type(lane).__name__}|{list(lane.line_types)}|{lane.priority}|".encode())
                h.update(np.array([*lane.position(0.0, 0.0), *lane.position(lane.length, 0.0), lane.width, lane.speed_limit]).tobytes())
    h.update(repr((town.sources, town.sinks, town.crossing_sites)).encode())
    return h.hexdigest()


_MAP_DIGEST = """
import sys; sys.path.insert(0, {tests!r})
from test_town import map_digest
from bevenv.town import generate_network
print(" ".join(map_digest(generate_network(s)) for s in (3, 9)))
"""


def test_generate_network_is_deterministic_in_any_process():
    here = " ".join(map_digest(generate_network(s)) for s in (3, 9))
    assert here == " ".join(map_digest(generate_network(s)) for s in (3, 9))
    code = _MAP_DIGEST.format(tests=os.path.dirname(__file__))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=dict(os.environ, PYTHONHASHSEED="12345"))
    assert out.stdout.split() == here.split()


def test_generated_maps_are_valid_or_refused():
    valid = 0
    for seed in range(20):
        try:
            town = generate_network(seed)
        except InvalidMapError as err:
            assert f"map seed {seed}" in str(err)
            continue
        valid += 1
        check_map(town)  # what generate_network returned passes its own checks
        net = town.network
        assert town.sources and town.sinks and town.crossing_sites and len(town.junctions) >= 2
        for (a, b, i), group in town.groups.items():
            lane = net.get_lane((a, b, i))
            if group[0] in "cd":  # roads proper: 1 to 4 lanes a direction, 3 to 4 m wide
                assert 1 <= len(net.graph[a][b]) <= 4 and 3.0 <= lane.width <= 4.0
        for site in town.crossing_sites:
            net.get_lane(site.lane)
    assert valid >= 18


def test_a_seed_without_a_valid_map_is_refused_with_the_reason():
    impossible = TownConfig(roundabout_share=0.0, curb=(200.0, 200.0), attempts=3)  # mouths beyond the neighbours
    with pytest.raises(InvalidMapError, match=r"map seed 5: no valid map after 3 attempts: road c\d+: no smooth path"):
        generate_network(5, impossible)
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_network(-1)


def _with_lane(town, key, lane, source_and_sink: bool):
    net = town.network
    net.add_lane(key[0], key[1], lane)
    extra = (key,) if source_and_sink else ()
    return dataclasses.replace(town, groups={**town.groups, key: "zz"}, successors=lane_successors(net),
                               sources=town.sources + extra, sinks=town.sinks + extra)


def test_check_map_refuses_broken_maps():
    town = generate_network(0)
    far = town.network.get_lane(town.sinks[0]).position(0.0, 0.0) + 500.0
    dangling = _with_lane(town, ("zz0", "zz1", 0), StraightLane(far, far + [30.0, 0.0]), source_and_sink=False)
    with pytest.raises(InvalidMapError, match="without a successor"):
        check_map(dangling)

    town = generate_network(0)
    key = next(k for k, g in town.groups.items() if g.startswith("c") and town.network.get_lane(k).length > 30)
    lane = town.network.get_lane(key)
    middle, across = lane.position(lane.length / 2, 0.0), np.array([-np.sin(lane.heading), np.cos(lane.heading)])
    crossing_road = StraightLane(middle - 15.0 * across, middle + 15.0 * across)
    with pytest.raises(InvalidMapError, match="overlap outside a junction"):
        check_map(_with_lane(town, ("zz0", "zz1", 0), crossing_road, source_and_sink=True))


def test_lane_table_finds_the_lanes_highway_env_finds():
    net = generate_network(9).network
    rng = np.random.default_rng(0)
    keys = list(net.table.keys)
    for _ in range(300):
        lane = net.get_lane(keys[rng.integers(len(keys))])
        p = lane.position(rng.uniform(-5, lane.length + 5), rng.uniform(-6, 6))
        h = rng.uniform(-np.pi, np.pi)
        assert net.get_closest_lane_index(p, h) == RoadNetwork.get_closest_lane_index(net, p, h)


def test_splits_partition_the_seeds_for_good():
    seeds = {split: set(map_seeds(split)) for split in ("train", "val", "test")}
    assert seeds["train"].isdisjoint(seeds["val"]) and seeds["train"].isdisjoint(seeds["test"]) and seeds["val"].isdisjoint(seeds["test"])
    assert set().union(*seeds.values()) == set(range(10_000))
    assert [len(seeds[s]) for s in ("train", "val", "test")] == [8000, 1000, 1000]
    assert map_seeds("test", 3) == [9, 19, 29] and map_seeds("val", 2) == [8, 18] and map_seeds("train", 3) == [0, 1, 2]
    assert split_of(np.int64(1239)) == "test"
    for bad in (lambda: split_of(10_000), lambda: split_of(-1), lambda: split_of(2.0), lambda: map_seeds("dev"), lambda: map_seeds("test", 1001)):
        with pytest.raises(ValueError):
            bad()


@pytest.fixture(scope="module")
def rollout():
    """300 steps (30 s) of traffic on one map; the ego is a ghost, so that the traffic
    keeps flowing round it."""
    env = TownSimEnv(config={**_RAW, "map_seed": 19})
    env.reset(seed=0)
    geometry = RoadGeometry.from_network(env.road.network, env.crossing_sites)
    env.vehicle.collidable = False
    seen, first, left_at_sink, counts = {}, [], [], []
    sinks = set(env.town_map.sinks)
    for _ in range(300):
        before = {id(v): v for v in env.road.vehicles}
        last_lane = {i: v.lane_index for i, v in before.items()}
        env.step(1)
        now = {id(v) for v in env.road.vehicles}
        left_at_sink += [last_lane[i] in sinks for i in before if i not in now]
        for v in env.road.vehicles:
            if id(v) not in seen:
                seen[id(v)] = v  # holding the vehicle keeps its id unique
                first.append((v, v.position.copy(), v.lane_index))
        counts.append(len(env.road.vehicles) - 1)
    return env, geometry, first, left_at_sink, counts


def test_traffic_appears_on_the_road_and_leaves_at_sinks(rollout):
    env, geometry, first, left_at_sink, counts = rollout
    assert all(geometry.is_drivable(xy) and env.road.network.get_lane(lane).on_lane(xy) for _, xy, lane in first)
    assert sum(left_at_sink) >= 5 and np.mean(left_at_sink) > 0.7  # the others were crashed and towed away
    target = env._target_count
    assert target >= 10 and min(counts[100:]) >= target - 4 and max(counts) <= target  # a steady density


def test_driver_styles_are_mixed(rollout):
    env, _, first, _, _ = rollout
    npcs = [v for v, _, _ in first if v is not env.vehicle]
    styles = [v.style for v in npcs]
    assert {"normal", "aggressive", "defensive"} <= set(styles)
    assert 0.5 < styles.count("normal") / len(styles) < 0.8
    assert len({round(v.speed_factor, 6) for v in npcs}) == len(npcs)  # everyone drives at their own pace


def test_map_seed_and_traffic_seed_are_separate():
    env = TownSimEnv(config=_RAW)
    positions = lambda: np.array([v.position for v in env.road.vehicles])
    env.reset(seed=0)
    town, start = env.town_map, positions()
    env.reset(seed=1)
    assert env.town_map is town  # same map seed: the map is kept, not rebuilt
    assert positions().shape != start.shape or not np.allclose(positions(), start)
    env.reset(seed=0, options={"map_seed": 9})
    assert env.town_map.map_seed == 9 and map_digest(env.town_map) != map_digest(town)
    env.reset(seed=0)  # options last only one episode: back to the configured map, the same traffic
    assert env.town_map.map_seed == 0 and map_digest(env.town_map) == map_digest(town)
    np.testing.assert_array_equal(positions(), start)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"map": 3})


def test_ego_starts_on_a_valid_route():
    env = TownSimEnv(config=_RAW)
    for seed in range(3):
        env.reset(seed=seed, options={"map_seed": 29})
        ego, town = env.vehicle, env.town_map
        assert ego.lane_index in town.sources and ego.route[0][:2] == ego.lane_index[:2]
        goal = ego.route[-1][1]
        assert goal in {k[1] for k in town.sinks}
        for (a, b, _), (c, d, _) in zip(ego.route[:-1], ego.route[1:]):
            assert b == c and d in town.network.graph[c]


def test_town_passes_check_env_and_renders():
    env = BevEnv(TOWN, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=False)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3
    env.close()




def _paint_hits(obs, hits, size):
    """For projected GT map points: (paint under them?, bare asphalt under them?)."""
    vm = vector_map(obs)
    crossings = [c.astype(np.float32) for c in vm.of_class(MapClass.PED_CROSSING)]
    images, depth = obs["cameras"]["images"], obs["cameras"]["depth"]
    w, h = size
    for k in range(len(images)):
        K, E = obs["cameras"]["intrinsics"][k], obs["cameras"]["cam_to_ego"][k]
        for cls in hits:
            pts = vm.of_class(cls).reshape(-1, 2)
            if cls == MapClass.CENTERLINE:  # lane centres run over the zebras
                pts = pts[[all(cv2.pointPolygonTest(c, (float(x), float(y)), False) < 0 for c in crossings) for x, y in pts]]
            px, z = project(np.c_[pts, np.zeros(len(pts))], K, E)
            ok = (z > 4) & (z < 25) & (px[:, 0] >= 2) & (px[:, 0] < w - 2) & (px[:, 1] >= 2) & (px[:, 1] < h - 2)
            for (u, v), zz in zip(np.rint(px[ok]).astype(int), z[ok]):
                if abs(depth[k, v, u] - zz) > 1.0:
                    continue  # hidden behind a vehicle
                patch = images[k, v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).astype(int)
                hits[cls].append(((patch.min(axis=1) > 150).any(), (np.abs(patch - palette.ASPHALT).max(axis=1) < 25).any()))


def test_projected_map_lands_on_its_marking():
    """GT map points projected with the observation's calibration hit their paint, on
    generated maps, along the ego's way through them."""
    size = (480, 270)
    env = BevEnv(TOWN, image_size=size, depth=True)
    hits = {MapClass.CENTERLINE: [], MapClass.DIVIDER: [], MapClass.BOUNDARY: []}
    for map_seed in (9, 19, 29):
        env.reset(seed=0, options={"map_seed": map_seed})
        env.simulator.vehicle.collidable = False  # keep driving through the junctions
        for step in range(60):
            obs, *_ = env.step(1)
            if step % 20 == 19:
                _paint_hits(obs, hits, size)
    centre, divider, boundary = (np.array(hits[c]) for c in (MapClass.CENTERLINE, MapClass.DIVIDER, MapClass.BOUNDARY))
    assert len(centre) > 200 and len(divider) > 100 and len(boundary) > 50
    assert centre[:, 1].mean() > 0.95 and centre[:, 0].mean() < 0.1  # lane centres: bare asphalt
    assert divider[:, 0].mean() > 0.4  # dashed (3 m in 6 m) or solid
    assert boundary[:, 0].mean() > 0.75  # edges and curbs are painted; road ends at the map's edge are not
    env.close()


def test_gallery_draws_a_contact_sheet(tmp_path):
    out = tmp_path / "sheet.png"
    sheet = draw_gallery([9, 18], out, tile_px=96)
    assert sheet.shape == (104, 204, 3) and out.exists()
    assert cv2.imread(str(out)).shape == sheet.shape
    tile = sheet[4:100, 4:100]
    assert (np.abs(tile.astype(int) - palette.GRASS).max(axis=-1) > 10).mean() > 0.05  # roads are drawn


@pytest.mark.parametrize("scenario, split", [("Town", "train"), ("TownVal", "val"), ("TownTest", "test")])
def test_town_scenarios_sweep_their_split_by_episode_seed(scenario, split):
    import gymnasium as gym

    from bevenv.town.splits import map_seeds, split_of

    env = gym.make(f"bevenv/{scenario}-v0", image_size=(64, 32))
    drawn = []
    for seed in (0, 1, 0):
        env.reset(seed=seed)
        drawn.append(env.unwrapped.simulator.town_map.map_seed)
    assert drawn == [map_seeds(split)[0], map_seeds(split)[1], map_seeds(split)[0]]
    assert all(split_of(s) == split for s in drawn)
    env.close()


def test_episode_map_seed_precedence():
    from bevenv.town.sim import episode_map_seed

    assert episode_map_seed(None, None, 5) == 0  # no split, no seed: map 0
    assert episode_map_seed(None, "train", 9) == 11 and episode_map_seed(None, "val", 2) == 28  # the split's k-th map
    assert episode_map_seed(None, "test", 1_000) == 9 and episode_map_seed(None, "test", 2_000_001) == 19  # modulo its size
    assert episode_map_seed(None, "val", None) == 8  # an unseeded reset: the split's first map
    assert episode_map_seed(39, "val", 2) == 39  # a configured map seed wins over the split
    assert episode_map_seed(39, "val", 2, option_seed=7) == 7  # and a reset option over both
