import warnings

import pytest
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork

import bevenv  # noqa: F401  (registers the env ids)


@pytest.fixture(autouse=True)
def _quiet_highway_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        yield


@pytest.fixture
def two_lane_road():
    """Factory: two parallel 100 m lanes along +x; the shared line is painted by both
    lanes when ``duplicate``, by one otherwise."""

    def make(duplicate: bool = True) -> RoadNetwork:
        net = RoadNetwork()
        c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
        net.add_lane("a", "b", StraightLane([0, 0], [100, 0], line_types=(c, s if duplicate else n)))
        net.add_lane("a", "b", StraightLane([0, 4], [100, 4], line_types=(s, c)))
        return net

    return make
