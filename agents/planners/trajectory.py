"""What trajectory planners share: paths from the route, obstacles on them, IDM speed profiles.

A trajectory planner (``action_mode = "trajectory"``) returns the ego-frame trajectory that
``BevEnv(action="trajectory")`` executes through its tracker (:mod:`bevenv.control`). The
pieces here build one the way nuPlan's IDM planner does: a path (a lane centerline of
``obs["route"]``, optionally shifted sideways), the vehicles that block it (each agent's
predicted positions over the horizon), and an IDM speed profile along it, its desired speed capped where the path curves
(:meth:`Path.curve_speed_cap`).

Above the desired speed the profile slows down with a 1 s time constant (IDM's free-road
term would take many seconds to shed a speed-limit drop).

**Blocking agents.** An agent counts when its predicted centre comes within half the ego's
width plus half its own width plus a margin of the path. If it is on the path now, it is a
leader at its arc position, moving at its speed along the path. If it only enters later
(crossing or merging traffic), it is a leader at the arc position where it enters, moving
at its along-path speed there, when it gets there before the ego could pass: the IDM then
waits at the conflict point rather than racing the other vehicle through it. Before a
junction (``obs["route"]["junction"]``) it waits at the entry instead, where the plan would
wait inside or meet crossing traffic there (:func:`idm_trajectories`).

**Speed caps.** The desired speed is capped by the curves ahead and by the speed limits of
the lanes the route leads into (``obs["route"]["speed_limits"]``), each reached by braking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ...control import MIN_TRAJECTORY_STEPS, TRAJECTORY_DT

HORIZON_STEPS = MIN_TRAJECTORY_STEPS  # 4 s at 10 Hz
JUNCTION_HORIZON_STEPS = 100  # 10 s: who arrives while the ego crosses a junction from standstill
WAITING_SPEED = 1.0  # m/s: a plan this slow inside a junction waits there
EXCESS_TIME_S = 1.0  # s: the time constant with which IDM sheds speed above its desired speed
DEFAULT_SPEED_LIMIT = 20.0  # m/s where the route has none
LANE_HALF_WIDTH = 2.0  # m: highway-env's lanes are 4 m wide


@dataclass(frozen=True)
class IDMParams:
    """IDM car following (PDM-Closed's settings: nuPlan's IDM with 1.5 m/s^2 acceleration)."""

    max_accel: float = 1.5  # m/s^2
    max_decel: float = 3.0  # m/s^2
    headway_s: float = 1.5
    min_gap_m: float = 1.0
    exponent: float = 4.0
    corridor_margin_m: float = 0.3  # beyond the two half widths, for a vehicle to block the path
    max_lateral_accel: float = 2.0  # m/s^2 through curves (bevenv.town's comfortable curve speed)
    curve_decel: float = 1.5  # m/s^2: how early the ego slows for a curve or a lower speed limit ahead
    yield_margin_s: float = 1.0  # an agent entering the path this much after the ego arrives still blocks it


@dataclass(frozen=True)
class Path:
    """A polyline (P, 2) in the ego frame with its arc length (P,)."""

    xy: np.ndarray
    arc: np.ndarray

    @classmethod
    def from_points(cls, points: np.ndarray) -> "Path":
        pts = np.asarray(points, np.float64)
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        keep = np.r_[True, np.diff(arc) > 1e-6]
        return cls(pts[keep], arc[keep])

    def offset(self, lateral_m: float) -> "Path":
        """The path shifted ``lateral_m`` to its left (ego frame: x right, y forward)."""
        if lateral_m == 0.0:
            return self
        tangent = np.gradient(self.xy, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        left = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
        return Path.from_points(self.xy + lateral_m * left)

    def sample(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(xy (..., 2), heading (...)) at arc lengths ``s``, continued straight past the end."""
        s = np.asarray(s, np.float64)
        xy = np.stack([np.interp(s, self.arc, self.xy[:, 0]), np.interp(s, self.arc, self.xy[:, 1])], -1)
        d = np.diff(self.xy, axis=0)
        seg_heading = np.arctan2(d[:, 1], d[:, 0])
        i = np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(d) - 1)
        beyond = s - self.arc[-1]
        xy = np.where((beyond > 0)[..., None], self.xy[-1] + beyond[..., None] * np.stack(
            [np.cos(seg_heading[-1]), np.sin(seg_heading[-1])], -1), xy)
        return xy, seg_heading[i]

    def curve_speed_cap(self, max_lateral_accel: float, decel: float, window_m: float = 5.0) -> np.ndarray:
        """(P,) the speed at each path point that keeps every curve ahead, reached by braking
        at ``decel``, within ``max_lateral_accel`` (curvature averaged over ``window_m``, as
        the tracker rounds a kink between lanes)."""
        d = np.diff(self.xy, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        ds = np.diff(self.arc)
        kappa = np.r_[0.0, np.diff(heading) / np.maximum((ds[1:] + ds[:-1]) / 2, 1e-6), 0.0]
        width = max(int(round(window_m / max(float(np.median(ds)), 1e-3))), 1)
        kappa = np.convolve(np.abs(kappa), np.ones(width) / width, mode="same")
        return reachable_by_braking(self.arc, np.sqrt(max_lateral_accel / np.maximum(kappa, 1e-6)), decel)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(arc length, unsigned distance) of each point's foot on the path: on one of the two
        segments around its nearest vertex (exact for paths sampled finer than their curves)."""
        p = np.asarray(points, np.float64)
        flat = p.reshape(-1, 2)
        if len(self.xy) < 2:
            return np.zeros(p.shape[:-1]), np.linalg.norm(p - self.xy[0], axis=-1)
        _, nearest = cKDTree(self.xy).query(flat)
        best_s, best_d = np.zeros(len(flat)), np.full(len(flat), np.inf)
        for j in (np.clip(nearest - 1, 0, len(self.xy) - 2), np.clip(nearest, 0, len(self.xy) - 2)):
            a, seg = self.xy[j], self.xy[j + 1] - self.xy[j]
            length2 = np.maximum((seg**2).sum(-1), 1e-12)
            t = np.clip(((flat - a) * seg).sum(-1) / length2, 0.0, 1.0)
            d = np.linalg.norm(a + t[:, None] * seg - flat, axis=-1)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_s = np.where(better, self.arc[j] + t * np.sqrt(length2), best_s)
        return best_s.reshape(p.shape[:-1]), best_d.reshape(p.shape[:-1])


def reachable_by_braking(arc: np.ndarray, cap: np.ndarray, decel: float) -> np.ndarray:
    """(P,) the highest speed at each point from which braking at ``decel`` keeps every cap
    ahead: min over s' >= s of sqrt(cap(s')^2 + 2 decel (s' - s)). NaN caps are none."""
    cap = np.where(np.isfinite(cap), cap, np.inf)
    ahead = np.sqrt(cap[None, :] ** 2 + 2 * decel * np.maximum(arc[None, :] - arc[:, None], 0.0))
    return np.where(arc[None, :] >= arc[:, None], ahead, np.inf).min(axis=1)


def route_arc(route: dict, points: int) -> np.ndarray:
    """(points,) arc lengths of the route's sampled points along its current lane."""
    return np.arange(points) * float(route["spacing"])


def speed_caps(observation: dict, path: Path, params: IDMParams) -> tuple[np.ndarray, np.ndarray]:
    """(arc lengths, speed caps) along ``path``: its curves (:meth:`Path.curve_speed_cap`) and
    the speed limits of the lanes the route's current lane leads into (``obs["route"]
    ["speed_limits"]``), each reached by braking at ``params.curve_decel``, so the ego enters
    a slower lane at its limit instead of shedding the excess once on it."""
    cap = path.curve_speed_cap(params.max_lateral_accel, params.curve_decel)
    route = observation.get("route") or {}
    limits = np.asarray(route.get("speed_limits", ()), np.float64)
    if np.isfinite(limits).any():
        arc = route_arc(route, len(limits))
        cap = np.minimum(cap, np.interp(path.arc, arc, reachable_by_braking(arc, limits, params.curve_decel)))
    return path.arc, cap


def route_path(observation: dict, lane: int = 1) -> Path | None:
    """The ego's lane (1; 0 left, 2 right) of ``obs["route"]``, or straight ahead without one."""
    route = observation.get("route")
    if route is None or not bool(route["valid"][lane]):
        if lane != 1:
            return None
        return Path.from_points(np.stack([np.zeros(129), np.arange(-4.0, 125.0)], -1))
    return Path.from_points(route["paths"][lane])


def speed_limit(observation: dict) -> float:
    limit = float(observation.get("route", {}).get("speed_limit", np.nan))
    return limit if np.isfinite(limit) and limit > 0 else DEFAULT_SPEED_LIMIT


# ---------------------------------------------------------------------- agents
@dataclass(frozen=True)
class AgentFutures:
    """N agents' predicted centres over the horizon, in the ego frame, with their sizes."""

    xy: np.ndarray  # (N, T + 1, 2): now, then every 0.1 s
    size: np.ndarray  # (N, 2) length, width
    track_ids: np.ndarray  # (N,)

    @property
    def heading(self) -> np.ndarray:
        """(N, T + 1) headings from the motion (the last known one where they stand still)."""
        d = np.diff(self.xy, axis=1)
        h = np.arctan2(d[..., 1], d[..., 0])
        h = np.concatenate([h[:, :1], h], axis=1)
        return h

    @property
    def speed(self) -> np.ndarray:
        d = np.linalg.norm(np.diff(self.xy, axis=1), axis=-1) / TRAJECTORY_DT
        return np.concatenate([d[:, :1], d], axis=1)

    def first(self, steps: int) -> "AgentFutures":
        """The same agents over at most ``steps`` steps."""
        return AgentFutures(self.xy[:, : steps + 1], self.size, self.track_ids)


def current_agents(observation: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(track ids, xy, velocity, heading, size) of the valid non-ego agents now, ego frame."""
    agents = observation["agents"]
    valid = np.asarray(agents["valid"])[:, -1] & (np.asarray(agents["track_ids"]) >= 0)
    valid[0] = False  # row 0 is the ego
    idx = np.flatnonzero(valid)
    return (np.asarray(agents["track_ids"])[idx], np.asarray(agents["xy"], np.float64)[idx, -1],
            np.asarray(agents["velocity"], np.float64)[idx, -1], np.asarray(agents["heading"], np.float64)[idx, -1],
            np.asarray(agents["size"], np.float64)[idx])


def constant_velocity_futures(observation: dict, steps: int = HORIZON_STEPS) -> AgentFutures:
    """Every observed agent continued at its current velocity (the privileged present)."""
    ids, xy, vel, _, size = current_agents(observation)
    t = np.arange(steps + 1) * TRAJECTORY_DT
    return AgentFutures(xy[:, None] + t[None, :, None] * vel[:, None], size, ids)


def with_standing(futures: AgentFutures, obstacles: np.ndarray | None) -> AgentFutures:
    """``futures`` plus standing obstacles ((M, 4) x, y, length, width, ego frame; track id -1)."""
    if obstacles is None or len(obstacles) == 0:
        return futures
    obstacles = np.asarray(obstacles, np.float64)
    xy = np.repeat(obstacles[:, None, :2], futures.xy.shape[1], axis=1)
    return AgentFutures(np.concatenate([futures.xy, xy]), np.concatenate([futures.size, obstacles[:, 2:]]),
                        np.r_[futures.track_ids, np.full(len(obstacles), -1, np.asarray(futures.track_ids).dtype)])


# ---------------------------------------------------------------------- IDM
def on_path(path: Path, futures: AgentFutures, ego_width: float, params: IDMParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arc position, whether in the ego's corridor, extent along the path), each (N, T + 1)."""
    s, dist = path.project(futures.xy)
    across, along = extents_on_path(path, futures, s)
    return s, dist < ego_width / 2 + across + params.corridor_margin_m, along


def blocking_leaders(path: Path, futures: AgentFutures, ego_s: float, ego_speed: float, ego_width: float,
                     params: IDMParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arc position, along-path speed, length) of each agent that blocks the path ahead."""
    if len(futures.xy) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    s, on, along = on_path(path, futures, ego_width, params)  # (N, T + 1)
    ahead = s > ego_s
    entering = on & ahead
    first = np.argmax(entering, axis=1)
    blocks = entering.any(axis=1)
    n = np.arange(len(s))
    s_at = s[n, first]
    # The agent's speed along the path where it is on it (its arc rate over the next step).
    nxt = np.minimum(first + 1, s.shape[1] - 1)
    v_along = np.where(nxt > first, (s[n, nxt] - s_at) / TRAJECTORY_DT, 0.0)
    arrive_agent = first * TRAJECTORY_DT
    arrive_ego = (s_at - ego_s) / max(ego_speed, 1.0)
    later = first > 0
    blocks &= ~later | (arrive_agent < arrive_ego + params.yield_margin_s)
    return s_at[blocks], np.maximum(v_along[blocks], 0.0), along[n, first][blocks]


def extents_on_path(path: Path, futures: AgentFutures, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, T + 1) each agent box's half extent across the path and full extent along it,
    from its heading relative to the path where it is projected. A vehicle crossing the
    path reaches into the ego's corridor by half its length, not half its width: with the
    width alone the ego saw crossing traffic late and stopped with its nose in its lane.
    Agents that stand still (no heading from their motion) count as aligned with the path."""
    step = np.diff(futures.xy, axis=1)
    moving = np.linalg.norm(step, axis=-1) > 1e-2  # above 0.1 m/s
    moving = np.concatenate([moving[:, :1], moving], axis=1)
    _, path_heading = path.sample(s)
    relative = np.where(moving, futures.heading - path_heading, 0.0)
    cos, sin = np.abs(np.cos(relative)), np.abs(np.sin(relative))
    length, width = futures.size[:, 0, None], futures.size[:, 1, None]
    return sin * length / 2 + cos * width / 2, cos * length + sin * width


def idm_profile(speed: float, ego_s: float, ego_length: float, target_speed: float, leader_s: np.ndarray,
                leader_v: np.ndarray, leader_length: np.ndarray, params: IDMParams, cap: tuple[np.ndarray, np.ndarray] | None = None,
                steps: int = HORIZON_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(arc positions, speeds) at t = 0.1 ... steps * 0.1 s of IDM behind constant-speed leaders,
    its desired speed capped by ``cap`` (arc lengths, speed caps) where given."""
    s, v = float(ego_s), float(speed)
    lead_s = np.asarray(leader_s, np.float64).copy()
    lead_v = np.asarray(leader_v, np.float64)
    half = (np.asarray(leader_length, np.float64) + ego_length) / 2
    positions, speeds = np.zeros(steps), np.zeros(steps)
    for k in range(steps):
        # The cap is read where the ego will be one EXCESS_TIME_S on: the excess over it is
        # closed at that time constant, so the ego reaches a cap's speed where it begins.
        read_at = s + v * EXCESS_TIME_S
        target = max(min(target_speed, float(np.interp(read_at, *cap))) if cap is not None else target_speed, 0.1)
        # Above the desired speed (a lower limit ahead, a start above it) IDM's free-road term
        # would only creep down to it; close the excess with a 1 s time constant instead.
        accel = params.max_accel * (1.0 - (v / target) ** params.exponent) if v <= target else -(v - target) / EXCESS_TIME_S
        gaps = lead_s - half - s
        ahead = gaps > -half  # a leader still in front of the ego's centre
        if ahead.any():
            j = int(np.argmin(np.where(ahead, gaps, np.inf)))
            gap = max(gaps[j], 0.1)
            dv = v - lead_v[j]
            desired = params.min_gap_m + max(0.0, v * params.headway_s + v * dv / (2 * np.sqrt(params.max_accel * params.max_decel)))
            accel -= params.max_accel * (desired / gap) ** 2
        accel = float(np.clip(accel, -params.max_decel, params.max_accel))
        accel = max(accel, -v / TRAJECTORY_DT)
        s += v * TRAJECTORY_DT + 0.5 * accel * TRAJECTORY_DT**2
        v += accel * TRAJECTORY_DT
        lead_s += lead_v * TRAJECTORY_DT
        positions[k], speeds[k] = s, v
    return positions, speeds


def junction_ahead(observation: dict, ego_s: float) -> tuple[float, float] | None:
    """(entry, exit) arc lengths along the route's current lane of the next junction
    (``obs["route"]["junction"]``), while the ego's centre is still before it; else None."""
    route = observation.get("route") or {}
    flags = np.asarray(route.get("junction", ()), bool)
    if not flags.any():
        return None
    arc = route_arc(route, len(flags))
    if flags[min(int(round(ego_s / float(route["spacing"]))), len(flags) - 1)]:
        return None  # inside one already
    ahead = np.flatnonzero(flags & (arc > ego_s))
    if len(ahead) == 0:
        return None
    start = int(ahead[0])
    run = int(np.argmin(flags[start:])) if not flags[start:].all() else len(flags) - start
    return float(arc[start]), float(arc[start + run - 1])


def waits_in_junction(positions: np.ndarray, speeds: np.ndarray, junction: tuple[float, float]) -> bool:
    """Whether a plan (arc lengths and speeds at 0.1 s steps) slows below WAITING_SPEED with
    the ego's centre inside the junction: it would wait there, in the way of the other lanes."""
    inside = (positions >= junction[0]) & (positions <= junction[1])
    return bool(np.any(inside & (speeds < WAITING_SPEED)))


def meets_in_junction(path: Path, futures: AgentFutures, junction: tuple[float, float], ego_positions: np.ndarray,
                      ego_s: float, ego_length: float, ego_width: float, params: IDMParams) -> bool:
    """Whether an agent that crosses or merges into the path inside the junction would be
    there while the ego is, the ego driving ``ego_positions`` (arc lengths at 0.1 s steps).

    The ego occupies an agent's entry point from when its front reaches the agent's box to
    when its rear has passed it; the agent from when it enters the ego's corridor until it
    leaves it (never, within the horizon, for one that merges and drives on along the path).
    They meet when the two spans come within ``yield_margin_s`` of each other. Agents on the
    path now (leaders, followers) are car following, not a conflict.
    """
    if len(futures.xy) == 0:
        return False
    s, on, along = on_path(path, futures, ego_width, params)
    entry, exit_ = junction
    inside = on & (s >= entry - along / 2) & (s <= exit_ + along / 2)
    times = np.arange(1, len(ego_positions) + 1) * TRAJECTORY_DT

    def reaches(arc: float) -> float:  # when the ego's centre gets to ``arc`` (inf: not within the horizon)
        if ego_s >= arc:
            return 0.0
        later = np.flatnonzero(ego_positions >= arc)
        return float(times[later[0]]) if len(later) else np.inf

    for n in np.flatnonzero(inside.any(axis=1) & ~on[:, 0]):
        k_in = int(np.argmax(inside[n]))
        stays = inside[n, k_in:]
        agent_out = np.inf if stays.all() else (k_in + int(np.argmin(stays))) * TRAJECTORY_DT
        reach = (ego_length + along[n, k_in]) / 2
        ego_in, ego_out = reaches(s[n, k_in] - reach), reaches(s[n, k_in] + reach)
        if k_in * TRAJECTORY_DT < ego_out + params.yield_margin_s and ego_in < agent_out + params.yield_margin_s:
            return True
    return False


def path_trajectory(path: Path, positions: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """(steps, 4) ego-frame rows (x, y, heading, speed) along ``path`` at the arc positions."""
    xy, heading = path.sample(positions)
    return np.c_[xy, heading, speeds]


def idm_trajectories(observation: dict, path: Path, futures: AgentFutures, target_speeds: list[float],
                     params: IDMParams = IDMParams(), phantom: tuple[float, float] | None = None) -> list[np.ndarray]:
    """IDM trajectories along ``path`` behind the agents that block it, one per desired
    speed (ego-frame rows); the path's leaders and curve caps are found once for all.
    ``phantom`` = (distance ahead, speed) adds a leader the ego cannot see past (the edge of
    what its forecasts cover). Leaders are read from the first HORIZON_STEPS of ``futures``;
    longer futures also serve the junction check.

    **Junctions** (``obs["route"]["junction"]``): before entering one, the ego checks its
    plan over the futures' whole horizon; where the plan would wait inside the junction
    (yielding at a conflict point, :func:`waits_in_junction`), or an agent that crosses or
    merges into the path inside it would be there while the ego is (:func:`meets_in_junction`),
    it waits at the entry instead (a standing leader there), out of the other lanes; only while
    it can still stop with its centre before the entry (its front may stand a little way in)."""
    ego_len, ego_width = (float(v) for v in np.asarray(observation["agents"]["size"], np.float64)[0])
    speed = float(np.linalg.norm(np.asarray(observation["agents"]["velocity"], np.float64)[0, -1]))
    ego_s = float(path.project(np.zeros(2))[0])
    lead = blocking_leaders(path, futures.first(HORIZON_STEPS), ego_s, speed, ego_width, params)
    if phantom is not None:
        lead = tuple(np.r_[a, b] for a, b in zip(lead, (ego_s + phantom[0], phantom[1], 0.0)))
    cap = speed_caps(observation, path, params)
    junction = junction_ahead(observation, ego_s)
    if junction is not None and speed**2 > 2 * params.max_decel * max(junction[0] - ego_s, 0.0):
        junction = None  # too late to stop with the centre before it
    out = []
    for target in target_speeds:
        leaders = lead
        if junction is not None:
            planned, planned_v = idm_profile(speed, ego_s, ego_len, target, *lead, params, cap, steps=futures.xy.shape[1] - 1)
            if (waits_in_junction(planned, planned_v, junction)
                    or meets_in_junction(path, futures, junction, planned, ego_s, ego_len, ego_width, params)):
                leaders = tuple(np.r_[a, b] for a, b in zip(lead, (junction[0], 0.0, 0.0)))
        out.append(path_trajectory(path, *idm_profile(speed, ego_s, ego_len, target, *leaders, params, cap)))
    return out


def idm_trajectory(observation: dict, path: Path, futures: AgentFutures, target_speed: float,
                   params: IDMParams = IDMParams()) -> np.ndarray:
    """The IDM trajectory along ``path`` behind the agents that block it (ego-frame rows)."""
    return idm_trajectories(observation, path, futures, [target_speed], params)[0]
