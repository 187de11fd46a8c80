"""bevenv.neighbours: the vectorised neighbour index gives highway-env's exact traffic."""

import warnings

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from bevenv import neighbours
from bevenv.env import BevEnv, restore_vehicle_class_constants
from bevenv.neighbours import IndexedRoad, could_be_on_lane, install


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


def test_on_lane_objects_and_neighbours_hand_worked(monkeypatch):
    """One straight 4 m lane: on it (|lateral| <= 2 + 1 m) the vehicles at x = 10, 20, 30,
    (20, 1) and 5, not the one 9 m to the side nor the landmark. The front neighbour of the
    vehicle at 10 is at 20, where two tie (highway-env's loop keeps the later one), its
    rear neighbour the one at 5."""
    monkeypatch.setattr(neighbours, "INDEX_FROM", 0)
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [100, 0], width=4))
    road = Road(network=net)
    for xy in ([10, 0], [20, 0], [30, 0], [20, 1.0], [25, 9.0], [5, 0]):
        road.vehicles.append(Vehicle(road, xy, speed=5.0))
    road.objects.append(Landmark(road, [40, 0]))
    expected = [Road.neighbour_vehicles(road, v, ("a", "b", 0)) for v in road.vehicles]
    install(road)
    rows, coords = road.on_lane_objects(net.get_lane(("a", "b", 0)))
    assert rows == [0, 1, 2, 3, 5] and coords == [10.0, 20.0, 30.0, 20.0, 5.0]
    assert road.neighbour_vehicles(road.vehicles[0], ("a", "b", 0)) == (road.vehicles[3], road.vehicles[5])
    assert [road.neighbour_vehicles(v, ("a", "b", 0)) for v in road.vehicles] == expected
    road.vehicles[1].position = np.array([50.0, 0.0])
    road.step(0.0)  # a road step: read again
    assert road.on_lane_objects(net.get_lane(("a", "b", 0)))[1] == [10.0, 50.0, 30.0, 20.0, 5.0]


def test_bevenv_installs_the_index_on_highway_env_roads_only():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        on, off, town = BevEnv("Merge"), BevEnv("Merge", neighbour_index=False), BevEnv("Town")
        for env in (on, off, town):
            env.reset(seed=0)
    assert isinstance(on.simulator.road, IndexedRoad)
    assert not isinstance(off.simulator.road, IndexedRoad)
    assert not isinstance(town.simulator.road, IndexedRoad)  # the Town road has its own numpy search
