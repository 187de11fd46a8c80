"""``BevEnv``: a highway-env scenario stepped at 10 Hz, observed through a camera rig.

One step: highway-env simulates (its own cheapest observation, so nothing is computed
twice), the vehicles are read into a world-frame snapshot with stable track ids, and the
observation is cut from it in the ego frame: agent histories, the GT vector map, and the
camera images with their calibration. ``info`` carries the world state (for scoring
forecasts against what happened). ``info`` stays deterministic, as Gymnasium's checker
demands, so the per-stage timings of the last step (milliseconds) live in
``env.unwrapped.last_timings`` instead; the forecasting wrapper copies them into its info.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, fields
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
from highway_env.vehicle.behavior import IDMVehicle
import numpy as np
from gymnasium import spaces

from . import frames
from .camera import NUSCENES_CAMERAS, CameraRig, DEFAULT_IMAGE_SIZE
from .gt_map import RoadGeometry
from .neighbours import install as install_neighbour_index
from .observation import agent_history, vector_map
from .render import palette
from .render.cameras import VEHICLE_HEIGHT, VIEW_DISTANCE, Boxes, CameraRenderer
from .render.ground import MARKING_WIDTH, GroundCanvas
from .render.topdown import camera_mosaic, compose, topdown_panel
from .scenarios import Scenario, get_scenario
from . import signals
from .detections import TRACK_MODES, observed_state, visible_vehicles
from . import work_zones as zoning
from .signals import SignalConfig, SignalTracker
from .vehicle_types import CATEGORIES, MIXES, VehicleTypes
from .replay import AGENT_MODES, Replay, log_env_kwargs, logged_rollout
from .trajectory_action import check_trajectory_action, hand_ego_to_tracker, trajectory_space
from .types import HISTORY_STEPS, MAP_POINTS, STEP_SECONDS, MapClass, VectorMap
from .world import History, TrackIds, WorldState, snapshot

POLICY_FREQUENCY = 10  # Hz: bevenv always steps at 10 Hz
# highway-env options that bevenv owns; everything else in highway_config passes through.
_RESERVED_HIGHWAY_KEYS = ("observation", "policy_frequency", "simulation_frequency")
# "trajectory": the scenario's own ego, driven by bevenv's tracker (bevenv.trajectory_action).
_ACTIONS = {"discrete": None, "continuous": {"type": "ContinuousAction"}, "trajectory": None}
EGO_DRIVERS = ("agent", "autopilot")
_INT_MAX = np.iinfo(np.int64).max


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _vehicle_class_constants() -> dict[type, dict[str, object]]:
    """The class-level parameters (UPPER_CASE attributes) of highway-env's vehicle classes."""
    from highway_env.vehicle.kinematics import Vehicle

    classes, todo = [], [Vehicle]
    while todo:
        cls = todo.pop()
        classes.append(cls)
        todo += cls.__subclasses__()
    return {cls: {k: v for k, v in vars(cls).items() if k.isupper()} for cls in classes}


_VEHICLE_CONSTANTS = _vehicle_class_constants()


def restore_vehicle_class_constants() -> None:
    """Undo highway-env's leaks between episodes of one process.

    Its intersection env overwrites IDMVehicle's DISTANCE_WANTED and COMFORT_ACC_* on the
    class at every reset, so without this an Intersection episode would change every later
    episode of other scenarios in the same process. BevEnv calls this on every reset.
    """
    for cls, constants in _VEHICLE_CONSTANTS.items():
        for name in [k for k in vars(cls) if k.isupper() and k not in constants]:
            delattr(cls, name)
        for name, value in constants.items():
            setattr(cls, name, value)


@dataclass(frozen=True)
class EnvConfig:
    """Everything ``gym.make("bevenv/...", **kwargs)`` accepts besides ``render_mode``."""

    cameras: Any = "nuscenes"  # "nuscenes", a list of nuScenes camera names, or a CameraRig
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE  # width, height
    depth: bool = False  # per-pixel z-depth for depth-supervised BEV models
    gt_map: bool = True  # the privileged ground-truth vector map in the observation
    max_agents: int = 32
    max_map_elements: int = 128
    max_world_vehicles: int = 256  # info["world_state"] is padded to this many rows (vector envs stack it)
    agent_radius: float = 50.0  # m: vehicles farther from the ego are not in the history
    x_range: tuple[float, float] = (-15.0, 15.0)  # perception range, ego frame
    y_range: tuple[float, float] = (-30.0, 30.0)
    action: str = "discrete"  # highway-env's DiscreteMetaAction, "continuous", or "trajectory" (tracked plans)
    # "agent": the actions passed to step() drive the ego. "autopilot": highway-env's IDM/MOBIL
    # driver takes the ego along its route and actions are ignored (open-loop evaluation
    # and datasets, where the ego should drive like the traffic around it).
    ego: str = "agent"
    # "reactive": highway-env's IDM/MOBIL traffic reacts to the ego (nuPlan's CLS-R).
    # "non_reactive": the other vehicles replay the reference's rollout of the same seed (bevenv.replay, CLS-NR).
    agents: str = "reactive"
    substeps: int = 1  # simulation steps per 10 Hz step
    # Turn indicators and brake lights (bevenv.signals); they change only the images and the
    # world state's intent fields.
    signal_lead_time: float = SignalConfig.signal_lead_time
    signal_never_fraction: float = SignalConfig.signal_never_fraction
    signal_late_fraction: float = SignalConfig.signal_late_fraction
    brake_threshold: float = SignalConfig.brake_threshold
    # "cars": highway-env's 5 x 2 m for all; "mixed": cars, vans, trucks, buses (bevenv.vehicle_types).
    vehicle_mix: str = "cars"
    view_distance: float = VIEW_DISTANCE  # m: the cameras' far distance (haze from half of it)
    marking_width: float = MARKING_WIDTH  # m of painted lines (real ones: 0.10-0.15)
    # "gt": histories of every vehicle; "visible": only steps where a vehicle shows at least
    # visible_pixels pixels in some camera, with detection noise (bevenv.detections).
    tracks: str = "gt"
    visible_pixels: int = 10
    detection_sigma: float = 0.0  # m, per axis
    detection_heading_sigma: float = 0.0  # rad
    # bevenv.neighbours: highway-env's neighbour search and collision checks vectorised, the
    # same traffic (tested); False runs highway-env's own loops
    neighbour_index: bool = True
    # Work zones (bevenv.work_zones): expected zones per km of road where one may go. None: the
    # scenario's default (0 in the stock scenarios, zoning.TOWN_RATE on Town maps).
    work_zones: float | None = None
    max_work_zones: int = zoning.MAX_ZONES  # info["world_state"]'s zone rows are padded to this many
    highway_config: dict = field(default_factory=dict)  # passed through to highway-env

    @classmethod
    def from_kwargs(cls, **kwargs) -> "EnvConfig":
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(names))
        if unknown:
            raise ValueError(f"unknown bevenv option(s) {unknown}; accepted: {names + ['render_mode']}")
        cfg = cls(**kwargs)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Every option's type and range, each error naming the option and what it accepts."""
        if self.ego not in EGO_DRIVERS:
            raise ValueError(f"ego must be one of {list(EGO_DRIVERS)}, got {self.ego!r}")
        if self.agents not in AGENT_MODES:
            raise ValueError(f"agents must be one of {list(AGENT_MODES)}, got {self.agents!r}")
        if self.agents == "non_reactive" and self.substeps != 1:
            raise ValueError(f"agents='non_reactive' replays a log kept at 10 Hz: it needs substeps=1, got {self.substeps!r}")
        if self.action not in _ACTIONS:
            raise ValueError(f"action must be one of {list(_ACTIONS)}, got {self.action!r}")
        for name in ("depth", "gt_map"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        for name in ("max_agents", "max_map_elements", "max_world_vehicles", "max_work_zones", "substeps"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if not _is_number(self.agent_radius) or not 0 < self.agent_radius < np.inf:
            raise ValueError(f"agent_radius must be a positive number of metres, got {self.agent_radius!r}")
        size = self.image_size
        if not (isinstance(size, (tuple, list)) and len(size) == 2 and all(_is_int(v) and v > 0 for v in size)):
            raise ValueError(f"image_size must be (width, height), two positive integers, got {size!r}")
        for name in ("x_range", "y_range"):
            value = getattr(self, name)
            if not (isinstance(value, (tuple, list)) and len(value) == 2 and all(_is_number(v) for v in value)
                    and value[0] < 0 < value[1] and np.isfinite(value).all()):
                raise ValueError(f"{name} must be (low, high) metres with low < 0 < high, got {value!r}")
        self.signal_config().validate()
        for name in ("view_distance", "marking_width"):
            if not _is_number(getattr(self, name)) or not 0 < getattr(self, name) < np.inf:
                raise ValueError(f"{name} must be a positive number of metres, got {getattr(self, name)!r}")
        if self.tracks not in TRACK_MODES:
            raise ValueError(f"tracks must be one of {list(TRACK_MODES)}, got {self.tracks!r}")
        if not _is_int(self.visible_pixels) or self.visible_pixels < 1:
            raise ValueError(f"visible_pixels must be a positive integer, got {self.visible_pixels!r}")
        for name in ("detection_sigma", "detection_heading_sigma"):
            if not _is_number(getattr(self, name)) or not 0 <= getattr(self, name) < np.inf:
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if self.work_zones is not None and (not _is_number(self.work_zones) or not 0 <= self.work_zones < np.inf):
            raise ValueError(f"work_zones must be None (the scenario's default) or a finite number of zones per km >= 0, got {self.work_zones!r}")
        if self.vehicle_mix not in MIXES:
            raise ValueError(f"vehicle_mix must be one of {list(MIXES)}, got {self.vehicle_mix!r}")
        if not isinstance(self.highway_config, dict):
            raise ValueError(f"highway_config must be a dict of highway-env options, got {type(self.highway_config).__name__}")
        reserved = [k for k in _RESERVED_HIGHWAY_KEYS if k in self.highway_config]
        if reserved:
            raise ValueError(f"highway_config may not set {reserved}: bevenv steps at 10 Hz with its own observation; use substeps")

    def signal_config(self) -> SignalConfig:
        return SignalConfig(signal_lead_time=self.signal_lead_time, signal_never_fraction=self.signal_never_fraction,
                            signal_late_fraction=self.signal_late_fraction, brake_threshold=self.brake_threshold)

    def rig(self) -> CameraRig:
        if isinstance(self.cameras, CameraRig):
            return self.cameras.with_size(self.image_size)
        base = CameraRig(NUSCENES_CAMERAS, tuple(self.image_size))
        if isinstance(self.cameras, str):
            if self.cameras != "nuscenes":
                raise ValueError(f"cameras must be 'nuscenes', a list of camera names {list(base.names)}, or a CameraRig; got {self.cameras!r}")
            return base
        if isinstance(self.cameras, (list, tuple)) and all(isinstance(n, str) for n in self.cameras):
            return base.select(list(self.cameras))
        raise ValueError(f"cameras must be 'nuscenes', a list of camera names {list(base.names)}, or a CameraRig; got {self.cameras!r}")


class BevEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": POLICY_FREQUENCY}

    def __init__(self, scenario: str | Scenario = "Highway", render_mode: str | None = None, **kwargs):
        self.scenario = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {[None, *self.metadata['render_modes']]}, got {render_mode!r}")
        self.render_mode = render_mode
        self.config = EnvConfig.from_kwargs(**kwargs)
        self.rig = self.config.rig()
        self._sim = self._make_simulator()
        self.action_space = trajectory_space() if self.config.action == "trajectory" else self._sim.action_space
        self._driver = None  # the tracker of action="trajectory"
        self._replay: Replay | None = None  # the log replay of agents="non_reactive"
        self.observation_space = self._observation_space()
        self._renderer = CameraRenderer(self.rig, depth=self.config.depth, view_distance=self.config.view_distance)
        self._intrinsics = self._renderer.intrinsics
        self._cam_to_ego = self._renderer.cam_to_ego
        self._tracks = TrackIds()
        self._signals = SignalTracker(self.config.signal_config(), STEP_SECONDS)
        self._types = VehicleTypes(self.config.vehicle_mix)
        self._episode_seed = 0  # drawn at every reset: driver styles, categories, detection noise, work zones
        self._zone_rate = zoning.default_rate(self._sim) if self.config.work_zones is None else float(self.config.work_zones)
        self._zones: list[zoning.WorkZone] = []
        self._zone_parts = zoning.ZoneParts.concat([])
        self._zone_fields: dict[str, np.ndarray] = {}
        self._history = History(HISTORY_STEPS)
        self._geometry: RoadGeometry | None = None
        self._canvas: GroundCanvas | None = None
        self._step = 0
        self._last_obs: dict | None = None
        self._warned_map_overflow = False
        self.last_timings: dict[str, float] = {}

    # ------------------------------------------------------------------ set-up
    def _make_simulator(self) -> gym.Env:
        sim_cfg = dict(self.scenario.config)
        sim_cfg.update(
            observation={"type": "AttributesObservation", "attributes": []},
            policy_frequency=POLICY_FREQUENCY,
            simulation_frequency=POLICY_FREQUENCY * self.config.substeps,
        )
        if _ACTIONS[self.config.action] is not None:
            sim_cfg["action"] = _ACTIONS[self.config.action]
        sim_class = self.scenario.simulator_class()
        accepted = set(sim_class.default_config())
        unknown = sorted(set(self.config.highway_config) - accepted)
        if unknown:
            raise ValueError(f"unknown highway-env option(s) {unknown} for {self.scenario.highway_id}; accepted: {sorted(accepted - set(_RESERVED_HIGHWAY_KEYS))}")
        sim_cfg.update(self.config.highway_config)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return sim_class(config=sim_cfg)

    def _observation_space(self) -> spaces.Dict:
        c = self.config
        k, (w, h) = len(self.rig.cameras), self.rig.image_size
        n, t, m = c.max_agents, HISTORY_STEPS, c.max_map_elements
        # Finite, generous bounds: metres in the ego frame, m/s, radians.
        box = lambda bound, *shape: spaces.Box(-bound, bound, shape, np.float32)
        cameras = {
            "images": spaces.Box(0, 255, (k, h, w, 3), np.uint8),
            "intrinsics": spaces.Box(0.0, 1e5, (k, 3, 3), np.float32),
            "cam_to_ego": box(100.0, k, 4, 4),
        }
        if c.depth:
            cameras["depth"] = spaces.Box(0.0, 1e5, (k, h, w), np.float32)
        obs = {
            "cameras": spaces.Dict(cameras),
            "agents": spaces.Dict({
                "track_ids": spaces.Box(-1, _INT_MAX, (n,), np.int64),
                "xy": box(1e4, n, t, 2),
                "heading": box(np.pi, n, t),
                "velocity": box(1e3, n, t, 2),
                "size": spaces.Box(0.0, 100.0, (n, 2), np.float32),
                "category": spaces.Box(0, len(CATEGORIES) - 1, (n,), np.int8),
                "valid": spaces.Box(0, 1, (n, t), np.bool_),
            }),
            "ego_pose": spaces.Box(-1e7, 1e7, (3,), np.float64),
            "timestamp": spaces.Box(0.0, 1e7, (), np.float64),
        }
        if c.gt_map:
            obs["map"] = spaces.Dict({
                "points": box(1e4, m, MAP_POINTS, 2),
                "classes": spaces.Box(0, len(MapClass) - 1, (m,), np.int64),
                "instance_ids": spaces.Box(-1, _INT_MAX, (m,), np.int64),
                "mask": spaces.Box(0, 1, (m,), np.bool_),
            })
        return spaces.Dict(obs)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = time.perf_counter()
        restore_vehicle_class_constants()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._sim.reset(seed=seed, options=options)
        if self.config.neighbour_index:
            install_neighbour_index(self._sim.road)
        # Generated networks (Town) place their own crossings; stock ones use the scenario's.
        crossings = getattr(self._sim, "crossing_sites", self.scenario.crossings)
        self._geometry = RoadGeometry.from_network(self._sim.road.network, tuple(crossings))
        self._canvas = GroundCanvas(self._geometry, marking_width=self.config.marking_width)
        if self.config.ego == "autopilot":
            _hand_ego_to_autopilot(self._sim)
        elif self.config.action == "trajectory":
            self._driver = hand_ego_to_tracker(self._sim)
        if self.config.agents == "non_reactive" and seed is None:
            raise ValueError("agents='non_reactive' replays the logged rollout of the episode's seed: call reset(seed=<int>)")
        self._step = 0
        self._tracks.reset(self._sim.vehicle)
        # Driver styles come from the episode's seed, so they repeat in every process.
        self._episode_seed = int(self.np_random.integers(2**31))
        self._signals.reset(self._episode_seed)
        self._types.reset(self._episode_seed)
        self._place_work_zones()
        if self.config.agents == "non_reactive":
            # After the work zones: the log starts from the road they leave (vehicles in a
            # closed stretch taken away), so the two roads hold the same vehicles in one order.
            log = logged_rollout(self.scenario, seed, options, log_env_kwargs(self.config))
            self._replay = Replay(log, self._sim.road, self._sim.vehicle)
        self._history.reset()
        timings = {"sim": (time.perf_counter() - start) * 1e3}
        obs, info = self._observe(timings)
        return obs, info

    def step(self, action):
        if self._geometry is None:
            raise RuntimeError("call reset() before step()")
        if self.config.action == "trajectory":
            trajectory = check_trajectory_action(action, self.action_space)
        elif not self.action_space.contains(action if not isinstance(action, list) else np.asarray(action, np.float32)):
            raise ValueError(f"action {action!r} is not in the action space {self.action_space}")
        start = time.perf_counter()
        if self._driver is not None:  # the tracker sets the ego's command; highway-env gets none
            self._driver.execute(trajectory)
            action = None
        if self._replay is not None:
            self._replay.advance()
        _, reward, terminated, truncated, sim_info = self._sim.step(action)
        if self._zones:  # vehicles that entered the map meanwhile
            zoning.make_zone_aware(self._sim.road.vehicles, skip=self._agent_ego())
        if self._replay is not None:
            self._replay.sync()
        self._step += 1
        timings = {"sim": (time.perf_counter() - start) * 1e3}
        obs, info = self._observe(timings)
        info.update(sim_info)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array" or self._last_obs is None:
            return None
        obs = self._last_obs
        mosaic = camera_mosaic(obs["cameras"]["images"], self.rig.names)
        panel = topdown_panel(
            vector_map(obs) if "map" in obs else None, agent_history(obs),
            self.config.x_range, self.config.y_range, scale=8.0,
        )
        return compose(mosaic, panel, height=max(mosaic.shape[0], 384))

    def close(self):
        self._sim.close()

    def _place_work_zones(self) -> None:
        """Draw the episode's work zones (their own stream after the episode seed, so the
        simulator's and every other stream are untouched) and put them on the road."""
        road = self._sim.road
        rng = np.random.default_rng([self._episode_seed, zoning.ZONE_STREAM])
        town = getattr(self._sim, "town_map", None)
        ego = self._sim.vehicle
        candidates = zoning.stretches(road.network, np.asarray(ego.position), float(ego.heading), town) if self._zone_rate > 0 else []
        self._zones = zoning.draw_zones(rng, candidates, self._zone_rate)
        self._zone_parts = zoning.ZoneParts.concat([zoning.zone_parts(z, road.network) for z in self._zones])
        self._zone_fields = zoning.world_fields(self._zones, road.network)
        if self._zones:
            zoning.install(road, self._zones, keep=self._sim.vehicle)
            zoning.make_zone_aware(road.vehicles, skip=self._agent_ego())

    def _agent_ego(self):
        """The ego when something other than highway-env's IDM/MOBIL drives it, else None."""
        return None if self.config.ego == "autopilot" else self._sim.vehicle

    @property
    def work_zones(self) -> list[zoning.WorkZone]:
        """The episode's work zones (lane, start and end along it, kind)."""
        return list(self._zones)

    # ------------------------------------------------------------------ observation
    @property
    def world_state(self) -> WorldState:
        return self._history.current

    @property
    def simulator(self) -> gym.Env:
        """The highway-env environment underneath (for privileged planners and figures)."""
        return self._sim

    def tracked_vehicles(self) -> dict[int, object]:
        """Track id -> highway-env vehicle, for every vehicle on the road now (the ego is 0)."""
        return {self._tracks(v): v for v in self._sim.road.vehicles}

    @property
    def geometry(self) -> RoadGeometry:
        """The episode's world-frame road geometry (for planners, metrics and figures)."""
        return self._geometry

    def _observe(self, timings: dict[str, float]) -> tuple[dict, dict]:
        c = self.config
        t0 = time.perf_counter()
        ego = self._sim.vehicle
        network = self._sim.road.network
        state = snapshot(self._step, ego, self._sim.road.vehicles, self._tracks,
                         lambda vehicles, ids: {**self._vehicle_extras(vehicles, ids, network), **self._zone_fields})
        t1 = time.perf_counter()
        # Rendered first: with tracks="visible" the histories keep only what the cameras show.
        self._canvas.update(state.xy[0])
        images, depth, *counts = self._renderer.render(self._canvas, state.xy[0], state.heading[0], self._boxes(state),
                                                       count_pixels=c.tracks == "visible")
        cameras = {"images": images, "intrinsics": self._intrinsics.copy(), "cam_to_ego": self._cam_to_ego.copy()}
        if depth is not None:
            cameras["depth"] = depth
        t2 = time.perf_counter()
        if counts:
            visible = visible_vehicles(counts[0], state.num_vehicles, c.visible_pixels)
            rng = np.random.default_rng([self._episode_seed, self._step])
            self._history.append(observed_state(state, visible, c.detection_sigma, c.detection_heading_sigma, rng))
        else:
            self._history.append(state)
        agents = self._history.agent_history(self._history.select_agents(c.max_agents, c.agent_radius))
        rows = state.index_of(agents.track_ids)
        obs = {
            "agents": {**_pad_agents(agents, c.max_agents), "category": _pad(state.category[rows], c.max_agents)},
            "ego_pose": state.ego_pose,
            "timestamp": np.array(self._step * STEP_SECONDS, np.float64),
        }
        t3 = time.perf_counter()
        if c.gt_map:
            vmap = self._geometry.vector_map(state.xy[0], state.heading[0], c.x_range, c.y_range)
            obs["map"] = self._pad_map(vmap)
        obs["cameras"] = cameras
        t4 = time.perf_counter()
        timings.update(history=(t1 - t0 + t3 - t2) * 1e3, map=(t4 - t3) * 1e3, render=(t2 - t1) * 1e3)
        self._last_obs = obs
        self.last_timings = timings
        info = {"step": self._step, "timestamp": self._step * STEP_SECONDS, "world_state": state.as_dict(pad_to=c.max_world_vehicles, zones_pad_to=c.max_work_zones)}
        return obs, info

    def _vehicle_extras(self, vehicles: list, ids: np.ndarray, network) -> dict[str, np.ndarray]:
        category, height = self._types.update(vehicles, ids)
        cues = self._signals.update(self._step, vehicles, ids, network)
        return {**{f.name: getattr(cues, f.name) for f in fields(cues)}, "category": category, "height": height}

    def _boxes(self, state: WorldState) -> Boxes:
        """Every vehicle but the ego (the cameras ride on it), then highway-env's static
        obstacles, then the work zones' cones and barriers (their closure blocks are not drawn)."""
        to_ego = frames.world_to_ego_matrix(state.xy[0], state.heading[0])
        objects = [o for o in self._sim.road.objects if not isinstance(o, zoning.ClosureBlock)]
        parts = self._zone_parts
        n_static = len(objects) + len(parts.xy)
        xy = np.concatenate([state.xy[1:], np.array([o.position for o in objects]).reshape(-1, 2), parts.xy])
        heading = np.concatenate([state.heading[1:], [o.heading for o in objects], parts.heading])
        size = np.concatenate([state.size[1:], np.array([[o.LENGTH, o.WIDTH] for o in objects]).reshape(-1, 2), parts.size[:, :2]])
        colors = [palette.vehicle_color(i) for i in state.track_ids[1:]] + [palette.ASPHALT] * len(objects)
        return Boxes(
            xy=frames.apply(to_ego, xy),
            yaw=frames.world_to_ego_heading(heading, state.heading[0]),
            length=size[:, 0],
            width=size[:, 1],
            height=np.concatenate([state.height[1:], np.full(len(objects), VEHICLE_HEIGHT), parts.size[:, 2]]),
            colors=np.concatenate([np.array(colors, np.uint8).reshape(-1, 3), parts.colors]),
            lamps=np.concatenate([_lamp_states(state)[1:], np.zeros((n_static, 3), bool)]),
            outlined=None if not len(parts.xy) else np.r_[np.ones(len(state.xy) - 1 + len(objects), bool), np.zeros(len(parts.xy), bool)],
        )

    def _pad_map(self, vmap: VectorMap) -> dict:
        m = self.config.max_map_elements
        if vmap.num_elements > m:
            if not self._warned_map_overflow:
                warnings.warn(f"{vmap.num_elements} map elements exceed max_map_elements={m}; keeping the nearest")
                self._warned_map_overflow = True
            nearest = np.argsort(np.linalg.norm(vmap.points, axis=-1).min(axis=1), kind="stable")[:m]
            vmap = VectorMap(vmap.points[nearest], vmap.classes[nearest], vmap.instance_ids[nearest])
        n = vmap.num_elements
        points = np.zeros((m, MAP_POINTS, 2), np.float32)
        points[:n] = vmap.points
        classes = np.zeros(m, np.int64)
        classes[:n] = vmap.classes
        ids = np.full(m, -1, np.int64)
        ids[:n] = vmap.instance_ids
        return {"points": points, "classes": classes, "instance_ids": ids, "mask": np.arange(m) < n}


def _lamp_states(state: WorldState) -> np.ndarray:
    """(V, 3) bool: left indicator, right indicator and brake lights lit, per vehicle."""
    lit = state.indicator_lit
    return np.stack([lit & (state.signal == signals.LEFT), lit & (state.signal == signals.RIGHT), state.braking], 1)


def idle_action(space: gym.Space):
    """A fixed, valid action: IDLE for meta-actions (keep lane and speed), zero otherwise."""
    if isinstance(space, spaces.Discrete):
        return 1
    return np.zeros(space.shape, space.dtype)


def _hand_ego_to_autopilot(sim) -> None:
    """Replace the controlled vehicle by an IDM/MOBIL vehicle in the same state and route."""
    ego = sim.vehicle
    auto = IDMVehicle(
        ego.road, ego.position, heading=ego.heading, speed=ego.speed,
        target_lane_index=getattr(ego, "target_lane_index", ego.lane_index),
        target_speed=getattr(ego, "target_speed", ego.speed), route=getattr(ego, "route", None),
    )
    sim.road.vehicles[sim.road.vehicles.index(ego)] = auto
    sim.controlled_vehicles = [auto]
    sim.action_type.controlled_vehicle = auto


def _pad(a: np.ndarray, n: int, fill=0) -> np.ndarray:
    """``a`` (k, ...) padded with ``fill`` to n rows."""
    out = np.full((n,) + a.shape[1:], fill, a.dtype)
    out[: len(a)] = a
    return out


def _pad_agents(agents, n: int) -> dict:
    pad = lambda a, fill=0: _pad(a, n, fill)
    return {
        "track_ids": pad(agents.track_ids, -1),
        "xy": pad(agents.xy),
        "heading": pad(agents.heading),
        "velocity": pad(agents.velocity),
        "size": pad(agents.size),
        "valid": pad(agents.valid, False),
    }
