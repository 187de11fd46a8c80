"""Simulator state as arrays: stable track ids, world-frame snapshots, agent histories.

``snapshot`` reads highway-env's vehicles once per step into a :class:`WorldState` (world
frame); :class:`History` keeps the last HISTORY_STEPS snapshots and cuts the ego-frame
:class:`AgentHistory` out of them. Everything downstream (maps, cameras, metrics) works
from these arrays, never from simulator objects.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields
from typing import Callable, ClassVar

import numpy as np

from . import frames
from .vehicle_types import DEFAULT_HEIGHT
from .work_zones import OUTLINE_POINTS
from .types import HISTORY_STEPS, AgentHistory


# Per-vehicle fields beyond highway-env's kinematics, and their values when not given.
_EXTRA_FIELDS = {"signal": (np.int8, 0), "indicator_lit": (bool, False), "braking": (bool, False),
                 "next_turn": (np.int8, 0), "category": (np.int8, 0), "height": (np.float64, DEFAULT_HEIGHT)}
# Per work zone (bevenv.work_zones): dtype and the shape of one row; none when not given.
_ZONE_FIELDS = {"zone_start": (np.float64, (2,)), "zone_end": (np.float64, (2,)), "zone_length": (np.float64, ()),
                "zone_width": (np.float64, ()), "zone_lane": (np.int8, ()), "zone_kind": (np.int8, ()),
                "zone_outline": (np.float64, (2 * OUTLINE_POINTS, 2))}


@dataclass(frozen=True)
class WorldState:
    """Every vehicle on the road at one step, world frame; row 0 is the ego.

    Every field is per vehicle (first axis V) except those in ``SCENE_FIELDS`` and the
    work zones' ``ZONE_FIELDS`` (first axis Z, one row per zone).
    """

    SCENE_FIELDS: ClassVar[tuple[str, ...]] = ("step",)
    ZONE_FIELDS: ClassVar[tuple[str, ...]] = tuple(_ZONE_FIELDS)

    step: int
    track_ids: np.ndarray  # (V,) int64, ascending: the ego (id 0) first
    xy: np.ndarray  # (V, 2) float64
    heading: np.ndarray  # (V,) float64, highway-env convention
    velocity: np.ndarray  # (V, 2) float64
    size: np.ndarray  # (V, 2) length, width
    crashed: np.ndarray  # (V,) bool
    # Intent cues (bevenv.signals has the codes: 0 none, 1 left, 2 right) and vehicle
    # categories (bevenv.vehicle_types); defaults when not given, so that states built
    # without them (tests, logs from older versions) still work.
    signal: np.ndarray | None = None  # (V,) int8: the turn indicator switched on
    indicator_lit: np.ndarray | None = None  # (V,) bool: its lamps lit this step (they blink)
    braking: np.ndarray | None = None  # (V,) bool: brake lights on
    next_turn: np.ndarray | None = None  # (V,) int8: the route's next turn, signalled or not
    category: np.ndarray | None = None  # (V,) int8: car, van, truck, bus
    height: np.ndarray | None = None  # (V,) m
    # Work zones (bevenv.work_zones), world frame: where each closure starts and ends on its
    # lane's centre, its length along the lane, the lane's width and index on its road
    # (highway-env's, 0 leftmost), CONES or BARRIERS, and the closed lane's outline (one
    # edge forward, the other back). No zones when not given.
    zone_start: np.ndarray | None = None  # (Z, 2)
    zone_end: np.ndarray | None = None  # (Z, 2)
    zone_length: np.ndarray | None = None  # (Z,) m
    zone_width: np.ndarray | None = None  # (Z,) m
    zone_lane: np.ndarray | None = None  # (Z,) int8
    zone_kind: np.ndarray | None = None  # (Z,) int8
    zone_outline: np.ndarray | None = None  # (Z, 2 * OUTLINE_POINTS, 2)

    def __post_init__(self):
        n = len(self.track_ids)
        for name, (dtype, value) in _EXTRA_FIELDS.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full(n, value, dtype))
        for name, (dtype, row) in _ZONE_FIELDS.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros((0,) + row, dtype))

    @classmethod
    def vehicle_fields(cls) -> tuple[str, ...]:
        """The names of the per-vehicle fields (first axis V)."""
        return tuple(f.name for f in fields(cls) if f.name not in cls.SCENE_FIELDS + cls.ZONE_FIELDS)

    @property
    def num_vehicles(self) -> int:
        return len(self.track_ids)

    @property
    def num_zones(self) -> int:
        return len(self.zone_length)

    def as_dict(self, pad_to: int | None = None, zones_pad_to: int | None = None) -> dict:
        """Plain arrays (for ``info``, where Gymnasium compares and vector envs stack them).

        With ``pad_to``, every per-vehicle array (first axis = number of vehicles) is padded
        to that many rows (track id -1, zeros elsewhere) and ``count`` says how many are
        real, so states with different numbers of vehicles have one shape; likewise the
        zone arrays to ``zones_pad_to`` rows, ``zone_count`` real.
        """
        out = {"count": np.int64(self.num_vehicles), "zone_count": np.int64(self.num_zones)}
        for f in fields(self):
            value = getattr(self, f.name)
            zone = f.name in self.ZONE_FIELDS
            rows, limit = (self.num_zones, zones_pad_to) if zone else (self.num_vehicles, pad_to)
            if limit is not None and f.name not in self.SCENE_FIELDS:
                if rows > limit:
                    option = "max_work_zones" if zone else "max_world_vehicles"
                    raise ValueError(f"{rows} {'work zones' if zone else 'vehicles'} exceed {option}={limit}: raise that env option")
                padded = np.full((limit,) + value.shape[1:], -1 if f.name == "track_ids" else 0, value.dtype)
                padded[:rows] = value
                value = padded
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "WorldState":
        """The state back from :meth:`as_dict` (padded or not); extra per-vehicle fields
        and zones missing from older records take their defaults."""
        n = int(data["count"]) if "count" in data else len(data["track_ids"])
        z = int(data["zone_count"]) if "zone_count" in data else None
        values = {}
        for f in fields(cls):
            if f.name not in data and (f.name in _EXTRA_FIELDS or f.name in _ZONE_FIELDS):
                continue
            value = data[f.name]
            values[f.name] = value if f.name in cls.SCENE_FIELDS else value[:z] if f.name in _ZONE_FIELDS else value[:n]
        return cls(**values)

    @property
    def ego_pose(self) -> np.ndarray:
        return np.array([self.xy[0, 0], self.xy[0, 1], self.heading[0]])

    def index_of(self, track_ids: np.ndarray) -> np.ndarray:
        """Row of each track id in this state, -1 where absent."""
        pos = np.minimum(np.searchsorted(self.track_ids, track_ids), len(self.track_ids) - 1)
        return np.where(self.track_ids[pos] == track_ids, pos, -1)


class TrackIds:
    """Stable integer ids for simulator vehicles over an episode; the ego is 0."""

    def __init__(self):
        self._ids: dict[object, int] = {}

    def reset(self, ego: object) -> None:
        self._ids = {ego: 0}

    def __call__(self, vehicle: object) -> int:
        # Keyed by the object itself (not id()), so a freed vehicle's address is never reused.
        if vehicle not in self._ids:
            self._ids[vehicle] = len(self._ids)
        return self._ids[vehicle]


def snapshot(step: int, ego, vehicles, track_ids: TrackIds,
             extras: Callable[[list, np.ndarray], dict[str, np.ndarray]] | None = None) -> WorldState:
    """The vehicles as arrays, the ego first. ``extras`` gives per-vehicle fields beyond
    the kinematics (intent cues, categories) and may resize vehicles, so it runs first."""
    others = [v for v in vehicles if v is not ego]
    ordered = [ego] + sorted(others, key=track_ids)
    ids = np.array([track_ids(v) for v in ordered], np.int64)
    more = extras(ordered, ids) if extras is not None else {}
    return WorldState(
        step=step,
        track_ids=ids,
        xy=np.array([v.position for v in ordered], np.float64).reshape(-1, 2),
        heading=np.array([v.heading for v in ordered], np.float64),
        velocity=np.array([v.velocity for v in ordered], np.float64).reshape(-1, 2),
        size=np.array([[v.LENGTH, v.WIDTH] for v in ordered], np.float64).reshape(-1, 2),
        crashed=np.array([bool(v.crashed) for v in ordered]),
        **more,
    )


class History:
    """The last ``steps`` world states."""

    def __init__(self, steps: int = HISTORY_STEPS):
        self.steps = steps
        self._states: deque[WorldState] = deque(maxlen=steps)

    def reset(self) -> None:
        self._states.clear()

    def append(self, state: WorldState) -> None:
        self._states.append(state)

    @property
    def current(self) -> WorldState:
        return self._states[-1]

    def select_agents(self, max_agents: int, radius: float) -> np.ndarray:
        """Track ids of the ego and up to max_agents - 1 nearest vehicles within radius."""
        now = self.current
        dist = np.linalg.norm(now.xy - now.xy[0], axis=1)
        others = np.flatnonzero((dist <= radius) & (np.arange(len(dist)) > 0))
        others = others[np.argsort(dist[others], kind="stable")][: max_agents - 1]
        return now.track_ids[np.r_[0, others].astype(np.int64)]

    def agent_history(self, track_ids: np.ndarray) -> AgentHistory:
        """Histories of the given tracks in the current ego frame (oldest step first)."""
        track_ids = np.asarray(track_ids, np.int64)
        states = list(self._states)
        now = states[-1]
        # One sorted key over all stored steps (ids ascend within a step), one search.
        counts = [len(s.track_ids) for s in states]
        key = np.repeat(np.arange(len(states), dtype=np.int64), counts) << 32 | np.concatenate([s.track_ids for s in states])
        query = np.arange(len(states), dtype=np.int64)[None, :] << 32 | track_ids[:, None]
        pos = np.minimum(np.searchsorted(key, query), len(key) - 1)
        found = key[pos] == query  # (n, stored steps)
        rows = pos[found]
        to_ego = frames.world_to_ego_matrix(now.xy[0], now.heading[0])
        n, t = len(track_ids), self.steps
        valid = np.zeros((n, t), bool)
        valid[:, t - len(states):] = found  # steps before the first stored one stay invalid
        xy = np.zeros((n, t, 2), np.float32)
        heading = np.zeros((n, t), np.float32)
        velocity = np.zeros((n, t, 2), np.float32)
        xy[valid] = frames.apply(to_ego, np.concatenate([s.xy for s in states])[rows])
        heading[valid] = frames.world_to_ego_heading(np.concatenate([s.heading for s in states])[rows], now.heading[0])
        velocity[valid] = frames.rotate(to_ego, np.concatenate([s.velocity for s in states])[rows])
        now_rows = now.index_of(track_ids)
        size = np.where((now_rows >= 0)[:, None], now.size[np.maximum(now_rows, 0)], 0.0)
        return AgentHistory(track_ids, xy, heading, velocity, size.astype(np.float32), valid)
