"""The ego's route as a planner sees it: lane centerlines ahead, in the ego frame.

:class:`RouteProvider` (or the one-shot :func:`route_observation`) reads where the ego is
going from the simulator's road network: the lane it is on (its target lane while a lane
change runs) and the lanes beside it, each followed along the ego's navigation route (or,
without one, the straightest continuation) for ``length`` metres, resampled every
``spacing`` metres from ``back`` metres behind the ego. Where the network leaves a gap
between consecutive lanes (highway-env's roundabout entries and exits meet the ring beside
it), the path is bridged along the neighbouring lane (:meth:`RouteProvider._bridge`). This is the ego's own mission
knowledge (nuPlan hands planners their route the same way); it says nothing about other
vehicles. Lane geometry comes from the episode's :class:`~bevenv.gt_map.RoadGeometry`,
sampled once per episode, so a step costs a few projections and array cuts.

``obs["route"]`` layout: ``paths`` (3, P, 2) float32 for [the lane LANE_LEFT goes to, the
current lane, the lane LANE_RIGHT goes to]; ``valid`` (3,) bool; ``speed_limit`` (m/s of the
current lane, NaN when unknown); ``speed_limits`` (P,) float32: the limit at each point of the
current lane's path (of the lane it lies on); ``junction`` (P,) bool: the current lane's points that lie in a
junction (on lanes of two or more roads, :meth:`RoadGeometry.in_junction`); ``spacing`` and
``back`` (m); ``closures`` (M, 4) float32:
the work zones' closure blocks within 250 m (x, y, length, width; none without zones).
"""

from __future__ import annotations

import numpy as np

from ... import frames
from ...work_zones import ClosureBlock

ROUTE_POINTS = 128
ROUTE_SPACING = 1.0  # m
ROUTE_BACK = 4.0  # m behind the ego's projection
MAX_SEGMENTS = 8
BRIDGE_GAP_M = 1.0  # a gap between consecutive lanes wider than this is bridged
BRIDGE_REACH_M = 3.0  # a bridging lane passes this close to both ends of the gap
BRIDGE_MAX_M = 30.0
CLOSURE_RANGE = 250.0  # m: work-zone closures reported this far from the ego (room to stop from 30 m/s at 2 m/s^2)


def _arc(points: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]


def _project(center: np.ndarray, arc: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """(arc length, distance) of the point's nearest foot on the polyline."""
    a, seg = center[:-1], np.diff(center, axis=0)
    length2 = np.maximum((seg**2).sum(-1), 1e-12)
    t = np.clip(((point - a) * seg).sum(-1) / length2, 0.0, 1.0)
    dist = np.linalg.norm(a + t[:, None] * seg - point, axis=1)
    i = int(np.argmin(dist))
    return float(arc[i] + t[i] * np.sqrt(length2[i])), float(dist[i])


def _heading(points: np.ndarray, at_end: bool) -> float:
    d = points[-1] - points[-2] if at_end else points[1] - points[0]
    return float(np.arctan2(d[1], d[0]))


def _closures(road, to_ego: np.ndarray) -> np.ndarray:
    """(M, 4) float32 ego-frame x, y, length, width of the work zones' closure blocks
    (bevenv.work_zones) within CLOSURE_RANGE: road works the navigation knows of."""
    blocks = [o for o in road.objects if isinstance(o, ClosureBlock)]
    if not blocks:
        return np.zeros((0, 4), np.float32)
    xy = frames.apply(to_ego, np.array([b.position for b in blocks], np.float64))
    out = np.column_stack([xy, [b.LENGTH for b in blocks], [b.WIDTH for b in blocks]]).astype(np.float32)
    return out[np.linalg.norm(xy, axis=1) <= CLOSURE_RANGE]


class RouteProvider:
    """Builds ``obs["route"]`` each step; caches the episode's lane samples."""

    def __init__(self, points: int = ROUTE_POINTS, spacing: float = ROUTE_SPACING, back: float = ROUTE_BACK):
        self.points, self.spacing, self.back = points, spacing, back
        self._geometry = None
        self._lanes: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def _lane(self, key) -> tuple[np.ndarray, np.ndarray] | None:
        return self._lanes.get(key)

    def _refresh(self, geometry) -> None:
        if geometry is not self._geometry:
            self._geometry = geometry
            self._lanes = {tuple(s.key): (np.asarray(s.center, np.float64), _arc(np.asarray(s.center, np.float64)))
                           for s in geometry.lanes}

    def __call__(self, env) -> dict:
        base = env.unwrapped
        self._refresh(base.geometry)
        sim = base.simulator
        ego = sim.vehicle
        network = sim.road.network
        key = tuple(getattr(ego, "target_lane_index", None) or ego.lane_index)
        route = list(getattr(ego, "route", None) or [])
        count = len(network.graph[key[0]][key[1]])
        keys = [(key[0], key[1], key[2] + d) if 0 <= key[2] + d < count else None for d in (-1, 0, 1)]
        to_ego = frames.world_to_ego_matrix(np.asarray(ego.position, np.float64), float(ego.heading))
        paths = np.zeros((3, self.points, 2), np.float32)
        valid = np.zeros(3, bool)
        junction = np.zeros(self.points, bool)
        limits = np.full(self.points, np.nan, np.float32)
        for i, k in enumerate(keys):
            if k is None or k not in self._lanes:
                continue
            world, lane_limits = self._path(network, k, route, np.asarray(ego.position, np.float64))
            if world is not None:
                paths[i] = frames.apply(to_ego, world)
                valid[i] = True
                if i == 1:
                    junction, limits = base.geometry.in_junction(world), lane_limits
        return {"paths": paths, "valid": valid, "speed_limit": _speed_limit(network.get_lane(key)), "speed_limits": limits,
                "junction": junction, "spacing": self.spacing, "back": self.back, "closures": _closures(sim.road, to_ego)}

    # ------------------------------------------------------------------ one lane
    def _path(self, network, key, route, position) -> tuple[np.ndarray | None, np.ndarray]:
        """(points, P) world points along the lane and its route successors, and (P,) the
        speed limit of the lane each point lies on (a bridge: the lane it leads to)."""
        lane = network.get_lane(key)
        s0 = float(lane.local_coordinates(position)[0])
        need = self.back + self.spacing * (self.points - 1)
        pieces, limits, start = [], [], s0 - self.back
        length_so_far = 0.0
        for _ in range(MAX_SEGMENTS):
            center, arc = self._lanes[key]
            lo = np.searchsorted(arc, max(start, 0.0))
            hi = np.searchsorted(arc, max(start, 0.0) + need - length_so_far) + 2  # only what is needed
            part = center[lo:hi]
            if start < 0 and not pieces:  # before the lane's start: extend it backwards
                direction = center[1] - center[0]
                direction /= max(np.linalg.norm(direction), 1e-9)
                part = np.vstack([center[0] + start * direction, part])
            if pieces and len(part) and np.linalg.norm(part[0] - pieces[-1][-1]) < 1e-6:
                part = part[1:]
            elif pieces and len(part) and np.linalg.norm(part[0] - pieces[-1][-1]) > BRIDGE_GAP_M:
                pieces.append(self._bridge(pieces[-1][-1], part[0]))
                limits.append(_speed_limit(network.get_lane(key)))
            if len(part):
                pieces.append(part)
                limits.append(_speed_limit(network.get_lane(key)))
                length_so_far = float(_arc(np.vstack(pieces))[-1])
            if length_so_far >= need:
                break
            nxt = self._successor(network, key, route)
            if nxt is None:
                break
            key, start = nxt, 0.0
        pts = np.vstack(pieces) if pieces else np.zeros((0, 2))
        none = (None, np.full(self.points, np.nan, np.float32))
        if len(pts) < 2:
            return none
        point_limits = np.concatenate([np.full(len(p), v) for p, v in zip(pieces, limits)])
        arc = _arc(pts)
        keep = np.r_[True, np.diff(arc) > 1e-6]
        pts, arc, point_limits = pts[keep], arc[keep], point_limits[keep]
        if len(pts) < 2:
            return none
        s = np.arange(self.points) * self.spacing
        out = np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], -1)
        beyond = s > arc[-1]
        if beyond.any():  # a dead end: continue straight
            direction = pts[-1] - pts[-2]
            direction /= max(np.linalg.norm(direction), 1e-9)
            out[beyond] = pts[-1] + (s[beyond] - arc[-1])[:, None] * direction
        # Each point takes the limit of the sampled point at or before it (its lane).
        return out, point_limits[np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 1)].astype(np.float32)

    def _bridge(self, end: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Points from a lane's end to the next lane's start where the network leaves a gap
        (highway-env's roundabout entries end, and its exits begin, beside the ring lane).

        The bridge runs along the lane that passes closest to both points (the ring), its
        lateral offset blended from the end's to the start's, so the ego changes lanes there
        on the road instead of cutting the chord across the kerb. Without such a lane, none.
        """
        best, best_cost = None, BRIDGE_REACH_M * 2
        for center, arc in self._lanes.values():
            (s1, d1), (s2, d2) = (_project(center, arc, p) for p in (end, start))
            if d1 < BRIDGE_REACH_M and d2 < BRIDGE_REACH_M and 0.0 < s2 - s1 < BRIDGE_MAX_M and d1 + d2 < best_cost:
                best, best_cost = (center, arc, s1, s2), d1 + d2
        if best is None:
            return np.zeros((0, 2))
        center, arc, s1, s2 = best
        s = np.arange(s1, s2, self.spacing)[1:]
        along = np.stack([np.interp(s, arc, center[:, 0]), np.interp(s, arc, center[:, 1])], -1)
        at = lambda v: np.array([np.interp(v, arc, center[:, 0]), np.interp(v, arc, center[:, 1])])
        u = ((s - s1) / (s2 - s1))[:, None]
        return along + (1 - u) * (end - at(s1)) + u * (start - at(s2))

    def _successor(self, network, key, route):
        a, b, i = key
        nexts = network.graph.get(b, {})
        if not nexts:
            return None
        next_to, next_id = None, None
        for r in route:
            if r[0] == b and r[1] in nexts:
                next_to, next_id = r[1], r[2]
                break
        center, _ = self._lanes[key]
        end, end_heading = center[-1], _heading(center, True)
        if next_to is None:  # no route: the straightest continuation
            def turn(c):
                lanes = [self._lanes.get((b, c, j)) for j in range(len(nexts[c]))]
                lanes = [l for l in lanes if l is not None]
                if not lanes:
                    return np.inf
                return abs(frames.wrap_angle(_heading(lanes[0][0], False) - end_heading))
            next_to = min(nexts, key=turn)
        count = len(nexts[next_to])
        if next_id is None or not 0 <= next_id < count:
            if count == len(network.graph[a][b]) and i < count:
                next_id = i
            else:
                starts = [self._lanes[(b, next_to, j)][0][0] for j in range(count) if (b, next_to, j) in self._lanes]
                next_id = int(np.argmin([np.linalg.norm(p - end) for p in starts])) if starts else 0
        nkey = (b, next_to, next_id)
        return nkey if nkey in self._lanes else None


def _speed_limit(lane) -> float:
    limit = getattr(lane, "speed_limit", None)
    return float(limit) if limit is not None else float("nan")


def route_observation(env, provider: RouteProvider | None = None) -> dict:
    """``obs["route"]`` for the env's current state (a fresh provider unless one is given)."""
    return (provider or RouteProvider())(env)


def straight_route(lane_width: float = 4.0, points: int = ROUTE_POINTS, spacing: float = ROUTE_SPACING,
                   back: float = ROUTE_BACK) -> dict:
    """The fallback without a road network: straight lanes at -w, 0, +w along the ego's heading."""
    y = np.arange(points) * spacing - back
    paths = np.stack([np.stack([np.full(points, x), y], -1) for x in (-lane_width, 0.0, lane_width)]).astype(np.float32)
    return {"paths": paths, "valid": np.array([True, True, True]), "speed_limit": float("nan"),
            "speed_limits": np.full(points, np.nan, np.float32), "junction": np.zeros(points, bool),
            "spacing": spacing, "back": back}
