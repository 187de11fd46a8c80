"""The HiVT-style predictor: geometry, masking, losses, the map setups, training, the feature cache."""

import math
import re
import shutil

import numpy as np
import pytest
import torch

from bevenv.agents.perception.checkpoint import FORMAT as MAP_FORMAT
from bevenv.agents.perception.checkpoint import save_atomic
from bevenv.agents.perception.features import FeatureSpec, cache_features, sample_steps
from bevenv.agents.perception.model import MapModel
from bevenv.agents.predictors.hivt.bev_attention import patch_index
from bevenv.agents.predictors.hivt.config import HivtConfig
from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.agents.predictors.hivt.embedding import MaskedAttention, to_ego, to_local
from bevenv.agents.predictors.hivt.losses import laplace_nll, prediction_loss
from bevenv.agents.predictors.hivt.model import HivtModel, future_in_agent_frame, to_ego_frame
from bevenv.agents.predictors.hivt.scene import collate, resample_polylines, scene_from_arrays
from bevenv.agents.predictors.hivt.train import PredictorTrainOptions, export, train_predictor
from bevenv.dataset import DatasetSpec, generate
from bevenv.integrity import BadFileError
from bevenv.predictor import make_predictor, validate_forecast
from bevenv.types import FUTURE_STEPS, HISTORY_STEPS, NUM_MODES
from training_checks import assert_resumes_exactly
from perception_tiny import one_thread, tiny  # noqa: F401  (one_thread: autouse fixture)

SMALL = dict(embed_dim=16, heads=2, bev_heads=2, bev_mlp_dim=16, bev_channels=4, bev_size=(12, 6), patch=(6, 3))


def random_scene(rng, n=4, lanes=5, with_future=True, bev_channels=4):
    t = np.arange(HISTORY_STEPS, dtype=np.float32)
    start = rng.uniform(-10, 10, (n, 2)).astype(np.float32)
    vel = rng.uniform(-5, 5, (n, 2)).astype(np.float32)
    xy = start[:, None] + vel[:, None] * 0.1 * (t[None, :, None] - HISTORY_STEPS + 1)
    heading = np.arctan2(vel[:, 1], vel[:, 0])[:, None].repeat(HISTORY_STEPS, 1).astype(np.float32)
    valid = np.ones((n, HISTORY_STEPS), bool)
    valid[1, :5] = False
    pts = rng.uniform(-20, 20, (lanes, 20, 2)).astype(np.float32)
    future = xy[:, -1:] + vel[:, None] * 0.1 * np.arange(1, FUTURE_STEPS + 1, dtype=np.float32)[None, :, None]
    return scene_from_arrays({"xy": xy, "valid": valid, "heading": heading}, pts, rng.integers(0, 4, lanes),
                             rng.uniform(0.1, 1, (lanes, 20, 2)), np.ones(n, bool), 10,
                             bev=rng.normal(size=(bev_channels, 12, 6)).astype(np.float32),
                             future=future if with_future else None,
                             future_valid=np.ones((n, FUTURE_STEPS), bool) if with_future else None)


def transform(scene: dict, angle: float, shift) -> dict:
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]], np.float32)
    move = lambda p: p @ rot.T + np.asarray(shift, np.float32)
    out = dict(scene)
    out.update(xy=move(scene["xy"]), heading=scene["heading"] + angle, lanes=move(scene["lanes"]),
               future=move(scene["future"]))
    return out


def test_rotations_round_trip_and_match_hand_values():
    v = torch.tensor([[1.0, 0.0]])
    c, s = torch.tensor(0.0), torch.tensor(1.0)  # heading pi/2: the agent faces +y
    assert torch.allclose(to_local(torch.tensor([[0.0, 1.0]]), c, s), v, atol=1e-6)  # +y is the agent's forward
    x = torch.randn(5, 2)
    h = torch.rand(5) * 6
    assert torch.allclose(to_ego(to_local(x, h.cos(), h.sin()), h.cos(), h.sin()), x, atol=1e-5)


@pytest.mark.parametrize("setup", ["gt-map", "unc"])
def test_vector_setups_are_invariant_to_rotating_and_moving_the_scene(setup):
    """HiVT's point: outputs in each agent's frame do not change under a rigid transform."""
    torch.manual_seed(0)
    model = HivtModel(HivtConfig(setup=setup, **SMALL)).eval()
    scene = random_scene(np.random.default_rng(1))
    with torch.no_grad():
        a = model(collate([scene]))
        b = model(collate([transform(scene, 0.7, (3.0, -2.0))]))
    for key in ("loc", "scale", "logits"):
        assert torch.allclose(a[key], b[key], atol=1e-4), key


def test_padding_agents_and_lanes_change_nothing():
    torch.manual_seed(0)
    model = HivtModel(HivtConfig(setup="baseline", **SMALL)).eval()
    rng = np.random.default_rng(2)
    small, big = random_scene(rng, n=3, lanes=2), random_scene(rng, n=6, lanes=7)
    with torch.no_grad():
        alone = model(collate([small]))["loc"][0, :3]
        batched = model(collate([small, big]))["loc"][0, :3]
    assert torch.allclose(alone, batched, atol=1e-5)


def test_attention_with_no_valid_key_gives_a_zero_update():
    attn = MaskedAttention(8, 2)
    q, kv = torch.randn(1, 3, 8), torch.randn(1, 4, 8)
    mask = torch.zeros(1, 3, 4, dtype=torch.bool)
    mask[0, 0, 1] = True
    out = attn(q, kv, mask)
    assert torch.isfinite(out).all()
    assert torch.allclose(out[0, 1], attn.out.bias) and torch.allclose(out[0, 2], attn.out.bias)


def test_laplace_nll_and_the_winner_takes_all_loss_by_hand():
    assert laplace_nll(torch.tensor(0.0), torch.tensor(0.5), torch.tensor(1.0)).item() == pytest.approx(math.log(1.0) + 2.0)
    loc = torch.zeros(1, 1, NUM_MODES, FUTURE_STEPS, 2)
    loc[0, 0, 2] = 1.0  # mode 2 sits on the truth
    out = {"loc": loc, "scale": torch.ones_like(loc), "logits": torch.zeros(1, 1, NUM_MODES)}
    future = torch.ones(1, 1, FUTURE_STEPS, 2)
    losses = prediction_loss(out, future, torch.ones(1, 1, FUTURE_STEPS, dtype=torch.bool), torch.ones(1, 1, dtype=torch.bool))
    assert losses["reg"].item() == pytest.approx(2 * math.log(2.0))  # |x - mu| = 0, two coordinates
    ade = torch.full((NUM_MODES,), math.sqrt(2.0))
    ade[2] = 0.0
    soft = torch.softmax(-ade, 0)
    assert losses["cls"].item() == pytest.approx(float(-(soft * math.log(1 / NUM_MODES)).sum()), rel=1e-5)


def test_patch_index_by_hand():
    cfg = HivtConfig(setup="bev")  # 60 x 30 grid of 1 m cells, 6 x 3 patches -> 10 x 10
    idx, offset, inside = patch_index(torch.tensor([[0.0, 0.0], [-15.0, 29.99], [-14.0, -29.0], [20.0, 0.0]]), cfg)
    assert idx.tolist()[:3] == [55, 0, 90]
    assert inside.tolist() == [True, True, True, False]
    assert torch.allclose(offset[0], torch.tensor([-1.0, -1.0]))  # the ego stands on a patch corner


def test_bev_setup_reads_the_bev_and_refuses_to_run_without_it():
    torch.manual_seed(0)
    model = HivtModel(HivtConfig(setup="bev", **SMALL)).eval()
    scene = random_scene(np.random.default_rng(3))
    batch = collate([scene])
    with torch.no_grad():
        a = model(batch)["loc"]
        batch.bev = batch.bev + 1.0
        b = model(batch)["loc"]
        assert not torch.allclose(a, b)
        batch.bev = None
        with pytest.raises(ValueError, match="bev"):
            model(batch)


def test_future_frames_round_trip():
    batch = collate([random_scene(np.random.default_rng(4))])
    local = future_in_agent_frame(batch)[:, :, None]
    assert torch.allclose(to_ego_frame(local, batch)[:, :, 0], batch.future, atol=1e-4)


def test_resample_keeps_the_ends():
    pts = np.stack([np.linspace(0, 19, 20), np.zeros(20)], -1)[None]
    out = resample_polylines(pts, 10)
    assert out.shape == (1, 10, 2) and out[0, 0, 0] == 0 and out[0, -1, 0] == pytest.approx(19)
    assert np.allclose(np.diff(out[0, :, 0]), 19 / 9)


def test_sample_steps_need_full_history_and_future():
    steps = np.arange(60)
    assert sample_steps(steps, 1).tolist() == list(range(19, 30))
    assert sample_steps(steps, 5).tolist() == [19, 24, 29]
    with pytest.raises(ValueError, match="stride 1"):
        sample_steps(np.arange(0, 60, 2), 1)


# ---------------------------------------------------------------------- data, cache, training
@pytest.fixture(scope="module")
def pred_data(tmp_path_factory):
    """A 52-step episode (two samples at stride 2) and a tiny temporal map model's features."""
    root = tmp_path_factory.mktemp("predds")
    spec = DatasetSpec(("Intersection",), episodes=1, max_steps=52, frame_stride=1,
                       env_options={"image_size": [64, 32], "ego": "autopilot"})
    generate(root, spec, progress=False)
    torch.manual_seed(0)
    cfg = tiny("maptr")
    ckpt = root / "maptr-tiny.pt"
    save_atomic({"format": MAP_FORMAT, "config": cfg.to_dict(), "model": MapModel(cfg).state_dict(), "step": 0}, ckpt)
    features = cache_features(root, root / "features" / "maptr", FeatureSpec(str(ckpt)), progress=False)
    return root, features, cfg


def test_cache_features_stores_bev_and_decoded_map_per_sample_and_resumes(pred_data):
    root, features, cfg = pred_data
    shard = next(features.glob("*.npz"))
    with np.load(shard) as z:
        assert z["bev"].shape == (len(z["frame"]), cfg.channels, cfg.bev_h, cfg.bev_w) and z["bev"].dtype == np.float16
        assert z["map_points"].shape[1:] == (FeatureSpec.max_elements, 20, 2)
        frames = z["frame"].tolist()
    with np.load(next(root.glob("Intersection-*.npz"))) as z:
        assert frames == sample_steps(z["step"], 2).tolist()
    before = shard.stat().st_mtime_ns
    cache_features(root, features, FeatureSpec(str(root / "maptr-tiny.pt")), progress=False)  # done: nothing redone
    assert shard.stat().st_mtime_ns == before
    with pytest.raises(ValueError, match="features made with"):
        cache_features(root, features, FeatureSpec(str(root / "maptr-tiny.pt"), sample_stride=3), progress=False)


def test_features_through_onnx_runtime_equal_the_torch_ones(pred_data, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    root, features, _ = pred_data
    ort = cache_features(root, tmp_path / "ort", FeatureSpec(str(root / "maptr-tiny.pt")), progress=False, runtime="onnxruntime")
    for shard in features.glob("*.npz"):
        with np.load(shard) as a, np.load(ort / shard.name) as b:
            assert a.files == b.files
            for key in a.files:
                np.testing.assert_allclose(b[key].astype(np.float64), a[key].astype(np.float64), rtol=2e-3, atol=2e-3, err_msg=key)


def test_a_bad_feature_shard_is_named_and_written_again(pred_data, tmp_path):
    root, features, _ = pred_data
    copy = shutil.copytree(features, tmp_path / "features")
    shard = next(copy.glob("*.npz"))
    good = shard.read_bytes()
    blob = bytearray(good)
    blob[len(blob) // 2] ^= 0xFF
    shard.write_bytes(bytes(blob))
    with pytest.raises(BadFileError, match=re.escape(str(shard)) + ".*corrupt"):
        load_samples(root, copy, "unc")
    with pytest.warns(UserWarning, match=re.escape(str(shard))):
        cache_features(root, copy, FeatureSpec(str(root / "maptr-tiny.pt")), progress=False)
    with np.load(shard) as fresh, np.load(features / shard.name) as original:
        assert all(np.array_equal(fresh[k], original[k]) for k in original.files)
    assert len(load_samples(root, copy, "unc")) == len(load_samples(root, features, "unc"))
    (copy / "manifest.json").write_text("{")
    with pytest.raises(BadFileError, match=re.escape(str(copy / "manifest.json"))):
        load_samples(root, copy, "unc")


@pytest.mark.parametrize("setup", ["gt-map", "unc", "bev"])
def test_samples_of_every_setup_share_frames_and_agents(pred_data, setup):
    root, features, _ = pred_data
    ref = load_samples(root, features, "baseline")
    got = load_samples(root, None if setup == "gt-map" else features, setup)
    assert [s.step for s in got] == [s.step for s in ref]
    assert all(np.array_equal(a.scored_mask, b.scored_mask) for a, b in zip(got, ref))
    if setup == "bev":
        assert got[0].bev is not None and got[0].vmap is None
    else:
        assert got[0].vmap is not None and (got[0].vmap.laplace_scale is None) == (setup == "gt-map")


def test_training_resumes_to_the_same_weights_and_the_predictor_runs(pred_data, tmp_path):
    root, features, cfg_map = pred_data
    samples = load_samples(root, features, "bev")
    cfg = HivtConfig(setup="bev", **{**SMALL, "bev_channels": cfg_map.channels, "bev_size": (cfg_map.bev_h, cfg_map.bev_w)})
    opts = PredictorTrainOptions(steps=4, batch_size=2, warmup=1)
    assert_resumes_exactly(train_predictor, cfg, samples, tmp_path, opts)

    path = export(tmp_path / "full", tmp_path / "hivt.pt")
    predictor = make_predictor("hivt", checkpoint=path)
    assert predictor.requires == frozenset({"history", "bev"})
    smp = next(s for s in samples if s.scored_mask.any())
    inputs = smp.inputs(predictor.requires)
    forecast = validate_forecast(predictor.predict(inputs), "hivt", inputs.target_ids)
    assert forecast.trajectories.shape[1:] == (NUM_MODES, FUTURE_STEPS, 2)
    with pytest.raises(ValueError, match="BEV grid"):
        predictor.predict(smp.inputs(frozenset({"history"})))


@pytest.fixture(scope="module")
def bev_checkpoint(pred_data, tmp_path_factory):
    root, features, cfg_map = pred_data
    out = tmp_path_factory.mktemp("hivt")
    cfg = HivtConfig(setup="bev", **{**SMALL, "bev_channels": cfg_map.channels, "bev_size": (cfg_map.bev_h, cfg_map.bev_w)})
    train_predictor(cfg, load_samples(root, features, "bev"), out / "run", PredictorTrainOptions(steps=2, batch_size=2, warmup=1),
                    progress=False)
    return export(out / "run", out / "hivt-bev.pt")


def test_prediction_figure_has_a_panel_per_checkpoint(pred_data, bev_checkpoint, tmp_path):
    import cv2

    from bevenv.agents.predictors.hivt.figure import prediction_figure

    root, features, _ = pred_data
    one = cv2.imread(str(prediction_figure([bev_checkpoint], root, features, [0], tmp_path / "one.png")))
    two = cv2.imread(str(prediction_figure([bev_checkpoint] * 2, root, features, [0], tmp_path / "two.png")))
    assert two.shape[1] > 2 * one.shape[1] - 10 and two.shape[0] == one.shape[0]
    with pytest.raises(ValueError, match="out of range"):
        prediction_figure([bev_checkpoint], root, features, [999], tmp_path / "bad.png")


def test_bench_stack_times_both_paths_on_the_same_scenes(pred_data, tmp_path):
    from bevenv.eval.bench_stack import format_stack_bench, run_stack_bench

    root, _, _ = pred_data
    row = run_stack_bench(str(root / "maptr-tiny.pt"), str(root), scenes=3, warmup=1, repeats=1, progress=False)
    med = row["median_ms"]
    assert med["direct"]["decode"] == 0.0 and med["decode"]["decode"] > 0.0
    assert row["speedup"] == pytest.approx(med["decode"]["total"] / med["direct"]["total"])
    assert len(row["scaling"]["by_agents"]["decode"]) == len(row["scaling"]["agents"])
    assert "decode/direct" in format_stack_bench([row])
    import cv2

    from bevenv.eval.bench_stack import stack_figure

    fig = cv2.imread(str(stack_figure([row, row], tmp_path / "runtime.png")))
    assert fig.shape[0] == 2 * 360 and fig.shape[1] == 2 * 520  # a row per config: agents | map elements
    with pytest.raises(ValueError, match="frames"):
        run_stack_bench(str(root / "maptr-tiny.pt"), str(root), scenes=10_000, progress=False)


def test_predictor_specs_pass_an_argument_or_say_why_not(bev_checkpoint):
    assert make_predictor(f"hivt:{bev_checkpoint}").cfg.setup == "bev"
    with pytest.raises(ValueError, match="does not take"):
        make_predictor("constant_velocity:x")
    with pytest.raises(ValueError, match="no hivt checkpoint"):
        make_predictor("hivt:/nonexistent.pt")


def test_open_loop_eval_runs_a_perception_module_and_names_the_stack(pred_data, bev_checkpoint, tmp_path):
    from bevenv.eval.runner import evaluate

    root, _, _ = pred_data
    result = evaluate(["Intersection"], ["constant_velocity", f"hivt:{bev_checkpoint}"], episodes=1, steps=25,
                      out=tmp_path, progress=False, env_kwargs={"image_size": [64, 32]},
                      perception=str(root / "maptr-tiny.pt"))
    names = {r["predictor"] for r in result.records}
    assert names == {"constant_velocity@maptr-tiny", f"hivt:{bev_checkpoint}@maptr-tiny"}
    assert all(r["timings_ms"]["encode"] > 0 for r in result.records)


def test_the_default_stack_is_committed_and_matches_the_makefile(pred_data):
    from pathlib import Path

    from bevenv.agents.predictors.hivt import DEFAULT_CHECKPOINT

    ckpt = torch.load(DEFAULT_CHECKPOINT, weights_only=True)
    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    assert f"PERCEPTION := checkpoints/{ckpt['perception']}.pt" in makefile  # the map model it was trained behind
    # a finished fixed-budget run, or a validated run's best checkpoint that says how it was chosen
    assert ckpt["step"] == ckpt["train"]["steps"] or ckpt["best_val_minFDE6"] > 0
    assert "minFDE_6" in ckpt["metrics"]["all scenarios"]["all"]
    predictor = make_predictor("hivt")
    root, features, _ = pred_data
    smp = next(s for s in load_samples(root, features, predictor.cfg.setup) if s.scored_mask.any())
    inputs = smp.inputs(predictor.requires)
    validate_forecast(predictor.predict(inputs), "hivt", inputs.target_ids)


def test_the_table_runs_every_row_end_to_end_and_resumes(pred_data, tmp_path):
    import json
    from pathlib import Path

    from bevenv import cli
    from bevenv.eval.prediction_table import ROWS

    root, _, _ = pred_data
    out = tmp_path / "table"
    args = ["paper-table", "--train", str(root), "--val", str(root), "--test", str(root), "--configs", "maptr",
            "--seeds", "1", "--curve-fractions", "1/2", "--max-epochs", "1", "--patience", "1", "--out", str(out),
            "--doc", str(tmp_path / "table.md"), "--figure", str(tmp_path / "curve.png"), "--quiet"]
    assert cli.main(args) == 0
    page = (tmp_path / "table.md").read_text()
    for name, row in ROWS.items():
        assert f"| {'maptr' if row.needs_map_model else '—'} | {name} | 1 |" in page
    assert "| maptr bev-agent | maptr bev |" in page and "## Learning curve" in page and (tmp_path / "curve.png").exists()
    record = json.loads((out / "maptr" / "bev-agent" / "seed0" / "scores.json").read_text())
    assert Path(record["checkpoint"]).name == "best.pt" and record["train"]["best_epoch"] is not None
    assert torch.load(record["checkpoint"], weights_only=True)["config"]["bev_frame"] == "agent"
    assert sum(e["n"] for e in record["episodes"]["all"]) > 0
    done = {p: p.stat().st_mtime_ns for p in out.rglob("scores.json")}
    assert len(done) == len(ROWS) + 3  # the table's rows, and the curve's three at 1/2
    assert cli.main(args) == 0  # everything finished: nothing is trained or scored again
    assert {p: p.stat().st_mtime_ns for p in out.rglob("scores.json")} == done
