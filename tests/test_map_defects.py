"""The GT map's defects found against highway-env's lanes, each pinned by a hand-worked case."""

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork

from bevenv.env import BevEnv
from bevenv.gt_map import RoadGeometry
from bevenv.observation import vector_map
from bevenv.types import MapClass


def _roundabout_geometry() -> RoadGeometry:
    env = BevEnv("Roundabout", cameras=["CAM_FRONT"], image_size=(32, 32))
    env.reset(seed=0)
    return env.geometry


def test_boundaries_sit_on_both_lane_edges():
    # Highway seed 0: four 4 m lanes from world y = -2 to 14, the ego heading +x; the ego
    # frame's x (right) is world y less the ego's, so the edges are at -2 - y and 14 - y.
    env = gym.make("bevenv/Highway-v0")
    obs, _ = env.reset(seed=0)
    xs = sorted(p[:, 0].mean() for p in vector_map(obs).of_class(MapClass.BOUNDARY))
    ego_y = env.unwrapped.world_state.xy[0, 1]
    np.testing.assert_allclose(xs, [-2.0 - ego_y, 14.0 - ego_y], atol=0.02)
    env.close()


def test_hand_made_road_edges_are_exact(two_lane_road):
    geo = RoadGeometry.from_network(two_lane_road())
    vm = geo.vector_map(np.array([50.0, 2.0]), 0.0, (-15, 15), (-30, 30))
    np.testing.assert_allclose(sorted(vm.of_class(MapClass.BOUNDARY)[:, :, 0].mean(axis=1)), [-4.0, 4.0], atol=0.02)
    # The raster holds exactly the cells whose centres are on the road (y in [-2, 6]).
    assert geo.is_drivable(np.array([[50.0, -1.95], [50.0, 5.95]])).all()
    assert not geo.is_drivable(np.array([[50.0, -2.1], [50.0, 6.1]])).any()


def test_separate_boundary_pieces_have_their_own_ids():
    env = gym.make("bevenv/Highway-v0")
    obs, _ = env.reset(seed=0)
    seen = []
    for _ in range(3):
        vm = vector_map(obs)
        ids = vm.instance_ids[vm.classes == MapClass.BOUNDARY]
        assert len(ids) == 2 and len(set(ids.tolist())) == 2  # the two road edges
        assert len(set(vm.instance_ids.tolist())) == vm.num_elements  # every element its own id
        seen.append(tuple(ids.tolist()))
        obs, *_ = env.step(1)
    assert seen[0] == seen[1] == seen[2]  # and the ids hold from step to step
    env.close()


def test_roundabout_mouths_are_not_painted_across():
    # highway-env's ring: lanes at radius 20 and 24 m, 4 m wide, so the outer edge is at
    # r = 26 m. Entries join it at 66, -24, -114 and 156 degrees, exits leave at 24, 114,
    # -66 and -156 degrees: there traffic crosses the edge, so no paint and no divider.
    geo = _roundabout_geometry()
    mouths = np.deg2rad([66, -24, -114, 156, 24, 114, -66, -156])
    at_edge = 26.0 * np.stack([np.cos(mouths), np.sin(mouths)], 1)
    painted = np.concatenate([m.points for m in geo.markings])
    assert np.linalg.norm(painted[None] - at_edge[:, None], axis=-1).min(axis=1).min() > 1.0
    dividers = [p for c, p in geo.elements_world() if c == MapClass.DIVIDER]
    divider_points = np.concatenate(dividers)
    assert np.linalg.norm(divider_points[None] - at_edge[:, None], axis=-1).min() > 1.0
    # The ring's own lane divider (r = 22 m, dashed) stays a divider.
    r = np.linalg.norm(divider_points, axis=1)
    assert (np.abs(r - 22.0) < 0.3).sum() > 50


def test_splitter_island_tip_is_not_paved():
    # The east arm's island lies between the entry (centre y = -7 + 5 cos(2 pi s / 85),
    # s = 42.5 - x) and the exit (mirror image): on y = 0 its edges are 0.82 m apart at
    # x = 37 m and 0.34 m apart at x = 39 m, the island's tip narrower than the 1 m cracks
    # that are closed between lanes.
    geo = _roundabout_geometry()
    tip = np.array([[36.0, 0.0], [37.0, 0.0], [38.0, 0.0]])
    assert not geo.is_drivable(tip).any()
    assert geo.is_drivable(np.array([[37.0, -2.5], [37.0, 2.5]])).all()  # the lanes either side


def _triangle_of_lanes(inner_line: int) -> RoadNetwork:
    """Three 4 m lanes round an equilateral island with 5 m inner sides (10.8 m^2), driven
    counter-clockwise; ``inner_line`` is painted on the island side."""
    net = RoadNetwork()
    inradius = 5.0 / (2 * np.sqrt(3))
    for k in range(3):
        normal = np.array([np.cos(2 * np.pi * k / 3 - np.pi / 2), np.sin(2 * np.pi * k / 3 - np.pi / 2)])
        along = np.array([-normal[1], normal[0]])
        center = (inradius + 2.0) * normal
        net.add_lane(f"a{k}", f"b{k}", StraightLane(center - 8.0 * along, center + 8.0 * along,
                                                    line_types=(LineType.CONTINUOUS_LINE, inner_line)))
    return net


@pytest.mark.parametrize("inner_line, paved", [(LineType.CONTINUOUS_LINE, False), (LineType.NONE, True)])
def test_small_islands_edged_by_paint_stay_islands(inner_line, paved):
    # A 10.8 m^2 hole is under the 20 m^2 that junction slivers are paved up to; edged by
    # solid paint it is an island (a Town roundabout's splitter island), unpainted a sliver.
    geo = RoadGeometry.from_network(_triangle_of_lanes(inner_line))
    assert geo.is_drivable(np.zeros((1, 2)))[0] == paved


def test_roundabout_traffic_keeps_its_corners_on_the_road():
    # highway-env steers across the 4-8 m kink between an entry's end and the ring; the
    # joint is paved so that no corner leaves the road by more than nuPlan's 0.3 m.
    env = BevEnv("Roundabout", ego="autopilot", cameras=["CAM_FRONT"], image_size=(32, 32))
    worst = 0.0
    for seed in (0, 1):
        env.reset(seed=seed)
        geo = env.geometry
        for _ in range(80):
            s = env.world_state
            on_map = np.abs(s.xy).max(axis=1) < 150.0  # vehicles run off the access roads' far ends
            f = np.stack([np.cos(s.heading), np.sin(s.heading)], -1)[on_map]
            left = np.stack([-f[:, 1], f[:, 0]], -1)
            half = s.size[on_map] / 2
            for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                corner = s.xy[on_map] + a * f * half[:, :1] + b * left * half[:, 1:]
                for shrink in np.arange(0.0, 1.01, 0.1):  # how far in until the corner is on the road
                    inside = geo.is_drivable(corner - shrink * (corner - s.xy[on_map]) / np.linalg.norm(corner - s.xy[on_map], axis=1, keepdims=True))
                    if inside.all():
                        worst = max(worst, shrink)
                        break
                else:
                    worst = max(worst, 1.0)
            env.step(1)
    assert worst <= 0.3, worst


def test_roads_go_on_past_the_map_edge_behind_a_town_start():
    # The ego starts 3-10 m into a dead-end road that enters the map; the road surface (and
    # its paint) must go on behind it beyond the back camera's view, not end 5 m behind.
    env = BevEnv("Town", cameras=["CAM_BACK"], image_size=(32, 32))
    for seed in (0, 1, 2):
        env.reset(seed=seed, options={"map_seed": seed})
        s = env.world_state
        back = -np.array([np.cos(s.heading[0]), np.sin(s.heading[0])])
        behind = s.xy[0] + np.arange(5.0, 61.0, 5.0)[:, None] * back
        assert env.geometry.is_drivable(behind).all(), seed
