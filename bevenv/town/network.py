"""Town-v0's road networks: a connected highway-env RoadNetwork generated from a map seed.

A map is a small graph of junctions (intersections and roundabouts) scattered on a coarse
layout and joined by two-way roads built from straight and circular pieces. The junctions'
free arms are dead-end roads where traffic enters and leaves the map (sources and sinks),
and a long straight may carry an on- or off-ramp. Everything random comes from one
``numpy.random.default_rng([map_seed, attempt])``: a seed gives the same map in every
process. A draw that fails :func:`~bevenv.town.validity.check_map` is redrawn with the
next attempt number, a bounded number of times, and the seed is refused after that.

Conventions are highway-env's: lane 0 of a road is its leftmost lane and a direction's
lanes lie to the right of the road's axis (traffic keeps right). Edges are painted
CONTINUOUS_LINE, lane dividers STRIPED, the line between the two directions CONTINUOUS
(solid) or STRIPED (dashed); inside junctions only the curbs are painted. Lanes that turn
through an intersection are one-lane roads of their own, one per lane pair, so vehicles
never change lanes inside a junction and every lane ends exactly where its successor starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import cv2
import numpy as np
from highway_env.road.lane import LineType

from ..gt_map import CrossingSite, LaneKey, fill_small_holes
from .geometry import Arc, Piece, Pose, Straight, arc_to_point, connect, dubins, ring_tangent, turn, unit, wrap
from .lanes import TownNetwork, lane_positions
from .raster import Raster, lane_outline
from .validity import InvalidMapError, check_map, lane_successors

NONE, STRIPED, SOLID, EDGE = LineType.NONE, LineType.STRIPED, LineType.CONTINUOUS, LineType.CONTINUOUS_LINE
LATERAL_ACCELERATION = 2.0  # m/s^2: comfortable speed through a curve is sqrt(a * radius)
_AREA_MARGIN = 3.0  # m: a junction's area reaches this far past its mouths


@dataclass(frozen=True)
class TownConfig:
    """What a generated map may contain (ranges are drawn uniformly)."""

    junctions: tuple[int, int] = (2, 4)  # how many intersections and roundabouts
    roundabout_share: float = 0.35
    lane_weights: tuple[float, float, float, float] = (0.35, 0.35, 0.2, 0.1)  # 1..4 lanes per direction
    lane_width: tuple[float, float] = (3.0, 4.0)  # m
    spacing: float = 150.0  # m: least distance between junction centres
    approach: tuple[float, float] = (20.0, 30.0)  # m: straight road before every junction
    dead_end: tuple[float, float] = (60.0, 110.0)  # m: length of the roads that leave the map
    road_speed: tuple[float, float] = (11.0, 16.7)  # m/s
    junction_speed: float = 8.3  # m/s: approaches and straight moves through junctions
    curb: tuple[float, float] = (5.0, 10.0)  # m: intersection mouths beyond the crossing roads' edges
    loop_share: float = 0.4  # chance of one extra road closing a loop
    ramp_share: float = 0.6  # chance of an on- or off-ramp on a long straight
    crossing_share: float = 0.75  # chance of a pedestrian crossing on each junction approach
    attempts: int = 10  # draws per seed before it is refused

    @classmethod
    def from_dict(cls, options: dict) -> "TownConfig":
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(options) - set(names))
        if unknown:
            raise ValueError(f"unknown Town map option(s) {unknown}; accepted: {names}")
        return cls(**options)


@dataclass(frozen=True)
class RoadSpec:
    """Cross-section of a two-way road: each direction has ``lanes`` lanes."""

    lanes: int
    width: float
    center_line: int  # LineType between the two directions (painted by the forward one)
    speed: float

    def offset(self, lane: int) -> float:
        """Distance of a lane's centre to the right of the road's axis."""
        return (lane + 0.5) * self.width

    @property
    def half_width(self) -> float:
        return self.lanes * self.width


@dataclass(frozen=True)
class Junction:
    """Where roads meet: inside ``area`` the ``members`` (road groups) may overlap."""

    kind: str  # "intersection", "roundabout", "merge" or "diverge"
    center: np.ndarray
    area: np.ndarray  # (k, 2) polygon, world frame
    members: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class TownMap:
    map_seed: int
    attempt: int  # which draw for this seed passed validation
    network: TownNetwork
    sources: tuple[LaneKey, ...]  # lanes where traffic enters the map
    sinks: tuple[LaneKey, ...]  # lanes where it leaves
    junctions: tuple[Junction, ...]
    crossing_sites: tuple[CrossingSite, ...]
    groups: dict[LaneKey, str]  # the road (corridor, dead end, junction, ramp) of each lane
    successors: dict[LaneKey, tuple[LaneKey, ...]]  # lanes starting where each lane ends


def generate_network(map_seed: int, config: TownConfig | None = None) -> TownMap:
    """The valid map of ``map_seed``, or InvalidMapError after ``config.attempts`` draws."""
    cfg = config or TownConfig()
    if isinstance(map_seed, bool) or not isinstance(map_seed, (int, np.integer)) or map_seed < 0:
        raise ValueError(f"map_seed must be a non-negative integer, got {map_seed!r}")
    seed = int(map_seed)
    reason = ""
    for attempt in range(cfg.attempts):
        try:
            town = _build(np.random.default_rng([seed, attempt]), cfg, seed, attempt)
            check_map(town)
            return town
        except InvalidMapError as err:
            reason = str(err)
    raise InvalidMapError(f"map seed {seed}: no valid map after {cfg.attempts} attempts: {reason}")


# ---------------------------------------------------------------------- layout
@dataclass
class _Arm:
    """One road leaving a junction, seen from the junction."""

    angle: float  # outward heading
    road: RoadSpec
    group: str  # the road's group: "c<k>" between junctions, "d<k>" for a dead end
    in_node: str  # where its inbound lanes end, at the mouth
    out_node: str  # where its outbound lanes start
    mouth: float = 0.0  # m from the junction centre to where the road proper begins

    def mouth_pose(self, center: np.ndarray) -> Pose:
        """On the road's axis at the mouth, heading out of the junction."""
        return Pose(center + self.mouth * unit(self.angle), self.angle)

    def in_pose(self, center: np.ndarray, lane: int) -> Pose:
        return self.mouth_pose(center).reversed().shifted(self.road.offset(lane))

    def out_pose(self, center: np.ndarray, lane: int) -> Pose:
        return self.mouth_pose(center).shifted(self.road.offset(lane))


@dataclass
class _Site:
    name: str
    kind: str  # "intersection" | "roundabout"
    center: np.ndarray
    arms: list[_Arm] = field(default_factory=list)


def _road_spec(rng: np.random.Generator, cfg: TownConfig, single_lane: bool) -> RoadSpec:
    weights = np.asarray(cfg.lane_weights, float)
    lanes = 1 if single_lane else int(rng.choice(np.arange(1, len(weights) + 1), p=weights / weights.sum()))
    width = round(float(rng.uniform(*cfg.lane_width)), 2)
    center = SOLID if rng.uniform() < 0.4 else STRIPED
    return RoadSpec(lanes, width, center, round(float(rng.uniform(*cfg.road_speed)), 1))


def _scatter(rng: np.random.Generator, count: int, spacing: float) -> np.ndarray:
    """``count`` junction centres at least ``spacing`` apart in a square sized for them."""
    side = spacing * (0.5 + 0.45 * count)
    points: list[np.ndarray] = []
    for _ in range(400):
        p = rng.uniform(0.0, side, 2)
        if all(np.linalg.norm(p - q) >= spacing for q in points):
            points.append(p)
            if len(points) == count:
                return np.array(points)
    raise InvalidMapError(f"could not place {count} junctions {spacing:.0f} m apart")


def _links(rng: np.random.Generator, centers: np.ndarray, loop_share: float) -> list[tuple[int, int]]:
    """A Euclidean minimum spanning tree (Prim), plus perhaps the shortest other link,
    which closes a loop."""
    n = len(centers)
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    inside, edges = [0], []
    while len(inside) < n:
        outside = [k for k in range(n) if k not in inside]
        a, b = min(((i, k) for i in inside for k in outside), key=lambda e: dist[e])
        edges.append((a, b))
        inside.append(b)
    if rng.uniform() < loop_share and n >= 3:
        others = [(a, b) for a in range(n) for b in range(a + 1, n) if (a, b) not in edges and (b, a) not in edges]
        edges.append(min(others, key=lambda e: dist[e]))
    return edges


def _arm_angles(rng: np.random.Generator, links: list[float], total: int, min_gap: float) -> list[tuple[float, int | None]]:
    """Outward headings: one per link (toward its neighbour, jittered), then dead ends in
    the widest gaps; arms closer than ``min_gap`` are pushed apart (the roads bend to
    follow). Entries are (angle, link index or None), sorted by angle."""
    arms = [(a + np.clip(rng.normal(0.0, 0.15), -0.3, 0.3), k) for k, a in enumerate(links)]
    while len(arms) < total:
        angles = sorted(a for a, _ in arms)
        gaps = [(angles[(k + 1) % len(angles)] - angles[k]) % (2 * np.pi) or 2 * np.pi for k in range(len(angles))]
        k = int(np.argmax(gaps))
        arms.append((angles[k] + gaps[k] * rng.uniform(0.4, 0.6), None))
    arms = sorted(((a % (2 * np.pi), k) for a, k in arms), key=lambda arm: arm[0])
    angles = np.array([a for a, _ in arms])
    for _ in range(50):
        gaps = (np.roll(angles, -1) - angles) % (2 * np.pi)
        short = np.flatnonzero(gaps < min_gap + 1e-3)
        if len(short) == 0:
            break
        for k in short:  # open the gap after arm k symmetrically
            push = 0.5 * (min_gap + 0.02 - gaps[k])
            angles[k] -= push
            angles[(k + 1) % len(angles)] += push
    else:
        raise InvalidMapError(f"{total} junction arms do not fit {np.degrees(min_gap):.0f} degrees apart")
    return sorted(((wrap(a), k) for a, (_, k) in zip(angles, arms)), key=lambda arm: arm[0])


# ---------------------------------------------------------------------- building
class _Builder:
    """Accumulates the network and what the map records about it."""

    def __init__(self):
        self.net = TownNetwork()
        self.groups: dict[LaneKey, str] = {}
        self.sources: list[LaneKey] = []
        self.sinks: list[LaneKey] = []
        self.crossings: list[CrossingSite] = []
        self.junctions: list[Junction] = []

    def lane(self, a: str, b: str, piece: Piece, offset: float, group: str, **lane_kwargs) -> LaneKey:
        self.net.add_lane(a, b, piece.lane(offset, **lane_kwargs))
        key = (a, b, len(self.net.graph[a][b]) - 1)
        self.groups[key] = group
        return key

    def chain(self, nodes: list[str], pieces: list[Piece], group: str, line_types: list[tuple[int, int]], **lane_kwargs) -> list[LaneKey]:
        """One one-lane road per piece, between consecutive nodes."""
        return [
            self.lane(a, b, piece, 0.0, group, line_types=lt, **lane_kwargs)
            for a, b, piece, lt in zip(nodes[:-1], nodes[1:], pieces, line_types)
        ]


def _build(rng: np.random.Generator, cfg: TownConfig, seed: int, attempt: int) -> TownMap:
    count = int(rng.integers(cfg.junctions[0], cfg.junctions[1] + 1))
    centers = _scatter(rng, count, cfg.spacing)
    links = _links(rng, centers, cfg.loop_share)
    sites = [
        _Site(f"j{k}", "roundabout" if rng.uniform() < cfg.roundabout_share else "intersection", centers[k])
        for k in range(count)
    ]
    at_roundabout = lambda *ks: any(sites[k].kind == "roundabout" for k in ks)
    corridor_specs = [_road_spec(rng, cfg, at_roundabout(a, b)) for a, b in links]
    dead_ends: list[tuple[_Site, _Arm]] = []
    for k, site in enumerate(sites):
        incident = [(e, b if a == k else a) for e, (a, b) in enumerate(links) if k in (a, b)]
        if len(incident) > 4:
            raise InvalidMapError(f"junction {site.name} has {len(incident)} roads")
        headings = [float(np.arctan2(*(centers[other] - site.center)[::-1])) for _, other in incident]
        total = max(len(incident), int(rng.choice([3, 4])))
        min_gap = np.radians(60.0 if site.kind == "roundabout" else 50.0)
        for q, (angle, link) in enumerate(_arm_angles(rng, headings, total, min_gap)):
            if link is None:
                group, road = f"d{len(dead_ends)}", _road_spec(rng, cfg, site.kind == "roundabout")
            else:
                group, road = f"c{incident[link][0]}", corridor_specs[incident[link][0]]
            arm = _Arm(angle, road, group, f"{site.name}a{q}i", f"{site.name}a{q}o")
            site.arms.append(arm)
            if link is None:
                dead_ends.append((site, arm))

    _fit_lanes(sites)
    b = _Builder()
    for site in sites:
        (_intersection if site.kind == "intersection" else _roundabout)(b, rng, cfg, site)
    roads = []  # (group, spec, pieces, nodes of both directions, junction at which ends)
    for e, (ka, kb) in enumerate(links):
        arm_a = next(arm for arm in sites[ka].arms if arm.group == f"c{e}")
        arm_b = next(arm for arm in sites[kb].arms if arm.group == f"c{e}")
        pieces = _corridor(rng, cfg, arm_a.mouth_pose(sites[ka].center), arm_b.mouth_pose(sites[kb].center).reversed(), arm_a.road, f"c{e}")
        roads.append((f"c{e}", arm_a.road, pieces, (arm_a.out_node, arm_b.in_node), (arm_b.out_node, arm_a.in_node), (True, True)))
    ramp_at = int(rng.integers(len(dead_ends))) if rng.uniform() < cfg.ramp_share else -1
    for k, (site, arm) in enumerate(dead_ends):
        pieces = _dead_end(rng, cfg, arm.mouth_pose(site.center), ramp=k == ramp_at)
        roads.append((arm.group, arm.road, pieces, (arm.out_node, f"{arm.group}x"), (f"{arm.group}s", arm.in_node), (True, False)))
    for group, road, pieces, fwd_nodes, rev_nodes, junction_ends in roads:
        _two_way(b, rng, cfg, group, road, pieces, fwd_nodes, rev_nodes, junction_ends, ramp=group == f"d{ramp_at}")
    return TownMap(
        map_seed=seed,
        attempt=attempt,
        network=b.net,
        sources=tuple(b.sources),
        sinks=tuple(b.sinks),
        junctions=tuple(b.junctions),
        crossing_sites=tuple(b.crossings),
        groups=b.groups,
        successors=lane_successors(b.net),
    )


def _fit_lanes(sites: list[_Site]) -> None:
    """Narrow roads until no intersection arm has more in-lanes than all its moves can take."""
    changed = True
    while changed:
        changed = False
        for site in sites:
            for arm in site.arms if site.kind == "intersection" else ():
                if arm.road.lanes > sum(other.road.lanes for other in site.arms if other is not arm):
                    narrower = replace(arm.road, lanes=arm.road.lanes - 1)
                    for other in (a for s in sites for a in s.arms if a.group == arm.group):
                        other.road = narrower
                    changed = True


def _curve_speed(radii: list[float], cap: float) -> float:
    """The comfortable speed through the tightest of these curves, at most ``cap``."""
    return round(min([cap] + [float(np.sqrt(LATERAL_ACCELERATION * r)) for r in radii]), 1)


def _radii(pieces: list[Piece]) -> list[float]:
    return [p.radius for p in pieces if isinstance(p, Arc)]


def _disc(center: np.ndarray, radius: float, points: int = 32) -> np.ndarray:
    phi = np.linspace(0.0, 2 * np.pi, points, endpoint=False)
    return center + radius * np.stack([np.cos(phi), np.sin(phi)], 1)


def _add_crossing(b: _Builder, rng: np.random.Generator, cfg: TownConfig, arriving: tuple[str, str]) -> None:
    if rng.uniform() < cfg.crossing_share:
        b.crossings.append(CrossingSite((arriving[0], arriving[1], 0), from_end=3.5, depth=3.0))


# ---------------------------------------------------------------------- intersections
def _intersection(b: _Builder, rng: np.random.Generator, cfg: TownConfig, site: _Site) -> None:
    """Arms at any angles; every in-lane feeds a contiguous block of moves (left turns
    from the left lanes, right turns from the right), each lane pair its own connector."""
    arms, c = site.arms, site.center
    curb = rng.uniform(*cfg.curb)
    for k, arm in enumerate(arms):
        need = arm.road.half_width
        for other in (arms[k - 1], arms[(k + 1) % len(arms)]):
            gap = abs(wrap(other.angle - arm.angle))
            if gap < np.radians(150.0):  # the two roads' strips must not meet past the mouths
                need = max(need, (other.road.half_width + arm.road.half_width * np.cos(gap)) / np.sin(gap))
        arm.mouth = need + curb
    major = max(((i, k) for i in range(len(arms)) for k in range(i + 1, len(arms))),
                key=lambda e: abs(wrap(arms[e[0]].angle - arms[e[1]].angle)))
    connectors = []  # ((first node, prefix of its own nodes, last node), pieces, lane kwargs) per lane pair
    for i, arm in enumerate(arms):
        moves = sorted((wrap(out.angle - arm.angle - np.pi), k) for k, out in enumerate(arms) if k != i)  # left to right
        blocks = _lane_blocks(arm.road.lanes, [arms[k].road.lanes for _, k in moves], [abs(a) < np.radians(30.0) for a, _ in moves])
        for (angle, k), (lo, hi) in zip(moves, blocks):
            out = arms[k]
            size = hi - lo + 1
            if abs(angle) < np.radians(30.0):  # straight on: keep the lanes' places
                first_out = min(lo, out.road.lanes - size)
            else:  # turn into the nearest lanes: left turns leftmost, right turns rightmost
                first_out = 0 if angle < 0 else out.road.lanes - size
            priority = (3 if i in major else 1) - (1 if angle < -np.radians(30.0) else 0)
            width = round(0.5 * (arm.road.width + out.road.width), 2)
            for q, lane in enumerate(range(lo, hi + 1)):
                pieces = connect(arm.in_pose(c, lane), out.out_pose(c, first_out + q), min_radius=4.0)
                if sum(p.length for p in pieces) > 3.0 * (arm.mouth + out.mouth) + 10.0:
                    raise InvalidMapError(f"intersection {site.name}: move {i}->{k} takes a detour")
                connectors.append(((arm.in_node, f"{site.name}m{i}{k}l{lane}p", out.out_node), pieces,
                                   dict(width=width, speed_limit=_curve_speed(_radii(pieces), cfg.junction_speed), priority=priority)))
    stubs = [np.array([p.xy for p in (arm.mouth_pose(c).shifted(-arm.road.half_width), arm.mouth_pose(c).shifted(arm.road.half_width),
                                      arm.mouth_pose(c).advance(6.0).shifted(arm.road.half_width), arm.mouth_pose(c).advance(6.0).shifted(-arm.road.half_width))])
             for arm in arms]
    curbs = _Curbs([p.lane(0.0, width=kw["width"]) for _, pieces, kw in connectors for p in pieces], stubs)
    for (first, prefix, last), pieces, kwargs in connectors:
        parts = [part for piece in pieces for part in curbs.split(piece, kwargs["width"])]
        nodes = [first] + [f"{prefix}{k}" for k in range(1, len(parts))] + [last]
        b.chain(nodes, [p for p, _ in parts], site.name, [lines for _, lines in parts], **kwargs)
    corners = [arm.mouth_pose(c).advance(_AREA_MARGIN).shifted(s * arm.road.half_width).xy for arm in arms for s in (-1, 1)]
    hull = cv2.convexHull(np.array(corners, np.float32))[:, 0, :].astype(np.float64)
    b.junctions.append(Junction("intersection", c, hull, (site.name, *[arm.group for arm in arms])))


class _Curbs:
    """Where the lanes crossing a junction have road beyond their sides, as bevenv's GT map
    rasterises the junction (cracks closed, slivers paved): a side is painted as a curb
    exactly where the surface ends, at a corner or round an island."""

    PROBE = 0.6  # m beyond a lane's side
    MIN_PART = 3.0  # m: shorter changes are not worth a lane of their own

    def __init__(self, lanes: list, stubs: list[np.ndarray], resolution: float = 0.2):
        outlines = [lane_outline(lane) for lane in lanes]
        self.raster = Raster(outlines + stubs, resolution)
        surface = self.raster.fill(outlines + stubs)
        self.surface = cv2.morphologyEx(surface, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
        fill_small_holes(self.surface, self.raster)

    def split(self, piece: Piece, width: float) -> list[tuple[Piece, tuple[int, int]]]:
        """The piece cut where either side changes between road and curb, each part with
        its line types."""
        lane = piece.lane(0.0, width=width)
        s = np.linspace(0.0, lane.length, max(2, int(np.ceil(lane.length))) + 1)
        beyond = [self.raster.lookup(self.surface, lane_positions(lane, s, side * (width / 2 + self.PROBE))) == 0 for side in (-1, 1)]
        state = _smooth_runs(beyond[0] * 1 + beyond[1] * 2, int(self.MIN_PART))
        cuts = [float(s[k]) for k in np.flatnonzero(np.diff(state)) + 1]
        parts = piece.split(cuts) if cuts else [piece]
        states = [state[0]] + [state[np.searchsorted(s, c)] for c in cuts]
        return [(part, (EDGE if st & 1 else NONE, EDGE if st & 2 else NONE)) for part, st in zip(parts, states)]


def _smooth_runs(state: np.ndarray, shortest: int) -> np.ndarray:
    """Runs of equal values, runs shorter than ``shortest`` samples taken over by the run before
    (the first by the one after)."""
    state = state.copy()
    starts = np.flatnonzero(np.r_[True, np.diff(state) != 0])
    ends = np.r_[starts[1:], len(state)]
    for a, b in zip(starts, ends):
        if b - a < shortest and len(starts) > 1:
            state[a:b] = state[a - 1] if a > 0 else state[b] if b < len(state) else state[a]
    return state


def _lane_blocks(lanes: int, out_lanes: list[int], straight: list[bool]) -> list[tuple[int, int]]:
    """In-lanes (lo, hi) feeding each move, moves ordered left to right. Each move gets a
    contiguous block no wider than the road it leads to; blocks follow each other across
    the road, dedicated where there are lanes enough, sharing a lane with the next move
    (from the left) where there are not. Turns give up width before straight moves."""
    sizes = [min(limit, lanes) for limit in out_lanes]
    if sum(sizes) < lanes:
        raise InvalidMapError(f"{lanes} in-lanes cannot all feed moves onto {out_lanes} lanes")
    while sum(sizes) > max(lanes, len(sizes)):
        k = max(range(len(sizes)), key=lambda m: (sizes[m], not straight[m], -m))
        sizes[k] -= 1
    shared = sum(sizes) - lanes
    blocks, lo = [], 0
    for size in sizes:
        blocks.append((lo, lo + size - 1))
        share = int(shared > 0)
        shared -= share
        lo += size - share
    return blocks


# ---------------------------------------------------------------------- roundabouts
def _roundabout(b: _Builder, rng: np.random.Generator, cfg: TownConfig, site: _Site) -> None:
    """A ring circled counter-clockwise on screen, one or two lanes; each arm enters and
    leaves on right-turn arcs tangent to the outer ring lane, with a splitter island
    between them. The ring grows until every arm's exit and entry fit between its
    neighbours'."""
    arms, c = site.arms, site.center
    ring_lanes = int(rng.integers(1, 3))
    width = round(float(rng.uniform(3.5, 4.0)), 2)
    radii = [(float(rng.uniform(12.0, 20.0)), float(rng.uniform(14.0, 24.0))) for _ in arms]  # entry, exit arcs
    order = sorted(range(len(arms)), key=lambda q: -arms[q].angle)  # circulation: the phase falls
    for island in np.arange(float(rng.uniform(9.0, 18.0)), 45.0, 1.5):
        outer = island + (ring_lanes - 0.5) * width  # the outer lane's centre
        contacts = [_ring_contacts(arms[q], c, outer, *radii[q]) for q in order]
        if all(contacts) and _ring_order_ok([phase for cs in contacts for phase in (cs[2], cs[3])]):
            break
    else:
        raise InvalidMapError(f"roundabout {site.name}: its arms do not fit round the ring")
    ring_edge = island + ring_lanes * width
    ring_nodes: list[tuple[float, str, int]] = []  # (phase, node, outer line after it), circulation order
    for q, (entry, leave, exit_phase, entry_phase) in zip(order, contacts):
        arm, (entry_radius, exit_radius) = arms[q], radii[q]
        arm.mouth = max(float((foot.xy - c) @ unit(arm.angle)) for foot in (entry[0], leave[0])) + 2.0
        exit_node, entry_node = f"{site.name}x{q}", f"{site.name}e{q}"
        # Where an arc runs within a lane's width of the ring, the ring's outer edge is open road.
        open_exit = _attached_angle(outer, exit_radius, width, arm.road.width)
        open_entry = _attached_angle(outer, entry_radius, width, arm.road.width)
        ring_nodes.append((exit_phase, exit_node, NONE))
        if (exit_phase - entry_phase) % (2 * np.pi) > open_exit + open_entry + 0.05:
            ring_nodes += [(exit_phase - open_exit, f"{exit_node}c", EDGE), (entry_phase + open_entry, f"{entry_node}c", NONE)]
        ring_nodes.append((entry_phase, entry_node, EDGE))
        kwargs = dict(group=site.name, center=c, ring_edge=ring_edge, width=arm.road.width)
        _ring_link(b, [arm.in_pose(c, 0), entry[0]], arc_to_point(entry[0], entry[1].xy), [arm.in_node, entry_node], entering=True,
                   speed_limit=_curve_speed([entry_radius], cfg.junction_speed), priority=1, **kwargs)
        _ring_link(b, [leave[0], arm.out_pose(c, 0)], arc_to_point(leave[1], leave[0].xy), [exit_node, arm.out_node], entering=False,
                   speed_limit=_curve_speed([exit_radius], cfg.junction_speed), priority=2, **kwargs)
    phases = np.array([phase for phase, _, _ in ring_nodes])
    steps = (phases - np.roll(phases, -1)) % (2 * np.pi)
    ring_speed = _curve_speed([outer], cfg.junction_speed)
    for (phase, node, outer_line), step, (_, next_node, _) in zip(ring_nodes, steps, ring_nodes[1:] + ring_nodes[:1]):
        piece = Arc(c, island, phase, phase - step, clockwise=False)
        for k in range(ring_lanes):  # lane 0 is the inner one: the driver's left
            lines = (EDGE if k == 0 else STRIPED, outer_line if k == ring_lanes - 1 else NONE)
            b.lane(node, next_node, piece, (k + 0.5) * width, site.name, width=width, line_types=lines,
                   speed_limit=ring_speed, priority=3)
    area = _disc(c, max(arm.mouth for arm in arms) + _AREA_MARGIN)
    b.junctions.append(Junction("roundabout", c, area, (site.name, *[arm.group for arm in arms])))


def _ring_contacts(arm: _Arm, c: np.ndarray, outer: float, entry_radius: float, exit_radius: float):
    """(entry (foot, touch), exit (foot, touch), exit phase, entry phase) of one arm, or None."""
    offset = arm.road.offset(0)
    entry = ring_tangent(Pose(c + 200.0 * unit(arm.angle), arm.angle + np.pi).shifted(offset), c, outer, entry_radius, True)
    leave = ring_tangent(Pose(c, arm.angle).shifted(offset), c, outer, exit_radius, False)
    if entry is None or leave is None:
        return None
    phase = lambda pose: float(np.arctan2(*(pose.xy - c)[::-1]))
    return entry, leave, phase(leave[1]), phase(entry[1])


def _ring_order_ok(phases: list[float]) -> bool:
    """Exits and entries, listed in circulation order, follow each other round the ring
    once, at least 10 degrees apart."""
    phases = np.array(phases)
    steps = (phases - np.roll(phases, -1)) % (2 * np.pi)
    return abs(steps.sum() - 2 * np.pi) < 1e-6 and bool((steps > np.radians(10.0)).all())


def _attached_angle(ring: float, radius: float, ring_width: float, lane_width: float) -> float:
    """Angle (at the ring centre) over which an arc of ``radius`` touching the ring from
    outside stays within half a lane of it, so that the two lanes' surfaces overlap."""
    reach = np.sqrt((ring_width + lane_width) / (1.0 / ring + 1.0 / radius))
    return (reach + 1.0) / ring


def _ring_link(b: _Builder, straight: list[Pose], arc: Piece, nodes: list[str], entering: bool, group: str,
               center: np.ndarray, ring_edge: float, width: float, **lane_kwargs) -> None:
    """An entry (straight on from the mouth, then the arc onto the ring) or an exit (the arc
    off the ring, then straight to the mouth). Both sides are curbs, except the inner side
    where the arc's surface meets the ring's."""
    if not isinstance(arc, Arc):
        raise InvalidMapError(f"roundabout {group}: an entry or exit does not curve")
    near, far = _split_at_ring(arc, center, ring_edge, width, entering)
    line = [Straight(straight[0].xy, straight[1].xy)] if np.linalg.norm(straight[1].xy - straight[0].xy) > 1e-3 else []
    curb, open_side = (EDGE, EDGE), (NONE, EDGE)
    pieces = line + [far, near] if entering else [near, far] + line
    lines = [curb] * (len(pieces) - 1) + [open_side] if entering else [open_side] + [curb] * (len(pieces) - 1)
    names = [nodes[0]] + [f"{nodes[0]}>{nodes[1]}{k}" for k in range(1, len(pieces))] + [nodes[1]]
    b.chain(names, pieces, group, lines, width=width, **lane_kwargs)


def _split_at_ring(arc: Arc, center: np.ndarray, ring_edge: float, width: float, entering: bool) -> tuple[Arc, Arc]:
    """The arc cut where its inner (left) edge crosses the ring's outer edge: (the part
    next to the ring, the part away from it)."""
    lane = arc.lane(0.0, width=width)
    s = np.linspace(0.0, lane.length, 200)
    inner = np.array([lane.position(si, -width / 2) for si in s])
    inside = np.linalg.norm(inner - center, axis=1) < ring_edge
    cut = s[np.argmax(inside)] if entering else s[len(s) - 1 - np.argmax(inside[::-1])]
    fraction = float(np.clip(cut / lane.length, 0.05, 0.95))
    first = turn(arc.start_pose(), arc.radius, arc.sign * arc.sweep * fraction)
    second = turn(first.end_pose(), arc.radius, arc.sign * arc.sweep * (1.0 - fraction))
    return (second, first) if entering else (first, second)


# ---------------------------------------------------------------------- roads
def _corridor(rng: np.random.Generator, cfg: TownConfig, start: Pose, end: Pose, road: RoadSpec, group: str) -> list[Piece]:
    """Approach straight, a smooth arc-straight-arc path (sometimes through a bend
    point), approach straight. ``start`` leaves one mouth, ``end`` arrives at the other."""
    a = start.advance(rng.uniform(*cfg.approach))
    z = Pose(end.xy - rng.uniform(*cfg.approach) * unit(end.heading), end.heading)
    distance = float(np.linalg.norm(z.xy - a.xy))
    min_radius = max(30.0, road.half_width + 15.0)
    top = max(min_radius, min(160.0, distance))
    for trial in range(6):  # wide curves first, tighter ones where the wide ones do not fit
        radii = (min_radius, min_radius) if trial == 5 else tuple(rng.uniform(min_radius, top, 2))
        top = max(min_radius, 0.6 * top)
        if trial < 2 and rng.uniform() < 0.35:
            along = float(np.arctan2(*(z.xy - a.xy)[::-1]))
            bend = Pose(0.5 * (a.xy + z.xy) + rng.uniform(-0.2, 0.2) * distance * unit(along + np.pi / 2), along + rng.normal(0.0, 0.2))
            first, second = dubins(a, bend, radii), dubins(bend, z, radii[::-1])
            middle = first + second if first and second else None
        else:
            middle = dubins(a, z, radii)
        if middle and _smooth(middle, distance):
            return [Straight(start.xy, a.xy)] + middle + [Straight(z.xy, end.xy)]
    raise InvalidMapError(f"road {group}: no smooth path between its junctions")


def _smooth(pieces: list[Piece], distance: float) -> bool:
    """No arc turns more than 150 degrees and the path is no detour."""
    return all(p.sweep <= np.radians(150.0) for p in pieces if isinstance(p, Arc)) and sum(p.length for p in pieces) <= 1.5 * distance + 40.0


def _dead_end(rng: np.random.Generator, cfg: TownConfig, start: Pose, ramp: bool) -> list[Piece]:
    """Approach straight, perhaps a gentle curve, then straight to the map's edge; the road
    that carries the map's ramp is a long straight instead."""
    first = Straight(start.xy, start.advance(rng.uniform(*cfg.approach)).xy)
    if ramp:
        return [first, Straight(first.end, first.end_pose().advance(rng.uniform(130.0, 160.0)).xy)]
    pieces: list[Piece] = [first]
    if rng.uniform() < 0.5:
        angle = rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(10.0, 40.0))
        pieces.append(turn(first.end_pose(), rng.uniform(50.0, 150.0), angle))
    rest = rng.uniform(*cfg.dead_end) - sum(p.length for p in pieces)
    pieces.append(Straight(pieces[-1].end_pose().xy, pieces[-1].end_pose().advance(max(rest, 20.0)).xy))
    return pieces


@dataclass(frozen=True)
class _Section:
    """One road of a driving direction: its lanes follow ``piece`` at the spec's offsets,
    plus, next to a ramp, an extra rightmost lane along ``extra``."""

    piece: Piece
    speed: float
    extra: Piece | None = None
    extra_parallel: bool = False  # the extra lane runs alongside (a dashed line to its left)


def _two_way(b: _Builder, rng: np.random.Generator, cfg: TownConfig, group: str, road: RoadSpec, pieces: list[Piece],
             fwd_nodes: tuple[str, str], rev_nodes: tuple[str, str], junction_ends: tuple[bool, bool], ramp: bool) -> None:
    """Both directions of a road along ``pieces`` (laid from its first end to its second);
    ``junction_ends`` says which ends meet a junction: the others leave the map, where the
    arriving direction is a sink and the departing one a source."""
    directions = [
        ([_Section(p, road.speed) for p in pieces], fwd_nodes, road.center_line, junction_ends),
        ([_Section(p.reversed(), road.speed) for p in reversed(pieces)], rev_nodes, NONE, junction_ends[::-1]),
    ]
    ramp_direction = int(rng.integers(2)) if ramp else -1
    for d, (sections, (first, last), center_line, (leaves_junction, arrives_at_junction)) in enumerate(directions):
        if arrives_at_junction:  # slow down before the junction
            sections[-1] = replace(sections[-1], speed=cfg.junction_speed)
        ramp_spec = _with_ramp(rng, cfg, sections, road, (leaves_junction, arrives_at_junction)) if d == ramp_direction else None
        if ramp_spec is not None:
            sections = ramp_spec[0]
        tag = "f" if d == 0 else "r"
        nodes = [first] + [f"{group}{tag}{k}" for k in range(1, len(sections))] + [last]
        keys = _lay_direction(b, group, sections, nodes, road, center_line)
        if arrives_at_junction:
            _add_crossing(b, rng, cfg, (nodes[-2], nodes[-1]))
        else:
            b.sinks += [k for k in keys if k[:2] == (nodes[-2], nodes[-1])]
        if not leaves_junction:
            b.sources += [k for k in keys if k[:2] == (nodes[0], nodes[1])]
        if ramp_spec is not None:
            _lay_ramp(b, rng, group, road, *ramp_spec[1:3], nodes[ramp_spec[3]], f"{group}{tag}m")


def _lay_direction(b: _Builder, group: str, sections: list[_Section], nodes: list[str], road: RoadSpec, center_line: int) -> list[LaneKey]:
    keys = []
    for sec, a, z in zip(sections, nodes[:-1], nodes[1:]):
        for i in range(road.lanes):
            left = center_line if i == 0 else STRIPED
            right = NONE if i < road.lanes - 1 else EDGE if sec.extra is None else STRIPED if sec.extra_parallel else NONE
            keys.append(b.lane(a, z, sec.piece, road.offset(i), group, width=road.width, line_types=(left, right), speed_limit=sec.speed))
        if sec.extra is not None:
            keys.append(b.lane(a, z, sec.extra, 0.0, group, width=road.width, line_types=(NONE, EDGE), speed_limit=sec.speed, priority=-1))
    return keys


def _with_ramp(rng: np.random.Generator, cfg: TownConfig, sections: list[_Section], road: RoadSpec, junction_ends: tuple[bool, bool]):
    """Rebuild one long straight section of a direction, away from junctions, with an
    on-ramp (acceleration lane, then a taper into the rightmost lane) or an off-ramp (a
    taper out of the rightmost lane, then a deceleration lane). Returns (sections, kind,
    ramp pose, node index) or None where no straight is long enough or the road already
    has four lanes."""
    if road.lanes >= 4:
        return None
    kind = "on" if rng.uniform() < 0.5 else "off"
    lead, parallel, taper = rng.uniform(5.0, 15.0), rng.uniform(35.0, 55.0), rng.uniform(30.0, 40.0)
    need = lead + parallel + taper + 10.0
    usable = range(1 if junction_ends[0] else 0, len(sections) - 1 if junction_ends[1] else len(sections))
    candidates = [k for k in usable if isinstance(sections[k].piece, Straight) and sections[k].piece.length >= need]
    if not candidates:
        return None
    k = int(rng.choice(candidates))
    sec = sections[k]
    w, outer, inner = road.width, road.offset(road.lanes), road.offset(road.lanes - 1)
    bend = 2.0 * np.arctan(w / taper)  # an S of two arcs shifts the lane by one width
    radius = taper / (2.0 * np.sin(bend))
    if kind == "on":
        parts = sec.piece.split([lead, lead + parallel, lead + parallel + taper / 2, lead + parallel + taper])
        added = Straight(parts[1].start_pose().shifted(outer).xy, parts[1].end_pose().shifted(outer).xy)
        first = turn(parts[2].start_pose().shifted(outer), radius, -bend)
        extras = [None, (added, True), (first, False), (turn(first.end_pose(), radius, bend), False), None]
        ramp_pose, node = added.start_pose(), k + 1
    else:
        parts = sec.piece.split([lead, lead + taper / 2, lead + taper, lead + taper + parallel])
        first = turn(parts[1].start_pose().shifted(inner), radius, bend)
        added = Straight(parts[3].start_pose().shifted(outer).xy, parts[3].end_pose().shifted(outer).xy)
        extras = [None, (first, False), (turn(first.end_pose(), radius, -bend), False), (added, True), None]
        ramp_pose, node = added.end_pose(), k + 4
    new = [replace(sec, piece=p, extra=e[0] if e else None, extra_parallel=e[1] if e else False) for p, e in zip(parts, extras)]
    return sections[:k] + new + sections[k + 1:], kind, ramp_pose, node


def _lay_ramp(b: _Builder, rng: np.random.Generator, group: str, road: RoadSpec, kind: str, pose: Pose, node: str, prefix: str) -> None:
    """A one-lane ramp meeting the road at ``pose`` (the start of the acceleration lane, or
    the end of the deceleration lane) from the right, at an angle; its far end leaves the map."""
    angle, radius, length = np.radians(rng.uniform(15.0, 30.0)), rng.uniform(50.0, 100.0), rng.uniform(40.0, 70.0)
    ramp = f"{prefix}r"
    if kind == "on":
        start = turn(pose.reversed(), radius, -angle).end_pose().reversed()
        arc = arc_to_point(start, pose.xy)
        pieces = [Straight(start.advance(-length).xy, start.xy), arc]
        nodes = [f"{ramp}s", f"{ramp}1", node]
    else:
        arc = turn(pose, radius, angle)
        pieces = [arc, Straight(arc.end_pose().xy, arc.end_pose().advance(length).xy)]
        nodes = [node, f"{ramp}1", f"{ramp}x"]
    keys = b.chain(nodes, pieces, ramp, [(EDGE, EDGE)] * 2, width=road.width, speed_limit=road.speed, priority=-1)
    if kind == "on":
        b.sources.append(keys[0])
    else:
        b.sinks.append(keys[-1])
    center = pose.xy + (-1.0 if kind == "on" else 1.0) * 10.0 * unit(pose.heading)
    b.junctions.append(Junction("merge" if kind == "on" else "diverge", center, _disc(center, 25.0), (group, ramp)))
