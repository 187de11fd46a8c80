"""Work zones: cones or barriers that close one lane over a stretch.

A zone closes an edge lane (the leftmost or rightmost of its road) from ``start`` to ``end``
(metres along it): a taper of cones leads across the lane, then cones (kind CONES) or
red-and-white barrier segments behind a striped board (kind BARRIERS) run along its side
toward the open lane. Zones are placed at reset from the episode's seed, at ``rate`` zones
per km of road where a zone may go (:func:`stretches`: roads of at least two lanes, away
from their ends, 60 m to 1 km from the ego's start; on Town maps only roads whose lanes all
lead the same way, never a junction approach or a source).

What the simulation sees is separate from what the cameras see. Traffic sees a row of
narrow :class:`ClosureBlock` obstacles (highway-env's ``road.objects``) on the closed lane's
centre, from the middle of the taper to the end: highway-env's neighbour search counts an
object on every lane whose centre is within half a width plus 1 m, so cones on the line
between two lanes would stop the open lane too. IDM brakes behind the first block, MOBIL
leaves the lane ahead of it, and :func:`make_zone_aware` lets a driver that had to stop pull
out once MOBIL's safety criterion allows (highway-env never changes lanes below 1 m/s).
The cameras see the cones and barriers (:func:`zone_parts`); the GT vector map never holds
a zone (the paint still shows the lane).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

from .gt_map import LaneKey
from .town.sim import TownSimEnv
from .town.traffic import safe_to_enter

TOWN_RATE = 5.0  # zones per km of road where one may go: the default on Town maps (stock scenarios: 0)
CONES, BARRIERS = 0, 1
KIND_NAMES = ("cones", "barriers")
ZONE_LENGTH = (40.0, 90.0)  # m, taper included
TAPER = 12.0  # m: the drums leading across the lane
TAPER_DRUMS = 6
END_MARGIN = 15.0  # m kept free at both ends of a lane
EGO_CLEARANCE = (60.0, 1000.0)  # m from the ego's start: where zones may go
ZONE_GAP = 30.0  # m between two zones on one road
BLOCK_LENGTH = 2.0  # m: the obstacles traffic sees (short: IDM keeps 10 m centre to centre, so the driver stops 6.5 m before it)
BLOCK_WIDTH = 1.0
COMFORT_BRAKING = 3.0  # m/s^2
CLOSED_LANE_MARGIN = 20.0  # m: nobody changes into a lane closed within its stopping distance plus this
CRAWL_RANGE = 8.0  # m: a driver pulling out this close to a closure crawls
CRAWL_SPEED = 1.5  # m/s
CRAWL_STOP = 1.0  # m: it stops this short of the closure
RESET_BRAKING = 3.0  # m/s^2: vehicles closer to a zone at reset than they stop at this are removed
OUTLINE_POINTS = 4  # per side of a zone's outline in the world state
MAX_ZONES = 16  # default padding of the world state's zone rows
ZONE_STREAM = 0x20AE  # the zone generator's key after the episode seed

# What the cameras draw: (length, width, height) m.
CONE_SIZE = (0.6, 0.6, 1.0)  # channelizer drums, as highway work zones use
CONE_SPACING = 5.0
BARRIER_SIZE = (2.0, 0.35, 0.9)
BARRIER_SPACING = 2.6
BOARD_STRIPES = 5  # boxes across the lane, alternating red and white
BOARD_SIZE = (0.2, 1.1)  # depth, height
EDGE_INSET = 0.3  # m inside the lane's edges
ORANGE, RED, WHITE = (255, 125, 0), (215, 25, 25), (245, 245, 245)


@dataclass(frozen=True)
class WorkZone:
    lanes: tuple[LaneKey, ...]  # the closed lane, road after road (one index on each)
    start: float  # m along them: the taper's first cone
    end: float
    kind: int  # CONES or BARRIERS

    @property
    def lane_index(self) -> int:
        return self.lanes[0][2]

    def open_side(self) -> float:
        """+1 where the open lane lies at positive lateral offsets (the zone closes lane 0), else -1."""
        return 1.0 if self.lane_index == 0 else -1.0


class LaneChain:
    """Consecutive lanes as one: positions and headings at metres along them."""

    def __init__(self, network, keys: tuple[LaneKey, ...]):
        self.lanes = [network.get_lane(k) for k in keys]
        self.offsets = np.cumsum([0.0] + [lane.length for lane in self.lanes])

    @property
    def length(self) -> float:
        return float(self.offsets[-1])

    @property
    def width(self) -> float:
        return float(self.lanes[0].width)

    def _locate(self, s: float):
        i = int(np.clip(np.searchsorted(self.offsets, s, side="right") - 1, 0, len(self.lanes) - 1))
        return self.lanes[i], s - self.offsets[i]

    def position(self, s: float, r: float) -> np.ndarray:
        lane, local = self._locate(s)
        return lane.position(local, r)

    def heading_at(self, s: float) -> float:
        lane, local = self._locate(s)
        return float(lane.heading_at(local))

    def covers(self, xy: np.ndarray, low: float, high: float) -> bool:
        """Whether a point lies on the chain's surface between ``low`` and ``high`` metres."""
        for lane, offset in zip(self.lanes, self.offsets):
            s, r = lane.local_coordinates(xy)
            if 0.0 <= s <= lane.length and abs(r) < lane.width / 2 and low <= s + offset <= high:
                return True
        return False


@dataclass(frozen=True)
class Stretch:
    """Where along a run of roads (lane k of each continues on lane k of the next) a zone may lie."""

    roads: tuple[tuple[str, str], ...]
    lanes: int
    low: float  # m along the run
    high: float


class ClosureBlock(Obstacle):
    """One piece of a closure as traffic sees it (not drawn: the cameras draw the zone's parts)."""

    def __init__(self, road, position, heading: float, length: float):
        super().__init__(road, position, heading)
        self.LENGTH, self.WIDTH = length, BLOCK_WIDTH
        self.diagonal = float(np.hypot(length, BLOCK_WIDTH))


# ---------------------------------------------------------------------- where zones go
def default_rate(sim) -> float:
    """Zones per km when the env option is not given."""
    return TOWN_RATE if isinstance(sim, TownSimEnv) else 0.0


def stretches(network, ego_start: np.ndarray, ego_heading: float, town=None) -> list[Stretch]:
    """Where zones may lie: runs of eligible roads (:func:`road_runs`), END_MARGIN from their
    ends, at least EGO_CLEARANCE[0] from the ego's start; on stock maps, whose roads run on
    for kilometres, only ahead of the ego and at most EGO_CLEARANCE[1] from it."""
    out = []
    for roads in road_runs(network, town):
        chain = LaneChain(network, tuple((*r, 0) for r in roads))
        s = np.arange(END_MARGIN, chain.length - END_MARGIN, 1.0)
        if len(s) < 2:
            continue
        offset = np.array([chain.position(v, 0.0) for v in s]) - ego_start
        d = np.linalg.norm(offset, axis=1)
        ok = d >= EGO_CLEARANCE[0]
        if town is None:
            ok &= (d <= EGO_CLEARANCE[1]) & (offset @ [np.cos(ego_heading), np.sin(ego_heading)] > 0)
        for lo, hi in _true_runs(ok):
            out.append(Stretch(roads, len(network.graph[roads[0][0]][roads[0][1]]), float(s[lo]), float(s[hi - 1])))
    return out


def road_runs(network, town=None) -> list[tuple[tuple[str, str], ...]]:
    """Maximal runs of eligible roads (:func:`_eligible`) where each road is the only one
    after the previous and lane k leads to lane k (Town maps cut a road into pieces)."""
    roads = [(a, b) for a, targets in network.graph.items() for b in targets if _eligible(network, (a, b), town)]
    eligible = set(roads)
    nxt = {}
    for a, b in roads:
        after = [(b, c) for c in network.graph.get(b, {})]
        if len(after) == 1 and after[0] in eligible and _lanes_continue(network, (a, b), after[0], town):
            nxt[(a, b)] = after[0]
    starts = [r for r in roads if r not in set(nxt.values())]
    runs = []
    for road in starts:
        run = [road]
        while run[-1] in nxt and nxt[run[-1]] not in run:
            run.append(nxt[run[-1]])
        runs.append(tuple(run))
    return runs


def _lanes_continue(network, road: tuple[str, str], after: tuple[str, str], town) -> bool:
    n = len(network.graph[road[0]][road[1]])
    if len(network.graph[after[0]][after[1]]) != n:
        return False
    return town is None or all(town.successors[(*road, k)] == ((*after, k),) for k in range(n))


def _eligible(network, road: tuple[str, str], town) -> bool:
    """At least two lanes of one width, none forbidden; stock maps: straight lanes; Town maps:
    a road proper (not a junction, ramp or source) whose lanes all lead to the same roads,
    none into a junction (approaches are where drivers pick their turn lane)."""
    lanes = network.graph[road[0]][road[1]]
    keys = [(*road, k) for k in range(len(lanes))]
    if len(lanes) < 2 or any(lane.forbidden or lane.width != lanes[0].width for lane in lanes):
        return False
    if town is None:
        return all(type(lane) is StraightLane for lane in lanes)
    if any(town.groups[k][0] not in "cd" or k in town.sources or lane.priority < 0 for k, lane in zip(keys, lanes)):
        return False
    leads = [frozenset(n[:2] for n in town.successors[k]) for k in keys]
    return all(x == leads[0] for x in leads) and not any(town.groups[n][0] == "j" for k in keys for n in town.successors[k])


def _true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    return list(zip(edges[::2], edges[1::2]))


def draw_zones(rng: np.random.Generator, candidates: list[Stretch], rate: float) -> list[WorkZone]:
    """Poisson(rate x km of the stretches long enough for a zone) zones, each on an edge lane
    of a stretch drawn by length; a draw within ZONE_GAP of an earlier zone on its run is dropped."""
    candidates = [c for c in candidates if c.high - c.low >= ZONE_LENGTH[0]]
    lengths = np.array([c.high - c.low for c in candidates])
    if rate <= 0 or not candidates:
        return []
    zones: list[tuple[Stretch, WorkZone]] = []
    for _ in range(int(rng.poisson(rate * lengths.sum() / 1000.0))):
        c = candidates[int(rng.choice(len(candidates), p=lengths / lengths.sum()))]
        length = float(rng.uniform(ZONE_LENGTH[0], min(ZONE_LENGTH[1], c.high - c.low)))
        start = c.low + float(rng.uniform()) * (c.high - c.low - length)
        k = 0 if rng.uniform() < 0.5 else c.lanes - 1
        kind = int(rng.integers(2))
        if any(d.roads == c.roads and start < z.end + ZONE_GAP and z.start < start + length + ZONE_GAP for d, z in zones):
            continue
        zones.append((c, WorkZone(tuple((*r, k) for r in c.roads), start, start + length, kind)))
    return [z for _, z in zones]


# ---------------------------------------------------------------------- the simulation
def closure_blocks(zone: WorkZone, road) -> list[ClosureBlock]:
    chain = LaneChain(road.network, zone.lanes)
    edges = np.arange(zone.start + TAPER / 2, zone.end, BLOCK_LENGTH)
    ends = np.r_[edges[1:], zone.end]
    return [ClosureBlock(road, chain.position((a + b) / 2, 0.0), chain.heading_at((a + b) / 2), b - a) for a, b in zip(edges, ends)]


def install(road, zones: list[WorkZone], keep: object) -> None:
    """Put the zones' blocks on the road and take away the vehicles (all but ``keep``, the
    ego) that stand in a closed stretch, or before it closer than they could stop (the zone
    appears at reset)."""
    for zone in zones:
        chain = LaneChain(road.network, zone.lanes)
        clear = lambda v: v.LENGTH + v.speed ** 2 / (2.0 * RESET_BRAKING)
        road.vehicles = [v for v in road.vehicles if v is keep or not chain.covers(v.position, zone.start - clear(v), zone.end + v.LENGTH)]
        road.objects.extend(closure_blocks(zone, road))


def choose_lane_near_closures(v: IDMVehicle) -> None:
    """After MOBIL: never head into a lane closed within a comfortable stopping distance
    (MOBIL sees only the acceleration there now); standing behind a closure (MOBIL never
    changes lanes below 1 m/s), head for a side lane as soon as its safety criterion allows."""
    if v.target_lane_index != v.lane_index:
        gap = closure_gap(v, v.target_lane_index)
        if gap is not None and gap < v.speed ** 2 / (2.0 * COMFORT_BRAKING) + CLOSED_LANE_MARGIN:
            v.target_lane_index = v.lane_index
    elif abs(v.speed) < 1.0 and closure_gap(v) is not None:
        for side in v.road.network.side_lanes(v.lane_index):
            if closure_gap(v, side) is None and safe_to_enter(v, side):
                v.target_lane_index = side
                return


def creep_past_closure(v: IDMVehicle) -> None:
    """Pulling out of a closed lane slowly, close to the closure, crawl at CRAWL_SPEED (stopping
    CRAWL_STOP short of it): IDM keeps 10 m to a leader, centre to centre, and would hold a
    standing driver where it is, while it cannot move sideways without moving forward."""
    if v.crashed or v.target_lane_index == v.lane_index:
        return
    gap = closure_gap(v)
    if gap is not None and gap < CRAWL_RANGE and v.speed <= CRAWL_SPEED:
        ahead, _ = v.road.neighbour_vehicles(v, v.target_lane_index)
        crawl = float(np.clip(2.0 * (CRAWL_SPEED - v.speed), -v.ACC_MAX, 1.0)) if gap > CRAWL_STOP else -v.ACC_MAX
        v.action["acceleration"] = float(np.clip(min(v.acceleration(ego_vehicle=v, front_vehicle=ahead), crawl), -v.ACC_MAX, v.ACC_MAX))


def closure_gap(v: IDMVehicle, lane_index: LaneKey | None = None) -> float | None:
    """Metres from ``v``'s front to the closure that leads it on a lane (its own by default), or None."""
    front, _ = v.road.neighbour_vehicles(v, lane_index or v.lane_index)
    if not isinstance(front, ClosureBlock):
        return None
    return v.lane_distance_to(front) - (v.LENGTH + front.LENGTH) / 2


@cache
def _zone_aware(cls: type) -> type:
    """``cls`` with :func:`choose_lane_near_closures` after its lane-change policy, :func:`creep_past_closure`
    after its action, and no reversing."""

    class ZoneAware(cls):
        zone_aware = True

        def change_lane_policy(self) -> None:
            super().change_lane_policy()
            choose_lane_near_closures(self)

        def act(self, action=None) -> None:
            super().act(action)
            creep_past_closure(self)

        def step(self, dt: float) -> None:
            # brake to a stop, never into reverse (IDM's braking is not bounded at zero speed,
            # and a driver backing up steers the wrong way)
            self.action["acceleration"] = max(self.action["acceleration"], -max(self.speed, 0.0) / dt)
            super().step(dt)

    ZoneAware.__name__ = ZoneAware.__qualname__ = f"ZoneAware{cls.__name__}"
    return ZoneAware


def make_zone_aware(vehicles: list, skip: object = None) -> None:
    """Give every IDM/MOBIL driver (but ``skip``) the zone-aware behaviour by swapping its
    class for a subclass (as bevenv.neighbours does with roads)."""
    for v in vehicles:
        if v is not skip and isinstance(v, IDMVehicle) and not getattr(v, "zone_aware", False):
            v.__class__ = _zone_aware(type(v))


# ---------------------------------------------------------------------- cameras and state
@dataclass(frozen=True)
class ZoneParts:
    """What the cameras draw, world frame: one row per cone, barrier segment or board stripe."""

    xy: np.ndarray  # (P, 2)
    heading: np.ndarray  # (P,)
    size: np.ndarray  # (P, 3) length, width, height
    colors: np.ndarray  # (P, 3) uint8

    @staticmethod
    def concat(parts: list["ZoneParts"]) -> "ZoneParts":
        if not parts:
            return ZoneParts(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
        return ZoneParts(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("xy", "heading", "size", "colors")))


def zone_parts(zone: WorkZone, network) -> ZoneParts:
    chain = LaneChain(network, zone.lanes)
    edge = zone.open_side() * (chain.width / 2 - EDGE_INSET)  # lateral offset of the side toward the open lane
    taper = np.linspace(0.0, 1.0, TAPER_DRUMS)
    groups = [(zone.start + taper * TAPER, -edge + taper * 2 * edge, CONE_SIZE, [ORANGE])]  # (s, r, size, colours)
    if zone.kind == CONES:
        run = np.arange(zone.start + TAPER + CONE_SPACING, zone.end + 1e-6, CONE_SPACING)
        groups.append((run, np.full(len(run), edge), CONE_SIZE, [ORANGE]))
    else:
        across = np.linspace(-edge, edge, BOARD_STRIPES + 1)
        board = (BOARD_SIZE[0], abs(across[1] - across[0]), BOARD_SIZE[1])
        groups.append((np.full(BOARD_STRIPES, zone.start + TAPER / 2 - 1.0), (across[:-1] + across[1:]) / 2, board, [RED, WHITE]))
        run = np.arange(zone.start + TAPER + BARRIER_SIZE[0] / 2, zone.end - BARRIER_SIZE[0] / 2 + 1e-6, BARRIER_SPACING)
        groups.append((run, np.full(len(run), edge), BARRIER_SIZE, [RED, WHITE]))
    s = np.concatenate([g[0] for g in groups])
    r = np.concatenate([g[1] for g in groups])
    size = np.concatenate([np.tile(g[2], (len(g[0]), 1)) for g in groups])
    colors = np.concatenate([np.array(g[3], np.uint8)[np.arange(len(g[0])) % len(g[3])] for g in groups])  # alternating
    xy = np.array([chain.position(a, b) for a, b in zip(s, r)])
    return ZoneParts(xy, np.array([chain.heading_at(a) for a in s]), size, colors)


def world_fields(zones: list[WorkZone], network) -> dict[str, np.ndarray]:
    """The zones as WorldState's zone_* arrays (world frame, one row per zone)."""
    rows = []
    for z in zones:
        chain = LaneChain(network, z.lanes)
        along = np.linspace(z.start, z.end, OUTLINE_POINTS)
        outline = [chain.position(s, -chain.width / 2) for s in along] + [chain.position(s, chain.width / 2) for s in along[::-1]]
        rows.append((chain.position(z.start, 0.0), chain.position(z.end, 0.0), z.end - z.start, chain.width, z.lane_index, z.kind, outline))
    n = len(rows)
    return {
        "zone_start": np.array([r[0] for r in rows], np.float64).reshape(n, 2),
        "zone_end": np.array([r[1] for r in rows], np.float64).reshape(n, 2),
        "zone_length": np.array([r[2] for r in rows], np.float64),
        "zone_width": np.array([r[3] for r in rows], np.float64),
        "zone_lane": np.array([r[4] for r in rows], np.int8),
        "zone_kind": np.array([r[5] for r in rows], np.int8),
        "zone_outline": np.array([r[6] for r in rows], np.float64).reshape(n, 2 * OUTLINE_POINTS, 2),
    }
