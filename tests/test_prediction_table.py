"""The paper table's machinery: per-episode scores, plan, resume and provenance, the report's
statistics and targets (synthetic records worked by hand; training runs live in test_hivt)."""

import json
import os

import numpy as np
import pytest

from bevenv.agents.predictors.hivt.data import Sample
from bevenv.eval import prediction_report as report
from bevenv.eval.prediction_table import (ROWS, Run, TablePlan, _claim, build, plan_runs, run_dir_of, score_episodes,
                                          training_subset)
from bevenv.predictor import Predictor
from bevenv.types import FUTURE_STEPS, HISTORY_STEPS, NUM_MODES, Forecast


class AtTheOrigin(Predictor):
    """Every mode stays at the ego-frame origin: an agent whose future ends (3, 4) m away has FDE 5."""

    name = "at_origin"

    def predict(self, inputs):
        n = len(inputs.target_ids)
        return Forecast(inputs.target_ids, np.zeros((n, NUM_MODES, FUTURE_STEPS, 2)), np.full((n, NUM_MODES), 1 / NUM_MODES))


def sample(episode, scenario, n_scored, n_agents=4):
    ids = np.arange(n_agents)
    scored = np.zeros(n_agents, bool)
    scored[:n_scored] = True
    agents = {"track_ids": ids, "xy": np.zeros((n_agents, HISTORY_STEPS, 2)), "heading": np.zeros((n_agents, HISTORY_STEPS)),
              "velocity": np.zeros((n_agents, HISTORY_STEPS, 2)), "size": np.ones((n_agents, 2)),
              "valid": np.ones((n_agents, HISTORY_STEPS), bool)}
    future = np.tile(np.array([3.0, 4.0]), (n_agents, FUTURE_STEPS, 1))
    return Sample(scenario, episode, 20, agents, future, np.ones((n_agents, FUTURE_STEPS), bool), None, None, scored, scored)


def test_scores_are_summed_per_episode_and_protocol():
    samples = [sample("TownTest-1.npz", "TownTest", 2), sample("TownTest-1.npz", "TownTest", 3),
               sample("Roundabout-0.npz", "Roundabout", 1), sample("Roundabout-2.npz", "Roundabout", 0)]
    scores = score_episodes(AtTheOrigin(), samples)
    by_name = {e["episode"]: e for e in scores["all"]}
    assert sorted(by_name) == ["Roundabout-0.npz", "TownTest-1.npz"]  # an episode with no scored agent is absent
    assert by_name["TownTest-1.npz"]["n"] == 5 and by_name["TownTest-1.npz"]["minFDE_6"] == pytest.approx(25.0)
    assert by_name["TownTest-1.npz"]["scenario"] == "Town" and by_name["Roundabout-0.npz"]["minADE_6"] == pytest.approx(5.0)
    assert [e["n"] for e in scores["ego"]] == [1, 2]  # row 0 (the ego) once per scored frame
    assert by_name["TownTest-1.npz"]["MR_6"] == 5  # every agent a miss (5 m > 2 m)


def test_training_subsets_are_nested_per_scenario_and_keep_each_scenario():
    samples = [sample(f"{s}-{i}.npz", s, 1) for s in ("Town", "Roundabout") for i in range(16) for _ in range(2)]
    quarter, half = training_subset(samples, 1 / 4), training_subset(samples, 1 / 2)
    episodes = lambda subset, s: {x.episode for x in subset if x.scenario == s}
    assert len(episodes(quarter, "Town")) == 4 and len(episodes(half, "Roundabout")) == 8
    assert episodes(quarter, "Town") <= episodes(half, "Town") and len(quarter) == 16  # whole episodes
    assert len(episodes(training_subset(samples, 1 / 100), "Town")) == 1
    assert training_subset(samples, 1 / 4) == quarter and training_subset(samples, 1.0) is samples


def record(row, seed, fdes, counts=(2, 1, 3), scenarios=("Town", "Town", "Roundabout"), epochs=None, val=None):
    """Per-episode sums whose per-agent minFDE_6 is ``fdes[e]`` in episode e; ``val`` the run's best validation minFDE_6."""
    entries = lambda: [{"episode": f"ep{e}", "scenario": scenarios[e], "n": counts[e],
                        **{m: fdes[e] * counts[e] * (0.5 if m == "minADE_6" else 1.0) for m in ("minADE_6", "minFDE_6")},
                        "MR_6": 0.0} for e in range(len(counts))]
    train = {"epochs": epochs[0], "best_epoch": epochs[1], "stopped_early": True} if epochs else {"steps": 5}
    if val is not None:
        train["best_val_minFDE6"] = val
    return {"row": row, "seed": seed, "train": train, "episodes": {"all": entries(), "ego": entries()}}


def fixture_results():
    references = {"constant_velocity": record("constant_velocity", 0, (9.0, 9.0, 9.0)),
                  "lane_following": record("lane_following", 0, (4.0, 4.0, 4.0))}
    results = {
        (1.0, None, "gt-map"): [record("gt-map", s, (2.0, 2.0, 2.0), epochs=(12, 9)) for s in range(3)],
        (1.0, "streammapnet", "baseline"): [record("baseline", s, (3.0, 3.0 + s / 10, 3.0), val=2.9) for s in range(3)],
        (1.0, "streammapnet", "bev"): [record("bev", s, (2.5, 2.5 + s / 10, 2.5), val=2.4 + s / 10) for s in range(3)],
        (1.0, "streammapnet", "unc"): [record("unc", s, (2.6, 3.4 + s / 10, 3.0), val=2.7) for s in range(3)],
    }
    return results, references


def test_rows_are_agent_weighted_means_over_seeds_with_the_epochs():
    results, references = fixture_results()
    table = report.format_rows(results, references, "all")
    assert "| — | gt-map | 3 | 12.0/9.0*, 12.0/9.0*, 12.0/9.0* | 1.000 ± 0.000 | 2.000 ± 0.000 |" in table
    # baseline seed s: (2 x 3 + 1 x (3 + s/10) + 3 x 3) / 6 -> 3 + s/60: mean 3.0167, std 0.0136
    assert "| streammapnet | baseline | 3 | 5 steps, 5 steps, 5 steps |" in table and "3.017 ± 0.014" in table
    assert "| — | lane following (GT map) | — | — |" in table


def test_comparisons_bold_a_real_difference_and_say_no_difference_otherwise():
    results, references = fixture_results()
    lines = report.format_comparisons(results, references, "all").splitlines()
    bev_vs_base = next(line for line in lines if line.startswith("| streammapnet bev | streammapnet baseline |"))
    # bev is 0.5 m better on every agent of every seed: exactly -0.5 / (3 + s/60) on average, bold
    assert "**-16.6% [-16." in bev_vs_base
    unc_vs_base = next(line for line in lines if line.startswith("| streammapnet unc | streammapnet baseline |"))
    # unc: -0.4 on two agents, +0.4 on one, 0 on three: +-0 overall, and the interval holds 0
    assert "| no difference (" in unc_vs_base and "**" not in unc_vs_base.split("|")[4]
    assert any(line.startswith("| lane following (GT map) | gt-map | ") and "**+100.0% [+100.0, +100.0]**" in line for line in lines)
    assert not any(line.startswith("| gt-map | gt-map") for line in lines)


def test_a_reference_pairs_with_every_seed_of_a_row():
    results, references = fixture_results()
    results[(1.0, None, "gt-map")] = [record("gt-map", s, (2.0 + s, 2.0 + s, 2.0 + s)) for s in range(3)]
    sides = {(c, r): side for c, r, side in report.table_sides(results, references)}
    d = report.compare(sides[("—", "lane following (GT map)")], sides[("—", "gt-map")], "all", report.ALL_SCENARIOS, "minFDE_6")
    # gt-map seeds at 2, 3, 4 (mean 3) against lane following at 4: +1 m, between 0 and +2 by the seeds drawn
    assert d.absolute.value == pytest.approx(1.0) and d.absolute.low == pytest.approx(0.0, abs=0.34) and d.absolute.high > 1.6
    assert d.n_seeds == 3


def test_targets_state_met_or_missed_with_intervals():
    results, references = fixture_results()
    checks = "\n".join(report.target_checks(results, references, ["Roundabout", "Town"]))
    assert "gt-map vs lane following, Town minFDE_6: **-50.0% [-50.0, -50.0]** (target <= -25%) — met" in checks
    assert "best camera-only row by validation (streammapnet bev, val minFDE_6 2.500) vs gt-map" in checks
    assert "(target <= +10%) — MISSED" in checks
    assert "streammapnet bev vs baseline, minFDE_6: **-16.6%" in checks and "anchor: -10.0%" in checks


def test_the_best_camera_only_row_is_chosen_on_validation_never_on_test():
    results, references = fixture_results()
    # unc is the worst on test (3.1 a seed) but the best on validation: it is the one chosen
    results[(1.0, "streammapnet", "unc")] = [record("unc", s, (3.1, 3.1, 3.1), val=2.0) for s in range(3)]
    checks = "\n".join(report.target_checks(results, references, ["Town"]))
    assert "best camera-only row by validation (streammapnet unc, val minFDE_6 2.000) vs gt-map, minFDE_6: **+55.0%" in checks
    # a row with a seed lacking validation is not a candidate; with none left, nothing is chosen
    for key in [k for k in results if k[1] == "streammapnet"]:
        results[key][0]["train"].pop("best_val_minFDE6")
    checks = "\n".join(report.target_checks(results, references, ["Town"]))
    assert "best camera-only row: not chosen (no run has validation scores" in checks


def test_seeds_that_scored_other_agents_are_refused():
    results, references = fixture_results()
    odd = record("bev", 3, (2.5, 2.5, 2.5), counts=(2, 1, 4))
    results[(1.0, "streammapnet", "bev")].append(odd)
    with pytest.raises(ValueError, match="scored other episodes or agents"):
        report.format_rows(results, references, "all")


def test_the_learning_curve_points_and_table():
    results, references = fixture_results()
    for key in list(results):
        for r in results[key]:
            r["train"]["num_samples"] = 100
    results[(0.25, None, "gt-map")] = [record("gt-map", 0, (3.0, 3.0, 3.0))]
    results[(0.25, None, "gt-map")][0]["train"]["num_samples"] = 25
    plan = TablePlan(train="t", val=None, test="t", configs=("streammapnet",), rows=tuple(ROWS), seeds=3, out="x",
                     curve_config="streammapnet")
    points = report.curve_points(results, plan)
    assert [(f, n) for f, n, _ in points["gt-map"]] == [(0.25, 25), (1.0, 100)] and points["gt-map"][0][2].value == 3.0
    curve = report.format_curve(points)
    assert "| row | 1/4 | all |" in curve
    assert "| gt-map | 3.000 [3.000, 3.000] (25 samples) | 2.000 [2.000, 2.000] (100 samples) |" in curve


def test_the_plan_orders_rows_by_priority_and_adds_the_curve():
    plan = TablePlan(train="t", val="v", test="s", configs=("streammapnet",), rows=("bev", "gt-map", "none"), seeds=2,
                     out="out", curve_config="streammapnet", curve_fractions=(0.5,), curve_rows=("gt-map", "bev"))
    runs = plan_runs(plan)
    assert [(r.config, r.row, r.seed, r.fraction) for r in runs] == [
        (None, "gt-map", 0, 1.0), (None, "gt-map", 1, 1.0), (None, "none", 0, 1.0), (None, "none", 1, 1.0),
        ("streammapnet", "bev", 0, 1.0), ("streammapnet", "bev", 1, 1.0),
        (None, "gt-map", 0, 0.5), ("streammapnet", "bev", 0, 0.5)]
    assert str(run_dir_of(plan, runs[-1])) == os.path.join("out", "curve", "1-2", "streammapnet", "bev", "seed0")
    with pytest.raises(ValueError, match="unknown table rows"):
        TablePlan(train="t", val=None, test="s", configs=(), rows=("bev-world",), seeds=1, out="o")
    with pytest.raises(ValueError, match="fractions must lie in"):
        TablePlan(train="t", val=None, test="s", configs=(), rows=("bev",), seeds=1, out="o", curve_fractions=(1.0,))


def test_parallel_table_builders_never_share_a_run(tmp_path):
    with _claim(tmp_path) as first:
        with _claim(tmp_path) as second:
            assert first and not second  # this process holds it
    (tmp_path / "running.lock").write_text("999999999")  # a crashed builder's lock
    with _claim(tmp_path) as third:
        assert third and (tmp_path / "running.lock").read_text() == str(os.getpid())
    assert not (tmp_path / "running.lock").exists()


def fake_split(root, name):
    folder = root / name
    (folder / "features" / "streammapnet").mkdir(parents=True)
    (folder / "manifest.json").write_text(json.dumps({"split": name}))
    (folder / "features" / "streammapnet" / "manifest.json").write_text(json.dumps({"config": "streammapnet"}))
    return str(folder)


def test_report_reads_finished_runs_and_refuses_another_producers(tmp_path):
    from bevenv.eval.prediction_table import run_producer

    train, val, test = (fake_split(tmp_path, n) for n in ("train", "val", "test"))
    plan = TablePlan(train=train, val=val, test=test, configs=("streammapnet",), rows=("baseline", "bev"), seeds=2,
                     out=str(tmp_path / "table"), options={"steps": 3})
    done = Run("streammapnet", "bev", 1)
    folder = run_dir_of(plan, done)
    folder.mkdir(parents=True)
    (folder / "scores.json").write_text(json.dumps({**record("bev", 1, (1.0, 1.0, 1.0)), "producer": run_producer(plan, done)}))
    results = build(plan, progress=False, train=False)
    assert list(results) == [(1.0, "streammapnet", "bev")] and results[(1.0, "streammapnet", "bev")][0]["seed"] == 1
    # the test split changed under the finished run: refused, naming what changed
    (tmp_path / "test" / "manifest.json").write_text(json.dumps({"split": "test", "episodes": 9}))
    with pytest.raises(ValueError, match=r"streammapnet bev seed 1 \(data.test: .* -> .*\).*--overwrite"):
        build(plan, progress=False, train=False)
    # so are other training options
    plan2 = TablePlan(**{**plan.__dict__, "options": {"steps": 4}})
    with pytest.raises(ValueError, match="options.steps: 3 -> 4"):
        build(plan2, progress=False, train=False)


def test_densetnt_rows_are_opt_in_and_leave_hivt_runs_their_folders_and_producers(tmp_path):
    import argparse

    from bevenv.eval.prediction_table import (DENSETNT_ROWS, add_paper_table_arguments, not_run, plan_from_args,
                                              rows_of, run_producer)

    parser = argparse.ArgumentParser()
    add_paper_table_arguments(parser)
    splits = [f"--{n}={fake_split(tmp_path, n)}" for n in ("train", "val", "test")]
    args = lambda *more: parser.parse_args([*splits, "--configs", "maptr,streammapnet", "--out", str(tmp_path / "t"), *more])
    hivt, both = plan_from_args(args()), plan_from_args(args("--predictors", "hivt,densetnt"))
    assert hivt.rows == tuple(ROWS) and both.rows == (*ROWS, *DENSETNT_ROWS)  # the default: HiVT's rows, as before
    for n in ("train", "val", "test"):  # fake_split made streammapnet's; maptr's for the producers of its runs
        (tmp_path / n / "features" / "maptr").mkdir(exist_ok=True)
        (tmp_path / n / "features" / "maptr" / "manifest.json").write_text(json.dumps({"config": "maptr"}))
    hivt_runs = plan_runs(hivt)
    densetnt_runs = [r for r in plan_runs(both) if r.row in DENSETNT_ROWS]
    assert [r for r in plan_runs(both) if r.row in ROWS] == hivt_runs
    for run in hivt_runs:  # the same folder and the same producer with or without the option
        assert run_dir_of(both, run) == run_dir_of(hivt, run) and run_producer(both, run) == run_producer(hivt, run)
        assert run_producer(hivt, run)["predictor"]["spec"] == "hivt"
    assert {run_dir_of(both, r) for r in densetnt_runs}.isdisjoint(run_dir_of(hivt, r) for r in hivt_runs)
    densetnt_producer = run_producer(both, densetnt_runs[0])["predictor"]
    assert densetnt_producer["spec"] == "densetnt" and {run_producer(both, r)["predictor"]["spec"] for r in densetnt_runs} == {"densetnt"}
    # DenseTNT's runs also name HiVT's code, which trains and validates them
    assert densetnt_producer["hivt_source_sha256"] == run_producer(hivt, hivt_runs[0])["predictor"]["source_sha256"]
    # per map model: baseline, unc, bev-vertices; bev-agents (strategy 3) for streammapnet only, said so
    per_model = lambda c: {r.row for r in densetnt_runs if r.config == c}
    assert per_model("maptr") == {"densetnt-baseline", "densetnt-unc", "densetnt-bev-vertices"}
    assert per_model("streammapnet") == per_model("maptr") | {"densetnt-bev-agents"}
    assert per_model(None) == {"densetnt-gt-map"} and len(densetnt_runs) == 3 * 8
    assert not_run(both) == ["maptr densetnt-bev-agents: not run (densetnt-bev-agents is for streammapnet only: "
                             "the map model with a temporal BEV)"] and not_run(hivt) == []
    assert rows_of(["densetnt"], ["densetnt-gt-map"]) == ("densetnt-gt-map",)
    with pytest.raises(ValueError, match="another predictor's than --predictors hivt"):
        rows_of(["hivt"], ["bev", "densetnt-bev-vertices"])
    with pytest.raises(ValueError, match="unknown table predictors.*accepted"):
        rows_of(["hivt", "tnt"])


def test_densetnt_strategies_are_compared_with_its_own_baseline_and_gt_map():
    results, references = fixture_results()
    results[(1.0, None, "densetnt-gt-map")] = [record("densetnt-gt-map", s, (2.0, 2.0, 2.0)) for s in range(3)]
    results[(1.0, "streammapnet", "densetnt-baseline")] = [record("densetnt-baseline", s, (4.0, 4.0, 4.0)) for s in range(3)]
    results[(1.0, "streammapnet", "densetnt-bev-agents")] = [record("densetnt-bev-agents", s, (3.2, 3.2, 3.2)) for s in range(3)]
    lines = report.format_comparisons(results, references, "all").splitlines()
    pair = lambda a, b: [line for line in lines if line.startswith(f"| {a} | {b} |")]
    # 3.2 against 4.0 on every agent of every seed: -20 % exactly, the interval a point
    assert "**-20.0% [-20.0, -20.0]**" in pair("streammapnet densetnt-bev-agents", "streammapnet densetnt-baseline")[0]
    assert "**+100.0% [+100.0, +100.0]**" in pair("streammapnet densetnt-baseline", "densetnt-gt-map")[0]
    assert pair("lane following (GT map)", "densetnt-gt-map") and not pair("streammapnet densetnt-baseline", "gt-map")
    assert not pair("streammapnet bev", "densetnt-gt-map") and not pair("densetnt-gt-map", "gt-map")
    checks = "\n".join(report.target_checks(results, references, ["Roundabout", "Town"]))
    assert "densetnt-gt-map vs lane following, Town minFDE_6: **-50.0% [-50.0, -50.0]** (target: better, " \
           "interval below 0) — met" in checks
    assert "streammapnet densetnt-bev-agents (strategy 3) vs densetnt-baseline, minFDE_6: **-20.0% [-20.0, -20.0]** " \
           "(the paper's anchor: -20.0%)" in checks
    assert "best camera-only row by validation (streammapnet bev" in checks  # HiVT's rows only, as before
