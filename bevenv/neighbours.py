"""A vectorised neighbour index for highway-env's roads: the same traffic, a faster step.

highway-env spends most of a crowded step in two O(N^2) Python loops: ``Road.neighbour_vehicles``
(called by every IDM/MOBIL vehicle several times a step) computes every road object's lane
coordinates for each query, and ``Road.step`` runs ``handle_collisions`` on every pair. Both
are mostly rejections. :func:`install` makes a road an :class:`IndexedRoad` that rejects,
with numpy over all objects at once, what provably cannot pass highway-env's own tests, and
runs highway-env's exact per-object code on the rest, in highway-env's order. So every
returned neighbour, every collision flag and impact is what highway-env computes (tested:
identical trajectories over whole episodes with and without the index).

The rejections are conservative bounds with a small slack (``SLACK`` metres, far above
float rounding):

- on a lane: ``AbstractLane.on_lane(margin=1)`` needs ``|lateral| <= width / 2 + 1`` and
  ``-VEHICLE_LENGTH <= longitudinal < length + VEHICLE_LENGTH``. For straight lanes that is
  a rectangle; a sine lane adds its amplitude to the lateral bound; a circular lane needs
  the distance from its centre within ``radius -+ (width / 2 + 1)``. Other lane types are
  never rejected (their objects all go to the exact test). The exact test runs once per
  lane and road step (:meth:`IndexedRoad.on_lane_objects`): every vehicle that searches a
  lane reuses its objects' coordinates, which are highway-env's own floats.
- collisions: highway-env's own spherical pre-check,
  ``|p_j - p_i| > (diag_i + diag_j) / 2 + speed_i dt``, on every pair at once.

Object positions (and the per-lane results) are read once per road step and again whenever
the road's object lists change. Roads with fewer than ``INDEX_FROM`` objects run highway-env's loops unchanged.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.objects import Landmark

SLACK = 1e-6  # m: bounds are loosened by this much, so float rounding never rejects a true candidate
NEIGHBOUR_MARGIN = 1.0  # highway-env's on_lane margin in neighbour_vehicles
# Below this many road objects numpy's per-call overhead outweighs the loop it saves:
# highway-env's own code runs (measured: a 6-vehicle roundabout steps 2x slower indexed).
INDEX_FROM = 16


def could_be_on_lane(lane, positions: np.ndarray, margin: float = NEIGHBOUR_MARGIN) -> np.ndarray:
    """(M,) bool: False only where ``lane.on_lane(p, margin=margin)`` is certainly False."""
    kind = type(lane)
    if kind in (StraightLane, SineLane):
        delta = positions - lane.start
        s = delta @ lane.direction
        lat = delta @ lane.direction_lateral
        half = lane.width / 2 + margin + (abs(lane.amplitude) if kind is SineLane else 0.0) + SLACK
        reach = lane.VEHICLE_LENGTH + SLACK
        return (np.abs(lat) <= half) & (s >= -reach) & (s <= lane.length + reach)
    if kind is CircularLane:
        r = np.linalg.norm(positions - lane.center, axis=1)
        return np.abs(lane.radius - r) <= lane.width / 2 + margin + SLACK
    return np.ones(len(positions), bool)


def search_lanes(road: Road, lane_index) -> list[tuple[object, float]]:
    """The lanes ``neighbour_vehicles`` searches for ``lane_index``, with the offsets that carry
    their longitudinal coordinate into its frame (highway-env's connected-lanes option)."""
    lane = road.network.get_lane(lane_index)
    lanes = [(lane, 0.0)]
    if not road.neighbour_vehicles_connected_lanes:
        return lanes
    start, end, k = lane_index
    for following in road.network.graph.get(end, {}).values():
        if following:
            lanes.append((following[k] if k < len(following) else following[0], lane.length))
    for to_dict in road.network.graph.values():
        previous = to_dict.get(start)
        if previous:
            before = previous[k] if k < len(previous) else previous[0]
            lanes.append((before, -before.length))
    return lanes


class IndexedRoad(Road):
    """A road answering ``neighbour_vehicles`` and stepping with the index. Roads become one
    with :func:`install` (which swaps their class), so every highway-env vehicle and env
    calls these methods unchanged, and a subclass that calls ``super().step`` (highway-env's
    ``RegulatedRoad``) reaches the indexed step."""

    def _snapshot(self) -> tuple[list, np.ndarray, np.ndarray]:
        """Vehicles then objects (highway-env's search order), their positions, and which are
        searched at all (not landmarks); read again after every step and whenever the lists
        change."""
        key = (self._index_steps, tuple(map(id, self.vehicles)), tuple(map(id, self.objects)))
        if key != self._index_key:
            # the snapshot holds the objects, so no id in the key can be reused while it lives
            self._index_key = key
            self._index_objects = self.vehicles + self.objects
            self._index_positions = np.array([o.position for o in self._index_objects], float).reshape(-1, 2)
            self._index_searchable = np.array([not isinstance(o, Landmark) for o in self._index_objects], bool)
            self._index_lanes = {}
        return self._index_objects, self._index_positions, self._index_searchable

    def on_lane_objects(self, lane) -> tuple[list[int], list[float]]:
        """The searched objects (not landmarks) on ``lane`` by highway-env's ``on_lane``
        (margin NEIGHBOUR_MARGIN): their rows in the snapshot, in road order, and their
        longitudinal coordinates on it. Once per lane and snapshot: positions do not change
        between road steps, so every query of the step would compute the same floats."""
        return self._on_lane(lane, *self._snapshot())

    def _on_lane(self, lane, objects: list, positions: np.ndarray, searchable: np.ndarray) -> tuple[list[int], list[float]]:
        """:meth:`on_lane_objects` of a snapshot just taken."""
        found = self._index_lanes.get(lane)
        if found is None:
            rows, coords = [], []
            for i in np.flatnonzero(searchable & could_be_on_lane(lane, positions)).tolist():
                position = objects[i].position
                s_v, lat_v = lane.local_coordinates(position)
                if lane.on_lane(position, s_v, lat_v, margin=NEIGHBOUR_MARGIN):
                    rows.append(i)
                    coords.append(s_v)
            found = self._index_lanes[lane] = (rows, coords)
        return found

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """The preceding and following object on the lane, as ``Road.neighbour_vehicles``."""
        if len(self.vehicles) + len(self.objects) < INDEX_FROM:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lanes = search_lanes(self, lane_index)
        s = lanes[0][0].local_coordinates(vehicle.position)[0]
        snapshot = self._snapshot()
        objects = snapshot[0]
        # Each object counts on the first search lane it is on, as in highway-env's loop.
        first: dict[int, float] = {}
        for lane, offset in lanes:
            for i, s_v in zip(*self._on_lane(lane, *snapshot)):
                first.setdefault(i, s_v + offset)
        s_front = s_rear = v_front = v_rear = None
        for i, s_v in (sorted(first.items()) if len(lanes) > 1 else first.items()):  # road order
            v = objects[i]
            if v is vehicle:
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
        return v_front, v_rear

    def step(self, dt: float) -> None:
        """Move every vehicle, then the collision checks of the pairs that pass highway-env's
        spherical pre-check, in highway-env's order (``Road.step``)."""
        self._index_steps += 1
        vehicles, objects = self.vehicles, self.objects
        if len(vehicles) + len(objects) < INDEX_FROM:
            return super().step(dt)
        for vehicle in vehicles:
            vehicle.step(dt)
        _, positions, _ = self._snapshot()
        n = len(vehicles)
        diag = np.array([o.diagonal for o in vehicles + objects], float)
        speed = np.array([v.speed for v in vehicles], float)
        dist = np.linalg.norm(positions[None, :, :] - positions[:n, None, :], axis=-1)  # (n, n + objects)
        close = dist <= (diag[:n, None] + diag[None, :]) / 2 + speed[:, None] * dt + SLACK
        close[:, :n] &= np.triu(np.ones((n, n), bool), 1)  # each vehicle pair once, i < j
        for i, j in zip(*np.nonzero(close)):  # row-major: i's later vehicles, then its objects
            vehicles[i].handle_collisions(vehicles[j] if j < n else objects[j - n], dt)


class IndexedRegulatedRoad(RegulatedRoad, IndexedRoad):
    """highway-env's intersection road (right of way) with the index below its rules."""


INDEXED_CLASSES = {Road: IndexedRoad, RegulatedRoad: IndexedRegulatedRoad}


def install(road: Road) -> bool:
    """Give ``road`` the index if it is one of highway-env's own road classes; roads of
    other classes (bevenv's Town road brings its own numpy neighbour search) are left as
    they are. Returns whether the road is indexed now."""
    cls = INDEXED_CLASSES.get(type(road))
    if cls is not None:
        road.__class__ = cls
        road._index_steps, road._index_key, road._index_lanes = 0, None, {}
    return isinstance(road, IndexedRoad)
