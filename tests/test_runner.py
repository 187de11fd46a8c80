"""Open-loop scoring (buffer, protocols, exclusions), the episode runner, resume, summary, CLI."""

from __future__ import annotations

import json
import math
import runpy
import warnings
from pathlib import Path

import numpy as np
import pytest

from bevenv import cli, frames
from bevenv import predictor as predictor_module
from bevenv.env import BevEnv
from bevenv.eval import runner
from bevenv.eval.forecasting import OpenLoopScorer, sample_means
from bevenv.eval.summary import format_table, mean_ci95, summarize
from bevenv.predictor import Predictor
from bevenv.types import FUTURE_STEPS, NUM_MODES, STEP_SECONDS, Forecast
from bevenv.world import WorldState

ROOT = Path(__file__).resolve().parents[1]
FAR = 1e3  # what an oracle writes where it does not know the future


def certain(n: int) -> np.ndarray:
    """All probability on mode 0, so a perfect forecast has zero Brier penalty too."""
    p = np.zeros((n, NUM_MODES), np.float32)
    p[:, 0] = 1.0
    return p


# ---------------------------------------------------------------------- synthetic scoring
def straight_states(num_states: int, lifetimes: dict[int, tuple[int, int]]) -> list[WorldState]:
    """Every vehicle drives along world +x at 10 m/s, vehicle v in lane y = 3.5 v; present on [first, last)."""
    states = []
    for t in range(num_states):
        ids = np.array(sorted(v for v, (a, b) in lifetimes.items() if a <= t < b), np.int64)
        xy = np.stack([t * 1.0 + 2.0 * ids, 3.5 * ids], axis=1).astype(np.float64)
        n = len(ids)
        states.append(WorldState(t, ids, xy, np.zeros(n), np.tile([10.0, 0.0], (n, 1)), np.tile([5.0, 2.0], (n, 1)), np.zeros(n, bool)))
    return states


def hand_forecast(state: WorldState, wrong: set[int] = frozenset()) -> Forecast:
    """The true future, worked by hand: with the ego heading along world +x, the ego frame at
    time t has x = world y - ego y and y = world x - ego x; each vehicle moves 1 m per step."""
    ego_x, ego_y = state.xy[0]
    k = np.arange(1, FUTURE_STEPS + 1)
    traj = np.stack([np.broadcast_to((state.xy[:, 1] - ego_y)[:, None], (len(state.track_ids), FUTURE_STEPS)),
                     (state.xy[:, 0] - ego_x)[:, None] + k], axis=-1)
    traj[np.isin(state.track_ids, list(wrong)), :, 1] += 50.0
    traj = np.repeat(traj[:, None], NUM_MODES, axis=1).astype(np.float32)
    return Forecast(state.track_ids, traj, certain(len(traj)))


def score(states, wrong=frozenset()):
    scorer = OpenLoopScorer()
    for s in states:
        scorer.add(s, {"p": hand_forecast(s, wrong)})
    return scorer.samples()


def test_perfect_forecasts_score_zero_and_incomplete_agents_are_excluded():
    # 80 states: predictions at t = 19..49 have 2 s of history and 3 s of future.
    # Vehicle 2 leaves at 60 (scorable t <= 29); vehicle 3 arrives at 10 (scorable t >= 29).
    states = straight_states(80, {0: (0, 80), 1: (0, 80), 2: (0, 60), 3: (10, 80)})
    samples = score(states)
    assert len(samples["p", "ego"]["minADE_6"]) == 31
    assert len(samples["p", "all"]["minADE_6"]) == 31 + 31 + 11 + 21
    for protocol in ("ego", "all"):
        for metric, values in samples["p", protocol].items():
            assert np.allclose(values, 0.0, atol=1e-4), (protocol, metric)


def test_leaver_is_excluded_not_scored_as_zero():
    # The leaver's forecasts are 50 m off: had it been scored after leaving, MR would show it.
    states = straight_states(80, {0: (0, 80), 1: (0, 80), 2: (0, 60)})
    samples = score(states, wrong={2})
    assert samples["p", "all"]["MR_6"].sum() == 11  # the 11 predictions with its full future
    assert len(samples["p", "all"]["MR_6"]) == 31 + 31 + 11


def test_ego_protocol_only_scores_the_ego():
    states = straight_states(60, {0: (0, 60), 1: (0, 60)})
    samples = score(states, wrong={1})
    assert len(samples["p", "ego"]["minFDE_6"]) == 60 - 49
    assert np.allclose(samples["p", "ego"]["minFDE_6"], 0.0, atol=1e-4)
    assert np.allclose(samples["p", "all"]["minFDE_6"].max(), 50.0, atol=1e-3)


def test_too_short_for_a_sample():
    samples = score(straight_states(49, {0: (0, 49)}))
    assert samples["p", "ego"] == {} and sample_means(samples["p", "ego"]) == {}


# ---------------------------------------------------------------------- predictors for runs
class ConstantVelocityStub(Predictor):
    name = "cv_stub"

    def predict(self, inputs):
        h = inputs.history
        rows = np.array([list(h.track_ids).index(i) for i in inputs.target_ids], np.int64)
        t = np.arange(1, FUTURE_STEPS + 1) * STEP_SECONDS
        traj = h.xy[rows, -1][:, None, None] + h.velocity[rows, -1][:, None, None] * t[:, None]
        traj = np.repeat(traj, NUM_MODES, axis=1).astype(np.float32)
        return Forecast(inputs.target_ids.copy(), traj, np.full((len(rows), NUM_MODES), 1 / NUM_MODES, np.float32))


class Oracle(Predictor):
    """Knows the recorded world states of the episode; the k-th call forecasts from state k."""

    name = "oracle"

    def __init__(self, states: list[WorldState]):
        self.states = states
        self.calls = 0

    def reset(self):
        self.calls = 0

    def predict(self, inputs):
        now = self.states[self.calls]
        self.calls += 1
        to_ego = frames.world_to_ego_matrix(now.xy[0], now.heading[0])
        traj = np.full((len(inputs.target_ids), FUTURE_STEPS, 2), FAR)
        for j, state in enumerate(self.states[now.step + 1: now.step + 1 + FUTURE_STEPS]):
            rows = state.index_of(inputs.target_ids)
            traj[rows >= 0, j] = frames.apply(to_ego, state.xy[rows[rows >= 0]])
        traj = np.repeat(traj[:, None], NUM_MODES, axis=1).astype(np.float32)
        return Forecast(inputs.target_ids.copy(), traj, certain(len(traj)))


def record_states(scenario: str, seed: int, steps: int) -> list[WorldState]:
    env = BevEnv(scenario)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, info = env.reset(seed=seed)
        states = [WorldState.from_dict(info["world_state"])]
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(1)
            states.append(WorldState.from_dict(info["world_state"]))
            if terminated or truncated:
                break
    return states


def test_oracle_scores_zero_in_a_real_rollout():
    states = record_states("Intersection", 3, 60)
    task = runner.EpisodeTask("Intersection", 0, 3, ("oracle", "cv_stub"), 60)
    records = runner.run_episode(task, {"oracle": Oracle(states), "cv_stub": ConstantVelocityStub()})
    by = {(r["predictor"], r["protocol"]): r for r in records}
    assert by["oracle", "ego"]["n_samples"] == len(states) - 49
    assert by["oracle", "all"]["n_samples"] >= by["oracle", "ego"]["n_samples"]
    for protocol in ("ego", "all"):
        assert all(abs(v) < 1e-3 for v in by["oracle", protocol]["metrics"].values())
        # Paired: both predictors are scored on the same targets.
        assert by["cv_stub", protocol]["n_samples"] == by["oracle", protocol]["n_samples"]
    assert set(by["oracle", "ego"]["timings_ms"]) == {"sim", "history", "map", "render", "encode", "decode", "predict"}


def test_an_intersection_episode_does_not_leak_into_the_next():
    # highway-env's intersection env rewrites IDMVehicle class constants at reset.
    task = runner.EpisodeTask("Roundabout", 0, 0, ("cv_stub",), 55)
    first = runner.run_episode(task, {"cv_stub": ConstantVelocityStub()})
    runner.run_episode(runner.EpisodeTask("Intersection", 0, 0, ("cv_stub",), 5), {"cv_stub": ConstantVelocityStub()})
    again = runner.run_episode(task, {"cv_stub": ConstantVelocityStub()})
    assert comparable(first) == comparable(again)


# ---------------------------------------------------------------------- runs, resume
def comparable(records):
    """Records without the wall-clock timings, in a fixed order."""
    return sorted((json.dumps({k: v for k, v in r.items() if k != "timings_ms"}, sort_keys=True) for r in records))


def small_eval(out: Path, **kwargs):
    kwargs = {"episodes": 2, "steps": 60, "progress": False, **kwargs}
    return runner.evaluate(["Roundabout"], [ConstantVelocityStub()], out=out, **kwargs)


def test_resume_runs_only_the_missing_episode(tmp_path, monkeypatch):
    full = small_eval(tmp_path / "full")
    assert {f.name for f in (tmp_path / "full").iterdir()} == {"results.jsonl", "summary.json", "summary.csv", ".lock"}
    lines = (tmp_path / "full" / "results.jsonl").read_text().splitlines(keepends=True)
    assert len(lines) == 4  # 2 episodes x 1 predictor x 2 protocols

    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "results.jsonl").write_text("".join(lines[:2]) + lines[2][: len(lines[2]) // 2])  # episode 0, then a torn line
    ran = []
    real = runner.run_episode
    monkeypatch.setattr(runner, "run_episode", lambda task, predictors: ran.append(task.seed) or real(task, predictors))
    resumed = small_eval(cut)
    assert ran == [1]
    assert comparable(resumed.records) == comparable(full.records)
    assert comparable(runner.read_records(cut / "results.jsonl")[0]) == comparable(full.records)

    ran.clear()
    small_eval(cut)  # nothing left to do
    assert ran == []


def test_resume_refuses_other_settings(tmp_path):
    small_eval(tmp_path, episodes=1, steps=30)
    with pytest.raises(ValueError, match="steps=30"):
        small_eval(tmp_path, episodes=1, steps=40)


def test_workers_give_the_same_records(tmp_path):
    one = small_eval(tmp_path / "one", workers=1)
    two = small_eval(tmp_path / "two", workers=2)
    assert comparable(one.records) == comparable(two.records)


def test_short_episodes_yield_no_samples(tmp_path):
    result = small_eval(tmp_path, episodes=1, steps=30)
    assert all(r["n_samples"] == 0 and r["metrics"] == {} for r in result.records)
    assert {r.metric for r in result.summary} == {f"{s}_ms" for s in ("sim", "history", "map", "render", "encode", "decode", "predict")}
    assert "-" in format_table(result.summary).splitlines()[2]


def test_unknown_names_list_what_is_accepted(tmp_path):
    with pytest.raises(ValueError, match="unknown scenario 'Moon'.*Roundabout"):
        runner.evaluate(["Moon"], [ConstantVelocityStub()], out=tmp_path)
    with pytest.raises(ValueError, match="unknown predictor 'nope'; available"):
        runner.evaluate(["Roundabout"], ["nope"], out=tmp_path)


# ---------------------------------------------------------------------- summary
def test_mean_and_t_interval():
    mean, half = mean_ci95([1.0, 2.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(4.302653 * 1.0 / math.sqrt(3), rel=1e-6)  # t(0.975, 2) = 4.3027
    assert math.isnan(mean_ci95([5.0])[1])


def test_summary_excludes_empty_episodes_from_metric_means():
    base = {"scenario": "S", "predictor": "p", "protocol": "ego", "timings_ms": {"predict": 1.0}}
    records = [
        {**base, "seed": 0, "n_samples": 3, "metrics": {"minADE_6": 1.0}},
        {**base, "seed": 1, "n_samples": 5, "metrics": {"minADE_6": 3.0}},
        {**base, "seed": 2, "n_samples": 0, "metrics": {}},
    ]
    rows = {r.metric: r for r in summarize(records)}
    assert (rows["minADE_6"].mean, rows["minADE_6"].n_episodes, rows["minADE_6"].n_samples) == (2.0, 2, 8)
    assert rows["predict_ms"].n_episodes == 3


# ---------------------------------------------------------------------- CLI and example
def test_cli_eval_writes_table_and_files(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(predictor_module, "_REGISTRY", dict(predictor_module._REGISTRY))
    predictor_module.register_predictor("cv_stub_cli", ConstantVelocityStub)
    out = tmp_path / "eval"
    code = cli.main(["eval", "--scenarios", "Roundabout", "--predictors", "cv_stub_cli", "--episodes", "1",
                     "--steps", "55", "--out", str(out), "--quiet"])
    assert code == 0
    table = capsys.readouterr().out
    assert "cv_stub_cli" in table and "minADE_6" in table and "Student-t" in table
    summary = json.loads((out / "summary.json").read_text())
    assert {row["protocol"] for row in summary["rows"]} == {"ego", "all"}
    assert (out / "summary.csv").read_text().startswith("scenario,predictor,protocol,metric,mean,ci95")
    assert cli.main(["eval", "--scenarios", "Roundabout", "--predictors", "missing", "--out", str(out)]) == 2
    assert "unknown predictor 'missing'" in capsys.readouterr().err


def test_example_predictor_evaluates(tmp_path, monkeypatch):
    monkeypatch.setattr(predictor_module, "_REGISTRY", dict(predictor_module._REGISTRY))
    example = runpy.run_path(str(ROOT / "examples" / "custom_predictor.py"))
    assert "braking" in predictor_module._REGISTRY
    result = runner.evaluate(["Roundabout"], ["braking"], episodes=1, steps=55, out=tmp_path, progress=False)
    samples = {r["protocol"]: r["n_samples"] for r in result.records}
    assert samples["ego"] == 56 - 49 and samples["all"] >= samples["ego"]
    assert isinstance(example["BrakingPredictor"](), Predictor)
