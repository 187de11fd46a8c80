"""The closed-loop runner: episodes, reference normalisation, latency, resume, summary, CLI, video."""

from __future__ import annotations

import argparse
import json
import math
import warnings

import numpy as np
import pytest

from bevenv.env import BevEnv
from bevenv.eval import closed_loop
from bevenv.eval.closed_loop import (
    EgoTracer,
    add_closed_loop_arguments,
    evaluate_closed_loop,
    format_closed_loop_table,
    run_closed_loop_command,
    summarize_closed_loop,
)
from bevenv.eval.video import record_video

ENV = {"image_size": [64, 48], "highway_config": {"vehicles_count": 8}}
STEPS = 12


def run(tmp_path, **kw):
    args = dict(episodes=1, steps=STEPS, out=tmp_path, env_kwargs=ENV, progress=False)
    args.update(kw)
    return evaluate_closed_loop(["Highway"], ["constant_velocity", "none"], **args)


def test_tracer_records_what_the_metrics_need():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = BevEnv("Highway", **ENV)
        _, info = env.reset(seed=0)
        tracer = EgoTracer(env)
        tracer.record(info)
        for _ in range(10):
            _, _, _, _, info = env.step(1)
            tracer.record(info)
    trace = tracer.trace()
    assert trace.num_steps == 11 and trace.others_xy.shape[:2] == (11, len(tracer.track_ids()))
    speed = trace.ego_speed
    assert trace.progress[0] == 0.0
    np.testing.assert_allclose(trace.progress[1:], speed[:-1] * 0.1, rtol=0.05)  # driving straight down its lane
    assert trace.corner_off_road.max() == 0.0 and not trace.ego_multi_lane.any()
    assert np.all(trace.speed_limit == 30.0)


def test_closed_loop_run_resume_and_summary(tmp_path, monkeypatch):
    result = run(tmp_path, latencies=["none", 300])
    keys = {(r["planner"], r["predictor"], r["latency"]) for r in result.records}
    assert keys == {("reference", "-", "none"), ("forecast", "constant_velocity", "none"),
                    ("forecast", "constant_velocity", "300ms"), ("forecast", "none", "none")}
    by = {(r["predictor"], r["latency"]): r for r in result.records}
    ref = by["-", "none"]
    assert ref["metrics"]["progress"] == 1.0 and ref["reference_progress_m"] is None
    for r in result.records:
        if r["planner"] != "reference":
            assert r["reference_progress_m"] == pytest.approx(ref["metrics"]["progress_m"])
            assert 0.0 <= r["metrics"]["score"] <= 1.0
    assert by["constant_velocity", "300ms"]["metrics"]["forecast_age_steps"] == 3.0
    assert by["constant_velocity", "none"]["metrics"]["forecast_age_steps"] == 0.0
    assert by["none", "none"]["metrics"]["forecast_age_steps"] is None
    assert "plan" in by["constant_velocity", "none"]["timings_ms"]
    # Resume: nothing left to run.
    monkeypatch.setattr(closed_loop, "run_closed_loop_episode", lambda *a, **k: pytest.fail("re-ran an episode"))
    again = run(tmp_path, latencies=["none", 300])
    assert len(again.records) == 4
    # A half-written tail is dropped and rerun; other settings are refused.
    monkeypatch.undo()
    path = tmp_path / "results.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:40])
    assert len(run(tmp_path, latencies=["none", 300]).records) == 4
    assert len(path.read_text().splitlines()) == 4
    with pytest.raises(ValueError, match="another output folder"):
        run(tmp_path, steps=STEPS + 1)
    table = format_closed_loop_table(result.summary)
    assert "reference" in table and "300ms" in table and "score" in table
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["kind"] == "closed_loop" and any(r["metric"] == "collision" for r in summary["rows"])


def test_summary_intervals_over_episodes():
    rec = lambda seed, score: {"scenario": "Highway", "planner": "forecast", "predictor": "cv", "latency": "none",
                               "seed": seed, "metrics": {"score": score}, "timings_ms": {"plan": 1.0}}
    rows = {r.metric: r for r in summarize_closed_loop([rec(0, 0.5), rec(1, 1.0)])}
    assert rows["score"].mean == 0.75 and rows["score"].n_episodes == 2 and rows["score"].ci95 > 0
    assert rows["collision"].n_episodes == 0 and math.isnan(rows["collision"].mean)
    assert rows["plan_ms"].mean == 1.0


def test_open_loop_results_are_refused(tmp_path):
    (tmp_path / "results.jsonl").write_text(json.dumps({"scenario": "Highway", "seed": 0, "predictor": "x"}) + "\n")
    with pytest.raises(ValueError, match="open-loop"):
        run(tmp_path)


def test_command_line_handler(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    for name, default in (("--scenarios", ["Highway"]), ("--predictors", ["constant_velocity"]), ("--episodes", 1),
                          ("--seed", 0), ("--steps", 5), ("--workers", 1), ("--out", str(tmp_path))):
        parser.add_argument(name, default=default)
    parser.add_argument("--quiet", action="store_true")
    add_closed_loop_arguments(parser)
    args = parser.parse_args(["--closed-loop", "--latency-ms", "200", "--quiet"])
    assert args.closed_loop and closed_loop.closed_loop_latencies(args) == ["none", "200.0"]
    assert run_closed_loop_command(args) == 0
    out = capsys.readouterr().out
    assert "200ms" in out and "results in" in out


def test_video_of_an_episode(tmp_path):
    path, book = record_video("Highway", "constant_velocity", seed=0, steps=4, latency=100, out=tmp_path / "v.mp4",
                              env_kwargs={"highway_config": {"vehicles_count": 5}})
    assert book["frames"] == 4 and path.exists()
    if path.suffix == ".mp4":
        import cv2

        cap = cv2.VideoCapture(str(path))
        ok, frame = cap.read()
        assert ok and frame.shape[0] >= 300


class BlindPerception:
    """A perception module that sees no map at all (lane following then falls back to its
    constant-velocity spread)."""

    name = "blind"

    def reset(self):
        pass

    def encode(self, cameras, ego_pose):
        return np.zeros((4, 8, 8), np.float32)

    def decode(self, bev):
        from bevenv.types import VectorMap

        return VectorMap.empty()


def test_a_perception_module_in_front_of_the_predictor(tmp_path):
    result = evaluate_closed_loop(["Highway"], ["lane_following"], episodes=1, steps=5, out=tmp_path, env_kwargs=ENV,
                                  progress=False, perception=BlindPerception(), latencies=["measured"])
    rec = [r for r in result.records if r["planner"] == "forecast"][0]
    assert rec["predictor"] == "lane_following@blind" and rec["map_source"] == "perception" and rec["latency"] == "measured"
    assert "encode" in rec["timings_ms"]
    with pytest.raises(ValueError, match="needs a perception"):
        evaluate_closed_loop(["Highway"], ["lane_following"], out=tmp_path / "x", map_source="perception")


def test_paired_difference_by_seed():
    rec = lambda scenario, seed, planner, value: {"scenario": scenario, "seed": seed, "planner": planner,
                                                 "metrics": {"score": value}}
    records = [rec("A", 0, "x", 1.0), rec("A", 1, "x", 0.5), rec("A", 2, "x", 0.0), rec("B", 0, "x", float("nan")),
               rec("A", 0, "y", 0.5), rec("A", 1, "y", 0.5), rec("A", 2, "y", 0.5), rec("B", 0, "y", 1.0),
               rec("A", 3, "y", 1.0)]
    d = closed_loop.paired_difference(records, "score", {"planner": "x"}, {"planner": "y"})
    # Pairs: A0 +0.5, A1 0, A2 -0.5 (B0 is NaN on x, A3 has no x): mean 0, sd 0.5, t(2) = 4.303.
    assert d.n_pairs == 3 and d.mean == pytest.approx(0.0)
    assert d.ci95 == pytest.approx(4.302653 * 0.5 / math.sqrt(3), rel=1e-5)


def test_a_junction_is_where_lanes_of_two_roads_overlap_not_a_joint_of_consecutive_lanes():
    from highway_env.road.lane import StraightLane

    from bevenv.eval.closed_loop import lane_contains, roads_under

    first, second = StraightLane([0, 0], [10, 0], width=4), StraightLane([10, 0], [20, 0], width=4)
    crossing = StraightLane([15, -10], [15, 10], width=4)
    lanes = [(("a", "b", 0), first), (("b", "c", 0), second), (("x", "y", 0), crossing)]
    joint = np.array([12.0, 0.0])  # 2 m into the second lane: highway-env's on_lane counts the first too
    assert first.on_lane(joint) and not lane_contains(first, joint)
    assert roads_under(lanes, joint) == {("b", "c")}
    assert roads_under(lanes, np.array([15.0, 1.0])) == {("b", "c"), ("x", "y")}  # the crossing: a junction
    assert roads_under(lanes, np.array([5.0, 2.5])) == set()  # beside the road


def test_trace_file_names_keep_their_fields_and_flatten_a_checkpoint_path():
    task = closed_loop.ClosedLoopTask("Roundabout", 0, 2000000, "pdm", "lane_following", "none", 100)
    assert closed_loop.trace_file_name(task) == "Roundabout_2000000_pdm_lane_following_none_reactive.npz"
    learned = closed_loop.ClosedLoopTask("TownTest", 0, 2000001, "pdm", "hivt:checkpoints/hivt-unc.pt", "300ms", 100)
    assert closed_loop.trace_file_name(learned) == "TownTest_2000001_pdm_hivt-checkpoints-hivt-unc.pt_300ms_reactive.npz"


def test_closed_loop_pairs_before_after_pairs_two_versions_by_seed():
    import runpy
    from pathlib import Path

    pairs = runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "closed_loop_pairs.py"))

    def record(seed: int, score: float, drivable: float) -> dict:
        metrics = {"score": score, "drivable_area_compliance": drivable, "progress": 0.9, "at_fault_collision": 0.0,
                   "ttc_within_bound": 1.0}
        return {"scenario": "TownTest", "seed": seed, "planner": "pdm", "predictor": "lane_following", "latency": "none",
                "agents": "reactive", "metrics": metrics}

    before = [record(1, 0.0, 0.0), record(2, 0.9, 1.0), record(3, 0.0, 0.0)]
    after = [record(1, 0.9, 1.0), record(2, 0.9, 1.0)]  # seed 3 not run again: not paired
    header, _, row = pairs["before_after"](before, after)
    assert header.split(" | ")[4:6] == ["drivable fails", "score"]
    cells = row.strip("| ").split(" | ")
    assert cells[:5] == ["pdm + lane_following", "reactive", "TownTest", "2", "1 -> 0"]
    assert cells[5] == "+0.450 ± 5.718"  # (0.9 + 0.0) / 2, the t interval of two pairs
