"""Vectorised lane queries over a whole road network.

highway-env finds each vehicle's lane by looping over every lane in Python
(``RoadNetwork.get_closest_lane_index``), for every vehicle at every simulation step. A
Town map holds hundreds of lanes, so that loop would dominate the step. :class:`LaneTable`
evaluates highway-env's own distance (``AbstractLane.distance_with_heading``) for all
lanes at once; it covers StraightLane and CircularLane, the only lanes Town builds.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import RoadNetwork

from ..gt_map import LaneKey


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2 * np.pi) - np.pi  # highway_env.utils.wrap_to_pi


class LaneTable:
    """Every lane of a network as arrays, in the network's own (graph) order."""

    def __init__(self, network: RoadNetwork):
        self.keys: list[LaneKey] = []
        lanes: list[AbstractLane] = []
        for a, targets in network.graph.items():
            for b, lane_list in targets.items():
                for i, lane in enumerate(lane_list):
                    if type(lane) not in (StraightLane, CircularLane):
                        raise TypeError(f"LaneTable handles StraightLane and CircularLane, not {type(lane).__name__} {(a, b, i)}")
                    self.keys.append((a, b, i))
                    lanes.append(lane)
        self.length = np.array([lane.length for lane in lanes])
        self.straight = np.flatnonzero([type(lane) is StraightLane for lane in lanes])
        self.circular = np.flatnonzero([type(lane) is CircularLane for lane in lanes])
        s = [lanes[k] for k in self.straight]
        self._start = np.array([lane.start for lane in s]).reshape(-1, 2)
        self._dir = np.array([lane.direction for lane in s]).reshape(-1, 2)
        self._lat = np.array([lane.direction_lateral for lane in s]).reshape(-1, 2)
        self._heading = np.array([lane.heading for lane in s])
        c = [lanes[k] for k in self.circular]
        self._center = np.array([lane.center for lane in c]).reshape(-1, 2)
        self._radius = np.array([lane.radius for lane in c])
        self._phase0 = np.array([lane.start_phase for lane in c])
        self._sense = np.array([lane.direction for lane in c], float)

    def local_coordinates(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Longitudinal and lateral coordinates of one world point on every lane, and
        each lane's heading at that longitudinal coordinate."""
        n = len(self.keys)
        s, r, heading = np.empty(n), np.empty(n), np.empty(n)
        delta = xy - self._start
        s[self.straight] = (delta * self._dir).sum(1)
        r[self.straight] = (delta * self._lat).sum(1)
        heading[self.straight] = self._heading
        delta = xy - self._center
        phi = self._phase0 + _wrap(np.arctan2(delta[:, 1], delta[:, 0]) - self._phase0)
        sc = self._sense * (phi - self._phase0) * self._radius
        s[self.circular] = sc
        r[self.circular] = self._sense * (self._radius - np.sqrt((delta * delta).sum(1)))
        heading[self.circular] = self._sense * sc / self._radius + self._phase0 + np.pi / 2 * self._sense
        return s, r, heading

    def distances(self, xy: np.ndarray, heading: float | None = None) -> np.ndarray:
        """highway-env's ``distance_with_heading`` (``distance`` without a heading) to every lane."""
        s, r, lane_heading = self.local_coordinates(np.asarray(xy, np.float64))
        d = np.abs(r) + np.maximum(s - self.length, 0.0) + np.maximum(-s, 0.0)
        if heading is not None:
            d = d + np.abs(_wrap(heading - lane_heading))
        return d

    def closest(self, xy: np.ndarray, heading: float | None = None) -> LaneKey:
        return self.keys[int(np.argmin(self.distances(xy, heading)))]


class TownNetwork(RoadNetwork):
    """A RoadNetwork whose closest-lane lookup runs on a :class:`LaneTable`."""

    def __init__(self):
        super().__init__()
        self._table: LaneTable | None = None

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        super().add_lane(_from, _to, lane)
        self._table = None

    @property
    def table(self) -> LaneTable:
        if self._table is None:
            self._table = LaneTable(self)
        return self._table

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneKey:
        return self.table.closest(position, heading)


def lane_positions(lane: AbstractLane, s: np.ndarray, lateral: float = 0.0) -> np.ndarray:
    """World points (n, 2) at longitudinal coordinates ``s`` and one lateral offset: the
    closed forms of StraightLane and CircularLane (``lane.position``), all at once."""
    s = np.asarray(s, np.float64)
    if type(lane) is StraightLane:
        return lane.start + s[:, None] * lane.direction + lateral * lane.direction_lateral
    if type(lane) is CircularLane:
        phi = lane.direction * s / lane.radius + lane.start_phase
        return lane.center + (lane.radius - lateral * lane.direction) * np.stack([np.cos(phi), np.sin(phi)], 1)
    raise TypeError(f"lane_positions handles StraightLane and CircularLane, not {type(lane).__name__}")


def sample_lane_points(lane: AbstractLane, spacing: float, laterals: tuple[float, ...]) -> list[np.ndarray]:
    """Points every ``spacing`` metres along a lane (both ends kept), one (n, 2) array per
    lateral offset."""
    s = np.linspace(0.0, lane.length, max(2, int(np.ceil(lane.length / spacing)) + 1))
    return [lane_positions(lane, s, lat) for lat in laterals]


def lane_coordinates(lane: AbstractLane, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal and lateral coordinates of many world points (n, 2) on one lane: the
    vectorised ``lane.local_coordinates``."""
    if type(lane) is StraightLane:
        delta = xy - lane.start
        return delta @ lane.direction, delta @ lane.direction_lateral
    if type(lane) is CircularLane:
        delta = xy - lane.center
        phi = lane.start_phase + _wrap(np.arctan2(delta[:, 1], delta[:, 0]) - lane.start_phase)
        return lane.direction * (phi - lane.start_phase) * lane.radius, lane.direction * (lane.radius - np.sqrt((delta * delta).sum(1)))
    raise TypeError(f"lane_coordinates handles StraightLane and CircularLane, not {type(lane).__name__}")
