"""bevenv.neighbours: the vectorised neighbour index gives highway-env's exact traffic."""

import warnings

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from bevenv import neighbours
from bevenv.env import BevEnv, restore_vehicle_class_constants
from bevenv.neighbours import IndexedRoad, could_be_on_lane, install, straight_lane_candidates


def _state(sim) -> list:
    return [(v.position.tobytes(), v.heading, v.speed, v.crashed, v.lane_index, getattr(v, "target_lane_index", None),
             np.asarray(getattr(v, "impact", None)).tobytes()) for v in sim.road.vehicles]


def _twin_episode(scenario: str, seed: int, steps: int, **highway_config) -> int:
    """Step a raw highway-env sim and an indexed twin with the same actions; every vehicle's
    state must match bit for bit after every step. Returns the steps run."""
    env = BevEnv(scenario, highway_config=highway_config, neighbour_index=False)
    plain, indexed = env._make_simulator(), env._make_simulator()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        restore_vehicle_class_constants()
        plain.reset(seed=seed)
        restore_vehicle_class_constants()
        indexed.reset(seed=seed)
    assert install(indexed.road) and not isinstance(plain.road, IndexedRoad)
    rng = np.random.default_rng(seed)
    for k in range(steps):
        action = int(rng.integers(plain.action_space.n))
        a, b = plain.step(action), indexed.step(action)
        assert _state(plain) == _state(indexed), f"{scenario} seed {seed}: traffic differs after step {k + 1}"
        assert a[1:4] == b[1:4]
        if a[2] or a[3]:
            break
    return k + 1


def test_crowded_highway_episodes_are_identical():
    for seed in (0, 1):
        _twin_episode("Highway", seed, 50, vehicles_count=30, duration=5)


def test_intersection_episode_is_identical():
    """RegulatedRoad (right of way above the index), vehicles spawned and removed."""
    _twin_episode("Intersection", 0, 80, duration=8)


@pytest.mark.parametrize("scenario", ["Roundabout", "Merge", "Exit"])
def test_small_scenes_indexed_from_the_first_object(monkeypatch, scenario):
    """Circular and sine lanes, obstacles: the index forced on however few objects there are."""
    monkeypatch.setattr(neighbours, "INDEX_FROM", 0)
    _twin_episode(scenario, 3, 60)


def test_every_vehicle_and_lane_answers_as_highway_env():
    env = BevEnv("Highway", highway_config={"vehicles_count": 50}, neighbour_index=False)
    sim = env._make_simulator()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim.reset(seed=4)
    road = sim.road
    lanes = road.network.lanes_list()
    lane_indices = [(a, b, i) for a, tos in road.network.graph.items() for b, ls in tos.items() for i in range(len(ls))]
    expected = {(id(v), li): Road.neighbour_vehicles(road, v, li) for v in road.vehicles for li in [None] + lane_indices}
    install(road)
    assert len(lanes) > 1 and len(road.vehicles) >= neighbours.INDEX_FROM
    for v in road.vehicles:
        for li in [None] + lane_indices:
            assert road.neighbour_vehicles(v, li) == expected[id(v), li]


def test_collisions_flag_and_push_as_highway_env():
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [500, 0]))

    def crash_scene():
        road = Road(network=net)
        for x in np.arange(0.0, 200.0, 10.0):  # a queue of 20, two of them overlapping
            road.vehicles.append(Vehicle(road, [x, 0.0], speed=5.0))
        road.vehicles.append(Vehicle(road, [52.0, 0.5], speed=8.0))
        return road

    plain, indexed = crash_scene(), crash_scene()
    install(indexed)
    for _ in range(3):
        plain.step(0.1)
        indexed.step(0.1)
    crashed = [v.crashed for v in plain.vehicles]
    assert sum(crashed) == 2  # the two overlapping ones, nobody else
    assert crashed == [v.crashed for v in indexed.vehicles]
    assert [tuple(v.position) for v in plain.vehicles] == [tuple(v.position) for v in indexed.vehicles]


@pytest.mark.parametrize("lane", [
    StraightLane([0, 0], [50, 10], width=4),
    SineLane([0, 0], [80, 0], amplitude=3, pulsation=0.2, phase=0.5),
    CircularLane([10, -5], 20, 0.3, 2.5, width=4),
])
def test_lane_bound_never_rejects_a_point_on_the_lane(lane):
    """Points all around the lane, many of them near the edges of the on_lane region."""
    rng = np.random.default_rng(0)
    s = rng.uniform(-lane.VEHICLE_LENGTH - 10, lane.length + lane.VEHICLE_LENGTH + 10, 4000)
    lat = rng.uniform(-8, 8, 4000)
    points = np.array([lane.position(a, b) for a, b in zip(s, lat)])
    maybe = could_be_on_lane(lane, points)
    on = np.array([lane.on_lane(p, margin=neighbours.NEIGHBOUR_MARGIN) for p in points])
    assert on.any() and (maybe | ~on).all()  # every point on the lane passes the bound
    assert not maybe.all()  # and the bound does reject


def test_straight_lane_candidates_hand_worked():
    lane = StraightLane([0, 0], [100, 0], width=4)
    positions = np.array([[10, 0], [20, 0], [30, 0], [20, 1.0], [25, 9.0], [5, 0]], float)
    searchable = np.ones(len(positions), bool)
    # query at s = 15: the front neighbour is at 20 (two objects tie there), the rear at 10;
    # 30 and 5 are beyond them, 25 is off the lane
    np.testing.assert_array_equal(straight_lane_candidates(lane, positions, searchable, 15.0), [0, 1, 3])
    searchable[0] = False  # not searched (the vehicle itself, or a landmark): the rear becomes 5
    np.testing.assert_array_equal(straight_lane_candidates(lane, positions, searchable, 15.0), [1, 3, 5])


def test_bevenv_installs_the_index_on_highway_env_roads_only():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        on, off, town = BevEnv("Merge"), BevEnv("Merge", neighbour_index=False), BevEnv("Town")
        for env in (on, off, town):
            env.reset(seed=0)
    assert isinstance(on.simulator.road, IndexedRoad)
    assert not isinstance(off.simulator.road, IndexedRoad)
    assert not isinstance(town.simulator.road, IndexedRoad)  # the Town road has its own numpy search
