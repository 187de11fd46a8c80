"""HiVT training: the stacked batches and packed model equal the per-scene path, the
convergence rule (validation as the scorer scores, best checkpoint, patience, resume, fresh
processes), the ``none`` setup, and the throughput bench."""

import json
import subprocess
import sys
from dataclasses import replace
from functools import partial

import numpy as np
import pytest
import torch

from bevenv import cli
from bevenv.agents.predictors.hivt.config import HivtConfig
from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.agents.predictors.hivt.losses import prediction_loss
from bevenv.agents.predictors.hivt.model import HivtModel, future_in_agent_frame
from bevenv.agents.predictors.hivt.scene import StackedScenes, collate
from bevenv.agents.predictors.hivt.train import PredictorTrainOptions, Validation, export, train_predictor
from bevenv.agents.training import batch_indices
from bevenv.eval.prediction_table import score_episodes
from bevenv.predictor import make_predictor
from perception_tiny import one_thread  # noqa: F401  (autouse fixture)
from test_hivt import SMALL, pred_data, random_scene  # noqa: F401  (pred_data: the tiny dataset fixture)
from training_checks import assert_resumes_exactly


def scenes_of_mixed_sizes(seed=0):
    rng = np.random.default_rng(seed)
    return [random_scene(rng, n=n, lanes=lanes) for n, lanes in ((3, 2), (6, 7), (2, 4), (4, 1), (5, 5))]


def test_a_stacked_batch_is_the_collate_of_its_scenes():
    scenes = scenes_of_mixed_sizes()
    stacked = StackedScenes.of(scenes)
    for idx in ([1, 0], [2, 3], [4, 4, 0]):
        got, want = stacked.batch(idx), collate([scenes[i] for i in idx])
        for name in ("xy", "valid", "heading", "target", "lanes", "lane_class", "lane_valid", "lane_scale", "bev",
                     "future", "future_valid"):
            assert torch.equal(getattr(got, name), getattr(want, name)), name


@pytest.mark.parametrize("setup", ["gt-map", "unc", "bev", "none"])
def test_the_batched_forward_and_loss_equal_one_scene_at_a_time(setup):
    """Packing agents and pairs across a batch changes no output and no loss (dropout off)."""
    torch.manual_seed(0)
    model = HivtModel(HivtConfig(setup=setup, **SMALL)).eval()
    scenes = scenes_of_mixed_sizes(1)
    batch = StackedScenes.of(scenes).batch(range(len(scenes)))
    with torch.no_grad():
        out = model(batch)
        alone = [model(collate([s])) for s in scenes]
        for i, (s, one) in enumerate(zip(scenes, alone)):
            n = len(s["xy"])
            for key in ("loc", "scale", "logits"):
                assert torch.allclose(out[key][i, :n], one[key][0], atol=1e-5), (key, i)
        loss = prediction_loss(out, future_in_agent_frame(batch), batch.future_valid, batch.target)
        # the same loss from the per-scene outputs, padded into the batch by hand
        padded = {k: torch.zeros_like(v) for k, v in out.items()}
        for i, one in enumerate(alone):
            for k in padded:
                padded[k][i, : one[k].shape[1]] = one[k][0]
        by_scene = prediction_loss(padded, future_in_agent_frame(batch), batch.future_valid, batch.target)
    for k in ("reg", "cls", "total"):
        assert loss[k].item() == pytest.approx(by_scene[k].item(), rel=1e-5)


def test_batch_indices_are_one_permutation_per_epoch():
    n, bs = 7, 3
    steps = [batch_indices(n, s, bs, seed=4) for s in range(7)]  # 21 items = 3 epochs
    flat = [i for b in steps for i in b]
    assert all(sorted(flat[e * n:(e + 1) * n]) == list(range(n)) for e in range(3))
    assert flat[:n] != flat[n:2 * n]  # a new order each epoch
    pool = np.array([10, 11, 12])
    assert sorted(batch_indices(3, 0, 3, seed=1, pool=pool)) == [10, 11, 12]


def test_validation_keeps_the_best_and_counts_patience_by_hand():
    val = Validation()
    improved = [val.record(step, step / 10, v) for step, v in zip((10, 20, 30, 40), (3.0, 2.0, 2.5, 2.0))]
    assert improved == [True, True, False, False]  # equal is not better
    assert (val.best, val.best_step, val.since_best) == (2.0, 20, 2)
    assert val.record(50, 5.0, 1.5) and val.since_best == 0


def test_options_name_what_is_wrong():
    with pytest.raises(ValueError, match="patience must be >= 1"):
        PredictorTrainOptions(patience=0)
    with pytest.raises(ValueError, match="max_epochs must be > 0"):
        PredictorTrainOptions(max_epochs=0)
    assert PredictorTrainOptions(max_epochs=2, batch_size=4).total_steps(10) == 5
    assert PredictorTrainOptions(batch_size=4).eval_interval(10) == 3


def tiny_cfg(setup="gt-map"):
    return HivtConfig(setup=setup, **SMALL)


def test_validation_is_the_scorers_minfde_and_best_pt_is_the_best(pred_data, tmp_path):
    root, _, _ = pred_data
    samples = load_samples(root, None, "gt-map")
    opts = PredictorTrainOptions(max_epochs=4, batch_size=1, warmup=1, eval_every=1, patience=2)
    summary = train_predictor(tiny_cfg(), samples, tmp_path / "run", opts, val_samples=samples, progress=False)
    history = summary["validation"]
    values = [h["val_minFDE6"] for h in history]
    assert summary["best_val_minFDE6"] == min(values)
    assert summary["best_step"] == history[values.index(min(values))]["step"]
    best_at = values.index(min(values))
    assert summary["stopped_early"] == (len(values) - 1 - best_at >= 2)
    assert summary["epochs"] == pytest.approx(summary["steps"] / len(samples))
    assert summary["samples_per_second"] > 0
    # the scorer (paper-table's score_episodes through the hivt:PATH predictor) agrees on best.pt
    predictor = make_predictor("hivt", checkpoint=summary["best_checkpoint"])
    episodes = score_episodes(predictor, samples)["all"]
    scored = sum(e["minFDE_6"] for e in episodes) / sum(e["n"] for e in episodes)
    assert scored == pytest.approx(summary["best_val_minFDE6"], rel=1e-5)
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert "samples_per_second" in log[0] and "val_minFDE6" in log[0]


def test_training_with_validation_resumes_exactly(pred_data, tmp_path):
    root, _, _ = pred_data
    samples = load_samples(root, None, "gt-map")
    opts = PredictorTrainOptions(steps=4, batch_size=1, warmup=1, eval_every=1)
    train = partial(train_predictor, val_samples=samples)
    assert_resumes_exactly(train, tiny_cfg(), samples, tmp_path, opts)
    full = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)["validation"]
    split = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)["validation"]
    assert full == split and len(full["history"]) == 4
    best = lambda run: torch.load(tmp_path / run / "best.pt", weights_only=True)["model"]
    assert all(torch.equal(v, best("split")[k]) for k, v in best("full").items())
    with pytest.raises(ValueError, match="another config, options or data"):
        train_predictor(tiny_cfg(), samples, tmp_path / "split", opts, val_samples=samples[:1], progress=False)


_FRESH = """
import json, sys
from bevenv.agents.predictors.hivt.config import HivtConfig
from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.agents.predictors.hivt.train import PredictorTrainOptions, train_predictor
from bevenv.agents.perception.checkpoint import checkpoint_hash
import torch
samples = load_samples(sys.argv[1], None, "gt-map")
cfg = HivtConfig(setup="gt-map", **json.loads(sys.argv[3]))
s = train_predictor(cfg, samples, sys.argv[2], PredictorTrainOptions(steps=3, batch_size=1, warmup=1, eval_every=1),
                    val_samples=samples, progress=False)
best = torch.load(s["best_checkpoint"], weights_only=True)["model"]  # the weights (the file also holds timings)
print(json.dumps([checkpoint_hash({"model": best}), s["validation"]]))
"""


def test_training_is_deterministic_in_fresh_processes(pred_data, tmp_path):
    root, _, _ = pred_data
    run = lambda out: subprocess.run([sys.executable, "-c", _FRESH, str(root), str(tmp_path / out), json.dumps(SMALL)],
                                     check=True, capture_output=True, text=True, env={"OMP_NUM_THREADS": "1", "PATH": ""}).stdout
    assert run("a") == run("b")


def test_none_setup_reads_history_only(pred_data, tmp_path):
    torch.manual_seed(0)
    model = HivtModel(tiny_cfg("none")).eval()
    scene = random_scene(np.random.default_rng(5))
    other = {**scene, "lanes": scene["lanes"] + 5.0, "bev": scene["bev"] + 1.0}
    with torch.no_grad():
        assert torch.equal(model(collate([scene]))["loc"], model(collate([other]))["loc"])
    root, _, _ = pred_data
    samples = load_samples(root, None, "none")
    assert samples[0].vmap is None and samples[0].bev is None
    out = tmp_path / "none"
    assert cli.main(["train-predictor", "--setup", "none", "--data", str(root), "--val-data", str(root), "--max-epochs", "1",
                     "--batch-size", "1", "--embed-dim", "16", "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["setup"] == "none" and summary["best_checkpoint"] == str(out / "best.pt")
    predictor = make_predictor("hivt", checkpoint=out / "best.pt")
    assert predictor.requires == frozenset({"history"})
    exported = torch.load(export(out, tmp_path / "none.pt"), weights_only=True)  # a validated run exports best.pt
    assert exported["step"] == summary["best_step"]


def test_bench_train_times_both_trainers(pred_data):
    from bevenv.agents.predictors.hivt.bench import BASELINE_COMMIT, REPO, bench_train

    if subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", BASELINE_COMMIT], capture_output=True).returncode:
        pytest.skip("the baseline commit is not in this checkout's history")
    root, _, _ = pred_data
    r = bench_train(str(root), steps=2, batch_size=1, rounds=1)
    assert len(r["baseline"]) == len(r["batched"]) == 1 and min(r["baseline"] + r["batched"]) > 0
    assert r["speedup"] == pytest.approx(r["median"]["batched"] / r["median"]["baseline"])


def test_the_sigterm_handler_is_restored_after_training(pred_data, tmp_path):
    import signal

    root, _, _ = pred_data
    before = signal.getsignal(signal.SIGTERM)
    train_predictor(tiny_cfg(), load_samples(root, None, "gt-map"), tmp_path / "run",
                    PredictorTrainOptions(steps=1, batch_size=1, warmup=1), progress=False)
    assert signal.getsignal(signal.SIGTERM) is before  # a process that trained is killable again
