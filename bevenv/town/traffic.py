"""Traffic on a Town map: routes, the road that keeps every route on its lanes, and the
drivers.

highway-env routes are lists of roads, and at the end of a lane a vehicle drives on to
the next road of its route, keeping its lane index where the two roads are equally wide,
else taking the nearest lane. On a Town map a lane feeds only some of the roads that
leave its end (a turn lane feeds its turn), so :class:`TownRoad` checks, as a vehicle
reaches the end of its lane, that its lane feeds the next road of its route; where it
does not, the route is replanned from a road the lane does feed, as a driver who missed
the turn lane goes on and finds another way. Nobody ever jumps sideways onto a lane.

Right of way is decided at the junction's entry, as a driver does at a stop line (and as
SUMO does): a driver about to enter waits there while a vehicle with precedence will cross
its path through the junction within the next seconds. Vehicles inside the junction
(roundabouts: on the ring) come first, then higher lane priority, then whoever reaches
its line first. That order is strict, so nobody waits in a circle and junctions do not
gridlock; and nobody enters while a vehicle stands in its way through the junction.

Drivers (:class:`TownIDM`, :class:`TownAggressive`, :class:`TownDefensive`) are
highway-env's IDM/MOBIL, aggressive and defensive vehicles that also change lanes
toward the lanes that feed their route, wait at junction entries, and keep a speed set
by the lane's limit and their own temperament.
"""

from __future__ import annotations

import heapq

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from ..gt_map import LaneKey
from .lanes import lane_coordinates, lane_positions, sample_lane_points
from .network import TownMap

HORIZON = np.arange(0.0, 5.01, 0.25)  # s: how far ahead a driver at a junction's entry looks
CLEARANCE = 2.5  # m: paths closer than this conflict (two half widths and a margin)
STOP_LINE_RANGE = 20.0  # m: drivers decide at least this far before a junction
PATH_LENGTH = 40.0  # m: the part of its way through a junction that a driver keeps clear
LOOKAHEAD = 60.0  # m: how far along its route a driver looks for the vehicle it follows


class RoutePlanner:
    """Shortest routes (by length) between the nodes of a map, and which sinks each node
    leads to."""

    def __init__(self, town: TownMap):
        graph = town.network.graph
        self.edges = {a: [(b, float(lanes[0].length)) for b, lanes in targets.items()] for a, targets in graph.items()}
        self.sink_nodes = tuple(dict.fromkeys(key[1] for key in town.sinks))
        into: dict[str, list[str]] = {}
        for a, targets in graph.items():
            for b in targets:
                into.setdefault(b, []).append(a)
        self._leads_to: dict[str, list[str]] = {}  # node -> sink nodes reachable from it
        for sink in self.sink_nodes:
            seen, stack = {sink}, [sink]
            while stack:
                for a in into.get(stack.pop(), []):
                    if a not in seen:
                        seen.add(a)
                        stack.append(a)
            for node in seen:
                self._leads_to.setdefault(node, []).append(sink)
        self._paths: dict[tuple[str, str], list[str]] = {}

    def sinks_from(self, node: str) -> list[str]:
        return self._leads_to.get(node, [])

    def path(self, start: str, goal: str) -> list[str]:
        """Nodes from start to goal (Dijkstra; ties go to the earlier road in the network)."""
        key = (start, goal)
        if key not in self._paths:
            best, previous, heap, order = {start: 0.0}, {}, [(0.0, 0, start)], 1
            while heap:
                d, _, node = heapq.heappop(heap)
                if node == goal:
                    break
                if d > best[node]:
                    continue
                for nxt, length in self.edges.get(node, []):
                    if d + length < best.get(nxt, np.inf):
                        best[nxt], previous[nxt] = d + length, node
                        heapq.heappush(heap, (d + length, order, nxt))
                        order += 1
            if goal not in best:
                raise ValueError(f"no route from {start} to {goal}")
            nodes = [goal]
            while nodes[-1] != start:
                nodes.append(previous[nodes[-1]])
            self._paths[key] = nodes[::-1]
        return self._paths[key]

    def length(self, start: str, goal: str) -> float:
        """Metres along the shortest route between two nodes."""
        nodes = self.path(start, goal)
        return sum(dict(self.edges[a])[b] for a, b in zip(nodes[:-1], nodes[1:]))

    def route(self, road: tuple[str, str], goal: str) -> list[tuple]:
        """A highway-env route from a road to ``goal``: roads without lane indices (a lane
        index on the current road would stop MOBIL from changing lanes on it)."""
        path = self.path(road[1], goal)
        return [(*road[:2], None)] + [(a, b, None) for a, b in zip(path[:-1], path[1:])]


def next_road(vehicle: ControlledVehicle) -> tuple[str, str] | None:
    """The road a vehicle's route takes after the one it is on."""
    route, lane = vehicle.route, vehicle.target_lane_index
    if route and len(route) > 1 and route[0][:2] == lane[:2]:
        return route[1][:2]
    return None


class TownRoad(Road):
    """highway-env's road on a Town map: routes kept on their lanes, right of way at
    junction entries, and the collision broad phase in numpy (Road tests every pair of
    vehicles every step, which grows with the square of the traffic)."""

    def __init__(self, town: TownMap, planner: RoutePlanner, np_random: np.random.Generator, record_history: bool = False):
        super().__init__(network=town.network, np_random=np_random, record_history=record_history)
        self.town = town
        self.planner = planner
        self._paths: dict[tuple, tuple[set, np.ndarray]] = {}
        self._futures: np.ndarray | None = None  # (vehicles, HORIZON, 2)
        self._positions: tuple[list, np.ndarray] | None = None
        self._lane_hits: dict[LaneKey, tuple[np.ndarray, np.ndarray]] = {}
        self._neighbours: dict[tuple, tuple] = {}

    def act(self) -> None:
        for v in self.vehicles:
            if isinstance(v, ControlledVehicle):
                self._keep_route_on_lanes(v)
        self._futures = self._positions = None  # positions change only in step()
        self._lane_hits, self._neighbours = {}, {}
        super().act()

    def feeds(self, lane: LaneKey, road: tuple[str, str]) -> bool:
        return any(n[:2] == road for n in self.town.successors[lane])

    def _keep_route_on_lanes(self, v: ControlledVehicle) -> None:
        """At the end of its lane, make sure the vehicle's route goes on along a road its
        lane feeds."""
        if self.network.get_lane(v.target_lane_index).after_end(v.position):
            self._reroute_if_unfed(v)

    def _reroute_if_unfed(self, v: ControlledVehicle) -> None:
        """If the vehicle's lane does not feed the next road of its route, replan from a
        road it does feed: toward the same sink if it can, else toward another."""
        lane_key = v.target_lane_index
        nexts = self.town.successors[lane_key]
        road = next_road(v)
        if not nexts or (road is not None and self.feeds(lane_key, road)):
            return
        goal = v.route[-1][1] if v.route else None
        options = [n for n in nexts if goal in self.planner.sinks_from(n[1])]
        if not options:
            options = [n for n in nexts if self.planner.sinks_from(n[1])]
            goal = None
        choice = options[int(self.np_random.integers(len(options)))]
        if goal is None:
            reachable = self.planner.sinks_from(choice[1])
            goal = reachable[int(self.np_random.integers(len(reachable)))]
        v.route = [(*lane_key[:2], None)] + self.planner.route(choice, goal)

    # ------------------------------------------------------------------ right of way
    def entry(self, v: Vehicle) -> tuple[str, float] | None:
        """(junction, metres to its entry) for a vehicle whose route enters a junction from
        the lane it is on; None for anyone else (inside a junction, say)."""
        road = next_road(v) if isinstance(v, ControlledVehicle) else None
        if road is None or v.lane_index[:2] != v.target_lane_index[:2]:
            return None
        junction = self.town.groups[(*road, 0)]
        if not junction.startswith("j") or self.town.groups[v.lane_index].startswith("j"):
            return None
        lane = self.network.get_lane(v.lane_index)
        return junction, lane.length - lane.local_coordinates(v.position)[0] - v.LENGTH / 2

    def stop_line(self, v: ControlledVehicle) -> float | None:
        """Metres to the junction entry ahead where ``v`` must wait, or None if it may go
        (or is not about to enter a junction, or is committed: too close to stop)."""
        entry = self.entry(v)
        if entry is None:
            return None
        junction, gap = entry
        if gap > max(STOP_LINE_RANGE, v.speed ** 2 / 6.0 + 10.0) or _committed(v, gap):
            return None
        self._reroute_if_unfed(v)  # too late to change lanes: go the way this lane goes
        own_lanes, path = self._path(v, junction)
        if len(path) == 0:  # its lane leads nowhere into the junction: nothing to keep clear
            return None
        futures = self._predicted()
        lo, hi = path.min(0) - CLEARANCE, path.max(0) + CLEARANCE
        near = np.flatnonzero(((futures.max(1) >= lo) & (futures.min(1) <= hi)).all(1))
        near = near[np.linalg.norm(futures[near][:, :, None] - path[None, None], axis=-1).min(axis=(1, 2)) < CLEARANCE]
        me = self.vehicles.index(v)
        rank = self._rank(v, me, junction)
        for k in near:
            w = self.vehicles[k]
            if k != me and w.lane_index not in own_lanes and self._rank(w, k, junction) > rank:  # own lanes: followed, not yielded to
                return gap
        return None

    def _path(self, v: ControlledVehicle, junction: str) -> tuple[set, np.ndarray]:
        """The lanes ``v`` is on and will take through the junction, and points along the
        latter, up to PATH_LENGTH."""
        roads = [r[:2] for r in v.route[1:]]
        key = (v.lane_index, v.target_lane_index, tuple(roads[:6]))
        if key not in self._paths:
            lanes, length = [v.target_lane_index], 0.0
            for road in roads:
                nexts = [n for n in self.town.successors[lanes[-1]] if n[:2] == road]
                if not nexts or self.town.groups[nexts[0]] != junction or length > PATH_LENGTH:
                    break
                lanes.append(nexts[0])
                length += self.network.get_lane(nexts[0]).length
            points = [sample_lane_points(self.network.get_lane(k), 1.0, (0.0,))[0] for k in lanes[1:]]
            self._paths[key] = ({v.lane_index, *lanes}, np.concatenate(points) if points else np.zeros((0, 2)))
        return self._paths[key]

    def _rank(self, v: Vehicle, index: int, junction: str) -> tuple:
        """Precedence at ``junction``: inside it, or committed to entering it, first; then
        the priority of the lane it will enter by; then the earlier arrival; the order on
        the road breaks exact ties."""
        order = -index
        if self.town.groups[v.lane_index] == junction:
            return (1, 0, 0.0, order)
        entry = self.entry(v)
        if entry is None or entry[0] != junction:
            return (0, -np.inf, -np.inf, order)
        if _committed(v, entry[1]):
            return (1, 0, 0.0, order)
        eta = entry[1] / max(v.speed, 0.5)
        return (0, self.network.get_lane((*next_road(v), 0)).priority, -eta, order)

    def _predicted(self) -> np.ndarray:
        """Every vehicle's positions over HORIZON at constant speed (computed once a step)."""
        if self._futures is None:
            self._futures = np.array([self._predict(v) for v in self.vehicles])
        return self._futures

    def _predict(self, v: Vehicle) -> np.ndarray:
        """Along the lanes the vehicle's route takes (highway-env's own prediction indexes
        the next road by the current lane's index, which fails where roads differ in
        width); straight ahead for a vehicle without a route."""
        if not isinstance(v, ControlledVehicle):
            return v.position + HORIZON[:, None] * v.velocity
        lane = self.network.get_lane(v.lane_index)
        ahead = lane.local_coordinates(v.position)[0] + max(v.speed, 0.0) * HORIZON
        keys, end = [v.lane_index], lane.length
        roads = [r[:2] for r in v.route or []]
        for road in roads[1:] if roads and roads[0] == v.lane_index[:2] else roads:
            if end >= ahead[-1]:
                break
            nexts = [n for n in self.town.successors[keys[-1]] if n[:2] == road]
            if not nexts:
                break
            keys.append(nexts[0])
            end += self.network.get_lane(nexts[0]).length
        lanes = [self.network.get_lane(k) for k in keys]
        offsets = np.cumsum([0.0] + [l.length for l in lanes[:-1]])
        which = np.clip(np.searchsorted(offsets, ahead, side="right") - 1, 0, len(lanes) - 1)
        out = np.empty((len(ahead), 2))
        for k in np.unique(which):
            out[which == k] = lane_positions(lanes[k], ahead[which == k] - offsets[k])
        return out

    # ------------------------------------------------------------------ car following
    def neighbour_vehicles(self, vehicle: Vehicle, lane_index: LaneKey = None) -> tuple[Vehicle | None, Vehicle | None]:
        """The vehicles ahead of and behind ``vehicle`` on a lane, as highway-env finds them
        (anyone within a metre of the lane's width; ties as in its loop), but looking on
        along the lanes the vehicle's route takes for LOOKAHEAD metres: roads are cut into
        pieces, some a metre long, and a queue two pieces ahead must be seen in time."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        key = (id(vehicle), lane_index, getattr(vehicle, "target_lane_index", None), len(getattr(vehicle, "route", None) or ()))
        if key not in self._neighbours:
            self._neighbours[key] = self._find_neighbours(vehicle, lane_index)
        return self._neighbours[key]

    def _find_neighbours(self, vehicle: Vehicle, lane_index: LaneKey) -> tuple[Vehicle | None, Vehicle | None]:
        others, xy = self._snapshot()
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        along, found = np.zeros(len(others)), np.zeros(len(others), bool)
        for key, offset in self._lanes_ahead(vehicle, lane_index, s + LOOKAHEAD):
            on, here = self._on_lane(key)
            new = here & ~found  # a vehicle counts on the first lane it is found on, as in highway-env's loop
            along[new], found = on[new] + offset, found | here
        if vehicle in others:
            found[others.index(vehicle)] = False
        front = np.flatnonzero(found & (along >= s))
        rear = np.flatnonzero(found & (along < s))
        lead = front[along[front] == along[front].min()][-1] if len(front) else None
        back = rear[along[rear] == along[rear].max()][0] if len(rear) else None
        return (None if lead is None else others[lead]), (None if back is None else others[back])

    def _lanes_ahead(self, vehicle: Vehicle, lane_index: LaneKey, reach: float) -> list[tuple[LaneKey, float]]:
        """``lane_index`` and the lanes after it, with where each starts along the chain,
        until ``reach``: along the vehicle's route where the lanes feed it, else the first
        successor."""
        roads = [r[:2] for r in vehicle.route or []] if isinstance(vehicle, ControlledVehicle) else []
        chain, key, end = [(lane_index, 0.0)], lane_index, self.network.get_lane(lane_index).length
        step = roads.index(key[:2]) + 1 if key[:2] in roads else 0
        while end < reach:
            nexts = self.town.successors.get(key, ())
            if not nexts:
                break
            on_route = [n for n in nexts if step < len(roads) and n[:2] == roads[step]]
            if not on_route and isinstance(vehicle, ControlledVehicle) and vehicle.target_lane_index in nexts:
                on_route = [vehicle.target_lane_index]  # it has just turned onto its next lane
                step = roads.index(on_route[0][:2]) if on_route[0][:2] in roads else step
            key = (on_route or list(nexts))[0]
            step += 1
            chain.append((key, end))
            end += self.network.get_lane(key).length
        return chain

    def _snapshot(self) -> tuple[list, np.ndarray]:
        """Vehicles and objects with their positions (cached: positions change only in step())."""
        if self._positions is None:
            others = self.vehicles + self.objects
            self._positions = (others, np.array([o.position for o in others]).reshape(-1, 2))
        return self._positions

    def _on_lane(self, key: LaneKey) -> tuple[np.ndarray, np.ndarray]:
        """Everyone's longitudinal coordinate on a lane, and who highway-env counts as on it
        (``AbstractLane.on_lane`` with a 1 m margin); cached like the positions, as are the
        neighbours found."""
        if key not in self._lane_hits:
            lane = self.network.get_lane(key)
            s, r = lane_coordinates(lane, self._snapshot()[1])
            self._lane_hits[key] = (s, (np.abs(r) <= lane.width / 2 + 1.0) & (s >= -lane.VEHICLE_LENGTH) & (s < lane.length + lane.VEHICLE_LENGTH))
        return self._lane_hits[key]

    # ------------------------------------------------------------------ dynamics
    def step(self, dt: float) -> None:
        """Road.step, with collisions tested only for pairs close enough to touch."""
        for v in self.vehicles:
            v.step(dt)
        if len(self.vehicles) > 1:
            xy = np.array([v.position for v in self.vehicles])
            half_diagonal = np.array([v.diagonal / 2 for v in self.vehicles])
            reach = half_diagonal[:, None] + half_diagonal[None] + np.abs([v.speed * dt for v in self.vehicles])[:, None] + 1e-6
            near = np.linalg.norm(xy[:, None] - xy[None], axis=-1) <= reach
            for i, j in zip(*np.nonzero(np.triu(near, 1))):
                self.vehicles[i].handle_collisions(self.vehicles[j], dt)
        if self.objects and self.vehicles:  # the same spherical pre-check against static objects (work zones)
            xy = np.array([v.position for v in self.vehicles])
            obj_xy = np.array([o.position for o in self.objects])
            reach = (np.array([v.diagonal for v in self.vehicles])[:, None] + np.array([o.diagonal for o in self.objects])[None]) / 2
            reach += np.abs([v.speed * dt for v in self.vehicles])[:, None] + 1e-6
            near = np.linalg.norm(xy[:, None] - obj_xy[None], axis=-1) <= reach
            for i, j in zip(*np.nonzero(near)):
                self.vehicles[i].handle_collisions(self.objects[j], dt)


def idm_toward_standstill(v: IDMVehicle, gap: float, jam: float = 1.0) -> float:
    """IDM's acceleration toward a standing obstacle ``gap`` metres ahead of ``v``'s front,
    with a jam distance of ``jam`` metres (IDM's own leader gap is 10 m, centre to centre)."""
    speed = max(v.speed, 0.0)
    wanted = jam + speed * v.TIME_WANTED + speed * speed / (2.0 * np.sqrt(v.COMFORT_ACC_MAX * -v.COMFORT_ACC_MIN))
    free = 1.0 - (speed / max(v.target_speed, 0.1)) ** v.DELTA
    return v.COMFORT_ACC_MAX * (free - (wanted / max(gap, 0.1)) ** 2)


def safe_to_enter(v: IDMVehicle, lane: LaneKey) -> bool:
    """MOBIL's safety criterion alone: nobody, ``v`` included, would brake too hard if ``v``
    entered ``lane``."""
    if not v.road.network.get_lane(lane).is_reachable_from(v.position):
        return False
    ahead, behind = v.road.neighbour_vehicles(v, lane)
    limit = -v.LANE_CHANGE_MAX_BRAKING_IMPOSED
    return v.acceleration(ego_vehicle=behind, front_vehicle=v) >= limit and v.acceleration(ego_vehicle=v, front_vehicle=ahead) >= limit


def _committed(v: Vehicle, gap: float) -> bool:
    """Too close to a junction's entry to stop there comfortably (5 m/s^2)."""
    return gap < v.speed ** 2 / 10.0


class TownDriver:
    """What every Town driver adds to its highway-env behaviour: a target speed that
    follows the lane's limit times its own ``speed_factor``; lane changes toward the lanes
    that feed its route, and none away from them; waiting at junction entries; braking
    that never closes on a leader faster than it can stop and never goes into reverse.

    The IDM constants are restated here because highway-env's IntersectionEnv overwrites
    them on IDMVehicle itself; Town traffic must not depend on which env ran first."""

    DISTANCE_WANTED = 5.0 + ControlledVehicle.LENGTH
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0
    collecting_data = False  # LinearVehicle logs features for regression otherwise
    speed_factor = 1.0
    style = "normal"

    def act(self, action=None) -> None:
        if self.crashed:
            super().act(action)
            return
        self.target_speed = self.speed_factor * self.lane.speed_limit
        super().act(action)
        limits = [self.action["acceleration"], self._braking_for_leader()]
        gap = self.road.stop_line(self)
        if gap is not None:
            limits.append(idm_toward_standstill(self, gap))
        self.action["acceleration"] = max(-self.ACC_MAX, min(limits))

    def _braking_for_leader(self) -> float:
        """Never close on the vehicle ahead faster than we can stop behind it: highway-env's
        aggressive and defensive models are linear controllers made for highway merges,
        too gentle for a queue standing at a stop line."""
        front, _ = self.road.neighbour_vehicles(self, self.lane_index)
        if front is None:
            return np.inf
        gap = self.lane_distance_to(front) - (self.LENGTH + front.LENGTH) / 2
        closing = self.speed - max(front.speed, 0.0)
        return -closing ** 2 / (2.0 * max(gap - 1.0, 0.1)) if closing > 0 else np.inf

    def step(self, dt: float) -> None:
        """Brake to a stop, never into reverse: IDM's braking is not bounded at zero speed,
        and highway-env's lane keeping steers the wrong way when a vehicle backs up."""
        self.action["acceleration"] = max(self.action["acceleration"], -self.speed / dt)
        super().step(dt)

    def change_lane_policy(self) -> None:
        road = next_road(self)
        if road is None or self.lane_index != self.target_lane_index:
            super().change_lane_policy()
            return
        feeding = [k for k in range(len(self.road.network.graph[self.lane_index[0]][self.lane_index[1]]))
                   if self.road.feeds((*self.lane_index[:2], k), road)]
        current = self.lane_index[2]
        if feeding and current not in feeding:  # head for the nearest lane that feeds the route
            toward = (*self.lane_index[:2], current + int(np.sign(min(feeding, key=lambda k: abs(k - current)) - current)))
            if safe_to_enter(self, toward):
                self.target_lane_index = toward
            return
        super().change_lane_policy()
        if feeding and self.target_lane_index[2] not in feeding:
            self.target_lane_index = self.lane_index



class TownIDM(TownDriver, IDMVehicle):
    TIME_WANTED = 1.5


class TownAggressive(TownDriver, AggressiveVehicle):
    TIME_WANTED = 1.2
    style = "aggressive"


class TownDefensive(TownDriver, DefensiveVehicle):
    TIME_WANTED = 2.5
    style = "defensive"


# Each style's speed factor range (times the lane's limit).
SPEED_FACTORS = {TownIDM: (0.9, 1.05), TownAggressive: (1.0, 1.15), TownDefensive: (0.8, 0.95)}
