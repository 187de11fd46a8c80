"""A sampling planner that scores candidate ego maneuvers against multimodal forecasts.

Each step :class:`ForecastPlanner` rolls every candidate maneuver out for 3 s (30 steps) in
the ego frame with a kinematic model of what the action does, and picks the cheapest:

- **Candidates.** Under DiscreteMetaAction: every available meta-action now, followed by
  IDLE, FASTER or SLOWER for the rest of the horizon (so "brake hard" and "change lane, then
  speed up" are candidates); a lane change that has no lane to go to is dropped, as
  highway-env would ignore it. Under ContinuousAction: target speeds around the current one
  times the lanes (current, left, right) — sampled trajectories, tracked with highway-env's
  own controller laws. The action set is read from the env (:class:`ActionSpec`), so
  Intersection's longitudinal-only set works as it is.
- **Ego model.** Longitudinal: highway-env's speed controller, ``a = (v_target - v) / 0.6 s``
  at 10 Hz, with MDPVehicle's target-speed rule (FASTER / SLOWER move one set point up or
  down from the one nearest the current speed). Lateral: the ego rides its lane's
  centerline (``obs["route"]``, :mod:`.route`; straight lanes when absent); a lane change
  moves the offset from the target lane's centerline along ``LATERAL_RESIDUAL``, the
  fraction of the offset left after each step, measured on highway-env's lane-change
  controller at 4-30 m/s.
- **Cost.** ``w_collision * risk + w_proximity * proximity - w_progress * progress +
  w_comfort * comfort + w_lane_change * lane_change + w_speed_limit * overspeed``, where
  ``risk`` is the probability-weighted count of forecast modes whose box meets the ego's box
  (inflated by ``margin_*``) within 3 s, discounted for late contacts and for contacts from
  behind while keeping the lane; ``proximity`` the same against a box stretched ahead by a
  time headway (a time-to-collision proxy); ``progress`` the distance covered over what the
  fastest set point covers; ``comfort`` the mean squared acceleration; ``overspeed`` the mean
  excess over the lane's speed limit.

It accepts a Forecast from any predictor (any number of modes; the ego's own row and
non-finite rows are ignored) and works without one (nothing to avoid). Everything is
vectorised over candidates x agents x modes x steps; :attr:`ForecastPlanner.last_plan`
keeps the chosen rollout for figures and videos.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...eval.metrics.closed_loop.boxes import box_axes, boxes_overlap
from ...frames import wrap_angle
from ...types import FUTURE_STEPS, STEP_SECONDS, Forecast
from ...planner import ActionSpec, Planner, register_planner
from .route import straight_route

TAU_ACC = 0.6  # s: highway-env ControlledVehicle speed controller
TAU_LATERAL, TAU_HEADING = 0.6, 0.2  # s: its lateral position and heading controllers
TAU_PURSUIT = 0.5 * TAU_HEADING
MAX_STEERING = np.pi / 3
EGO_LENGTH, EGO_WIDTH = 5.0, 2.0
LONGITUDINAL = ("IDLE", "FASTER", "SLOWER")

# Fraction of a lane-change offset left after k = 1..30 steps of highway-env's lane-change
# controller, at the speeds in LATERAL_RESIDUAL_SPEEDS (m/s; measured by stepping an
# MDPVehicle; a stopped vehicle cannot move sideways).
LATERAL_RESIDUAL_SPEEDS = np.array([0.0, 4.0, 8.0, 12.0, 16.0, 20.0, 25.0, 30.0])
LATERAL_RESIDUAL = np.array([
    [1.0] * 30,
    [0.935, 0.862, 0.782, 0.696, 0.606, 0.511, 0.42, 0.34, 0.311, 0.285, 0.261, 0.238, 0.218, 0.199, 0.181,
     0.165, 0.151, 0.137, 0.125, 0.114, 0.104, 0.095, 0.086, 0.079, 0.072, 0.065, 0.059, 0.054, 0.049, 0.045],
    [0.869, 0.71, 0.572, 0.479, 0.41, 0.354, 0.307, 0.266, 0.231, 0.2, 0.174, 0.151, 0.131, 0.113, 0.098,
     0.085, 0.074, 0.064, 0.056, 0.048, 0.042, 0.036, 0.031, 0.027, 0.024, 0.021, 0.018, 0.015, 0.013, 0.012],
    [0.816, 0.678, 0.565, 0.471, 0.394, 0.329, 0.275, 0.23, 0.193, 0.161, 0.135, 0.113, 0.094, 0.079, 0.066,
     0.055, 0.046, 0.039, 0.032, 0.027, 0.023, 0.019, 0.016, 0.013, 0.011, 0.009, 0.008, 0.007, 0.005, 0.005],
    [0.866, 0.734, 0.613, 0.507, 0.417, 0.341, 0.279, 0.227, 0.185, 0.15, 0.122, 0.099, 0.08, 0.065, 0.053,
     0.043, 0.035, 0.028, 0.023, 0.019, 0.015, 0.012, 0.01, 0.008, 0.007, 0.005, 0.004, 0.003, 0.003, 0.002],
    [0.894, 0.769, 0.645, 0.532, 0.433, 0.35, 0.281, 0.224, 0.178, 0.142, 0.112, 0.089, 0.07, 0.055, 0.044,
     0.034, 0.027, 0.021, 0.017, 0.013, 0.01, 0.008, 0.006, 0.005, 0.004, 0.003, 0.002, 0.002, 0.002, 0.001],
    [0.916, 0.797, 0.671, 0.553, 0.447, 0.357, 0.282, 0.221, 0.172, 0.134, 0.103, 0.079, 0.061, 0.046, 0.035,
     0.027, 0.02, 0.015, 0.012, 0.009, 0.007, 0.005, 0.004, 0.003, 0.002, 0.002, 0.001, 0.001, 0.001, 0.001],
    [0.93, 0.816, 0.69, 0.567, 0.457, 0.362, 0.283, 0.219, 0.168, 0.128, 0.096, 0.072, 0.054, 0.04, 0.029,
     0.021, 0.016, 0.011, 0.008, 0.006, 0.004, 0.003, 0.002, 0.002, 0.001, 0.001, 0.001, 0.0, 0.0, 0.0],
])


@dataclass(frozen=True)
class PlannerConfig:
    """Cost weights and safety margins of :class:`ForecastPlanner` (defaults used in the docs' numbers)."""

    margin_long: float = 0.5  # m added at the front and back of the ego box for the collision test
    margin_lat: float = 0.3  # m added on each side
    headway_s: float = 1.0  # the proximity box reaches this many seconds of travel ahead ...
    headway_min_m: float = 2.0  # ... plus this
    proximity_lat: float = 0.5  # m added on each side of the proximity box
    w_collision: float = 20.0
    w_proximity: float = 3.0
    w_progress: float = 1.0
    w_comfort: float = 0.1
    w_lane_change: float = 0.15
    w_speed_limit: float = 2.0
    rear_weight: float = 0.3  # contacts from behind, while keeping the lane, count this much
    late_weight: float = 0.4  # a contact 3 s out counts this much relative to one now
    continuous_speed_offsets: tuple[float, ...] = (-8.0, -4.0, -2.0, 0.0, 2.0, 4.0)  # m/s
    max_speed: float | None = None  # progress normaliser; default: top set point, or the speed limit


@dataclass(frozen=True)
class Plan:
    """What the planner considered at one step (ego frame of that step)."""

    candidates: np.ndarray  # (C, T, 2) rolled-out ego centres
    costs: np.ndarray  # (C,)
    terms: dict[str, np.ndarray]  # each (C,) cost term before weighting
    labels: list[str]  # a name per candidate, e.g. "LANE_LEFT>IDLE"
    chosen: int
    action: object

    @property
    def trajectory(self) -> np.ndarray:
        return self.candidates[self.chosen]


def _speed_to_index(v: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """MDPVehicle.speed_to_index: the set point nearest the speed, on a uniform grid."""
    if len(grid) == 1:
        return np.zeros_like(v, dtype=np.int64)
    x = (v - grid[0]) / (grid[-1] - grid[0])
    return np.clip(np.round(x * (len(grid) - 1)), 0, len(grid) - 1).astype(np.int64)


def lateral_residual(speed: float, steps: int = FUTURE_STEPS) -> np.ndarray:
    """(steps,) fraction of a lane-change offset left after 1..steps steps at ``speed``."""
    v = float(np.clip(speed, LATERAL_RESIDUAL_SPEEDS[0], LATERAL_RESIDUAL_SPEEDS[-1]))
    table = np.array([np.interp(v, LATERAL_RESIDUAL_SPEEDS, LATERAL_RESIDUAL[:, k]) for k in range(LATERAL_RESIDUAL.shape[1])])
    if steps > len(table):
        table = np.r_[table, np.full(steps - len(table), table[-1])]
    return table[:steps]


@dataclass(frozen=True)
class _Path:
    points: np.ndarray  # (P, 2)
    arc: np.ndarray  # (P,)
    s0: float  # arc length of the ego's projection
    d0: float  # the ego's signed offset to the right of the path


def _project_origin(points: np.ndarray) -> _Path:
    pts = np.asarray(points, np.float64)
    seg = np.diff(pts, axis=0)
    length = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    arc = np.r_[0.0, np.cumsum(length)]
    t = np.clip(((-pts[:-1]) * seg).sum(-1) / length**2, 0.0, 1.0)
    foot = pts[:-1] + t[:, None] * seg
    i = int(np.argmin(np.linalg.norm(foot, axis=1)))
    tangent = seg[i] / length[i]
    right = np.array([tangent[1], -tangent[0]])
    return _Path(pts, arc, float(arc[i] + t[i] * length[i]), float(-(foot[i] @ right)))


def _along(path: _Path, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points at arc lengths ``s`` offset ``d`` to the right, and the path yaw there."""
    pts, arc = path.points, path.arc
    x, y = np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])
    seg = np.clip(np.searchsorted(arc, s) - 1, 0, len(arc) - 2)
    tangent = pts[seg + 1] - pts[seg]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=-1, keepdims=True), 1e-9)
    beyond = s > arc[-1]  # past the end: straight on
    x = np.where(beyond, pts[-1, 0] + (s - arc[-1]) * tangent[..., 0], x)
    y = np.where(beyond, pts[-1, 1] + (s - arc[-1]) * tangent[..., 1], y)
    right = np.stack([tangent[..., 1], -tangent[..., 0]], -1)
    xy = np.stack([x, y], -1) + d[..., None] * right
    return xy, np.arctan2(tangent[..., 1], tangent[..., 0])


@register_planner("forecast")
class ForecastPlanner(Planner):
    """Scores meta-actions (or sampled trajectories) against forecast modes; see the module doc."""

    name = "forecast"

    def __init__(self, config: PlannerConfig | None = None, **overrides):
        base = config or PlannerConfig()
        self.config = PlannerConfig(**{**base.__dict__, **overrides})
        self.spec: ActionSpec | None = None
        self.last_plan: Plan | None = None
        self._target: float | None = None

    def setup(self, spec: ActionSpec) -> None:
        if spec.kind == "discrete" and spec.index("IDLE") is None:
            raise ValueError(f"planner {self.name!r} needs an IDLE meta-action; the env offers {spec.actions}")
        self.spec = spec

    def reset(self) -> None:
        self._target = None
        self.last_plan = None

    # ------------------------------------------------------------------ act
    def act(self, observation: dict, forecast: Forecast | None):
        if self.spec is None:
            raise RuntimeError("call setup(ActionSpec.from_env(env)) before act()")
        agents = observation["agents"]
        v0 = float(np.linalg.norm(np.asarray(agents["velocity"])[0, -1]))
        size = np.asarray(agents["size"], np.float64)[0]
        ego_len, ego_wid = (size if size.min() > 0 else np.array([EGO_LENGTH, EGO_WIDTH]))
        route = observation.get("route") or straight_route()
        paths = [(_project_origin(p) if ok else None) for p, ok in zip(route["paths"], route["valid"])]
        if paths[1] is None:
            paths[1] = _project_origin(straight_route()["paths"][1])
        limit = float(route.get("speed_limit", np.nan))
        T = FUTURE_STEPS
        if self.spec.kind == "discrete":
            labels, lanes, v_before, v_after, lane_change = self._discrete_candidates(v0, paths, T)
        else:
            labels, lanes, v_before, v_after, lane_change = self._continuous_candidates(v0, paths, T, limit)
        xy, yaw = self._rollout(paths, lanes, v_before, v0, T)
        terms = self._terms(xy, yaw, v_before, v_after, lanes, lane_change, ego_len, ego_wid, forecast, agents, limit, v0)
        c = self.config
        costs = (c.w_collision * terms["risk"] + c.w_proximity * terms["proximity"] - c.w_progress * terms["progress"]
                 + c.w_comfort * terms["comfort"] + c.w_lane_change * terms["lane_change"]
                 + c.w_speed_limit * terms["overspeed"])
        best = int(np.argmin(costs))
        action = self._action(best, labels, lanes, paths, v0, v_after)
        self.last_plan = Plan(xy, costs, terms, labels, best, action)
        return action

    # ------------------------------------------------------------------ candidates
    def _grid(self) -> np.ndarray:
        return np.asarray(self.spec.target_speeds, np.float64)

    def _discrete_candidates(self, v0: float, paths, T: int):
        spec, grid = self.spec, self._grid()
        if self._target is None:
            self._target = float(grid[_speed_to_index(np.array(v0), grid)])
        available = list(spec.actions.values())
        rest = [a for a in LONGITUDINAL if a in available]
        firsts = ["IDLE"] + [a for a in available if a != "IDLE"]  # IDLE first: ties keep the lane and speed
        labels, lanes, change = [], [], []
        for first in firsts:
            lane = {"LANE_LEFT": 0, "LANE_RIGHT": 2}.get(first, 1)
            if paths[lane] is None:
                continue
            for then in rest:
                labels.append(f"{first}>{then}")
                lanes.append(lane)
                change.append(lane != 1)
        n = len(labels)
        firsts_arr = np.array([l.split(">")[0] for l in labels])
        rest_arr = np.array([l.split(">")[1] for l in labels])
        target = np.full(n, self._target)
        v = np.full(n, v0)
        v_before, v_after = np.zeros((n, T)), np.zeros((n, T))
        for k in range(T):
            act = firsts_arr if k == 0 else rest_arr
            idx = _speed_to_index(v, grid)
            target = np.where(act == "FASTER", grid[np.clip(idx + 1, 0, len(grid) - 1)], target)
            target = np.where(act == "SLOWER", grid[np.clip(idx - 1, 0, len(grid) - 1)], target)
            v_before[:, k] = v
            v = v + (target - v) * STEP_SECONDS / TAU_ACC
            v_after[:, k] = v
        return labels, np.array(lanes), v_before, v_after, np.array(change)

    def _continuous_candidates(self, v0: float, paths, T: int, limit: float):
        spec = self.spec
        lo, hi = spec.speed_range
        top = self.config.max_speed or (limit if np.isfinite(limit) else hi)
        offsets = self.config.continuous_speed_offsets if spec.longitudinal else (0.0,)
        targets = sorted({float(np.clip(v0 + o, max(lo, 0.0), max(top, v0))) for o in offsets})
        lane_ids = [1, 0, 2] if spec.lateral else [1]
        labels, lanes, tgt = [], [], []
        for lane in lane_ids:
            if paths[lane] is None:
                continue
            for vt in targets:
                labels.append(f"{['left', 'keep', 'right'][lane]}@{vt:.1f}")
                lanes.append(lane)
                tgt.append(vt)
        tgt = np.array(tgt)
        v = np.full(len(tgt), v0)
        v_before, v_after = np.zeros((len(tgt), T)), np.zeros((len(tgt), T))
        amin, amax = spec.acceleration_range
        for k in range(T):
            v_before[:, k] = v
            if spec.longitudinal:
                v = v + np.clip((tgt - v) / TAU_ACC, amin, amax) * STEP_SECONDS
            v_after[:, k] = v
        lanes = np.array(lanes)
        return labels, lanes, v_before, v_after, lanes != 1

    # ------------------------------------------------------------------ rollout
    def _rollout(self, paths, lanes: np.ndarray, v_before: np.ndarray, v0: float, T: int):
        n = len(lanes)
        xy, yaw = np.zeros((n, T, 2)), np.zeros((n, T))
        residual = lateral_residual(v0, T)
        ds = np.cumsum(v_before * STEP_SECONDS, axis=1)
        for lane in np.unique(lanes):
            rows = np.flatnonzero(lanes == lane)
            path = paths[lane]
            d = path.d0 * np.broadcast_to(residual, (len(rows), T))
            pts, path_yaw = _along(path, path.s0 + ds[rows], d)
            xy[rows], yaw[rows] = pts, path_yaw
        prev = np.concatenate([np.zeros((n, 1, 2)), xy[:, :-1]], axis=1)
        step = xy - prev
        moving = np.linalg.norm(step, axis=-1) > 0.05
        yaw = np.where(moving, np.arctan2(step[..., 1], step[..., 0]), yaw)
        return xy, yaw

    # ------------------------------------------------------------------ costs
    def _terms(self, xy, yaw, v_before, v_after, lanes, lane_change, ego_len, ego_wid, forecast, agents, limit, v0):
        c, n, T = self.config, len(xy), xy.shape[1]
        terms = {"risk": np.zeros(n), "proximity": np.zeros(n)}
        boxes = self._agent_boxes(forecast, agents, T)
        if boxes is not None:
            a_xy, a_yaw, a_len, a_wid, prob = boxes  # (N,K,T,2), (N,K,T), (N,), (N,), (N,K)
            e_xy, e_yaw = xy[:, None, None], yaw[:, None, None]  # (C,1,1,T,...)
            L, W = a_len[None, :, None, None], a_wid[None, :, None, None]
            hit = boxes_overlap(e_xy, e_yaw, ego_len + 2 * c.margin_long, ego_wid + 2 * c.margin_lat,
                                a_xy[None], a_yaw[None], L, W)
            reach = c.headway_min_m + c.headway_s * v_after  # (C, T)
            f, _ = box_axes(yaw)
            shifted = xy + f * (reach / 2)[..., None]
            near = boxes_overlap(shifted[:, None, None], e_yaw, (ego_len + reach)[:, None, None],
                                 ego_wid + 2 * c.proximity_lat, a_xy[None], a_yaw[None], L, W)
            weight_t = 1.0 - (1.0 - c.late_weight) * np.arange(T) / max(T - 1, 1)
            for key, mask in (("risk", hit), ("proximity", near)):
                first = np.argmax(mask, axis=-1)  # (C,N,K)
                any_ = mask.any(axis=-1)
                w = np.where(any_, weight_t[first], 0.0)
                if key == "risk":
                    ego_at = np.take_along_axis(xy[:, None, None], first[..., None, None], axis=3)[..., 0, :]
                    ego_f = np.take_along_axis(f[:, None, None], first[..., None, None], axis=3)[..., 0, :]
                    agent_at = np.take_along_axis(np.broadcast_to(a_xy[None], (n, *a_xy.shape)), first[..., None, None], axis=3)[..., 0, :]
                    behind = ((agent_at - ego_at) * ego_f).sum(-1) < -ego_len / 2
                    w = np.where(behind & ~lane_change[:, None, None], w * c.rear_weight, w)
                terms[key] = (prob[None] * w).sum(axis=(1, 2))
        top = c.max_speed or max(float(np.max(self.spec.target_speeds)) if self.spec.kind == "discrete" else 0.0,
                                 limit if np.isfinite(limit) else 0.0, v0, 1.0)
        terms["progress"] = (v_before * STEP_SECONDS).sum(axis=1) / (top * T * STEP_SECONDS)
        accel = (v_after - v_before) / STEP_SECONDS
        terms["comfort"] = (accel**2).mean(axis=1) / 25.0
        terms["lane_change"] = lane_change.astype(np.float64)
        over = np.maximum(v_after - limit, 0.0) if np.isfinite(limit) else np.zeros_like(v_after)
        terms["overspeed"] = over.mean(axis=1) / max(limit if np.isfinite(limit) else 1.0, 1.0)
        return terms

    @staticmethod
    def _agent_boxes(forecast: Forecast | None, agents: dict, T: int):
        if forecast is None or len(forecast.track_ids) == 0:
            return None
        ids = np.asarray(forecast.track_ids, np.int64)
        traj = np.asarray(forecast.trajectories, np.float64)
        prob = np.asarray(forecast.probabilities, np.float64)
        keep = (ids != 0) & np.isfinite(traj).all(axis=(1, 2, 3)) & np.isfinite(prob).all(axis=1)
        if not keep.any():
            return None
        ids, traj, prob = ids[keep], traj[keep], prob[keep]
        if traj.shape[2] < T:  # pad short horizons by holding the last point
            traj = np.concatenate([traj, np.repeat(traj[:, :, -1:], T - traj.shape[2], axis=2)], axis=2)
        traj = traj[:, :, :T]
        hist_ids = np.asarray(agents["track_ids"], np.int64)
        rows = np.array([np.flatnonzero(hist_ids == i)[0] if (hist_ids == i).any() else -1 for i in ids])
        found = rows >= 0
        sizes = np.tile([EGO_LENGTH, EGO_WIDTH], (len(ids), 1)).astype(np.float64)
        heading = np.full(len(ids), np.pi / 2)
        start = traj[:, 0, 0].copy()
        if found.any():
            r = rows[found]
            sz = np.asarray(agents["size"], np.float64)[r]
            sizes[found] = np.where(sz > 0, sz, sizes[found])
            heading[found] = np.asarray(agents["heading"], np.float64)[r, -1]
            present = np.asarray(agents["valid"], bool)[r, -1]
            start[found] = np.where(present[:, None], np.asarray(agents["xy"], np.float64)[r, -1], start[found])
        prev = np.concatenate([np.broadcast_to(start[:, None, None], (len(ids), traj.shape[1], 1, 2)), traj[:, :, :-1]], axis=2)
        step = traj - prev
        yaw = np.arctan2(step[..., 1], step[..., 0])
        moving = np.linalg.norm(step, axis=-1) > 0.05
        # Where an agent (nearly) stands still its box keeps the last known heading.
        yaw = np.where(moving, yaw, heading[:, None, None])
        prob = prob / np.maximum(prob.sum(axis=1, keepdims=True), 1e-12)
        return traj, yaw, sizes[:, 0], sizes[:, 1], prob

    # ------------------------------------------------------------------ action
    def _action(self, best: int, labels, lanes, paths, v0: float, v_after: np.ndarray):
        spec = self.spec
        if spec.kind == "discrete":
            first = labels[best].split(">")[0]
            grid = self._grid()
            idx = int(_speed_to_index(np.array(v0), grid))
            if first == "FASTER":
                self._target = float(grid[min(idx + 1, len(grid) - 1)])
            elif first == "SLOWER":
                self._target = float(grid[max(idx - 1, 0)])
            return spec.index(first)
        out = []
        if spec.longitudinal:
            accel = (v_after[best, 0] - v0) / STEP_SECONDS
            lo, hi = spec.acceleration_range
            out.append(np.clip(2 * (accel - lo) / (hi - lo) - 1, -1, 1))
        if spec.lateral:
            delta = steering_to_path(paths[lanes[best]], v0)
            lo, hi = spec.steering_range
            out.append(np.clip(2 * (delta - lo) / (hi - lo) - 1, -1, 1))
        return np.array(out, np.float32)


def steering_to_path(path: _Path, speed: float, length: float = EGO_LENGTH) -> float:
    """highway-env's ControlledVehicle.steering_control, in the ego frame, towards ``path``.

    Steering is in highway-env's convention (positive turns towards the ego's right).
    """
    v = speed if abs(speed) > 1e-2 else 1e-2
    _, yaw_ahead = _along(path, np.array([path.s0 + speed * TAU_PURSUIT]), np.zeros(1))
    future = float(np.pi / 2 - yaw_ahead[0])  # the path's heading relative to the ego's, clockwise-positive
    heading_command = np.arcsin(np.clip(-path.d0 / TAU_LATERAL / v, -1, 1))
    rate = float(wrap_angle(future + np.clip(heading_command, -np.pi / 4, np.pi / 4))) / TAU_HEADING
    slip = np.arcsin(np.clip(length / 2 / v * rate, -1, 1))
    return float(np.clip(np.arctan(2 * np.tan(slip)), -MAX_STEERING, MAX_STEERING))
