"""Turn indicators and brake lights: what every driver shows, and the intent behind it.

Each step, for every vehicle (the ego included):

- **route turn**: at the next node on its route where the road branches, the chosen road
  is compared with the straightest one on offer (headings 10 m into each); a chosen road
  more than TURN_ANGLE to the left or right of it is a turn (a junction turn, a roundabout
  exit, an off-ramp). ``next_turn`` is that turn whenever the vehicle has one ahead within
  ROUTE_LOOKAHEAD metres, signalled or not;
- **signal**: a lane change from the moment MOBIL (or the ego's meta-action) commits to it
  (the target lane differs from the current lane of the same road) until it is done; else
  the route turn, from ``signal_lead_time`` seconds before its node until the vehicle has left the
  chosen road's first lane (the junction connector, the exit lane). A ``signal_never_fraction`` of
  drivers never signal; a ``signal_late_fraction`` start ``signal_late_delay`` seconds late (and so signal
  a short lane change not at all);
- **braking**: deceleration above ``brake_threshold`` (m/s^2), or standing still;
- **lamp lit**: an active indicator blinks at ``signal_blink_hz``, lit for the first half of
  each period from the moment it is switched on.

Codes (int8), the same in ``info["world_state"]`` and in datasets:

| value | signal / next_turn |
|---|---|
| 0 | none (straight on, or nothing ahead) |
| 1 | left |
| 2 | right |

Driver styles are drawn per track from the episode's seed, so they are the
same in every process. Left and right are the driver's: highway-env's lateral axis points
to the driver's right, and its headings grow clockwise on its y-down screen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .frames import wrap_angle

NONE, LEFT, RIGHT = 0, 1, 2
PROMPT, LATE, NEVER = 0, 1, 2  # driver styles
TURN_ANGLE = np.deg2rad(15.0)  # chosen road this far off the straightest option: a turn
OPTION_PROBE = 10.0  # m into each option where its heading is taken
ROUTE_LOOKAHEAD = 150.0  # m: farthest a route turn is looked for
LANE_CHANGE_DONE = 0.5  # m from the target lane's centre where a lane change ends
STANDSTILL = 0.3  # m/s: slower than this (and not speeding up) the brake lights are on


@dataclass(frozen=True)
class SignalConfig:
    """How drivers signal; the env's ``signal_*`` and ``brake_threshold`` options."""

    signal_lead_time: float = 3.0  # s before a route turn's node that a prompt driver starts signalling
    signal_never_fraction: float = 0.2  # drivers who never signal
    signal_late_fraction: float = 0.2  # drivers who start signal_late_delay seconds late
    signal_late_delay: float = 2.0  # s
    brake_threshold: float = 1.0  # m/s^2 of deceleration
    signal_blink_hz: float = 1.5

    def validate(self) -> None:
        for name in ("signal_lead_time", "signal_late_delay", "brake_threshold"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("signal_never_fraction", "signal_late_fraction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a fraction in [0, 1], got {value!r}")
        if self.signal_never_fraction + self.signal_late_fraction > 1.0:
            raise ValueError(f"signal_never_fraction + signal_late_fraction must be <= 1, got {self.signal_never_fraction} + {self.signal_late_fraction}")
        if isinstance(self.signal_blink_hz, bool) or not isinstance(self.signal_blink_hz, (int, float, np.integer, np.floating)) or not self.signal_blink_hz > 0:
            raise ValueError(f"signal_blink_hz must be a number > 0, got {self.signal_blink_hz!r}")


@dataclass(frozen=True)
class VehicleSignals:
    """The signalling state of V vehicles at one step, in the order they were given."""

    signal: np.ndarray  # (V,) int8: NONE / LEFT / RIGHT, the indicator switched on
    indicator_lit: np.ndarray  # (V,) bool: the indicator's lamps are lit this step (blink phase)
    braking: np.ndarray  # (V,) bool: brake lights on
    next_turn: np.ndarray  # (V,) int8: NONE / LEFT / RIGHT, the route's next turn


@dataclass
class _Track:
    style: int
    change: tuple | None = None  # the lane change under way: (target lane, side, step it was committed)
    shown: int = NONE  # the indicator switched on
    since: int = 0  # step it was switched on: indicators start lit
    road: tuple | None = None  # the road it is on
    previous: tuple | None = None  # the road it came from


def _side(value: float) -> int:
    return RIGHT if value > 0 else LEFT


def lane_change(vehicle, under_way: tuple | None) -> tuple | None:
    """The lane change the vehicle is making: (target lane, side), or None. It starts when
    the target lane is another lane of the vehicle's road (MOBIL's decision, or the ego's
    meta-action) and lasts until the vehicle is within LANE_CHANGE_DONE of that lane's
    centre (highway-env switches its lane index halfway across)."""
    target, current = getattr(vehicle, "target_lane_index", None), getattr(vehicle, "lane_index", None)
    if target is None or current is None or target[:2] != current[:2]:
        return None
    if target[2] == current[2] and (under_way is None or under_way[0] != target):
        return None
    lateral = float(vehicle.road.network.get_lane(target).local_coordinates(vehicle.position)[1])
    if target[2] == current[2] and abs(lateral) < LANE_CHANGE_DONE:
        return None
    return target, _side(-lateral)  # right of the target lane's centre: going left


def route_turn(vehicle, network, previous: tuple[str, str] | None) -> tuple[int, float]:
    """(turn, metres to its node) of the first turn on the vehicle's route, counting the
    choice of the road it is on (``previous``: the road it came from; the distance is then
    <= 0); (NONE, inf) if there is none within ROUTE_LOOKAHEAD."""
    lane_index = getattr(vehicle, "lane_index", None)
    if lane_index is None:
        return NONE, np.inf
    here = lane_index[:2]
    ahead = [r[:2] for r in (getattr(vehicle, "route", None) or [])]
    roads = ahead[ahead.index(here):] if here in ahead else [here] + ahead  # highway-env pops roads as they are left
    lane = network.get_lane(lane_index)
    distance = -float(lane.local_coordinates(vehicle.position)[0])
    arrive = previous
    for i, road in enumerate(roads):
        if arrive is not None:
            turn = _turn_at(network, arrive, road)
            if turn != NONE:
                return turn, distance
        distance += lane.length if i == 0 else network.get_lane((*road, 0)).length
        if distance > ROUTE_LOOKAHEAD:
            break
        arrive = road
    return NONE, np.inf


def _turn_at(network, arrive: tuple[str, str], chosen: tuple[str, str]) -> int:
    """How the road ``chosen`` leaves the node where ``arrive`` ends, against the straightest
    road on offer there (U-turns back down ``arrive`` are no option)."""
    node = arrive[1]
    options = [dest for dest in network.graph.get(node, {}) if dest != arrive[0]]
    if chosen[0] != node or len(options) < 2:
        return NONE
    incoming = network.get_lane((*arrive, 0))
    heading_in = incoming.heading_at(incoming.length)

    def bend(dest: str) -> float:
        lane = network.get_lane((node, dest, 0))
        return float(wrap_angle(lane.heading_at(min(OPTION_PROBE, lane.length)) - heading_in))

    bends = {dest: bend(dest) for dest in options}
    straightest = min(bends.values(), key=abs)
    off = bends[chosen[1]] - straightest
    return NONE if abs(off) < TURN_ANGLE else _side(off)


class SignalTracker:
    """Per-track signalling memory over an episode (styles, lane changes under way)."""

    def __init__(self, config: SignalConfig, step_seconds: float):
        config.validate()
        self.config = config
        self.dt = step_seconds
        self._seed = 0
        self._tracks: dict[int, _Track] = {}

    def reset(self, seed: int) -> None:
        self._seed = int(seed)
        self._tracks = {}

    def _track(self, track_id: int) -> _Track:
        if track_id not in self._tracks:
            u = np.random.default_rng([self._seed, int(track_id)]).uniform()
            c = self.config
            style = NEVER if u < c.signal_never_fraction else LATE if u < c.signal_never_fraction + c.signal_late_fraction else PROMPT
            self._tracks[track_id] = _Track(style)
        return self._tracks[track_id]

    def update(self, step: int, vehicles: list, track_ids: np.ndarray, network) -> VehicleSignals:
        c = self.config
        n = len(vehicles)
        signal = np.zeros(n, np.int8)
        next_turn = np.zeros(n, np.int8)
        braking = np.zeros(n, bool)
        lit = np.zeros(n, bool)
        for row, (v, tid) in enumerate(zip(vehicles, track_ids)):
            track = self._track(int(tid))
            delay = c.signal_late_delay if track.style == LATE else 0.0
            change = lane_change(v, track.change)
            if change is None:
                track.change = None
            elif track.change is None or track.change[0] != change[0]:
                track.change = (*change, step)
            road = v.lane_index[:2] if getattr(v, "lane_index", None) else None
            if road != track.road:
                track.previous, track.road = track.road, road
            turn, distance = route_turn(v, network, track.previous)
            next_turn[row] = turn
            if track.style != NEVER:
                if track.change is not None and (step - track.change[2]) * self.dt >= delay:
                    signal[row] = track.change[1]
                elif turn != NONE and distance <= max(c.signal_lead_time - delay, 0.0) * max(float(v.speed), 1.0):
                    signal[row] = turn
            if signal[row] != track.shown:
                track.shown, track.since = int(signal[row]), step
            lit[row] = signal[row] != NONE and ((step - track.since) * self.dt * c.signal_blink_hz) % 1.0 < 0.5
            accel = float(getattr(v, "action", {}).get("acceleration", 0.0))
            braking[row] = accel < -c.brake_threshold or (abs(float(v.speed)) < STANDSTILL and accel <= 0.0)
        return VehicleSignals(signal, lit, braking, next_turn)
