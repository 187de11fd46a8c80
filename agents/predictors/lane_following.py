"""Lane following: ride the centerlines of the given map, one mode per reachable branch.

The predictor sees only the VectorMap it is handed (the GT map or a predicted one) and uses
only its CENTERLINE elements. Per call it:

1. builds a small directed lane graph geometrically (:class:`LaneGraph`): element A leads
   to B when A's last point is within ``LINK_DISTANCE`` of B's first point and their
   directions there agree within ``LINK_ANGLE`` (centerlines point in the driving
   direction; clipping to the perception range splits lanes into pieces, and successive
   lanes are separate elements whose endpoints nearly coincide), or across a short forward
   gap (``GAP_LINK_*``);
2. matches every target to candidate start lanes by distance and heading agreement
   (vectorised over targets and lanes);
3. enumerates the paths reachable from each start lane (depth-limited DFS over successors)
   far enough for the 3 s horizon, continuing the last element past the end of the map
   (along its end curvature by default, or straight);
4. moves the target along each path by arc length with a speed profile from its history
   (current speed plus a clipped acceleration estimate), its lateral offset from the lane
   decaying linearly to zero over ``OFFSET_DECAY_S``;
5. keeps one mode per geometrically distinct path (plus a free-motion hypothesis that
   leaves the lanes), ranked by match quality and by how well the path's turn agrees with
   the target's measured yaw rate; fills the remaining modes with speed variants of the best
   paths, then with the constant-velocity spread. Targets that match no lane (off the map,
   or an empty map) get the constant-velocity spread.

Probabilities are the normalised mode scores. The per-target work is a short Python loop
over a few numpy calls per path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...frames import wrap_angle
from ...predictor import PredictionInputs, Predictor, register_predictor
from ...types import FUTURE_STEPS, NUM_MODES, STEP_SECONDS, Forecast, MapClass, VectorMap
from .kinematic import (
    MotionState,
    _clipped_ramp_integral,
    _empty_forecast,
    _forecast,
    constant_velocity_modes,
    motion_state,
    target_rows,
)

# ---------------------------------------------------------------------- constants
LINK_DISTANCE = 1.5  # m: end of A to start of B for A -> B
LINK_ANGLE = np.deg2rad(45.0)  # largest direction change across a link
# Gap links: B starts up to GAP_LINK_DISTANCE ahead of A's end, and the straight chord
# from A's end to B's start turns at most GAP_LINK_ANGLE from A's end direction and from
# B's start direction. highway-env's roundabout needs them: its entry and exit lanes stop
# 4-8 m short of the ring with a ~45 degree kink (vehicles steer across the gap), so with
# touching links alone no exit is ever reachable. A chord that runs sideways (into a
# parallel lane) or backwards never qualifies.
GAP_LINK_DISTANCE = 8.0  # m
GAP_LINK_ANGLE = np.deg2rad(60.0)
MIN_LANE_LENGTH = 0.5  # m: shorter centerline pieces are ignored
# Near-duplicate centerlines (a predicted map may hold the same lane twice): pieces whose
# corresponding vertices are this close on average collapse to the best-scored one.
DUPLICATE_LANE_DISTANCE = 0.5  # m
MATCH_DISTANCE = 4.5  # m: farthest a start lane may be from the target
MATCH_HEADING = np.deg2rad(60.0)  # largest heading disagreement with a start lane
SIGMA_DISTANCE = 1.0  # m: match score exp(-d^2 / 2 sigma^2) ...
SIGMA_HEADING = 0.35  # rad: ... times exp(-dh^2 / 2 sigma^2)
MAX_START_LANES = 4
MAX_DEPTH = 8  # elements per path
MAX_PATHS = 12  # per start lane
MAX_CANDIDATES = 24  # (start lane, path) pairs evaluated per target, best start lanes first
TURN_LOOKAHEAD_S = 1.0  # s: compare the path's turn over this time with the yaw rate
TURN_SIGMA = 0.3  # rad
TURN_FLOOR = 0.25  # a path that disagrees with the yaw rate keeps this share of its score
TURN_MIN_SPEED = 1.0  # m/s: below this the yaw rate says nothing about the branch
EXTENSION_FIT = 8.0  # m: a lane's end curvature is measured over (at most) this much of it
MAX_EXTENSION_CURVATURE = 0.1  # 1/m (10 m radius)
MAX_EXTENSION_TURN = np.pi  # rad: an extension turns at most this much, then goes straight
EXTENSION_STEP = 2.0  # m: vertex spacing of extensions
OFFSET_DECAY_S = 2.0  # s: the lateral offset from the lane decays to 0 over this time
NOMINAL_ACCEL_RANGE = (-2.0, 1.0)  # m/s^2: the history's acceleration, clipped
# Speed variants of the best paths: (acceleration offset m/s^2, score weight vs. the path).
SPEED_VARIANTS: tuple[tuple[float, float], ...] = (
    (-1.5, 0.5),
    (+1.0, 0.5),
    (-3.0, 0.25),
    (+2.0, 0.25),
    (-5.0, 0.1),
    (+3.0, 0.1),
)
# The free-motion hypothesis: the target leaves the mapped lanes (a lane change, a gap in
# the map, an unmapped exit) and keeps its current velocity. It competes with the paths as
# one more branch with this score (a lane match scores 1 at best, about 0.6 at 1 m off),
# so it ranks first when no lane fits well and takes a spare mode otherwise.
FREE_MOTION_SCORE = 0.05
FALLBACK_WEIGHT = 0.05  # score of a constant-velocity filler mode vs. the best path
SAME_PATH_DISTANCE = 1.0  # m: paths whose nominal trajectories stay this close are one branch
SAME_MODE_DISTANCE = 0.3  # m: a filler mode this close to an existing one adds nothing
_TANGENT_STEP = 0.5  # m: finite difference for path tangents


# ---------------------------------------------------------------------- lane graph
@dataclass(frozen=True)
class LaneGraph:
    """Centerline pieces and their successors, built from one VectorMap."""

    points: np.ndarray  # (L, P, 2) float64
    cum: np.ndarray  # (L, P) arc length at each vertex
    weights: np.ndarray  # (L,) map scores (1 for the GT map)
    successors: tuple[tuple[int, ...], ...]
    end_heading: np.ndarray  # (L,) heading at the last vertex
    end_curvature: np.ndarray  # (L,) mean curvature over the last EXTENSION_FIT metres (left > 0)

    @property
    def num_lanes(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def empty(cls) -> "LaneGraph":
        return cls(np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros(0), (), np.zeros(0), np.zeros(0))

    @classmethod
    def from_map(cls, vmap: VectorMap | None) -> "LaneGraph":
        if vmap is None or vmap.num_elements == 0:
            return cls.empty()
        keep = np.asarray(vmap.classes) == int(MapClass.CENTERLINE)
        pts = np.asarray(vmap.points, np.float64)[keep]
        weights = np.ones(len(pts)) if vmap.scores is None else np.asarray(vmap.scores, np.float64)[keep]
        if len(pts) == 0 or pts.shape[1] < 2:
            return cls.empty()
        d = np.diff(pts, axis=1)
        seg = np.sqrt((d * d).sum(-1))
        cum = np.concatenate([np.zeros((len(pts), 1)), np.cumsum(seg, axis=1)], axis=1)
        good = (cum[:, -1] >= MIN_LANE_LENGTH) & np.isfinite(pts).all(axis=(1, 2))
        # Near-duplicates: keep the best-scored of each group (greedy, in score order).
        idx = np.flatnonzero(good)
        idx = idx[np.argsort(-weights[idx], kind="stable")]
        if len(idx) > 1:
            sep = np.sqrt(((pts[idx, None] - pts[None, idx]) ** 2).sum(-1)).mean(-1)  # (m, m)
            dup = np.triu(sep < DUPLICATE_LANE_DISTANCE, k=1)
            keep_dup = np.ones(len(idx), bool)
            for a in range(len(idx)):
                if keep_dup[a]:
                    keep_dup[dup[a]] = False
            idx = np.sort(idx[keep_dup])
        pts, cum, weights, d, seg = pts[idx], cum[idx], weights[idx], d[idx], seg[idx]
        if len(pts) == 0:
            return cls.empty()
        start_dir = _unit(_end_segment(d, seg, first=True))
        end_vec = _end_segment(d, seg, first=False)
        end_dir = _unit(end_vec)
        # Lane graph: touching links and forward gap links.
        chord = pts[None, :, 0] - pts[:, None, -1]  # (A, B): A's end to B's start
        gap = np.sqrt((chord * chord).sum(-1))
        link = (gap <= LINK_DISTANCE) & ((end_dir[:, None] * start_dir[None]).sum(-1) >= np.cos(LINK_ANGLE))
        unit = chord / np.maximum(gap, 1e-9)[..., None]
        cos_gap = np.cos(GAP_LINK_ANGLE)
        link |= ((gap <= GAP_LINK_DISTANCE)
                 & ((unit * end_dir[:, None]).sum(-1) >= cos_gap)
                 & ((unit * start_dir[None]).sum(-1) >= cos_gap))
        np.fill_diagonal(link, False)
        successors = tuple(tuple(np.flatnonzero(row).tolist()) for row in link)
        end_heading, end_curvature = _end_curvature(d, seg, end_vec)
        return cls(pts, cum, weights, successors, end_heading, end_curvature)

    def project(self, xy: np.ndarray, yaw: np.ndarray) -> dict[str, np.ndarray]:
        """Project n points onto every lane: (n, L) distance, arc position, signed lateral
        offset (left positive), heading disagreement. Arc positions run past either end of a
        lane along its end segments, so a target just beyond a clipped piece still has one."""
        a, b = self.points[:, :-1], self.points[:, 1:]  # (L, S, 2)
        d = b - a
        len2 = np.maximum((d * d).sum(-1), 1e-12)
        rel = xy[:, None, None, :] - a[None]  # (n, L, S, 2)
        u_raw = (rel * d[None]).sum(-1) / len2[None]
        u = np.clip(u_raw, 0.0, 1.0)
        gap = rel - u[..., None] * d[None]
        dist_all = np.sqrt((gap * gap).sum(-1))
        seg = np.argmin(dist_all, axis=2)  # (n, L)
        n, num = seg.shape
        ii, ll = np.meshgrid(np.arange(n), np.arange(num), indexing="ij")
        last = self.points.shape[1] - 2
        ur = u_raw[ii, ll, seg]
        lo = np.where(seg == 0, -np.inf, 0.0)
        hi = np.where(seg == last, np.inf, 1.0)
        ur = np.clip(ur, lo, hi)
        seg_len = np.sqrt(len2[ll, seg])
        tangent = d[ll, seg] / seg_len[..., None]
        r = rel[ii, ll, seg]
        lane_yaw = np.arctan2(tangent[..., 1], tangent[..., 0])
        return {
            "distance": dist_all[ii, ll, seg],
            "s": self.cum[ll, seg] + ur * seg_len,
            "lateral": tangent[..., 0] * r[..., 1] - tangent[..., 1] * r[..., 0],
            "dheading": np.abs(wrap_angle(lane_yaw - yaw[:, None])),
        }

    def paths_from(self, start: int, needed: float) -> list[tuple[int, ...]]:
        """Element sequences from ``start`` until ``needed`` metres are covered, the map
        runs out, or MAX_DEPTH is reached (depth-first, at most MAX_PATHS)."""
        out: list[tuple[int, ...]] = []
        stack = [((start,), float(self.cum[start, -1]))]
        while stack and len(out) < MAX_PATHS:
            path, covered = stack.pop()
            nxt = [j for j in self.successors[path[-1]] if j not in path]
            if covered >= needed or not nxt or len(path) >= MAX_DEPTH:
                out.append(path)
                continue
            for j in reversed(nxt):
                stack.append((path + (j,), covered + float(self.cum[j, -1])))
        return out

    def extensions(self, back: float, ahead: float, extension: str = "arc") -> tuple[np.ndarray, np.ndarray]:
        """Per lane, the point ``back`` metres straight before its start, (L, 2), and the
        vertices continuing it ``ahead`` metres past its end, (L, E, 2): along its end
        curvature (``extension="arc"``) or straight.

        The map is clipped to the perception range, so a lane on a bend (a roundabout ring)
        is cut mid-bend: continuing the bend is the least surprising guess about the unseen
        part, and a straight lane has zero curvature, so it stays straight. The curvature is
        clipped to MAX_EXTENSION_CURVATURE and the extension turns at most
        MAX_EXTENSION_TURN before going straight.
        """
        first = _unit(_end_segment(np.diff(self.points, axis=1), np.diff(self.cum, axis=1), first=True))
        before = self.points[:, 0] - back * first
        kappa = self.end_curvature if extension == "arc" else np.zeros(self.num_lanes)
        s = np.arange(1, int(np.ceil(ahead / EXTENSION_STEP)) + 1) * EXTENSION_STEP
        turn = np.clip(kappa[:, None] * (s - 0.5 * EXTENSION_STEP)[None], -MAX_EXTENSION_TURN, MAX_EXTENSION_TURN)
        heading = self.end_heading[:, None] + turn
        steps = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * EXTENSION_STEP
        return before, self.points[:, -1, None] + np.cumsum(steps, axis=1)

    def polyline(self, path: tuple[int, ...], before: np.ndarray, tails: np.ndarray,
                 back: float) -> tuple[np.ndarray, np.ndarray]:
        """The path's vertices, from the point before its first lane (``before``, from
        :meth:`extensions`) through its lanes (gap links as straight chords) to the last
        lane's tail, and their arc lengths (0 at the first lane's start, ``-back`` before)."""
        pts = np.concatenate([before[path[0], None]] + [self.points[j] for j in path] + [tails[path[-1]]])
        d = np.diff(pts, axis=0)
        cum = np.empty(len(pts))
        cum[0] = -back
        np.cumsum(np.sqrt((d * d).sum(-1)), out=cum[1:])
        cum[1:] -= back
        return pts, cum


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.sqrt((v * v).sum(-1, keepdims=True)), 1e-9)


def _end_segment(d: np.ndarray, seg: np.ndarray, first: bool) -> np.ndarray:
    """(L, 2) first or last segment vector of each lane (the chord if that one is degenerate)."""
    end = d[:, 0] if first else d[:, -1]
    ok = (seg[:, 0] if first else seg[:, -1]) > 1e-6
    return np.where(ok[:, None], end, d.sum(axis=1))


def _end_curvature(d: np.ndarray, seg: np.ndarray, end_vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(L,) heading at the last vertex and mean curvature over each lane's last
    EXTENSION_FIT metres: the heading change between an earlier segment and the last one
    over the arc between their midpoints (0 for lanes of one segment)."""
    num_seg = seg.shape[1]
    end_heading = np.arctan2(end_vec[:, 1], end_vec[:, 0])
    if num_seg < 2:
        return end_heading, np.zeros(len(seg))
    back = np.cumsum(seg[:, ::-1], axis=1)  # arc length back from the end, per segment
    k = np.clip((back < EXTENSION_FIT).sum(axis=1), 1, num_seg - 1)  # segments back
    rows = np.arange(len(seg))
    early = d[rows, num_seg - 1 - k]
    span = back[rows, k] - 0.5 * (seg[rows, num_seg - 1 - k] + seg[:, -1])
    turn = wrap_angle(end_heading - np.arctan2(early[:, 1], early[:, 0]))
    kappa = np.clip(np.where(span > 1e-3, turn / np.maximum(span, 1e-3), 0.0), -MAX_EXTENSION_CURVATURE, MAX_EXTENSION_CURVATURE)
    # The last segment's direction is the tangent at its midpoint; the bend goes on to the end.
    return end_heading + kappa * 0.5 * seg[:, -1], kappa


def _along(cum: np.ndarray, fx: np.ndarray, fy: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, 2) positions at the arc positions s (m,) of the polyline (fx, fy) with arc
    lengths cum, and (m, 2) unit left normals there."""
    m = len(s)
    q = np.concatenate([s, s - _TANGENT_STEP, s + _TANGENT_STEP])
    x = np.interp(q, cum, fx)
    y = np.interp(q, cum, fy)
    tx, ty = x[2 * m:] - x[m:2 * m], y[2 * m:] - y[m:2 * m]
    norm = np.maximum(np.sqrt(tx * tx + ty * ty), 1e-9)
    return np.stack([x[:m], y[:m]], axis=-1), np.stack([-ty / norm, tx / norm], axis=-1)


# ---------------------------------------------------------------------- predictor
@register_predictor("lane_following")
class LaneFollowingPredictor(Predictor):
    """Follows the given map's centerlines: one mode per reachable branch, speed from history."""

    name = "lane_following"
    requires = frozenset({"history", "vector_map"})
    map_classes = frozenset({int(MapClass.CENTERLINE)})  # without them it would be constant velocity

    def __init__(self, extension: str = "arc"):
        """``extension``: how paths continue where the map ends, "arc" (along the lane's
        end curvature) or "straight"."""
        if extension not in ("arc", "straight"):
            raise ValueError(f"extension must be 'arc' or 'straight', got {extension!r}")
        self.extension = extension

    def predict(self, inputs: PredictionInputs) -> Forecast:
        if len(inputs.target_ids) == 0:
            return _empty_forecast(inputs.target_ids)
        state = motion_state(inputs.history, target_rows(inputs.history, inputs.target_ids))
        cv_traj, cv_prob = constant_velocity_modes(state)
        traj, prob = cv_traj.copy(), cv_prob.copy()
        graph = LaneGraph.from_map(inputs.vector_map)
        if graph.num_lanes:
            proj = graph.project(state.xy, state.yaw)
            score = graph.weights[None] * np.exp(
                -0.5 * (proj["distance"] / SIGMA_DISTANCE) ** 2 - 0.5 * (proj["dheading"] / SIGMA_HEADING) ** 2
            )
            ok = (proj["distance"] <= MATCH_DISTANCE) & (proj["dheading"] <= MATCH_HEADING) & (score > 0)
            profiles = _distance_profiles(state)  # (n, V, T): nominal first, then SPEED_VARIANTS
            paths = _PathCache(graph, reach=float(profiles.max()) if profiles.size else 0.0, extension=self.extension)
            for i in np.flatnonzero(ok.any(axis=1)):
                modes = _agent_modes(paths, proj, score[i], ok[i], i, state, profiles[i], cv_traj[i])
                if modes is not None:
                    traj[i], prob[i] = modes
        return _forecast(inputs.target_ids, traj, prob)


class _PathCache:
    """The paths from each start lane and their polylines, shared by all targets of a call.

    Paths are enumerated far enough for the farthest-reaching target from anywhere on the
    start lane, and polylines extended far enough for it; a target that needs less simply
    uses less of them (branches beyond its reach give it the same trajectory twice, which
    the branch merge folds into one mode).
    """

    def __init__(self, graph: LaneGraph, reach: float, extension: str):
        self.graph, self.reach = graph, reach
        self.back = MATCH_DISTANCE + 5.0  # a matched target is at most this far before a lane start
        longest = float(graph.cum[:, -1].max()) if graph.num_lanes else 0.0
        self.before, self.tails = graph.extensions(self.back, longest + MATCH_DISTANCE + reach + 5.0, extension)
        self._paths: dict[int, list[tuple[int, ...]]] = {}
        self._lines: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}

    def paths(self, lane: int) -> list[tuple[int, ...]]:
        if lane not in self._paths:
            # From the end of the start lane (plus the lateral slack of a match) onwards.
            needed = float(self.graph.cum[lane, -1]) + MATCH_DISTANCE + self.reach + 1.0
            self._paths[lane] = self.graph.paths_from(lane, needed)
        return self._paths[lane]

    def polyline(self, path: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        if path not in self._lines:
            self._lines[path] = self.graph.polyline(path, self.before, self.tails, self.back)
        return self._lines[path]


def _distance_profiles(state: MotionState) -> np.ndarray:
    """(n, 1 + len(SPEED_VARIANTS), T) distance travelled at each future step."""
    a0 = np.clip(state.accel, *NOMINAL_ACCEL_RANGE)
    offsets = np.r_[0.0, [v[0] for v in SPEED_VARIANTS]]
    accel = a0[:, None] + offsets[None]  # (n, V)
    t = (state.lag[:, None] + np.arange(1, FUTURE_STEPS + 1)[None]) * STEP_SECONDS  # (n, T)
    v0 = state.speed[:, None, None]
    return _clipped_ramp_integral(v0, accel[..., None], np.zeros_like(t)[:, None], t[:, None])


def _mean_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean over time of the distance between trajectories (..., T, 2)."""
    d = a - b
    return np.sqrt((d * d).sum(-1)).mean(-1)


def _agent_modes(paths: _PathCache, proj: dict, score: np.ndarray, ok: np.ndarray, i: int,
                 state: MotionState, profile: np.ndarray, cv_traj: np.ndarray):
    """(K, T, 2) trajectories and (K,) probabilities for target i, or None without a path.

    ``profile`` is (V, T): distance travelled, nominal first then the speed variants. All
    candidate paths of the target are evaluated in one batch: their polylines are laid end
    to end on one monotone arc-length axis (with gaps between them that no query reaches).
    """
    starts = np.flatnonzero(ok)
    starts = starts[np.argsort(-score[starts], kind="stable")][:MAX_START_LANES]
    cand = [(lane, path) for lane in starts.tolist() for path in paths.paths(lane)][:MAX_CANDIDATES]
    if not cand:
        return None
    num_v, steps = profile.shape
    lanes = np.array([c[0] for c in cand])
    lines = [paths.polyline(c[1]) for c in cand]
    s0, lat0 = proj["s"][i, lanes], proj["lateral"][i, lanes]  # (J,)
    first = np.array([c[0] for _, c in lines])
    last = np.array([c[-1] for _, c in lines])
    base = np.r_[0.0, np.cumsum(last - first + 10.0)[:-1]]  # each path's start on the shared axis
    xp = np.concatenate([c - c[0] + b for (_, c), b in zip(lines, base)])
    fx = np.concatenate([p[:, 0] for p, _ in lines])
    fy = np.concatenate([p[:, 1] for p, _ in lines])

    speed, yaw_rate = float(state.speed[i]), float(state.yaw_rate[i])
    lookahead = max(speed * TURN_LOOKAHEAD_S, 2.0)
    local = np.concatenate([profile.ravel(), [0.0, lookahead]])  # (Q,) distances from s0
    s = np.clip(s0[:, None] + local[None], first[:, None] + _TANGENT_STEP, last[:, None] - _TANGENT_STEP)
    q = (s - first[:, None] + base[:, None]).ravel()
    pos, normal = _along(xp, fx, fy, q)
    pos, normal = pos.reshape(len(cand), -1, 2), normal.reshape(len(cand), -1, 2)
    t = (state.lag[i] + np.arange(1, steps + 1)) * STEP_SECONDS
    decay = np.tile(np.clip(1.0 - t / OFFSET_DECAY_S, 0.0, 1.0), num_v)  # (V*T,)
    trajs = (pos[:, :-2] + normal[:, :-2] * (lat0[:, None, None] * decay[None, :, None]))
    trajs = trajs.reshape(len(cand), num_v, steps, 2)
    sc = score[lanes].astype(np.float64)
    if speed >= TURN_MIN_SPEED:  # does the path turn the way the target is turning?
        n0, n1 = normal[:, -2], normal[:, -1]
        turn = np.arctan2(n0[:, 0] * n1[:, 1] - n0[:, 1] * n1[:, 0], (n0 * n1).sum(-1))
        miss = wrap_angle(turn - yaw_rate * lookahead / speed)
        sc = sc * (TURN_FLOOR + (1.0 - TURN_FLOOR) * np.exp(-0.5 * (miss / TURN_SIGMA) ** 2))

    # One mode per distinct branch, best first; a branch reached several ways keeps its best score.
    nominal = np.concatenate([trajs[:, 0], cv_traj[:1]])  # the free-motion hypothesis last
    sc = np.r_[sc, FREE_MOTION_SCORE]
    order = np.argsort(-sc, kind="stable")
    dist = _mean_distance(nominal[:, None], nominal[None])
    kept: list[int] = []
    for j in order.tolist():
        if not kept or dist[j, kept].min() >= SAME_PATH_DISTANCE:
            kept.append(j)
    kept = kept[:NUM_MODES]
    modes = [nominal[j] for j in kept]
    scores = [float(sc[j]) for j in kept]
    if len(modes) < NUM_MODES:
        # Fillers, in order: speed variants of the kept paths, then the constant-velocity spread.
        paths_kept = [j for j in kept if j < len(cand)]
        fill = np.concatenate([trajs[paths_kept, 1:].transpose(1, 0, 2, 3).reshape(-1, steps, 2), cv_traj])
        weights = np.array([w for _, w in SPEED_VARIANTS])
        fill_scores = np.concatenate([(weights[:, None] * sc[paths_kept][None]).ravel(),
                                      np.full(len(cv_traj), scores[0] * FALLBACK_WEIGHT)])
        nearest = _mean_distance(fill[:, None], np.stack(modes)[None]).min(axis=1)
        for f in range(len(fill)):
            if len(modes) == NUM_MODES:
                break
            if nearest[f] >= SAME_MODE_DISTANCE:
                modes.append(fill[f])
                scores.append(float(fill_scores[f]))
                nearest = np.minimum(nearest, _mean_distance(fill, fill[f]))
    while len(modes) < NUM_MODES:  # nothing new left (a standing target): repeat the best
        modes.append(modes[0])
        scores.append(0.0)
    scores_arr = np.asarray(scores, np.float64)
    return np.stack(modes), scores_arr / scores_arr.sum()
