"""``TownSimEnv``: highway-env traffic on a generated Town map (the simulator behind
bevenv/Town-v0).

The map seed and the traffic seed are separate. The map comes from
``reset(options={"map_seed": k})`` for that episode, else from ``config["map_seed"]`` for
every episode, else from ``config["map_split"]`` by episode seed (:func:`episode_map_seed`);
it is regenerated only when the seed changes. ``reset(seed=...)`` seeds the traffic: which vehicles, where, with which
routes and temperaments, and the ego's start and route.

Traffic keeps a steady density for the whole episode: the map starts populated (vehicles
spread over its roads), vehicles enter at the sources while there are fewer than the
target, and leave at the sinks. A mix of drivers: highway-env's IDM/MOBIL vehicle and its
aggressive and defensive variants, each with randomised parameters and speed. The ego
starts on a source lane with a route to a sink; the episode ends when it crashes or
arrives, and is truncated at ``duration``.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from ..gt_map import CrossingSite, LaneKey
from .network import TownConfig, TownMap, generate_network
from .splits import map_seeds
from .traffic import SPEED_FACTORS, RoutePlanner, TownAggressive, TownDefensive, TownIDM, TownRoad
from .validity import spawn_interval

SINK_LENGTH = 15.0  # m: a vehicle this close to the end of a sink lane leaves the map
APPROACH_CLEAR = 15.0  # m before a junction where the initial traffic is not placed
_RESET_OPTIONS = ("map_seed", "config")


def episode_map_seed(config_seed: int | None, split: str | None, episode_seed: int | None,
                     option_seed: int | None = None) -> int:
    """The map an episode drives on: the reset option, else the configured map seed, else
    the split's map of the episode seed (its first map when the reset is unseeded), else 0."""
    if option_seed is not None:
        return option_seed
    if config_seed is not None:
        return config_seed
    if split is None:
        return 0
    seeds = map_seeds(split)
    return seeds[0 if episode_seed is None else episode_seed % len(seeds)]


class TownSimEnv(AbstractEnv):
    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "observation": {"type": "Kinematics", "absolute": True, "vehicles_count": 15,
                            "features_range": {"x": [-600, 600], "y": [-600, 600], "vx": [-20, 20], "vy": [-20, 20]}},
            "action": {"type": "DiscreteMetaAction", "longitudinal": True, "lateral": True, "target_speeds": [0, 4, 8, 12, 16]},
            "map_seed": None,  # a fixed map for every episode (None: drawn from map_split, else map 0)
            # "train" / "val" / "test": every reset(seed=s) drives on map map_seeds(split)[s % size],
            # so a dataset or an evaluation over episode seeds sweeps that split's maps.
            "map_split": None,
            "town": {},  # TownConfig fields: what maps may contain
            "duration": 60,  # s
            "vehicles_density": 8.0,  # vehicles per km of road lane (junctions and ramps left out)
            "max_vehicles": 40,
            "aggressive_fraction": 0.2,
            "defensive_fraction": 0.2,
            "spawn_clearance": 15.0,  # m: no vehicle appears closer than this to another
            "crash_clear_time": 3.0,  # s: crashed traffic is towed away after this
            "collision_reward": -1.0,
            "high_speed_reward": 0.4,
            "arrived_reward": 1.0,
            "reward_speed_range": [6.0, 12.0],  # m/s
            "policy_frequency": 10,
            "simulation_frequency": 10,
            "screen_width": 800,
            "screen_height": 800,
            "centering_position": [0.5, 0.5],
            "scaling": 3.0,
        })
        return config

    # ------------------------------------------------------------------ episodes
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        unknown = sorted(set(options or {}) - set(_RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; accepted: {list(_RESET_OPTIONS)}")
        self._episode_map_seed = episode_map_seed(self.config["map_seed"], self.config["map_split"], seed,
                                                  (options or {}).get("map_seed", None))
        return super().reset(seed=seed, options=options)

    def _reset(self) -> None:
        map_seed = self._episode_map_seed
        town_config = TownConfig.from_dict(self.config["town"])
        if getattr(self, "_town", None) is None or (self._town.map_seed, self._town_config) != (map_seed, town_config):
            self._town = generate_network(map_seed, town_config)
            self._town_config = town_config
            self._planner = RoutePlanner(self._town)
            self._road_lanes = [k for k, g in self._town.groups.items() if g[0] in "cd"]  # roads proper
            lengths = np.array([self._town.network.get_lane(k).length for k in self._road_lanes])
            self._road_lane_weights = lengths / lengths.sum()
            self._target_count = int(min(self.config["max_vehicles"], round(self.config["vehicles_density"] * lengths.sum() / 1000.0)))
            self._sinks = frozenset(self._town.sinks)
        self.road = TownRoad(self._town, self._planner, self.np_random, record_history=self.config["show_trajectories"])
        self._crashed_since: dict[int, float] = {}
        self._make_ego()
        self._populate()

    @property
    def town_map(self) -> TownMap:
        return self._town

    @property
    def crossing_sites(self) -> tuple[CrossingSite, ...]:
        """Where bevenv paints pedestrian crossings on this map."""
        return self._town.crossing_sites

    # ------------------------------------------------------------------ vehicles
    def _make_ego(self) -> None:
        rng = self.np_random
        source = self._town.sources[int(rng.integers(len(self._town.sources)))]
        lane = self.road.network.get_lane(source)
        s = float(rng.uniform(*spawn_interval(lane)))
        ego = self.action_type.vehicle_class(self.road, lane.position(s, 0.0), lane.heading_at(s), lane.speed_limit)
        _check_on_lane(ego, source)
        if isinstance(ego, ControlledVehicle):  # to one of the farther sinks on other roads: long episodes
            reachable = self._planner.sinks_from(source[1])
            elsewhere = [k[1] for k in self._town.sinks if k[1] in reachable and self._town.groups[k] != self._town.groups[source]]
            goals = sorted(dict.fromkeys(elsewhere or reachable), key=lambda g: -self._planner.length(source[1], g))
            ego.route = self._planner.route(source, goals[int(rng.integers(-(-len(goals) // 2)))])
        if isinstance(ego, MDPVehicle):
            ego.speed_index = ego.speed_to_index(lane.speed_limit)
            ego.target_speed = ego.index_to_speed(ego.speed_index)
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]

    def _populate(self) -> None:
        """Spread the target number of vehicles over the roads, as if traffic had been
        running for a while."""
        rng = self.np_random
        for _ in range(4 * self._target_count):
            if self._npc_count() >= self._target_count:
                break
            key = self._road_lanes[int(rng.choice(len(self._road_lanes), p=self._road_lane_weights))]
            lane = self.road.network.get_lane(key)
            s = float(rng.uniform(0.0, lane.length))
            if self.road.network.get_closest_lane_index(lane.position(s, 0.0), lane.heading_at(s)) != key:
                continue  # where lanes overlap (a taper), the vehicle would belong to another
            if s > lane.length - APPROACH_CLEAR and any(self._town.groups[n][0] == "j" for n in self._town.successors[key]):
                continue  # nobody starts committed to entering a junction
            self._spawn(key, s)

    def _spawn_at_sources(self) -> None:
        rng = self.np_random
        for _ in range(2):
            if self._npc_count() >= self._target_count:
                return
            key = self._town.sources[int(rng.integers(len(self._town.sources)))]
            self._spawn(key, float(rng.uniform(*spawn_interval(self.road.network.get_lane(key)))))

    def _spawn(self, key: LaneKey, s: float) -> Vehicle | None:
        """A driver of a random style on lane ``key`` at ``s``, routed to a sink it can
        reach; none where another vehicle is within the clearance."""
        rng, lane = self.np_random, self.road.network.get_lane(key)
        position = lane.position(s, 0.0)
        if any(np.linalg.norm(v.position - position) < self.config["spawn_clearance"] for v in self.road.vehicles):
            return None
        u = rng.uniform()
        aggressive, defensive = self.config["aggressive_fraction"], self.config["defensive_fraction"]
        cls = TownAggressive if u < aggressive else TownDefensive if u < aggressive + defensive else TownIDM
        factor = float(rng.uniform(*SPEED_FACTORS[cls]))
        vehicle = cls(self.road, position, lane.heading_at(s), factor * lane.speed_limit * float(rng.uniform(0.8, 1.0)))
        _check_on_lane(vehicle, key)
        goals = self._planner.sinks_from(key[1])
        vehicle.route = self._planner.route(key, goals[int(rng.integers(len(goals)))])
        vehicle.speed_factor = factor
        vehicle.randomize_behavior()
        self.road.vehicles.append(vehicle)
        return vehicle

    def _npc_count(self) -> int:
        return len(self.road.vehicles) - len(self.controlled_vehicles)

    def _clear_vehicles(self) -> None:
        """Traffic leaves at the sinks; crashed traffic is towed after ``crash_clear_time``."""
        keep = []
        for v in self.road.vehicles:
            if v in self.controlled_vehicles:
                keep.append(v)
                continue
            if v.crashed:
                self._crashed_since.setdefault(id(v), self.time)
                if self.time - self._crashed_since[id(v)] >= self.config["crash_clear_time"]:
                    continue
            if not self._at_sink(v):
                keep.append(v)
        self.road.vehicles = keep

    def _at_sink(self, v: Vehicle) -> bool:
        lane = self.road.network.get_lane(v.lane_index)
        return v.lane_index in self._sinks and lane.local_coordinates(v.position)[0] >= lane.length - SINK_LENGTH

    # ------------------------------------------------------------------ stepping
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self._clear_vehicles()
        self._spawn_at_sources()
        return obs, reward, terminated, truncated, info

    def _rewards(self, action) -> dict[str, float]:
        ego = self.vehicle
        scaled = utils.lmap(ego.speed, self.config["reward_speed_range"], [0, 1])
        return {
            "collision_reward": float(ego.crashed),
            "high_speed_reward": float(np.clip(scaled, 0, 1)),
            "arrived_reward": float(self._at_sink(ego)),
            "on_road_reward": float(ego.on_road),
        }

    def _reward(self, action) -> float:
        rewards = self._rewards(action)
        total = sum(self.config[name] * value for name, value in rewards.items() if name != "on_road_reward")
        return float(total * rewards["on_road_reward"])

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or self._at_sink(self.vehicle))

    def _is_truncated(self) -> bool:
        return self.time >= self.config["duration"]

    def _info(self, obs, action=None) -> dict:
        info = super()._info(obs, action)
        info["arrived"] = self._at_sink(self.vehicle)
        info["map_seed"] = self._town.map_seed
        return info


def _check_on_lane(vehicle: Vehicle, key: LaneKey) -> None:
    """Nothing appears off the road: a new vehicle must sit on the lane it was placed on."""
    lane = vehicle.road.network.get_lane(key)
    if vehicle.lane_index != key or not lane.on_lane(vehicle.position):
        raise RuntimeError(f"a vehicle placed on lane {key} at {np.round(vehicle.position, 1)} is on {vehicle.lane_index}")
