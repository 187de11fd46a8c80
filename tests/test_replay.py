"""Non-reactive agents (bevenv.replay): the other vehicles replay the reference's logged rollout."""

import warnings

import numpy as np
import pytest

from bevenv import replay
from bevenv.agents.planners import ActionSpec, RouteProvider, make_planner
from bevenv.agents.planners.trajectory import path_trajectory, route_path
from bevenv.env import BevEnv
from bevenv.eval.closed_loop import EgoTracer, evaluate_closed_loop, format_closed_loop_table
from bevenv.eval.metrics.closed_loop import episode_collisions
from bevenv.eval.metrics.closed_loop.collision import CollisionType
from bevenv.replay import AgentState

pytestmark = pytest.mark.filterwarnings("ignore")
STEP = 0.1


@pytest.fixture(autouse=True)
def fresh_logs():
    """Tests below edit or count cached logs: each starts and ends with an empty cache."""
    replay._LOGS.clear()
    yield
    replay._LOGS.clear()


def at_speed(obs: dict, routes: RouteProvider, env: BevEnv, speed: float) -> np.ndarray:
    """A trajectory along the route at a constant speed, blind to every other vehicle."""
    path = route_path({**obs, "route": routes(env)})
    s0 = float(path.project(np.zeros(2))[0])
    return path_trajectory(path, s0 + speed * STEP * np.arange(1, 41), np.full(40, speed))


def straight(speed: float) -> np.ndarray:
    k = np.arange(1, 41) * STEP
    return np.stack([np.zeros(40), speed * k, np.full(40, np.pi / 2), np.full(40, speed)], 1)


def others(world_state: dict) -> dict[int, np.ndarray]:
    ids, xy = np.asarray(world_state["track_ids"]), np.asarray(world_state["xy"])
    return {int(i): xy[j] for j, i in enumerate(ids) if i > 0}


def rollout(env: BevEnv, seed: int, steps: int, drive) -> list[dict]:
    obs, info = env.reset(seed=seed)
    states = [info["world_state"]]
    for _ in range(steps):
        obs, _, _, _, info = env.step(drive(obs))
        states.append(info["world_state"])
    return states


def reference_driver(env: BevEnv):
    planner, routes = make_planner("reference"), RouteProvider()
    planner.setup(ActionSpec.from_env(env))
    planner.reset()
    return lambda obs: planner.act({**obs, "route": routes(env)}, None)


def test_replayed_agents_follow_the_log_whatever_the_ego_does():
    # Intersection: highway-env spawns vehicles during the episode; they must enter at the log's steps.
    env = BevEnv("Intersection", action="trajectory", agents="non_reactive")
    routes = RouteProvider()
    states = rollout(env, 0, 30, lambda obs: at_speed(obs, routes, env, 8.0))
    log = env._replay.log
    assert len({len(log.at(k)) for k in range(31)}) > 1, "no vehicle entered the road in the log: the test covers nothing"
    for k, state in enumerate(states):
        seen = others(state)
        assert sorted(seen) == sorted(log.at(k)), k
        for track, xy in seen.items():
            np.testing.assert_array_equal(xy, log.at(k)[track].position)
    # the ego did drive otherwise: blind at 8 m/s, where the reference yields at the junction
    assert np.linalg.norm(np.asarray(states[-1]["xy"])[0] - log.ego[30][:2]) > 2.0


@pytest.mark.parametrize("scenario, seed, steps", [
    ("Intersection", 1, 40),
    # work zones that take vehicles off the road at reset (the replay once started before them
    # and refused this seed: "the logged rollout does not start from this episode's traffic")
    ("TownTest", 2000002, 10),
])
def test_the_reference_among_replayed_agents_reproduces_the_log_exactly(scenario, seed, steps):
    reactive = BevEnv(scenario, action="trajectory")
    logged = rollout(reactive, seed, steps, reference_driver(reactive))
    env = BevEnv(scenario, action="trajectory", agents="non_reactive")
    replayed = rollout(env, seed, steps, reference_driver(env))
    assert scenario != "TownTest" or env.work_zones, "no work zone: the Town case covers nothing"
    for k, (a, b) in enumerate(zip(logged, replayed)):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=f"step {k}, {key}")
    ego = np.array([np.r_[s["xy"][0], s["heading"][0], np.linalg.norm(s["velocity"][0])] for s in replayed])
    np.testing.assert_allclose(ego, np.array(env._replay.log.ego[: steps + 1]), rtol=0, atol=1e-12)


def test_a_collision_into_a_replayed_vehicle_is_the_egos_fault():
    env = BevEnv("Highway", action="trajectory", agents="non_reactive")
    obs, info = env.reset(seed=0)
    tracer = EgoTracer(env)
    tracer.record(info)
    for _ in range(70):  # 40 m/s straight ahead: the replayed traffic ahead does not make way
        obs, _, terminated, _, info = env.step(straight(40.0))
        tracer.record(info)
        if terminated:
            break
    assert info["crashed"]
    collisions = episode_collisions(tracer.trace())
    assert [(c.type, c.at_fault) for c in collisions] == [(CollisionType.ACTIVE_FRONT, True)]


def test_a_replayed_vehicle_running_into_the_ego_is_detected_and_not_its_fault():
    env = BevEnv("Highway", action="trajectory", agents="non_reactive")
    obs, info = env.reset(seed=0)
    log = env._replay.log
    log.at(40)
    ego = env.simulator.vehicle
    start, lane = np.array(ego.position), tuple(ego.lane_index)
    for k in range(1, 41):  # track 1 rewritten: from 25 m behind the ego in its lane, at 35 m/s
        position = start + [-25.0 + 35.0 * STEP * k, 0.0]
        log.states[k][1] = AgentState(position, 0.0, 35.0, 5.0, 2.0, lane, lane, None, 0.0, 0.0, False)
    tracer = EgoTracer(env)
    tracer.record(info)
    for _ in range(40):
        obs, _, terminated, _, info = env.step(straight(float(ego.speed)))
        tracer.record(info)
        if terminated:
            break
    collisions = episode_collisions(tracer.trace())
    assert info["crashed"] and len(collisions) == 1
    assert collisions[0].type == CollisionType.ACTIVE_REAR and not collisions[0].at_fault
    assert tracer.track_ids()[collisions[0].track] == 1


def test_the_agent_mode_is_checked():
    with pytest.raises(ValueError, match=r"agents must be one of \['reactive', 'non_reactive'\], got 'replay'"):
        BevEnv("Highway", agents="replay")
    with pytest.raises(ValueError, match="needs substeps=1"):
        BevEnv("Highway", agents="non_reactive", substeps=2)
    with pytest.raises(ValueError, match=r"call reset\(seed=<int>\)"):
        BevEnv("Highway", agents="non_reactive", action="trajectory").reset()


def test_the_log_is_rolled_out_once_per_seed_and_process():
    env = BevEnv("Highway", action="trajectory", agents="non_reactive")
    env.reset(seed=3)
    first = env._replay.log
    env.reset(seed=3)
    assert env._replay.log is first and len(replay._LOGS) == 1
    env.reset(seed=4)
    assert env._replay.log is not first and len(replay._LOGS) == 2


def test_closed_loop_run_reports_both_agent_modes(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = evaluate_closed_loop(["Highway"], ["constant_velocity"], planners=["pdm"], episodes=1, steps=12,
                                      seed=5, out=tmp_path, progress=False, agents=["reactive", "non_reactive"])
    by = {(r["planner"], r["agents"]): r for r in result.records}
    assert sorted(by) == [("pdm", "non_reactive"), ("pdm", "reactive"), ("reference", "non_reactive"), ("reference", "reactive")]
    assert by["pdm", "non_reactive"]["agents_log"] == {"planner": "reference", "agents": "reactive"}
    assert by["pdm", "reactive"]["agents_log"] is None
    # the reference among replayed agents drives the log itself: the same metrics as among reactive ones
    assert by["reference", "non_reactive"]["metrics"] == by["reference", "reactive"]["metrics"]
    assert {(r.planner, r.agents) for r in result.summary} == set(by)
    assert "non_reactive" in format_closed_loop_table(result.summary)
    with pytest.raises(ValueError, match="agents must be a non-empty list"):
        evaluate_closed_loop(["Highway"], ["none"], episodes=1, steps=2, out=tmp_path / "b", progress=False, agents=["both"])
