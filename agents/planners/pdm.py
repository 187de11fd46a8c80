"""A PDM-Closed-style planner (Dauner et al., "Parting with Misconceptions about
Learning-based Vehicle Motion Planning", CoRL 2023), on bevenv's forecasts.

Every step, as PDM-Closed does:

1. **Proposals**: the route's centerline (``obs["route"]``, the ego's lane) shifted by each
   of ``lateral_offsets`` (-1, 0, +1 m), times an IDM speed profile towards each of
   ``speed_factors`` (0.2 ... 1.0) of the speed limit, behind the vehicles the most likely
   forecast mode puts on that path (15 proposals of 4 s).
2. **Simulation**: each proposal is tracked by the same LQR tracker and bicycle model the env
   executes trajectories with (:meth:`bevenv.control.LQRTracker.simulate_batch`) over the
   forecast horizon (3 s; PDM-Closed simulates its 4 s), from the ego's current state (its
   steering and acceleration estimated from its last two observed steps).
3. **Scoring** against the forecast, with bevenv's nuPlan metric functions themselves over
   the simulated 3 s: the multipliers ``no_at_fault_collisions`` (nuPlan's collision
   classification) and drivable area (every box corner within the lane half width plus
   0.3 m of one of the route's three lanes), and the weighted mean of ``progress`` (arc length
   along the centerline over the best proposal's, weight 5), ``ttc_within_bound`` (nuPlan's
   constant-velocity TTC, weight 5) and ``comfortable`` (nuPlan's comfort on the simulated
   states, weight 2), PDM-Closed's weights. Multimodal forecasts are scored per joint mode
   (every agent's m-th most likely mode; the ``max_modes`` most likely, weighted by their
   mean probability) and the expected score is kept.
4. The best proposal is executed (ties: the one whose expected first at-fault collision
   comes latest, then the faster one).

Without a forecast (the ``none`` control) the planner knows of no other vehicle. Where it
departs from PDM-Closed: bevenv's forecasts stop at the 30 m BEV range, so the IDM also
follows a phantom vehicle at that range moving at half the speed limit (whatever lies
beyond could be that slow; PDM-Closed sees every track nuPlan has); bevenv's route gives the ego's lane only, so the centerline is
that lane's (no lane changes); drivable area is read from the route's lanes, not a map
polygon; joint modes stand in for PDM's single constant-velocity forecast; the proposals
are simulated for 3 s, not 4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...control import BicycleState, LQRTracker, steering_of_curvature, trajectory_to_ego, trajectory_to_world
from ...eval.metrics.closed_loop import (
    Collision,
    box_corners,
    collision_type,
    MAX_VIOLATION_M,
    drivable_area_compliance,
    is_at_fault,
    is_comfortable,
    no_at_fault_collisions_score,
    overlaps,
    time_to_collision,
)
from ...planner import Planner, register_planner
from ...types import FUTURE_STEPS, STEP_SECONDS, Forecast
from .forecast_planner import Plan
from .trajectory import (
    HORIZON_STEPS,
    LANE_HALF_WIDTH,
    AgentFutures,
    IDMParams,
    Path,
    current_agents,
    idm_trajectories,
    route_path,
    speed_limit,
)

DEFAULT_AGENT_SIZE = (5.0, 2.0)


@dataclass(frozen=True)
class PDMConfig:
    lateral_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)  # m, left positive
    speed_factors: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the speed limit
    max_modes: int = 3
    # bevenv's forecasts cover the BEV range (30 m ahead); past it the planner assumes a
    # vehicle at this share of the speed limit, as it cannot rule one out.
    sensing_range_m: float = 30.0
    phantom_speed_factor: float = 0.5
    idm: IDMParams = field(default_factory=IDMParams)
    weights: tuple[tuple[str, float], ...] = (("progress", 5.0), ("ttc_within_bound", 5.0), ("comfortable", 2.0))


@dataclass(frozen=True)
class Proposal:
    lateral_offset: float
    speed_factor: float
    trajectory: np.ndarray  # (40, 4) ego frame: what the planner would return
    simulated: np.ndarray  # (41, 4) ego frame: what the tracker makes of it, from now
    scores: dict[str, float]
    score: float


# ---------------------------------------------------------------------- forecasts
def forecast_modes(observation: dict, forecast: Forecast, max_modes: int, steps: int = HORIZON_STEPS) -> tuple[list[AgentFutures], np.ndarray]:
    """Joint modes (every agent's m-th most likely future, from now over ``steps``) and their weights."""
    ids, xy, _, _, size = current_agents(observation)
    size_of = {int(i): s for i, s in zip(ids, size)}
    now_of = {int(i): p for i, p in zip(ids, xy)}
    keep = [n for n, t in enumerate(forecast.track_ids) if int(t) in now_of and np.isfinite(forecast.trajectories[n]).all()]
    if not keep:
        return [], np.zeros(0)
    traj = np.asarray(forecast.trajectories, np.float64)[keep]  # (N, K, F, 2)
    prob = np.asarray(forecast.probabilities, np.float64)[keep]
    order = np.argsort(-prob, axis=1, kind="stable")
    traj = np.take_along_axis(traj, order[:, :, None, None], 1)
    prob = np.take_along_axis(prob, order, 1)
    track = np.asarray(forecast.track_ids)[keep]
    now = np.array([now_of[int(t)] for t in track])
    sizes = np.array([size_of.get(int(t), DEFAULT_AGENT_SIZE) for t in track], np.float64)
    f = traj.shape[2]
    # Past the forecast's end each mode goes on at its last velocity.
    last_v = traj[:, :, -1] - (traj[:, :, -2] if f > 1 else now[:, None])
    extra = np.arange(1, max(steps - f, 0) + 1)
    tail = traj[:, :, -1:, :] + extra[None, None, :, None] * last_v[:, :, None, :]
    full = np.concatenate([np.repeat(now[:, None, None], traj.shape[1], 1), traj, tail], axis=2)[:, :, :steps + 1]
    m = min(max_modes, traj.shape[1])
    weights = prob[:, :m].mean(axis=0)
    weights = weights / weights.sum() if weights.sum() > 0 else np.full(m, 1.0 / m)
    return [AgentFutures(full[:, k], sizes, track) for k in range(m)], weights


# ---------------------------------------------------------------------- the ego now
def ego_state(observation: dict) -> BicycleState:
    """The ego's world state, its steering and acceleration estimated from the last two steps."""
    pose = np.asarray(observation["ego_pose"], np.float64)
    agents = observation["agents"]
    vel = np.asarray(agents["velocity"], np.float64)[0]
    heading = np.asarray(agents["heading"], np.float64)[0]
    valid = np.asarray(agents["valid"])[0]
    speed = float(np.linalg.norm(vel[-1]))
    accel = steering = 0.0
    if valid[-2:].all():
        accel = (speed - float(np.linalg.norm(vel[-2]))) / STEP_SECONDS
        # Ego-frame yaw turns the other way from highway-env's heading.
        yaw_rate = -math.remainder(float(heading[-1] - heading[-2]), 2 * math.pi) / STEP_SECONDS
        if speed > 0.5:
            length = float(np.asarray(agents["size"], np.float64)[0, 0])
            steering = steering_of_curvature(yaw_rate / speed, length)
    return BicycleState(float(pose[0]), float(pose[1]), float(pose[2]), speed, steering, accel)


# ---------------------------------------------------------------------- scoring
def lane_distances(observation: dict, xy: np.ndarray) -> np.ndarray:
    """(3, ...) distance (m) of points from each route lane [left, ego's, right] (inf where
    the lane is missing), over the lanes' stretch near the points."""
    route = observation.get("route")
    lo, hi = xy.reshape(-1, 2).min(axis=0) - 5.0, xy.reshape(-1, 2).max(axis=0) + 5.0
    out = np.full((3, *xy.shape[:-1]), np.inf)
    for i in range(3):
        lane = route_path(observation) if route is None and i == 1 else (
            Path.from_points(route["paths"][i]) if route is not None and route["valid"][i] else None)
        if lane is None:
            continue
        near = np.flatnonzero(((lane.xy >= lo) & (lane.xy <= hi)).all(axis=1))
        if len(near) == 0:
            continue
        a, b = max(near[0] - 1, 0), min(near[-1] + 2, len(lane.xy))
        if b - a >= 2:
            out[i] = Path.from_points(lane.xy[a:b]).project(xy)[1]
    return out


def _at_fault_collisions(ego: np.ndarray, ego_size: np.ndarray, futures: AgentFutures, hit: np.ndarray,
                         multi_lane: np.ndarray, off_road: np.ndarray) -> list[Collision]:
    """nuPlan-classified first contacts of one simulated ego (T, 4) with one joint mode."""
    out = []
    for n in np.flatnonzero(hit.any(axis=0)):
        k = int(np.argmax(hit[:, n]))
        kind = collision_type(ego[k, :2], ego[k, 2], ego[k, 3], ego_size, futures.xy[n, k], futures.heading[n, k],
                              futures.speed[n, k], futures.size[n])
        out.append(Collision(k, int(n), kind, is_at_fault(kind, bool(multi_lane[k]), bool(off_road[k]))))
    return out


def collision_and_ttc_scores(sims: np.ndarray, ego_size: np.ndarray, modes: list[AgentFutures], multi_lane: np.ndarray,
                             off_road: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, M) ``no_at_fault_collisions``, ``ttc_within_bound`` and the step of the first
    at-fault collision (T without one) of P simulated egos (P, T, 4) against M joint modes;
    every (proposal, mode, step) is one row of nuPlan's TTC."""
    p, t = sims.shape[:2]
    m = len(modes)
    n = len(modes[0].xy)
    oxy = np.stack([f.xy[:, :t] for f in modes]).transpose(0, 2, 1, 3)  # (M, T, N, 2)
    oh = np.stack([f.heading[:, :t] for f in modes]).transpose(0, 2, 1)
    ov = np.stack([f.speed[:, :t] for f in modes]).transpose(0, 2, 1)
    size = modes[0].size
    ego = np.broadcast_to(sims[:, None], (p, m, t, 4)).reshape(p * m * t, 4)
    o_xy = np.broadcast_to(oxy[None], (p, m, t, n, 2)).reshape(p * m * t, n, 2)
    o_h = np.broadcast_to(oh[None], (p, m, t, n)).reshape(p * m * t, n)
    o_v = np.broadcast_to(ov[None], (p, m, t, n)).reshape(p * m * t, n)
    present = np.ones(o_h.shape, bool)
    hit = overlaps(ego[:, :2], ego[:, 2], ego_size, o_xy, o_h, size, present).reshape(p, m, t, n)
    collision = np.ones((p, m))
    excluded = np.zeros((p, m, t, n), bool)
    at_fault = np.zeros((p, m, t), bool)
    for i, j in zip(*np.nonzero(hit.any(axis=(2, 3)))):
        found = _at_fault_collisions(sims[i], ego_size, modes[j], hit[i, j], multi_lane[i], off_road[i])
        collision[i, j] = no_at_fault_collisions_score(found)
        for c in found:
            excluded[i, j, c.step:, c.track] = True
            at_fault[i, j, c.step] |= c.at_fault
    scope = np.broadcast_to((multi_lane | off_road)[:, None], (p, m, t)).reshape(-1)
    ttc = time_to_collision(ego[:, :2], ego[:, 2], ego[:, 3], ego_size, o_xy, o_h, o_v, size, present, scope,
                            excluded.reshape(p * m * t, n), at_fault.reshape(-1)).reshape(p, m, t)
    ttc_ok = (ttc.min(axis=2) >= 0.95).astype(np.float64)  # ttc_within_bound per (proposal, mode)
    first = np.where(at_fault.any(axis=2), np.argmax(at_fault, axis=2), t).astype(np.float64)
    return collision, ttc_ok, first


def score_proposals(observation: dict, simulated: np.ndarray, centerline: Path, modes: list[AgentFutures],
                    weights: np.ndarray, config: PDMConfig) -> list[tuple[dict[str, float], float]]:
    """Each simulated proposal's (P, T, 4) metric scores and its PDM score (expected over the joint modes)."""
    ego_size = np.asarray(observation["agents"]["size"], np.float64)[0]
    s = centerline.project(simulated[..., :2])[0]
    progress = np.maximum(s[:, -1] - s[:, 0], 0.0)
    corners = box_corners(simulated[..., :2], simulated[..., 2], ego_size[0], ego_size[1])  # (P, T, 4, 2)
    distances = lane_distances(observation, corners)
    off = np.maximum(distances.min(axis=0) - LANE_HALF_WIDTH, 0.0)
    multi_lane = (distances[1] > LANE_HALF_WIDTH).any(axis=-1)  # the box straddles its lane's edge
    off_road = (off > MAX_VIOLATION_M).any(axis=-1)
    comfortable = is_comfortable(simulated[..., 2], simulated[..., 3])
    horizon = FUTURE_STEPS + 1
    if modes and len(modes[0].xy):
        collision, ttc, first = collision_and_ttc_scores(simulated[:, :horizon], ego_size, modes, multi_lane[:, :horizon],
                                                         off_road[:, :horizon])
        collision, ttc, first = collision @ weights, ttc @ weights, first @ weights
    else:
        collision, ttc, first = np.ones(len(simulated)), np.ones(len(simulated)), np.full(len(simulated), float(horizon))
    out = []
    for i in range(len(simulated)):
        scores = {"no_at_fault_collisions": float(collision[i]), "drivable_area_compliance": drivable_area_compliance(off[i]),
                  "progress": float(progress[i] / max(progress.max(), 1e-6)), "ttc_within_bound": float(ttc[i]),
                  "comfortable": float(comfortable[i]), "collision_free_s": float(first[i]) * STEP_SECONDS}
        weighted = sum(w * scores[k] for k, w in config.weights) / sum(w for _, w in config.weights)
        out.append((scores, scores["no_at_fault_collisions"] * scores["drivable_area_compliance"] * weighted))
    return out


def rank(p: Proposal) -> tuple:
    """Best score; among equals (every proposal colliding, say) the one that collides latest,
    then the faster and the more central."""
    return round(p.score, 9), round(p.scores["collision_free_s"], 6), p.speed_factor, -abs(p.lateral_offset)


@register_planner("pdm")
class PDMPlanner(Planner):
    name = "pdm"
    action_mode = "trajectory"
    uses_forecasts = True

    def __init__(self, config: PDMConfig = PDMConfig()):
        self.config = config
        self.proposals: list[Proposal] = []  # this step's, scored
        self.last_plan: Plan | None = None  # the same for videos: simulated centres, scores, the chosen one

    def reset(self) -> None:
        self.proposals, self.last_plan = [], None

    def act(self, observation: dict, forecast: Forecast | None) -> np.ndarray:
        """The best proposal's ego-frame trajectory (40 rows of x, y, heading, speed)."""
        c = self.config
        modes, weights = forecast_modes(observation, forecast, c.max_modes) if forecast is not None else ([], np.zeros(0))
        leaders = modes[0] if modes else AgentFutures(np.zeros((0, HORIZON_STEPS + 1, 2)), np.zeros((0, 2)), np.zeros(0, np.int64))
        centerline = route_path(observation)
        limit = speed_limit(observation)
        pose = np.asarray(observation["ego_pose"], np.float64)
        state = ego_state(observation)
        tracker = LQRTracker(float(np.asarray(observation["agents"]["size"], np.float64)[0, 0]))
        candidates = []
        for offset in c.lateral_offsets:
            path = centerline.offset(offset)
            phantom = (c.sensing_range_m, c.phantom_speed_factor * limit) if forecast is not None else None
            trajs = idm_trajectories(observation, path, leaders, [limit * f for f in c.speed_factors], c.idm, phantom)
            for factor, traj in zip(c.speed_factors, trajs):
                candidates.append((offset, factor, traj))
        world = np.stack([trajectory_to_world(traj, pose) for _, _, traj in candidates])
        simulated = np.stack([trajectory_to_ego(w, pose) for w in tracker.simulate_batch(state, world, FUTURE_STEPS)])
        scored = score_proposals(observation, simulated, centerline, modes, weights, c)
        self.proposals = [Proposal(o, f, traj, sim, scores, total)
                          for (o, f, traj), sim, (scores, total) in zip(candidates, simulated, scored)]
        best = max(self.proposals, key=rank)
        self.last_plan = Plan(
            candidates=np.stack([p.simulated[1:, :2] for p in self.proposals]),
            costs=-np.array([p.score for p in self.proposals]),
            terms={k: np.array([p.scores[k] for p in self.proposals]) for k in best.scores},
            labels=[f"offset {p.lateral_offset:+.0f} m, {p.speed_factor:.0%} of the limit" for p in self.proposals],
            chosen=self.proposals.index(best), action=best.trajectory)
        return best.trajectory
