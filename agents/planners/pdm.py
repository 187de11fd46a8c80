"""A PDM-Closed-style planner (Dauner et al., "Parting with Misconceptions about
Learning-based Vehicle Motion Planning", CoRL 2023), on bevenv's forecasts.

Every step, as PDM-Closed does:

1. **Forecasts**: every mode of every forecast agent with its probability, and every agent
   the observation tracks but the forecast does not cover (outside the 60 m x 30 m
   perception range, within the observation's 50 m) continued at constant velocity, PDM-Closed's
   own forecast (:func:`forecast_modes`). Without a forecasting module (the ``none``
   control) the planner sees no vehicle.
2. **Proposals**: the route's centerline (``obs["route"]``, the ego's lane) shifted by each
   of ``lateral_offsets`` (-1, 0, +1 m), times an IDM speed profile towards each of
   ``speed_factors`` (0.2 ... 1.0) of the speed limit, behind the vehicles (and work-zone
   closures) each agent's most likely future puts on that path, waiting before a junction as the
   reference does, over 10 s of those futures; plus one proposal that brakes at 3 m/s^2 to
   a standstill on the centerline, the fallback where every other one collides (16 of 4 s).
3. **Simulation**: each proposal is tracked by the same LQR tracker and bicycle model the env
   executes trajectories with (:meth:`bevenv.control.LQRTracker.simulate_batch`) over the
   forecast horizon (3 s; PDM-Closed simulates its 4 s), from the ego's current state (its
   steering and acceleration estimated from its last two observed steps).
4. **Scoring** with bevenv's nuPlan metric functions themselves over the simulated 3 s, each
   (agent, mode) future on its own: nuPlan's collision classification and TTC give, per
   proposal and future, whether it collides at fault and whether its TTC falls below 0.95 s.
   The multipliers are the probability of no at-fault collision (agents independent: the
   product over agents of one minus the summed probability of their colliding modes) and
   drivable area (every box corner on the map's road surface, read from the outline that
   ``obs["map"]``'s boundaries draw within the perception range, with no tolerance, as
   PDM-Closed's scorer; beyond that range, within the lane half width plus nuPlan's 0.3 m
   of one of the route's three lanes: :func:`corners_off_road`); the weighted mean is of
   ``progress`` (arc length along the centerline over the best proposal's, weight 5),
   the probability that the TTC stays within bound (the same product, weight 5) and
   ``comfortable`` (nuPlan's comfort on the simulated states, weight 2), PDM-Closed's weights.
5. The best proposal is executed (ties: the one whose expected first at-fault collision
   comes latest, then the one less off the road, then the faster one).

Where it departs from PDM-Closed: the IDM also follows a phantom vehicle at the observation's
50 m range moving at half the speed limit (whatever lies beyond could be that slow;
PDM-Closed sees every track nuPlan has); bevenv's route gives the ego's lane only, so the
centerline is that lane's (no lane changes); the drivable area is the vector map's outline
of the road (20 vertices an element) within the perception range, the route's lanes at 4 m
beyond it, not the map's polygons; forecast modes with probabilities stand in for PDM's single
constant-velocity forecast; the proposals are simulated for 3 s, not 4 (the forecasts' horizon);
the stopping proposal is bevenv's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...control import TRAJECTORY_DT, BicycleState, LQRTracker, steering_of_curvature, trajectory_to_ego, trajectory_to_world
from ...eval.metrics.closed_loop import (
    Collision,
    box_corners,
    collision_type,
    MAX_VIOLATION_M,
    drivable_area_compliance,
    is_at_fault,
    is_comfortable,
    overlaps,
    time_to_collision,
)
from ...eval.metrics.closed_loop.ttc import LEAST_MIN_TTC_S
from ...planner import Planner, register_planner
from ...types import FUTURE_STEPS, STEP_SECONDS, Forecast
from .drivable import RoadOutline
from .forecast_planner import Plan
from .trajectory import (
    HORIZON_STEPS,
    LANE_HALF_WIDTH,
    JUNCTION_HORIZON_STEPS,
    AgentFutures,
    IDMParams,
    Path,
    current_agents,
    idm_trajectories,
    path_trajectory,
    route_path,
    speed_limit,
    with_standing,
)


@dataclass(frozen=True)
class PDMConfig:
    lateral_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)  # m, left positive
    speed_factors: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the speed limit
    stop_proposal: bool = True  # also a proposal that brakes to a standstill on the centerline
    # The observation tracks vehicles within BevEnv's agent_radius (50 m); past it the planner
    # assumes a vehicle at this share of the speed limit, as it cannot rule one out.
    sensing_range_m: float = 50.0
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
@dataclass(frozen=True)
class ModeFutures:
    """Every agent's every future as one column: its forecast modes with their probabilities,
    and, for an observed agent the forecast does not cover (outside the perception range),
    its constant-velocity continuation with probability 1 (PDM-Closed's own forecast)."""

    futures: AgentFutures  # (C, T + 1, 2) columns, from now
    agent: np.ndarray  # (C,) int: which agent (0 ... A - 1) each column belongs to
    probability: np.ndarray  # (C,) of the column's mode; each agent's sum to 1

    @property
    def num_agents(self) -> int:
        return int(self.agent.max()) + 1 if len(self.agent) else 0

    def most_likely(self) -> AgentFutures:
        """Each agent's most probable column (the first among equals)."""
        order = np.lexsort((np.arange(len(self.agent)), -self.probability, self.agent))
        first = order[np.r_[True, np.diff(self.agent[order]) != 0]] if len(order) else order
        f = self.futures
        return AgentFutures(f.xy[first], f.size[first], f.track_ids[first])

    def first(self, steps: int) -> "ModeFutures":
        return ModeFutures(self.futures.first(steps), self.agent, self.probability)


NO_MODES = ModeFutures(AgentFutures(np.zeros((0, HORIZON_STEPS + 1, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)),
                       np.zeros(0, np.int64), np.zeros(0))


def continue_at_last_velocity(xy: np.ndarray, now: np.ndarray, steps: int) -> np.ndarray:
    """(..., steps + 1, 2): ``now`` then the (..., F, 2) future, continued past its end at its
    last velocity (or cut) to ``steps`` steps."""
    f = xy.shape[-2]
    last_v = xy[..., -1, :] - (xy[..., -2, :] if f > 1 else now)
    extra = np.arange(1, max(steps - f, 0) + 1)
    tail = xy[..., -1:, :] + extra[:, None] * last_v[..., None, :]
    return np.concatenate([np.broadcast_to(now[..., None, :], (*xy.shape[:-2], 1, 2)), xy, tail], axis=-2)[..., :steps + 1, :]


def forecast_modes(observation: dict, forecast: Forecast | None, steps: int = HORIZON_STEPS) -> ModeFutures:
    """All modes of every observed agent over ``steps`` steps from now (:class:`ModeFutures`);
    none without a forecasting module (the ``none`` control sees no vehicle)."""
    if forecast is None:
        return NO_MODES
    ids, xy, vel, _, size = current_agents(observation)
    row_of = {int(t): n for n, t in enumerate(forecast.track_ids) if np.isfinite(forecast.trajectories[n]).all()}
    columns, agent, prob, track, sizes = [], [], [], [], []
    cv = np.arange(1, FUTURE_STEPS + 1)[:, None] * STEP_SECONDS
    for a, (t, now, v, s) in enumerate(zip(ids, xy, vel, size)):
        n = row_of.get(int(t))
        if n is None:  # observed, not forecast: continued at constant velocity
            modes, p = (now + cv * v)[None], np.ones(1)
        else:
            modes, p = np.asarray(forecast.trajectories[n], np.float64), np.asarray(forecast.probabilities[n], np.float64)
            p = p / p.sum() if p.sum() > 0 else np.full(len(p), 1.0 / len(p))
        columns.append(continue_at_last_velocity(modes, now, steps))
        agent += [a] * len(p)
        prob.append(p)
        track += [int(t)] * len(p)
        sizes += [s] * len(p)
    if not columns:
        return NO_MODES.first(steps)
    futures = AgentFutures(np.concatenate(columns), np.asarray(sizes, np.float64).reshape(-1, 2), np.asarray(track))
    return ModeFutures(futures, np.asarray(agent), np.concatenate(prob))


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


def corners_off_road(observation: dict, corners: np.ndarray, anchors: np.ndarray,
                     distances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each box corner's (..., 4) distance (m) off the road, and how far it lies beyond what
    PDM's own drivable check allows (0: allowed); ``anchors`` (...) are the boxes' feet on the
    route's centerline, ``distances`` the corners' :func:`lane_distances`.

    Where the observation's map covers a corner, the road is the map's surface
    (:class:`RoadOutline`: what the metric measures) and nothing beyond it is allowed, as
    PDM-Closed's scorer counts any corner outside the drivable polygons (nuPlan's metric
    tolerates 0.3 m; the planner keeps that as its margin). Beyond the map's range (or without
    a map) the road is the route's lanes at LANE_HALF_WIDTH, with nuPlan's 0.3 m allowed."""
    lanes = np.maximum(distances.min(axis=0) - LANE_HALF_WIDTH, 0.0)
    outline = RoadOutline.from_observation(observation)
    if outline is None:
        return lanes, np.maximum(lanes - MAX_VIOLATION_M, 0.0)
    mapped, known = outline.off_road(corners, np.broadcast_to(anchors[..., None, :], corners.shape))
    return np.where(known, mapped, lanes), np.where(known, mapped, np.maximum(lanes - MAX_VIOLATION_M, 0.0))


def first_contacts(ego: np.ndarray, ego_size: np.ndarray, futures: AgentFutures, hit: np.ndarray,
                   multi_lane: np.ndarray, off_road: np.ndarray) -> list[Collision]:
    """nuPlan-classified first contact of one simulated ego (T, 4) with each column it meets."""
    out = []
    heading, speed = futures.heading, futures.speed
    for n in np.flatnonzero(hit.any(axis=0)):
        k = int(np.argmax(hit[:, n]))
        kind = collision_type(ego[k, :2], ego[k, 2], ego[k, 3], ego_size, futures.xy[n, k], heading[n, k],
                              speed[n, k], futures.size[n])
        out.append(Collision(k, int(n), kind, is_at_fault(kind, bool(multi_lane[k]), bool(off_road[k]))))
    return out


def column_outcomes(sims: np.ndarray, ego_size: np.ndarray, futures: AgentFutures, multi_lane: np.ndarray,
                    off_road: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, C) whether each of P simulated egos (P, T, 4) collides at fault with each future
    column, whether its ``ttc_within_bound`` fails against that column alone, and the step of
    that at-fault collision (T without one); nuPlan's classification and TTC, one column at a time."""
    p, t = sims.shape[:2]
    c = len(futures.xy)
    oxy = futures.xy[:, :t].transpose(1, 0, 2)  # (T, C, 2)
    oh, ov = futures.heading[:, :t].T, futures.speed[:, :t].T  # (T, C)
    ego = sims.reshape(p * t, 4)
    present = np.ones((p * t, c), bool)
    hit = overlaps(ego[:, :2], ego[:, 2], ego_size, np.tile(oxy, (p, 1, 1)), np.tile(oh, (p, 1)), futures.size,
                   present).reshape(p, t, c)
    at_fault_at = np.full((p, c), t)
    excluded = np.zeros((p, t, c), bool)
    for i in np.flatnonzero(hit.any(axis=(1, 2))):
        for contact in first_contacts(sims[i], ego_size, futures, hit[i], multi_lane[i], off_road[i]):
            excluded[i, contact.step:, contact.track] = True
            if contact.at_fault:
                at_fault_at[i, contact.track] = contact.step
    # TTC per (proposal, step, column): each row one ego state against one column.
    rows = p * t * c
    ego_rows = np.repeat(ego, c, axis=0)
    starts = (np.arange(t)[None, :, None] == at_fault_at[:, None, :]).reshape(rows)
    scope = np.repeat((multi_lane | off_road).reshape(p * t), c)
    ttc = time_to_collision(ego_rows[:, :2], ego_rows[:, 2], ego_rows[:, 3], ego_size,
                            np.tile(oxy.reshape(t * c, 1, 2), (p, 1, 1)), np.tile(oh.reshape(t * c, 1), (p, 1)),
                            np.tile(ov.reshape(t * c, 1), (p, 1)), np.tile(futures.size, (p * t, 1)),
                            np.ones((rows, 1), bool), scope, excluded.reshape(rows, 1), starts).reshape(p, t, c)
    return at_fault_at < t, ttc.min(axis=1) < LEAST_MIN_TTC_S, at_fault_at.astype(np.float64)


def per_agent_expectation(values: np.ndarray, modes: ModeFutures) -> np.ndarray:
    """(P, A) each agent's expectation of per-column ``values`` (P, C) over its modes."""
    out = np.zeros((len(values), modes.num_agents))
    np.add.at(out.T, modes.agent, (values * modes.probability).T)
    return out


def per_agent_probability(event: np.ndarray, modes: ModeFutures) -> np.ndarray:
    """(P, A) the probability of an event per agent: the summed probabilities of its columns
    where ``event`` (P, C) holds."""
    return np.clip(per_agent_expectation(event, modes), 0.0, 1.0)


def score_proposals(observation: dict, simulated: np.ndarray, centerline: Path, modes: ModeFutures,
                    config: PDMConfig) -> list[tuple[dict[str, float], float]]:
    """Each simulated proposal's (P, T, 4) metric scores and its PDM score.

    Against every mode of every agent: ``no_at_fault_collisions`` is the probability that no
    agent is hit at fault and ``ttc_within_bound`` that no agent brings the TTC under its
    bound, the agents taken as independent (the product over agents of one minus the
    summed probability of their modes that collide, or fail the TTC)."""
    ego_size = np.asarray(observation["agents"]["size"], np.float64)[0]
    s = centerline.project(simulated[..., :2])[0]
    progress = np.maximum(s[:, -1] - s[:, 0], 0.0)
    corners = box_corners(simulated[..., :2], simulated[..., 2], ego_size[0], ego_size[1])  # (P, T, 4, 2)
    distances = lane_distances(observation, corners)
    multi_lane = (distances[1] > LANE_HALF_WIDTH).any(axis=-1)  # the box straddles its lane's edge
    off, excess = corners_off_road(observation, corners, centerline.sample(s)[0], distances)
    off_road = (off > MAX_VIOLATION_M).any(axis=-1)
    comfortable = is_comfortable(simulated[..., 2], simulated[..., 3])
    horizon = FUTURE_STEPS + 1
    p = len(simulated)
    collision, ttc, collision_free = np.ones(p), np.ones(p), np.full(p, FUTURE_STEPS * STEP_SECONDS)
    if len(modes.agent):
        hits, ttc_fails, first = column_outcomes(simulated[:, :horizon], ego_size, modes.futures.first(FUTURE_STEPS),
                                                 multi_lane[:, :horizon], off_road[:, :horizon])
        collision = np.prod(1.0 - per_agent_probability(hits, modes), axis=1)
        ttc = np.prod(1.0 - per_agent_probability(ttc_fails, modes), axis=1)
        # each agent's expected at-fault contact step; the earliest agent's bounds the proposal
        collision_free = per_agent_expectation(np.minimum(first, FUTURE_STEPS), modes).min(axis=1) * STEP_SECONDS
    out = []
    for i in range(p):
        scores = {"no_at_fault_collisions": float(collision[i]),
                  "drivable_area_compliance": drivable_area_compliance(excess[i], threshold=0.0),
                  "progress": float(progress[i] / max(progress.max(), 1e-6)), "ttc_within_bound": float(ttc[i]),
                  "comfortable": float(comfortable[i]), "collision_free_s": float(collision_free[i]),
                  "off_road_m": float(excess[i].max())}
        weighted = sum(w * scores[k] for k, w in config.weights) / sum(w for _, w in config.weights)
        out.append((scores, scores["no_at_fault_collisions"] * scores["drivable_area_compliance"] * weighted))
    return out


def stopping_trajectory(observation: dict, path: Path, decel: float) -> np.ndarray:
    """The fallback proposal: brake at ``decel`` along ``path`` to a standstill and stay (ego-frame rows)."""
    speed = float(np.linalg.norm(np.asarray(observation["agents"]["velocity"], np.float64)[0, -1]))
    t = np.arange(1, HORIZON_STEPS + 1) * TRAJECTORY_DT
    moving = np.minimum(t, speed / decel)
    speeds = np.maximum(speed - decel * t, 0.0)
    positions = float(path.project(np.zeros(2))[0]) + speed * moving - 0.5 * decel * moving**2
    return path_trajectory(path, positions, speeds)


def label(p: Proposal) -> str:
    if p.speed_factor == 0.0:
        return "stop"
    return f"offset {p.lateral_offset:+.0f} m, {p.speed_factor:.0%} of the limit"


def rank(p: Proposal) -> tuple:
    """Best score; among equals (every proposal colliding, say) the one that collides latest,
    then the one less off the road, then the faster and the more central."""
    return (round(p.score, 9), round(p.scores["collision_free_s"], 6), -round(p.scores["off_road_m"], 2), p.speed_factor,
            -abs(p.lateral_offset))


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
        # Leaders and the junction check read each agent's most likely future over 10 s, as the
        # reference reads its constant-velocity one (a junction is crossed from standstill).
        modes = forecast_modes(observation, forecast, JUNCTION_HORIZON_STEPS)
        leaders = with_standing(modes.most_likely(), observation.get("route", {}).get("closures"))
        centerline = route_path(observation)
        limit = speed_limit(observation)
        pose = np.asarray(observation["ego_pose"], np.float64)
        state = ego_state(observation)
        tracker = LQRTracker(float(np.asarray(observation["agents"]["size"], np.float64)[0, 0]))
        phantom = (c.sensing_range_m, c.phantom_speed_factor * limit) if forecast is not None else None
        candidates = []
        for offset in c.lateral_offsets:
            path = centerline.offset(offset)
            trajs = idm_trajectories(observation, path, leaders, [limit * f for f in c.speed_factors], c.idm, phantom)
            candidates += [(offset, factor, traj) for factor, traj in zip(c.speed_factors, trajs)]
        if c.stop_proposal:
            candidates.append((0.0, 0.0, stopping_trajectory(observation, centerline, c.idm.max_decel)))
        world = np.stack([trajectory_to_world(traj, pose) for _, _, traj in candidates])
        simulated = np.stack([trajectory_to_ego(w, pose) for w in tracker.simulate_batch(state, world, FUTURE_STEPS)])
        scored = score_proposals(observation, simulated, centerline, modes, c)
        self.proposals = [Proposal(o, f, traj, sim, scores, total)
                          for (o, f, traj), sim, (scores, total) in zip(candidates, simulated, scored)]
        best = max(self.proposals, key=rank)
        self.last_plan = Plan(
            candidates=np.stack([p.simulated[1:, :2] for p in self.proposals]),
            costs=-np.array([p.score for p in self.proposals]),
            terms={k: np.array([p.scores[k] for p in self.proposals]) for k in best.scores},
            labels=[label(p) for p in self.proposals],
            chosen=self.proposals.index(best), action=best.trajectory)
        return best.trajectory
