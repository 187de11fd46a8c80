import gymnasium as gym
import numpy as np

from bevenv.gt_map import CrossingSite, RoadGeometry
from bevenv.observation import vector_map
from bevenv.types import MAP_POINTS, MapClass


def test_shared_line_is_deduplicated(two_lane_road):
    for duplicate in (True, False):
        geo = RoadGeometry.from_network(two_lane_road(duplicate))
        vm = geo.vector_map(np.array([50.0, 2.0]), 0.0, (-15, 15), (-30, 30))
        assert (vm.classes == MapClass.DIVIDER).sum() == 1
        assert (vm.classes == MapClass.BOUNDARY).sum() == 2  # both road edges
        assert (vm.classes == MapClass.CENTERLINE).sum() == 2
        divider = vm.of_class(MapClass.DIVIDER)[0]
        # The divider sits at world y = 2, i.e. ego x = 0 (ego at y = 2 heading +x), full range.
        np.testing.assert_allclose(divider[:, 0], 0.0, atol=1e-6)
        np.testing.assert_allclose(sorted(divider[[0, -1], 1]), [-30.0, 30.0], atol=1e-6)
        # Painted once each: three lines along the road (the roads' open ends go on beyond
        # x = 0 and 100 as separate pieces).
        assert sum(m.points[:, 0].min() < 99 and m.points[:, 0].max() > 1 for m in geo.markings) == 3


def test_boundaries_follow_the_road_edge(two_lane_road):
    geo = RoadGeometry.from_network(two_lane_road())
    vm = geo.vector_map(np.array([50.0, 2.0]), 0.0, (-15, 15), (-30, 30))
    xs = sorted(vm.of_class(MapClass.BOUNDARY)[:, :, 0].mean(axis=1))
    np.testing.assert_allclose(xs, [-4.0, 4.0], atol=0.25)  # raster resolution 0.2 m


def test_crossing_spans_the_road(two_lane_road):
    net = two_lane_road()
    geo = RoadGeometry.from_network(net, (CrossingSite(("a", "b", 0), from_end=10.0, depth=3.0),))
    (poly,) = geo.crossings
    np.testing.assert_allclose(poly[:, 0].min(), 88.5, atol=1e-6)
    np.testing.assert_allclose(poly[:, 0].max(), 91.5, atol=1e-6)
    np.testing.assert_allclose([poly[:, 1].min(), poly[:, 1].max()], [-2.0, 6.0], atol=0.25)
    vm = geo.vector_map(np.array([90.0, 2.0]), 0.0, (-15, 15), (-30, 30))
    crossing = vm.of_class(MapClass.PED_CROSSING)
    assert crossing.shape == (1, MAP_POINTS, 2)
    np.testing.assert_allclose(crossing[0, 0], crossing[0, -1], atol=1e-6)  # closed ring


def test_stock_maps_in_range_resampled_and_stable():
    for eid, crossings in (("bevenv/Intersection-v0", 4), ("bevenv/Roundabout-v0", 4), ("bevenv/Highway-v0", 0)):
        env = gym.make(eid)
        obs, _ = env.reset(seed=0)
        assert len(env.unwrapped.geometry.crossings) == crossings
        ids = []
        for _ in range(3):
            vm = vector_map(obs)
            assert vm.points.shape[1:] == (MAP_POINTS, 2)
            assert (np.abs(vm.points[..., 0]) <= 15 + 1e-4).all() and (np.abs(vm.points[..., 1]) <= 30 + 1e-4).all()
            ids.append(set(vm.instance_ids.tolist()))
            obs, *_ = env.step(1)
        assert ids[0] & ids[1]  # the same elements keep their ids from step to step
        env.close()


def test_intersection_draws_no_line_twice():
    env = gym.make("bevenv/Intersection-v0")
    env.reset(seed=0)
    geo = env.unwrapped.geometry
    pts = [m.points for m in geo.markings]
    # No painted point lies on another marking (within the duplicate tolerance).
    for i, a in enumerate(pts):
        for j, b in enumerate(pts):
            if i < j:
                d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
                assert (d.min(axis=1) > 0.3).mean() > 0.9, (i, j)
    env.close()


def test_a_junction_is_where_lanes_of_two_roads_overlap():
    """Road a-b-e runs along y = 0 (two lanes, joint at x = 100), road c-d crosses it at
    x = 50; lanes are 4 m wide. Only the square where the two roads overlap is a junction:
    not the joint of consecutive lanes, not two lanes of one road side by side."""
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import RoadNetwork

    net = RoadNetwork()
    for y in (0.0, 4.0):
        net.add_lane("a", "b", StraightLane([0.0, y], [100.0, y]))
        net.add_lane("b", "e", StraightLane([100.0, y], [200.0, y]))
    net.add_lane("c", "d", StraightLane([50.0, -50.0], [50.0, 50.0]))
    geometry = RoadGeometry.from_network(net)
    points = np.array([[50.0, 0.0], [51.5, 1.5], [50.0, 5.0], [20.0, 0.0], [20.0, 2.0], [100.0, 0.0], [50.0, 30.0],
                       [50.0, 6.5]])
    assert geometry.in_junction(points).tolist() == [True, True, True, False, False, False, False, False]
    assert geometry.in_junction(points.reshape(2, 4, 2)).shape == (2, 4)
