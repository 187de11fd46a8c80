"""The rules every generated Town map must pass before it is returned.

:func:`check_map` raises :class:`InvalidMapError` naming the first rule a map breaks:

- a road's lanes start side by side;
- lanes connect: every lane but a sink ends where a successor starts (0.1 m, 3 degrees),
  and where highway-env itself picks the next lane (same index between roads of equal
  width, else the nearest) it picks that successor;
- every lane is reachable from a source and has a route to a sink;
- the surfaces of different roads do not overlap except inside a junction they both
  belong to;
- painted lines agree with the surface, so that the camera images (painted from the line
  types) and the GT map (boundaries from the surface) tell the same story: a dashed or
  solid divider has road on both sides, an edge line on one side only;
- a vehicle placed on a source lane is on that lane and on the road.
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import cv2
import numpy as np
from highway_env.road.lane import AbstractLane, LineType
from highway_env.road.road import RoadNetwork

from ..gt_map import LaneKey
from .lanes import sample_lane_points
from .raster import Raster, lane_outline

if TYPE_CHECKING:
    from .network import TownMap

CONNECT_TOLERANCE = 0.1  # m
HEADING_TOLERANCE = np.radians(3.0)
RESOLUTION = 0.5  # m per pixel of the overlap and paint rasters
PROBE = 0.75  # m beyond a painted line where the surface is probed
SPAWN_RANGE = (3.0, 10.0)  # m along a source lane where traffic appears
_BAD_PAINT_SHARE = 0.1  # of a line's probed points, outside junctions


class InvalidMapError(ValueError):
    """A generated map broke one of the rules; the message names the rule and where."""


def check_map(town: "TownMap") -> None:
    net = town.network
    lanes = {key: net.get_lane(key) for key in _keys(net)}
    _check_connections(net, lanes, town.successors, set(town.sinks))
    _check_reachable(net, lanes, town.successors, town.sources, town.sinks)
    outlines = {key: lane_outline(lane) for key, lane in lanes.items()}
    raster = Raster(list(outlines.values()), RESOLUTION)
    masks = {g: raster.fill([outlines[k] for k in lanes if town.groups[k] == g]) for g in dict.fromkeys(town.groups.values())}
    areas = [(set(j.members), cv2.dilate(raster.fill([j.area]), np.ones((5, 5), np.uint8))) for j in town.junctions]
    _check_overlaps(masks, areas, raster)
    surface = cv2.morphologyEx(np.bitwise_or.reduce(list(masks.values())), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    junction_area = np.bitwise_or.reduce([a for _, a in areas]) if areas else np.zeros_like(surface)
    _check_paint(lanes, surface, junction_area, raster)
    _check_spawns(net, lanes, town.sources, surface, raster)


def lane_successors(network: RoadNetwork) -> dict[LaneKey, tuple[LaneKey, ...]]:
    """For every lane, the lanes that start where it ends, heading the same way."""
    out = {}
    for key in _keys(network):
        lane = network.get_lane(key)
        end, heading = lane.position(lane.length, 0.0), lane.heading_at(lane.length)
        out[key] = tuple(
            (key[1], c, k)
            for c, nexts in network.graph.get(key[1], {}).items()
            for k, nxt in enumerate(nexts)
            if np.linalg.norm(nxt.position(0.0, 0.0) - end) < CONNECT_TOLERANCE
            and abs(_wrap(nxt.heading_at(0.0) - heading)) < HEADING_TOLERANCE
        )
    return out


def spawn_interval(lane: AbstractLane) -> tuple[float, float]:
    """Where along a source lane a vehicle may appear: a few metres in (so that it is on
    the road) and short of the lane's end (so that it is on this lane)."""
    lo = min(SPAWN_RANGE[0], 0.3 * lane.length)
    return lo, max(lo, min(SPAWN_RANGE[1], lane.length - 1.0))


def _keys(network: RoadNetwork) -> list[LaneKey]:
    return [(a, b, i) for a, targets in network.graph.items() for b, lanes in targets.items() for i in range(len(lanes))]


def _wrap(x: float) -> float:
    return (x + np.pi) % (2 * np.pi) - np.pi


def _check_connections(net: RoadNetwork, lanes: dict, successors: dict, sinks: set) -> None:
    for key, lane in lanes.items():
        if key[2] > 0 and np.linalg.norm(lane.position(0.0, 0.0) - net.get_lane((key[0], key[1], key[2] - 1)).position(0.0, 0.0)) > 2 * lane.width:
            raise InvalidMapError(f"lane {key} does not start beside the lane to its left: a road's lanes run side by side")
        nexts = successors[key]
        if key in sinks:
            if net.graph.get(key[1]):
                raise InvalidMapError(f"sink lane {key} ends where other roads start")
            continue
        if not nexts:
            raise InvalidMapError(f"lane {key} ends at {np.round(lane.position(lane.length, 0.0), 1)} without a successor")
        # highway-env's own choice of next lane on each road this lane feeds must be a successor.
        projected = lane.position(lane.length - AbstractLane.VEHICLE_LENGTH / 2, 0.0)
        for road in dict.fromkeys(n[:2] for n in nexts):
            width_here, width_next = len(net.graph[key[0]][key[1]]), len(net.graph[road[0]][road[1]])
            if width_here == width_next:
                chosen = (*road, key[2])
            else:
                chosen = (*road, min(range(width_next), key=lambda k: net.get_lane((*road, k)).distance(projected)))
            if chosen not in nexts:
                raise InvalidMapError(f"lane {key} feeds road {road}, but highway-env would drive on to {chosen}")


def _check_reachable(net: RoadNetwork, lanes: dict, successors: dict, sources, sinks) -> None:
    """Over successors and lane changes (neighbours on the same road)."""
    forward: dict[LaneKey, list[LaneKey]] = {key: list(successors[key]) for key in lanes}
    for a, b, i in lanes:
        forward[(a, b, i)] += [(a, b, k) for k in (i - 1, i + 1) if 0 <= k < len(net.graph[a][b])]
    backward: dict[LaneKey, list[LaneKey]] = {key: [] for key in lanes}
    for key, nexts in forward.items():
        for n in nexts:
            backward[n].append(key)
    for graph, starts, what in ((forward, sources, "cannot be reached from any source"), (backward, sinks, "has no route to a sink")):
        seen = _flood(graph, starts)
        missing = [key for key in lanes if key not in seen]
        if missing:
            raise InvalidMapError(f"lane {missing[0]} {what} ({len(missing)} such lanes)")


def _flood(graph: dict, starts) -> set:
    seen, queue = set(starts), deque(starts)
    while queue:
        for n in graph[queue.popleft()]:
            if n not in seen:
                seen.add(n)
                queue.append(n)
    return seen


def _check_overlaps(masks: dict[str, np.ndarray], areas: list[tuple[set, np.ndarray]], raster: Raster) -> None:
    """Surfaces shrunk by a pixel, so that roads which only touch (at a mouth) pass."""
    kernel = np.ones((3, 3), np.uint8)
    shrunk = {g: cv2.erode(m, kernel) for g, m in masks.items()}
    boxes = {g: cv2.boundingRect(m) for g, m in shrunk.items()}
    groups = list(shrunk)
    for a_index, a in enumerate(groups):
        for b in groups[a_index + 1:]:
            (ax, ay, aw, ah), (bx, by, bw, bh) = boxes[a], boxes[b]
            x0, y0, x1, y1 = max(ax, bx), max(ay, by), min(ax + aw, bx + bw), min(ay + ah, by + bh)
            if x0 >= x1 or y0 >= y1:
                continue
            both = shrunk[a][y0:y1, x0:x1] & shrunk[b][y0:y1, x0:x1]
            for members, area in areas:
                if a in members and b in members:
                    both &= 1 - area[y0:y1, x0:x1]
            if both.sum() > 4:
                row, col = np.argwhere(both)[0]
                raise InvalidMapError(f"roads {a} and {b} overlap outside a junction near {np.round(raster.world(col + x0, row + y0), 1)}")


def _check_paint(lanes: dict, surface: np.ndarray, junction_area: np.ndarray, raster: Raster) -> None:
    expect_road = {LineType.STRIPED: True, LineType.CONTINUOUS: True, LineType.CONTINUOUS_LINE: False}
    for key, lane in lanes.items():
        for side, line_type in zip((-1.0, 1.0), lane.line_types):
            if line_type not in expect_road or lane.length < 5.0:
                continue
            line, beyond = sample_lane_points(lane, 1.0, (side * lane.width / 2, side * (lane.width / 2 + PROBE)))
            keep = raster.lookup(junction_area, line) == 0
            keep[:2] = keep[-2:] = False  # a line's ends meet other roads
            if keep.sum() < 5:
                continue
            wrong = (raster.lookup(surface, beyond[keep]) > 0) != expect_road[line_type]
            if wrong.mean() > _BAD_PAINT_SHARE:
                what = "a divider without road beyond it" if expect_road[line_type] else "an edge line with road beyond it"
                raise InvalidMapError(f"lane {key} paints {what} ({wrong.mean():.0%} of its length)")


def _check_spawns(net: RoadNetwork, lanes: dict, sources, surface: np.ndarray, raster: Raster) -> None:
    for key in sources:
        lane = lanes[key]
        for s in spawn_interval(lane):
            xy = lane.position(s, 0.0)
            if net.get_closest_lane_index(xy, lane.heading_at(s)) != key or not raster.lookup(surface, xy):
                raise InvalidMapError(f"a vehicle placed on source lane {key} at {s:.0f} m would not be on it")
