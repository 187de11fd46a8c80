"""Non-reactive agents (nuPlan's CLS-NR): the other vehicles replay a logged rollout.

``BevEnv(agents="non_reactive")`` puts, at every reset, the other vehicles under a
:class:`Replay` of the *log* of the same scenario, seed and reset options: the rollout in
which the privileged reference planner (``bevenv.agents.planners.ReferencePlanner``) drives
the ego through the tracker and highway-env's IDM/MOBIL drives everyone else (the
reactive mode, ``agents="reactive"``, the default). Replayed vehicles then go where they
went in the log, step by step, whatever the ego does: they ignore it, as nuPlan's log
replay ignores the planner. The ego still collides with them (highway-env's collision
checks run on the replayed poses), and vehicles that entered or left the road in the log
(highway-env's spawns and clean-ups) enter and leave at the same steps.

The log is rolled out on demand, as far as an episode needs it, and kept per process
(:func:`logged_rollout`, a small LRU cache): one rollout per (scenario, seed, options,
env settings), deterministic, so every process builds the same log.
"""

from __future__ import annotations

import copy
import json
from collections import OrderedDict
from dataclasses import dataclass, fields

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

AGENT_MODES = ("reactive", "non_reactive")
LOG_PLANNER = "reference"  # who drives the ego in the log
LOG_CACHE_SIZE = 8  # logs kept per process (each holds its env, to extend on demand)
# The log env does not need the cameras when nothing it observes depends on them.
_CHEAP_CAMERAS = {"cameras": ["CAM_FRONT"], "image_size": (32, 32), "depth": False}


@dataclass(frozen=True)
class AgentState:
    """What a replayed vehicle takes from the log at one step (what bevenv reads of a
    vehicle: pose, speed, size, lane bookkeeping for the turn signals, the applied command)."""

    position: np.ndarray
    heading: float
    speed: float
    length: float
    width: float
    lane_index: tuple | None
    target_lane_index: tuple | None
    route: tuple | None
    acceleration: float
    steering: float
    crashed: bool

    @classmethod
    def of(cls, v) -> "AgentState":
        target = getattr(v, "target_lane_index", None)
        route = getattr(v, "route", None)
        return cls(np.array(v.position, np.float64), float(v.heading), float(v.speed), float(v.LENGTH), float(v.WIDTH),
                   tuple(v.lane_index) if v.lane_index is not None else None, tuple(target) if target is not None else None,
                   tuple(tuple(r) for r in route) if route is not None else None,
                   float(v.action.get("acceleration", 0.0)), float(v.action.get("steering", 0.0)), bool(v.crashed))

    def coasted(self, dt: float) -> "AgentState":
        """This state moved on at constant velocity for ``dt`` (a vehicle the log removed
        during the step it is still simulated in)."""
        direction = np.array([np.cos(self.heading), np.sin(self.heading)])
        return AgentState(**{**{f.name: getattr(self, f.name) for f in fields(self)},
                             "position": self.position + self.speed * dt * direction})


class LoggedRollout:
    """The log of one (scenario, seed): the reference drives the ego, IDM/MOBIL the rest.

    ``at(step)`` is every other vehicle's :class:`AgentState` by track id after ``step``
    steps (0: after reset); the rollout is extended as far as asked. ``ego[step]`` is the
    ego's (x, y, heading, speed). Past the log's own end (a crash, a Town sink) it keeps
    stepping, so the traffic stays defined for any episode length.
    """

    def __init__(self, scenario, seed: int, options: dict | None, env_kwargs: dict):
        from .agents.planners import ActionSpec, RouteProvider, make_planner  # the planners import the env
        from .env import BevEnv

        self.env = BevEnv(scenario, **env_kwargs)
        self._obs, _ = self.env.reset(seed=seed, options=options)
        self.planner = make_planner(LOG_PLANNER)
        self.planner.setup(ActionSpec.from_env(self.env))
        self.planner.reset()
        self._routes = RouteProvider()
        self.states: list[dict[int, AgentState]] = []
        self.ego: list[np.ndarray] = []
        self._record()

    def _record(self) -> None:
        ego = self.env.simulator.vehicle
        self.ego.append(np.array([*ego.position, ego.heading, ego.speed], np.float64))
        self.states.append({tid: AgentState.of(v) for tid, v in self.env.tracked_vehicles().items() if v is not ego})

    def at(self, step: int) -> dict[int, AgentState]:
        while len(self.states) <= step:
            action = self.planner.act({**self._obs, "route": self._routes(self.env)}, None)
            self._obs, *_ = self.env.step(action)
            self._record()
        return self.states[step]

    def close(self) -> None:
        self.env.close()


_LOGS: OrderedDict[str, LoggedRollout] = OrderedDict()


def log_env_kwargs(config) -> dict:
    """The log's env settings: the episode's, with reactive agents and the reference's
    trajectory action; a cheap camera rig unless the tracks depend on what cameras see."""
    kwargs = {f.name: getattr(config, f.name) for f in fields(config)}
    kwargs.update(agents="reactive", action="trajectory", ego="agent")
    if kwargs["tracks"] == "gt":
        kwargs.update(_CHEAP_CAMERAS)
    return kwargs


def logged_rollout(scenario, seed: int, options: dict | None, env_kwargs: dict) -> LoggedRollout:
    """The per-process log of (scenario, seed, options, settings), rolled out on first use."""
    key = json.dumps([repr(scenario), seed, options, {k: repr(v) for k, v in sorted(env_kwargs.items())}], default=repr)
    if key in _LOGS:
        _LOGS.move_to_end(key)
        return _LOGS[key]
    log = LoggedRollout(scenario, seed, options, env_kwargs)
    _LOGS[key] = log
    while len(_LOGS) > LOG_CACHE_SIZE:
        _LOGS.popitem(last=False)[1].close()
    return log


class ReplayVehicle(Vehicle):
    """A vehicle that goes where the log says: no controller, no reaction to anyone."""

    def __init__(self, road, track: int, state: AgentState, replay: "Replay"):
        super().__init__(road, state.position, state.heading, state.speed)
        self.track, self.replay = track, replay
        self.hit_by_ego = False  # crashed from then on, as highway-env marks both vehicles (it still replays)
        self.check_collisions = False  # replayed pairs are the log's business; the ego checks against them
        self.place(state)

    def act(self, action=None) -> None:
        pass

    def __deepcopy__(self, memo):
        """A copy that shares the replay (highway-env deep-copies vehicles, and with them the
        road, to predict them; the log and its env are never copied)."""
        memo[id(self.replay)] = self.replay
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        for k, v in self.__dict__.items():
            setattr(new, k, copy.deepcopy(v, memo))
        return new

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list, list]:
        """Straight ahead at the current speed (what highway-env's right-of-way rules ask of
        the vehicles they compare; replayed vehicles never yield, so only the ego's
        decision could read this)."""
        direction = np.array([np.cos(self.heading), np.sin(self.heading)])
        return [self.position + self.speed * t * direction for t in times], [self.heading] * len(times)

    def step(self, dt: float) -> None:
        # highway-env's collision check since the last step: an impact to apply, or the crashed flag set
        self.hit_by_ego = self.hit_by_ego or self.impact is not None or (self.crashed and not self._logged_crashed)
        self.place(self.replay.state_of(self.track, dt))

    def place(self, s: AgentState) -> None:
        self.position = s.position.copy()
        self.heading, self.speed, self.impact = s.heading, s.speed, None
        self._logged_crashed, self.crashed = s.crashed, s.crashed or self.hit_by_ego
        self.LENGTH, self.WIDTH = s.length, s.width
        self.diagonal = float(np.hypot(s.length, s.width))  # highway-env's collision pre-check
        self.action = {"acceleration": s.acceleration, "steering": s.steering}
        self.lane_index, self.target_lane_index = s.lane_index, s.target_lane_index
        self.lane = self.road.network.get_lane(s.lane_index) if s.lane_index is not None else None
        self.route = [tuple(r) for r in s.route] if s.route is not None else []  # highway-env drops route-less vehicles


class Replay:
    """Keeps a road's other vehicles on the log: ``advance()`` before the simulator steps,
    ``sync()`` after it (the road then holds exactly the log's vehicles of that step)."""

    def __init__(self, log: LoggedRollout, road, ego):
        self.log, self.road, self.ego = log, road, ego
        self.step = 0
        self.states = log.at(0)
        self._previous = self.states
        others = [v for v in road.vehicles if v is not ego]
        tracks = sorted(self.states)  # track ids are handed out in road order at reset
        if len(others) != len(tracks) or not all(np.array_equal(v.position, self.states[t].position)
                                                   for v, t in zip(others, tracks)):
            raise RuntimeError("the logged rollout does not start from this episode's traffic "
                               "(same scenario, seed and reset options expected)")
        self.vehicles = {t: ReplayVehicle(road, t, self.states[t], self) for t in tracks}
        by_original = dict(zip(map(id, others), tracks))
        road.vehicles = [v if v is ego else self.vehicles[by_original[id(v)]] for v in road.vehicles]

    def state_of(self, track: int, dt: float) -> AgentState:
        if track in self.states:
            return self.states[track]
        return self._previous[track].coasted(dt)

    def advance(self) -> None:
        self.step += 1
        self._previous, self.states = self.states, self.log.at(self.step)

    def sync(self) -> None:
        kept = [v for v in self.road.vehicles if v is self.ego or (isinstance(v, ReplayVehicle) and v.track in self.states)]
        present = {v.track for v in kept if v is not self.ego}
        for t in sorted(set(self.states) - present):  # entered the road in the log (ids follow in this order)
            v = self.vehicles.get(t)
            if v is None:
                v = self.vehicles[t] = ReplayVehicle(self.road, t, self.states[t], self)
            else:
                v.place(self.states[t])
            kept.append(v)
        self.road.vehicles = kept
