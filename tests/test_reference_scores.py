"""What kept the privileged reference below nuPlan's 0.85: each cause, fixed where it lay."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from bevenv.agents.planners import ReferencePlanner, RouteProvider, straight_route
from bevenv.agents.planners.route import ROUTE_BACK, ROUTE_POINTS, ROUTE_SPACING
from bevenv.env import BevEnv
from bevenv.eval.closed_loop import ClosedLoopTask, run_closed_loop_episode

SMALL = {"image_size": [64, 48]}


def reference_episode(scenario: str, seed: int, steps: int) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_closed_loop_episode(ClosedLoopTask(scenario, 0, seed, "reference", "-", "none", steps, SMALL), {})


def test_merge_lanes_are_limited_to_the_speed_everyone_starts_at():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = BevEnv("Merge", **SMALL)
        env.reset(seed=0)
    sim = env.simulator
    assert {lane.speed_limit for lane in sim.road.network.lanes_list()} == {sim.vehicle.speed} == {30.0}
    env.close()
    # merge-v0's 20 m/s lanes: 10 m/s over from the first step, compliance 0.0.
    assert reference_episode("Merge", 0, 20)["metrics"]["speed_limit_compliance"] == pytest.approx(1.0)


# ---------------------------------------------------------------------- planner scenes (ego frame)
def scene(speed: float, others=(), **route) -> dict:
    """The ego at ``speed`` heading forward on a straight route; others as (x, y, vx, vy)."""
    n, t = 1 + len(others), 20
    xy, velocity = np.zeros((n, t, 2)), np.zeros((n, t, 2))
    velocity[0, :, 1] = speed
    heading = np.full((n, t), math.pi / 2)
    for i, (x, y, vx, vy) in enumerate(others, start=1):
        back = 0.1 * (np.arange(t) - t + 1)
        xy[i] = np.stack([x + vx * back, y + vy * back], -1)
        velocity[i] = vx, vy
        heading[i] = math.atan2(vy, vx)
    agents = {"track_ids": np.arange(n), "xy": xy, "heading": heading, "velocity": velocity,
              "size": np.tile([5.0, 2.0], (n, 1)), "valid": np.ones((n, t), bool)}
    return {"agents": agents, "ego_pose": np.zeros(3), "route": {**straight_route(), "speed_limit": 10.0, **route}}


def junction_flags(start_y: float, end_y: float) -> np.ndarray:
    y = np.arange(ROUTE_POINTS) * ROUTE_SPACING - ROUTE_BACK  # the route's points, ego frame
    return (y >= start_y) & (y <= end_y)


# A car from the left at 8 m/s that enters the ego's corridor (half its length + the ego's
# half width + 0.3 m = 3.8 m from the path) at y = 23 after 2.5 s and leaves it after 3.45 s;
# the ego at 8 m/s would be there (front at 23 - 1) after 2.25 s.
CROSSING = (-3.8 - 8.0 * 2.5, 23.0, 8.0, 0.0)


def test_the_reference_waits_at_a_junction_entry_not_at_the_conflict_point():
    planner = ReferencePlanner()
    inside = planner.act(scene(8.0, [CROSSING]), None)  # no junction known: it yields at the conflict
    assert inside[-1, 1] > 16.0  # its centre past y = 16 after 4 s, still rolling towards y = 23 - 4.5
    waits = planner.act(scene(8.0, [CROSSING], junction=junction_flags(16.0, 30.0)), None)
    assert waits[-1, 3] < 1.0 and waits[-1, 1] + 2.5 <= 16.0  # all but stopped, its front before the junction
    # Once inside, it yields at the conflict point as before; with nobody coming it drives on.
    already_in = planner.act(scene(8.0, [CROSSING], junction=junction_flags(-4.0, 30.0)), None)
    assert already_in == pytest.approx(inside)
    free = planner.act(scene(8.0, junction=junction_flags(16.0, 30.0)), None)
    assert free[-1, 3] > 8.0


def test_the_reference_enters_a_slower_lane_at_its_limit():
    """10 m/s, the route's lane 25 m ahead limited to 5 m/s: braking at 1.5 m/s^2 from
    sqrt(5^2 + 2 * 1.5 * 25) = 10 m/s on, it crosses into it at about 5 m/s (5.5: the tracker-free
    plan still lags its cap a little); without the limits ahead, at 10 m/s."""
    limits = np.where(np.arange(ROUTE_POINTS) * ROUTE_SPACING - ROUTE_BACK < 25.0, 10.0, 5.0).astype(np.float32)
    planner = ReferencePlanner()
    for route, bound in (({}, (9.5, 10.5)), ({"speed_limits": limits}, (4.5, 6.0))):
        plan = planner.act(scene(10.0, **route), None)
        at_joint = float(np.interp(25.0, plan[:, 1], plan[:, 3]))
        assert bound[0] < at_joint < bound[1], (route.keys(), at_joint)


def test_intersection_seed_that_collided_now_waits_at_the_entry():
    """Seed 2000007: the reference, yielding inside the junction to oncoming traffic, crept
    into the crossing lane and was hit at the front by a car from the left (step 74, at
    fault). It now waits before the junction until it can cross without stopping in it."""
    metrics = reference_episode("Intersection", 2000007, 80)["metrics"]
    assert metrics["at_fault_collision"] == 0.0 and metrics["ttc_within_bound"] == 1.0


def test_the_route_carries_junctions_and_speed_limits_ahead():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = BevEnv("Intersection", action="trajectory", **SMALL)
        env.reset(seed=2000000)
        route = RouteProvider()(env)
    ego = env.simulator.vehicle
    to_end = ego.lane.length - float(ego.lane.local_coordinates(ego.position)[0])  # to the approach's end
    first = int(np.argmax(route["junction"])) * ROUTE_SPACING - ROUTE_BACK
    assert route["junction"].any() and first == pytest.approx(to_end, abs=1.0)
    env.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = BevEnv("TownTest", action="trajectory", **SMALL)
        env.reset(seed=2000000)  # a 15 m/s road into an 8.3 m/s junction lane, 50 m on
        route = RouteProvider()(env)
    limits = route["speed_limits"]
    assert limits[int(ROUTE_BACK / ROUTE_SPACING)] == pytest.approx(route["speed_limit"])
    lane_limits = {np.float32(lane.speed_limit) for lane in env.simulator.road.network.lanes_list()}
    assert set(limits.tolist()) <= lane_limits and limits.min() < limits[int(ROUTE_BACK / ROUTE_SPACING)]
    env.close()
