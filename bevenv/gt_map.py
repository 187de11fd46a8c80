"""Ground-truth road geometry of an episode, and the per-step vector map cut from it.

The road network is sampled once per episode (:meth:`RoadGeometry.from_network`) into
world-frame polylines: lane centerlines, painted markings with their line types, the
drivable-area boundary, and pedestrian crossings. Each step only transforms the elements
near the ego into the ego frame, clips them to the perception range and resamples them to
MAP_POINTS vertices (:meth:`RoadGeometry.vector_map`).

Boundaries are the contour of the union of all lane surfaces (rasterised at
``resolution``), so junctions and merges get one clean outline however highway-env drew
them. Dividers are the painted lines that have road on both sides. Lines that highway-env
draws twice (shared by two lanes, or repeated in intersection and racetrack) are merged
geometrically, keeping the most visible line type.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from highway_env.road.lane import AbstractLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

from . import frames, polyline
from .types import MAP_POINTS, MapClass, VectorMap

LaneKey = tuple[str, str, int]

# When two painted lines coincide, the more visible type wins.
_LINE_PRIORITY = {LineType.CONTINUOUS_LINE: 3, LineType.CONTINUOUS: 2, LineType.STRIPED: 1}
DUPLICATE_TOLERANCE = 0.3  # m: lines closer than this are the same line
_CHUNK = 32  # points per culling chunk
SIMPLIFY_TOLERANCE = 0.02  # m: stored polylines deviate at most this from the sampled ones
JUNCTION_RESOLUTION = 0.5  # m: cells of the junction raster (RoadGeometry.in_junction)


@dataclass(frozen=True)
class CrossingSite:
    """Where to paint a pedestrian crossing: across the road that holds ``lane``, centred
    ``from_end`` metres before the lane's end, ``depth`` metres deep along the road."""

    lane: LaneKey
    from_end: float = 4.0
    depth: float = 3.0


@dataclass(frozen=True)
class Marking:
    """A painted line in the world frame."""

    points: np.ndarray  # (n, 2)
    solid: bool


@dataclass(frozen=True)
class LaneSample:
    key: LaneKey
    center: np.ndarray  # (n, 2)
    sides: tuple[np.ndarray, np.ndarray]  # (n, 2) at lateral -w/2 and +w/2
    line_types: tuple[int, int]


def sample_lane(key: LaneKey, lane: AbstractLane, spacing: float) -> LaneSample:
    """Centre and side lines of one lane, every ``spacing`` metres (both ends kept)."""
    n = max(2, int(np.ceil(lane.length / spacing)) + 1)
    s = np.linspace(0.0, lane.length, n)
    if type(lane) is StraightLane:  # closed form (not its SineLane subclass): 10 km lanes cost nothing
        center = lane.start + s[:, None] * lane.direction
        half = lane.width / 2.0 * lane.direction_lateral
        sides = (center - half, center + half)
    else:
        width = np.array([lane.width_at(si) for si in s])
        center = np.array([lane.position(si, 0.0) for si in s])
        sides = tuple(
            np.array([lane.position(si, sign * wi / 2.0) for si, wi in zip(s, width)])
            for sign in (-1.0, 1.0)
        )
    return LaneSample(key, center, sides, tuple(int(t) for t in lane.line_types))


class _Raster:
    """A world-aligned grid (row along world y, column along world x)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, resolution: float):
        self.origin = lo
        self.resolution = resolution
        self.shape = (int(np.ceil((hi[1] - lo[1]) / resolution)) + 1, int(np.ceil((hi[0] - lo[0]) / resolution)) + 1)

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy) - self.origin) / self.resolution - 0.5

    def to_world(self, px: np.ndarray) -> np.ndarray:
        return (np.asarray(px, np.float64) + 0.5) * self.resolution + self.origin

    def lookup(self, image: np.ndarray, xy: np.ndarray) -> np.ndarray:
        px = np.rint(self.to_pixel(xy)).astype(np.int64)
        inside = (px[..., 0] >= 0) & (px[..., 0] < self.shape[1]) & (px[..., 1] >= 0) & (px[..., 1] < self.shape[0])
        out = np.zeros(px.shape[:-1], image.dtype)
        out[inside] = image[px[inside][:, 1], px[inside][:, 0]]
        return out

    def fixed_point(self, xy: np.ndarray, shift: int = 2) -> np.ndarray:
        """Pixel coordinates in cv2's fixed-point format for sub-pixel drawing."""
        return np.rint(self.to_pixel(xy) * (1 << shift)).astype(np.int32)



class RoadGeometry:
    """World-frame geometry of one road network, built once per episode."""

    def __init__(
        self,
        lanes: list[LaneSample],
        markings: list[Marking],
        elements: list[tuple[MapClass, np.ndarray]],
        crossings: list[np.ndarray],
        raster: _Raster,
        drivable: np.ndarray,
    ):
        self.lanes = lanes
        self.markings = markings
        self.crossings = crossings
        self._raster = raster
        self._drivable = drivable
        # Elements are stored simplified (a 10 km straight lane is two points): the per-step
        # cut then touches a handful of vertices, and resampling restores MAP_POINTS.
        line_elements = [(c, polyline.simplify(p, SIMPLIFY_TOLERANCE)) for c, p in elements if c != MapClass.PED_CROSSING]
        self._classes = np.array([int(c) for c, _ in line_elements], np.int64)
        self._points = np.concatenate([p for _, p in line_elements]) if line_elements else np.zeros((0, 2))
        self._owner = np.concatenate(
            [np.full(len(p), i, np.int64) for i, (_, p) in enumerate(line_elements)]
        ) if line_elements else np.zeros(0, np.int64)
        self._chunks = _chunk_index(self._points, self._owner)
        self._crossing_id0 = len(line_elements)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_network(
        cls,
        network: RoadNetwork,
        crossing_sites: tuple[CrossingSite, ...] = (),
        spacing: float = 1.0,
        resolution: float = 0.2,
    ) -> "RoadGeometry":
        lanes = [
            sample_lane((a, b, i), lane, spacing)
            for a, targets in network.graph.items()
            for b, lane_list in targets.items()
            for i, lane in enumerate(lane_list)
        ]
        if not lanes:
            raise ValueError("the road network has no lanes")
        network_lanes = lanes  # the geometry's ``lanes``: highway-env's own, by their keys
        lanes = lanes + _open_end_continuations(lanes, spacing)
        all_sides = np.concatenate([s for lane in lanes for s in lane.sides])
        raster = _Raster(all_sides.min(0) - 10.0, all_sides.max(0) + 10.0, resolution)

        lane_surface = _fill(_lane_polygons(lanes, inset=resolution / 2), raster)
        fillets = _fill(_joint_fillets(lanes), raster)
        raw = lane_surface | fillets
        markings = _deduplicated_markings(lanes, raster, flares=fillets & (1 - lane_surface))
        drivable = _road_surface(raw, raster, _solid_paint(markings, raster))
        boundaries = _drivable_boundaries(drivable, raster, spacing)
        dividers = _dividers(markings, drivable, raster)
        crossings = [_crossing_polygon(network, site, drivable, raster) for site in crossing_sites]
        elements = (
            [(MapClass.DIVIDER, d) for d in dividers]
            + [(MapClass.BOUNDARY, b) for b in boundaries]
            + [(MapClass.CENTERLINE, lane.center) for lane in lanes]
            + [(MapClass.PED_CROSSING, c) for c in crossings]
        )
        return cls(network_lanes, markings, elements, crossings, raster, drivable)

    # ------------------------------------------------------------------ queries
    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        """Whether world points (..., 2) lie on the road surface."""
        return self._raster.lookup(self._drivable, xy).astype(bool)

    def drivable_window(self, origin: np.ndarray, shape: tuple[int, int], resolution: float) -> np.ndarray:
        """The drivable mask resampled onto another world-aligned grid whose pixel (0, 0)
        is centred on world ``origin``: (rows, cols) uint8, 1 on the road."""
        r = self._raster
        scale = resolution / r.resolution
        start = (np.asarray(origin) - r.origin) / r.resolution - 0.5
        to_src = np.array([[scale, 0.0, start[0]], [0.0, scale, start[1]]])
        return cv2.warpAffine(self._drivable, to_src, (shape[1], shape[0]),
                              flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0)

    def in_junction(self, xy: np.ndarray) -> np.ndarray:
        """Whether world points (..., 2) lie on the surfaces of lanes of two or more roads:
        where roads cross or merge (the closed-loop metrics' junction test, on a raster of
        JUNCTION_RESOLUTION). Consecutive lanes only touch at their joint: a joint is none."""
        raster, junction = self._junctions
        return raster.lookup(junction, np.asarray(xy, np.float64)).astype(bool)

    @cached_property
    def _junctions(self) -> tuple[_Raster, np.ndarray]:
        """The cells covered by lanes of two or more roads, built on first use (only route
        planners ask): each road's lanes filled into their own box, the boxes summed."""
        sides = np.concatenate([side for lane in self.lanes for side in lane.sides])
        raster = _Raster(sides.min(0) - 1.0, sides.max(0) + 1.0, JUNCTION_RESOLUTION)
        count = np.zeros(raster.shape, np.uint8)
        by_road: dict[tuple[str, str], list[LaneSample]] = {}
        for lane in self.lanes:
            by_road.setdefault(lane.key[:2], []).append(lane)
        for lanes in by_road.values():
            polygons = [raster.fixed_point(p) for p in _lane_polygons(lanes, inset=raster.resolution / 2)]
            corner = np.min([p.min(0) for p in polygons], axis=0) >> 2  # shift 2: fixed point
            far = np.max([p.max(0) for p in polygons], axis=0) >> 2
            road = np.zeros((far[1] - corner[1] + 2, far[0] - corner[0] + 2), np.uint8)
            for polygon in polygons:  # one call per polygon, as _fill
                cv2.fillPoly(road, [polygon - (corner << 2)], 1, cv2.LINE_8, shift=2)
            count[corner[1]:corner[1] + road.shape[0], corner[0]:corner[0] + road.shape[1]] += road
        # Opened by one cell: where consecutive lanes meet, rounding can fill a cell line twice.
        return raster, cv2.morphologyEx((count >= 2).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))

    def elements_world(self) -> list[tuple[MapClass, np.ndarray]]:
        """Every map element as (class, world polyline); crossings last, closed."""
        out = [
            (MapClass(int(self._classes[i])), self._points[self._owner == i])
            for i in range(len(self._classes))
        ]
        return out + [(MapClass.PED_CROSSING, np.vstack([c, c[:1]])) for c in self.crossings]

    def vector_map(
        self,
        ego_xy: np.ndarray,
        ego_heading: float,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        num_points: int = MAP_POINTS,
        min_length: float = 1.0,
    ) -> VectorMap:
        """The elements inside the ego-frame box x_range x y_range, resampled."""
        box = (x_range[0], x_range[1], y_range[0], y_range[1])
        radius = float(np.hypot(max(map(abs, x_range)), max(map(abs, y_range)))) + 2.0
        to_ego = frames.world_to_ego_matrix(ego_xy, ego_heading)
        idx = self._chunks.near(np.asarray(ego_xy, np.float64), radius)
        owner = self._owner[idx]
        # A new polyline starts wherever culling removed points in between.
        breaks = (owner[1:] != owner[:-1]) | (np.diff(idx) > 1)
        part = np.r_[0, np.cumsum(breaks)][: len(idx)]
        part_owner = owner[np.r_[0, np.flatnonzero(breaks) + 1]] if len(idx) else owner
        clipped, piece, source = polyline.clip_ragged_to_box(
            frames.apply(to_ego, self._points[idx]), part, box, min_length
        )
        ids = part_owner[source]
        parts = [resample_or_empty(clipped, piece, num_points)]
        # An element cut into several pieces (a road's outline: both edges in view) gives each
        # its own instance: the k-th piece along the element gets id + k * (element count).
        stride = self._crossing_id0 + len(self.crossings)
        classes, instance_ids = [self._classes[ids]], [ids + _rank_within(ids) * stride]
        for k, poly in enumerate(self.crossings):
            inside = polyline.clip_polygon_to_box(frames.apply(to_ego, poly), box)
            if inside is not None:
                parts.append(polyline.resample(np.vstack([inside, inside[:1]]), num_points)[None])
                classes.append(np.array([int(MapClass.PED_CROSSING)]))
                instance_ids.append(np.array([self._crossing_id0 + k]))
        return VectorMap(
            points=np.concatenate(parts).astype(np.float32),
            classes=np.concatenate(classes).astype(np.int64),
            instance_ids=np.concatenate(instance_ids).astype(np.int64),
        )


def _rank_within(ids: np.ndarray) -> np.ndarray:
    """(n,) how many earlier entries share each entry's value."""
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    first = np.r_[0, np.flatnonzero(sorted_ids[1:] != sorted_ids[:-1]) + 1]
    rank = np.arange(len(ids)) - np.repeat(first, np.diff(np.r_[first, len(ids)]))
    out = np.empty_like(rank)
    out[order] = rank
    return out


def resample_or_empty(points: np.ndarray, owner: np.ndarray, num: int) -> np.ndarray:
    if len(owner) == 0:
        return np.zeros((0, num, 2))
    return polyline.resample_ragged(points, owner, num)


# ---------------------------------------------------------------------- helpers
OPEN_END_LENGTH = 80.0  # m: how far a road that leaves the map goes on, past the cameras' view


def _open_end_continuations(lanes: list[LaneSample], spacing: float) -> list[LaneSample]:
    """Straight continuations of the lanes where a road leaves the network: before every
    lane that nothing leads into and after every lane that leads nowhere, OPEN_END_LENGTH
    metres at the lane's end width, heading and paint. Roads do not stop at a map's edge;
    without these the back cameras see the asphalt end a few metres behind a start."""
    into = {lane.key[1] for lane in lanes}
    out_of = {lane.key[0] for lane in lanes}
    s = np.linspace(0.0, OPEN_END_LENGTH, max(2, int(np.ceil(OPEN_END_LENGTH / spacing)) + 1))
    extra = []
    for lane in lanes:
        a, b, i = lane.key
        for backwards, node, k in ((True, a, 0), (False, b, -1)):
            if (backwards and a in into) or (not backwards and b in out_of):
                continue
            left, right = lane.sides[0][k], lane.sides[1][k]
            across = right - left
            forward = np.array([across[1], -across[0]]) / max(np.linalg.norm(across), 1e-9)  # across turned back: +lateral is right
            d = (-s[::-1] if backwards else s)[:, None] * forward
            key = (f"{node}~", a, i) if backwards else (b, f"{node}~", i)
            extra.append(LaneSample(key, lane.center[k] + d, (left + d, right + d), lane.line_types))
    return extra


def _lane_polygons(lanes: list[LaneSample], inset: float) -> list[np.ndarray]:
    """Each lane's surface in chunks, its sides moved ``inset`` towards the centre.

    cv2.fillPoly fills every cell whose centre is within half a cell of the polygon, edges
    rounded to the nearest centre, so a road whose edge lies on a cell border comes out one
    cell too wide; moved in by half a cell, it fills exactly the cells whose centres are on
    the road.
    """
    out = []
    for lane in lanes:
        half = 0.5 * np.linalg.norm(lane.sides[1] - lane.sides[0], axis=1, keepdims=True)
        keep = np.clip(1.0 - inset / np.maximum(half, 1e-9), 0.0, 1.0)
        left, right = (lane.center + keep * (side - lane.center) for side in lane.sides)
        out += [np.concatenate([left[a : b + 1], right[a : b + 1][::-1]]) for a, b in _chunk_bounds(len(lane.center))]
    return out


def _chunk_bounds(n: int, size: int = _CHUNK) -> list[tuple[int, int]]:
    """Inclusive (start, end) index pairs covering 0..n-1 with one point of overlap."""
    return [(a, min(a + size, n - 1)) for a in range(0, max(n - 1, 1), size)]


class _ChunkIndex:
    """Runs of up to _CHUNK consecutive points with bounding circles, for culling."""

    def __init__(self, centers: np.ndarray, radii: np.ndarray, starts: np.ndarray, ends: np.ndarray):
        self.centers, self.radii, self.starts, self.ends = centers, radii, starts, ends

    def near(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of the points whose chunk comes within ``radius`` of ``xy``."""
        d = self.centers - xy
        close = np.flatnonzero(np.sqrt((d * d).sum(axis=1)) - self.radii < radius)
        if len(close) == 0:
            return np.zeros(0, np.int64)
        starts, lengths = self.starts[close], self.ends[close] - self.starts[close]
        # Concatenated aranges start..end of every selected chunk.
        first = np.repeat(starts - np.r_[0, np.cumsum(lengths)[:-1]], lengths)
        return first + np.arange(lengths.sum())


def _chunk_index(points: np.ndarray, owner: np.ndarray) -> _ChunkIndex:
    if len(points) == 0:
        empty = np.zeros(0, np.int64)
        return _ChunkIndex(np.zeros((0, 2)), np.zeros(0), empty, empty)
    starts = np.r_[0, np.flatnonzero(owner[1:] != owner[:-1]) + 1]
    within = np.arange(len(owner)) - np.repeat(starts, np.diff(np.r_[starts, len(owner)]))
    chunk = np.cumsum(within % _CHUNK == 0) - 1
    counts = np.bincount(chunk)
    centers = np.stack([np.bincount(chunk, points[:, i]) for i in range(2)], 1) / counts[:, None]
    radii = np.zeros(len(counts))
    np.maximum.at(radii, chunk, np.linalg.norm(points - centers[chunk], axis=1))
    chunk_starts = np.r_[0, np.cumsum(counts)[:-1]]
    return _ChunkIndex(centers, radii + 1.0, chunk_starts, chunk_starts + counts)


def _fill(polygons: list[np.ndarray], raster: _Raster) -> np.ndarray:
    """The union of the polygons on the raster, (rows, cols) uint8."""
    mask = np.zeros(raster.shape, np.uint8)
    for polygon in polygons:  # one call per polygon: a single call fills by parity, so overlaps would be holes
        cv2.fillPoly(mask, [raster.fixed_point(polygon)], 1, cv2.LINE_8, shift=2)
    return mask


def _deduplicated_markings(lanes: list[LaneSample], raster: _Raster, flares: np.ndarray) -> list[Marking]:
    mouths = _mouths(lanes, raster, flares)
    sides = [
        (lane.sides[k], lane.line_types[k], mouths[i, k])
        for i, lane in enumerate(lanes)
        for k in (0, 1)
        if lane.line_types[k] in _LINE_PRIORITY
    ]
    sides.sort(key=lambda side: -_LINE_PRIORITY[side[1]])
    claimed = np.zeros(raster.shape, np.uint8)
    thickness = max(1, int(round(2 * DUPLICATE_TOLERANCE / raster.resolution)))
    markings = []
    for points, line_type, mouth in sides:
        free = (raster.lookup(claimed, points) == 0) & ~mouth
        for a, b in polyline.runs(free):
            if b - a >= 2:
                markings.append(Marking(points[a:b], solid=line_type != LineType.STRIPED))
        cv2.polylines(claimed, [raster.fixed_point(points)], False, 1, thickness, cv2.LINE_8, shift=2)
    return markings


MOUTH_PROBE = 0.6  # m beyond a painted side: where the road on the other side is looked for


def _mouths(lanes: list[LaneSample], raster: _Raster, flares: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """Per (lane, side), where the side opens onto a lane of another road that meets this
    one at a node, or onto a joint's fillet beyond every lane (``flares``): a roundabout ring's edge across an entry or
    exit mouth. highway-env paints those sides (the ring's outer line runs unbroken), but
    traffic drives across them, so they are neither paint nor dividers."""
    by_node: dict[str, list[int]] = {}
    for i, lane in enumerate(lanes):
        for node in lane.key[:2]:
            by_node.setdefault(node, []).append(i)
    out = {}
    for i, lane in enumerate(lanes):
        road = lane.key[:2]
        joining = sorted({
            j for node in road for j in by_node[node]
            if lanes[j].key[:2] not in (road, road[::-1])
        })
        for k in (0, 1):
            side = lane.sides[k]
            outward = side - lane.center
            probe = side + MOUTH_PROBE * outward / np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-9)
            mouth = raster.lookup(flares, probe) > 0
            for j in joining:
                mouth |= _on_lane(probe, lanes[j])
            out[i, k] = mouth
    return out


def _on_lane(points: np.ndarray, lane: LaneSample) -> np.ndarray:
    """(n,) whether points lie on the lane's surface: within half its width of its centre
    line, beside it (not beyond either end)."""
    # Only points inside the centre line's box grown by the widest half width can pass:
    # the exact test below is (points x segments), too big for a long highway lane.
    half_width = 0.5 * np.linalg.norm(lane.sides[1] - lane.sides[0], axis=1)
    reach = half_width.max(initial=0.0)
    near = np.all((points >= lane.center.min(0) - reach) & (points <= lane.center.max(0) + reach), axis=1)
    out = np.zeros(len(points), bool)
    if near.any():
        out[near] = _on_lane_exact(points[near], lane, half_width)
    return out


def _on_lane_exact(points: np.ndarray, lane: LaneSample, half_width: np.ndarray) -> np.ndarray:
    a, b = lane.center[:-1], lane.center[1:]
    d = b - a
    len2 = np.maximum((d * d).sum(-1), 1e-12)
    rel = points[:, None] - a[None]
    u = (rel * d[None]).sum(-1) / len2[None]  # (n, segments)
    closest = rel - np.clip(u, 0.0, 1.0)[..., None] * d[None]
    dist = np.sqrt((closest * closest).sum(-1))
    seg = dist.argmin(axis=1)
    rows = np.arange(len(points))
    beside = ((u[rows, seg] >= 0.0) | (seg > 0)) & ((u[rows, seg] <= 1.0) | (seg < len(d) - 1))
    return beside & (dist[rows, seg] < half_width[seg])


JOINT_REACH = 8.0  # m: a lane end and a successor start farther apart than this are not joined
JOINT_ANGLE = np.deg2rad(60.0)  # a successor starts ahead of the end, within this of its direction
JOINT_ALONG = 4.0  # m on either side of a joint that its fillet spans


SEAMLESS_GAP, SEAMLESS_TURN = 0.1, np.deg2rad(3.0)  # a joint this tight needs no fillet


def _turn(lane: LaneSample, nxt: LaneSample) -> float:
    """The heading change (rad) across a joint, from the cross-sections at the lane's end
    and the successor's start (exact tangents, where sampled segments would add curvature)."""
    a, b = lane.sides[1][-1] - lane.sides[0][-1], nxt.sides[1][0] - nxt.sides[0][0]
    return float(abs(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)))


def _joint_fillets(lanes: list[LaneSample]) -> list[np.ndarray]:
    """Paving across each joint where a lane's successor starts off its end or at a kink:
    the convex hull of the lane's last and the successor's first JOINT_ALONG metres.
    Vehicles steer across these joints (highway-env's roundabout entries stop short of the
    ring, with a kink), so their corners sweep pavement that a real road has there; without
    it they run up to 0.7 m off the road at the entries."""
    starts: dict[str, list[LaneSample]] = {}
    for lane in lanes:
        starts.setdefault(lane.key[0], []).append(lane)
    out = []
    for lane in lanes:
        s = polyline.arc_length(lane.center)
        last = int(np.searchsorted(s, s[-1] - JOINT_ALONG, side="right")) - 1
        end = np.concatenate([side[max(last, 0) :] for side in lane.sides])
        for nxt in starts.get(lane.key[1], []):
            chord = nxt.center[0] - lane.center[-1]
            gap = float(np.linalg.norm(chord))
            if gap < SEAMLESS_GAP:
                if _turn(lane, nxt) < SEAMLESS_TURN:
                    continue
            elif gap > JOINT_REACH or chord @ (lane.center[-1] - lane.center[-2]) < np.cos(JOINT_ANGLE) * gap * np.linalg.norm(lane.center[-1] - lane.center[-2]):
                continue  # too far, or beside the end (a neighbouring lane's successor), not ahead of it
            if nxt.key[:2] == lane.key[:2][::-1]:
                continue
            k = min(len(nxt.center) - 1, int(np.searchsorted(polyline.arc_length(nxt.center), JOINT_ALONG)))
            ring = np.concatenate([end, nxt.sides[0][: k + 1], nxt.sides[1][: k + 1]])
            out.append(cv2.convexHull(ring.astype(np.float32))[:, 0, :].astype(np.float64))
    return out


CRACK_KERNEL = 5  # cells (1 m): cracks up to this wide where two lanes meet are closed
MAX_HOLE_AREA = 20.0  # m^2
ISLAND_PAINT_SHARE = 0.5  # a hole or closed-up wedge this much edged by solid paint is an island
_PAINT_REACH = 0.5  # m: how close to a solid line counts as edged by it


def _solid_paint(markings: list[Marking], raster: _Raster) -> np.ndarray:
    """(rows, cols) uint8: 1 within _PAINT_REACH of a solid painted line."""
    mask = np.zeros(raster.shape, np.uint8)
    thickness = max(1, int(round(2 * _PAINT_REACH / raster.resolution)))
    lines = [raster.fixed_point(m.points) for m in markings if m.solid]
    cv2.polylines(mask, lines, False, 1, thickness, cv2.LINE_8, shift=2)
    return mask


def _road_surface(raw: np.ndarray, raster: _Raster, solid: np.ndarray) -> np.ndarray:
    """The lane surfaces with cracks closed and junction slivers paved, islands kept.

    Closing cracks (up to ~1 m, where two lanes meet at slightly different widths or
    headings) also fills the pointed tip of every island; a closed-up region edged by solid
    paint over most of its cells is such a tip and is opened again. Holes under
    MAX_HOLE_AREA are the slivers that lanes crossing a junction leave between them and are
    paved, unless solid paint edges most of their outline: then they are islands (a Town
    roundabout's small splitter islands).
    """
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (CRACK_KERNEL, CRACK_KERNEL))
    closed = cv2.morphologyEx(raw, cv2.MORPH_CLOSE, kernel)
    count, labels = cv2.connectedComponents(closed & (1 - raw), connectivity=8)
    if count > 1:
        painted = np.bincount(labels.ravel(), weights=solid.ravel(), minlength=count)
        share = painted / np.maximum(np.bincount(labels.ravel(), minlength=count), 1)
        tips = share >= ISLAND_PAINT_SHARE
        tips[0] = False
        closed[tips[labels]] = 0
    fill_small_holes(closed, raster, keep=solid)
    return closed


def fill_small_holes(drivable: np.ndarray, raster, keep: np.ndarray | None = None) -> None:
    """Fill holes under MAX_HOLE_AREA in place; with ``keep``, not those whose outline lies
    mostly (ISLAND_PAINT_SHARE) on it."""
    contours, hierarchy = cv2.findContours(drivable, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return
    holes = [
        c for c, (_, _, _, parent) in zip(contours, hierarchy[0])
        if parent >= 0 and abs(cv2.contourArea(c)) * raster.resolution**2 < MAX_HOLE_AREA
        and (keep is None or keep[c[:, 0, 1], c[:, 0, 0]].mean() < ISLAND_PAINT_SHARE)
    ]
    cv2.drawContours(drivable, holes, -1, 1, thickness=cv2.FILLED)


def _drivable_boundaries(drivable: np.ndarray, raster: _Raster, spacing: float) -> list[np.ndarray]:
    contours, _ = cv2.findContours(drivable, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    out = []
    min_area = 8.0 / raster.resolution**2  # drop specks under 8 m^2
    half_pixel = raster.resolution / 2
    for contour in contours:
        if abs(cv2.contourArea(contour)) < min_area:
            continue
        simple = cv2.approxPolyDP(contour, 0.5, True)[:, 0, :]
        ring = polyline.densify(np.vstack([raster.to_world(simple)] * 2)[: len(simple) + 1], spacing)
        # Contour points are centres of the outermost road pixels: move them half a pixel
        # out, onto the road's edge, to whichever side is off-road.
        probe = raster.lookup(drivable, polyline.offset(ring, raster.resolution)).mean()
        out.append(polyline.offset(ring, half_pixel if probe < 0.5 else -half_pixel))
    return out


def _dividers(markings: list[Marking], drivable: np.ndarray, raster: _Raster) -> list[np.ndarray]:
    """The parts of painted lines with road on both sides (not on the road's edge)."""
    out = []
    for marking in markings:
        left = raster.lookup(drivable, polyline.offset(marking.points, -0.6))
        right = raster.lookup(drivable, polyline.offset(marking.points, 0.6))
        for a, b in polyline.runs((left > 0) & (right > 0)):
            if b - a >= 2:
                out.append(marking.points[a:b])
    return out


def _crossing_polygon(network: RoadNetwork, site: CrossingSite, drivable: np.ndarray, raster: _Raster) -> np.ndarray:
    """A (4, 2) rectangle across the whole road surface at the site."""
    try:
        lane = network.get_lane(site.lane)
    except (KeyError, IndexError) as err:
        raise ValueError(f"crossing site {site.lane} names no lane of this road network") from err
    s = max(0.0, lane.length - site.from_end)
    center = np.asarray(lane.position(s, 0.0))
    heading = lane.heading_at(s)
    forward = np.array([np.cos(heading), np.sin(heading)])
    lateral = np.array([-forward[1], forward[0]])
    steps = np.arange(0.0, 40.0, raster.resolution / 2)
    extent = []
    for sign in (-1.0, 1.0):
        on_road = raster.lookup(drivable, center + sign * steps[:, None] * lateral) > 0
        off = np.flatnonzero(~on_road)
        extent.append(sign * steps[off[0] - 1 if len(off) else -1])
    half = site.depth / 2.0 * forward
    a, b = center + extent[0] * lateral, center + extent[1] * lateral
    return np.array([a - half, b - half, b + half, a + half])
