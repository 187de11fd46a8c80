"""What kept the privileged reference below nuPlan's 0.85: each cause, fixed where it lay."""

from __future__ import annotations

import warnings

import pytest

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
