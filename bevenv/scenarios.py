"""The stock highway-env layouts as bevenv scenarios.

Each scenario names the highway-env environment it wraps, the configuration bevenv changes
(10 Hz stepping, episode length, traffic), and where pedestrian crossings are painted
(highway-env has none; they go across the approaches of intersections and roundabout
entries, where a person would expect them).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
from gymnasium.envs.registration import load_env_creator
from highway_env.envs.merge_env import MergeEnv

from .gt_map import CrossingSite


@dataclass(frozen=True)
class Scenario:
    name: str
    highway_id: str  # a highway-env Gymnasium id, or an entry point "module:Class"
    config: dict[str, Any] = field(default_factory=dict)
    crossings: tuple[CrossingSite, ...] = ()

    @property
    def env_id(self) -> str:
        return f"bevenv/{self.name}-v0"

    def simulator_class(self) -> type:
        """The highway-env AbstractEnv subclass this scenario runs."""
        entry_point = self.highway_id if ":" in self.highway_id else gym.spec(self.highway_id).entry_point
        return load_env_creator(entry_point)


MERGE_SPEED_LIMIT = 30.0  # m/s: merge-v0's ego starts at 30 m/s, its traffic at 29-31.5 m/s


class MergeSimEnv(MergeEnv):
    """highway-env's merge-v0 with its lanes limited to the 30 m/s it starts everyone at.

    merge-v0 builds its lanes with ``StraightLane``'s default limit of 20 m/s, so an ego that
    keeps the traffic's (and its own initial) speed overspeeds by 10 m/s from the first step,
    and one that obeys the limit sheds 10 m/s among traffic at 30 m/s. highway-env's own newer
    merge variant (``MergeGenericEnv``) gives its lanes 30 m/s; so does this one. highway-env's
    IDM caps its desired speed at the lane's limit, so merge-v0's traffic also braked from its
    29-31.5 m/s to 20 m/s within 3 s; with 30 m/s lanes it keeps the speeds it is given.
    """

    def _make_road(self) -> None:
        super()._make_road()
        for lane in self.road.network.lanes_list():
            lane.speed_limit = MERGE_SPEED_LIMIT


_ROUNDABOUT_ENTRIES = tuple(CrossingSite((f"{d}er", f"{d}es", 0), from_end=4.0) for d in "senw")
_INTERSECTION_APPROACHES = tuple(CrossingSite((f"o{k}", f"ir{k}", 0), from_end=4.0) for k in range(4))

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("Highway", "highway-v0", {"vehicles_count": 20, "duration": 40}),
        Scenario("Merge", "bevenv.scenarios:MergeSimEnv"),  # merge-v0, lanes at 30 m/s
        Scenario("Roundabout", "roundabout-v0", {"duration": 20}, _ROUNDABOUT_ENTRIES),
        Scenario("Intersection", "intersection-v0", {"duration": 20}, _INTERSECTION_APPROACHES),
        # The one exception to DiscreteMetaAction: highway-env's racetrack only builds its
        # ego with continuous control (its vehicle factory rejects MDPVehicle), so it keeps
        # its own lateral-only ContinuousAction.
        Scenario("Racetrack", "racetrack-v0", {"duration": 30}),
        Scenario("Exit", "exit-v0", {"duration": 20}),
        Scenario("UTurn", "u-turn-v0", {"duration": 15}),
        # Generated road networks: episode seed s drives on the s-th map of the split
        # (bevenv.town.splits; modulo its size), unless highway_config or the reset options
        # name a map_seed. Train on Town, tune on TownVal, report on TownTest.
        Scenario("Town", "bevenv.town.sim:TownSimEnv", {"duration": 60, "map_split": "train"}),
        Scenario("TownVal", "bevenv.town.sim:TownSimEnv", {"duration": 60, "map_split": "val"}),
        Scenario("TownTest", "bevenv.town.sim:TownSimEnv", {"duration": 60, "map_split": "test"}),
    )
}


def get_scenario(name: str) -> Scenario:
    """Look a scenario up by name ("Roundabout") or id ("bevenv/Roundabout-v0")."""
    key = name.removeprefix("bevenv/").removesuffix("-v0")
    if key not in SCENARIOS:
        accepted = ", ".join(sorted(SCENARIOS))
        raise ValueError(f"unknown scenario {name!r}; accepted: {accepted}")
    return SCENARIOS[key]
