"""Overfitting, resumable deterministic training, checkpoints, eval-map, the in-loop Perception."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from bevenv.agents.perception import evaluate as evaluate_mod
from bevenv.agents.perception.checkpoint import export_weights, load_checkpoint, model_from_checkpoint
from bevenv.agents.perception.cli import add_commands
from bevenv.agents.perception.data import MapFrames, collate
from bevenv.agents.perception.evaluate import evaluate_map
from bevenv.agents.perception.fast import FastEncoder
from bevenv.agents.perception.losses import SetCriterion
from bevenv.agents.perception.model import MapModel
from bevenv.agents.perception.runtime import MapPerception
from bevenv.agents.perception.train import TrainOptions, compute_loss, train
from bevenv.dataset import DatasetSpec, generate
from bevenv.perception import Perception
from bevenv.types import VectorMap
from bevenv.wrappers import ForecastingWrapper

from perception_tiny import one_thread, tiny  # noqa: F401  (one_thread: autouse fixture)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("mapds")
    spec = DatasetSpec(("Intersection",), episodes=1, max_steps=6, frame_stride=2,
                       env_options={"ego": "autopilot", "image_size": [64, 32], "depth": True})
    generate(root, spec, progress=False)
    return root


def test_tiny_overfit_reduces_the_loss(dataset):
    torch.manual_seed(0)
    cfg = tiny("maptrv2", decoder_layers=2)
    frames = MapFrames(dataset, depth=True)
    batch = collate([frames[0], frames[1]], cfg.image_size)
    model = MapModel(cfg).train()
    crit = SetCriterion(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss, logs = compute_loss(model, crit, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(logs)
    first, last = losses[0], np.mean([l["loss"] for l in losses[-3:]])
    assert last < 0.5 * first["loss"], (first, losses[-1])
    assert losses[-1]["pts"] < 0.6 * first["pts"]


def _weights(path):
    return load_checkpoint(path)["model"]


def test_resume_is_exact_and_checkpoints_load_weights_only(dataset, tmp_path):
    cfg = tiny("maptr")  # temporal: exercises the memory clips too
    opts = dict(batch_size=2, warmup=2, ckpt_every=2, log_every=1, seed=3, threads=1)
    straight = train(cfg, dataset, tmp_path / "a", TrainOptions(steps=4, **opts), progress=False)
    assert straight["steps"] == 4
    train(cfg, dataset, tmp_path / "b", TrainOptions(steps=2, **opts), progress=False)
    resumed = train(cfg, dataset, tmp_path / "b", TrainOptions(steps=4, **opts), progress=False)
    assert resumed["steps"] == 4
    a, b = _weights(tmp_path / "a" / "checkpoint.pt"), _weights(tmp_path / "b" / "checkpoint.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    rows = (tmp_path / "b" / "log.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [1, 2, 3, 4]
    ckpt = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ckpt["config"] == cfg.to_dict() and ckpt["step"] == 4 and "optimizer" in ckpt
    with pytest.raises(ValueError, match="another config"):
        train(tiny("maptr", channels=8, attn_heads=2), dataset, tmp_path / "b", TrainOptions(steps=5, **opts), progress=False)
    small = export_weights(tmp_path / "b" / "checkpoint.pt", tmp_path / "small.pt", half=True, metrics={"mAP": 0.1})
    model, cfg2, meta = model_from_checkpoint(small)
    assert cfg2 == cfg and "optimizer" not in meta and meta["metrics"]["mAP"] == 0.1
    assert small.stat().st_size < (tmp_path / "b" / "checkpoint.pt").stat().st_size


def test_eval_map_uses_the_accumulator(dataset, monkeypatch):
    cfg = tiny("maptrv2-cl")
    frames = MapFrames(dataset)
    model = MapModel(cfg)
    metrics = evaluate_map(model, cfg, frames, progress=False)
    assert metrics["num_frames"] == len(frames) and 0.0 <= metrics["mAP"] <= 1.0
    assert {"AP_centerline", "AP_divider@0.5", "mAP@1.5", "mAP_3class"} <= metrics.keys()
    # An oracle decoder (the GT itself, with scores) must score mAP 1.
    gts = iter([frames[i] for i in range(len(frames))])

    def oracle(out, cfg, score_threshold=0.0, max_elements=None):
        item = next(gts)
        keep = np.isin(item["map_classes"], cfg.classes)
        n = int(keep.sum())
        return [VectorMap(item["map_points"][keep], item["map_classes"][keep], np.full(n, -1), np.ones(n, np.float32))]

    monkeypatch.setattr(evaluate_mod, "postprocess", oracle)
    perfect = evaluate_map(model, cfg, frames, progress=False, batch_size=1)
    assert perfect["mAP"] == pytest.approx(1.0)


@pytest.mark.parametrize("name", ["maptrv2-cl", "streammapnet"])
def test_eval_map_inference_path_scores_as_the_reference_forward(dataset, name):
    cfg = tiny(name)
    frames = MapFrames(dataset)
    torch.manual_seed(0)
    model = MapModel(cfg)
    fast = evaluate_map(model, cfg, frames, progress=False)
    reference = evaluate_map(model, cfg, frames, progress=False, fast=False)
    keys = [k for k in reference if k.startswith(("AP_", "mAP"))]
    assert keys and {k: fast[k] for k in keys} == pytest.approx({k: reference[k] for k in keys}, abs=1e-6)
    assert fast["num_pred"] == reference["num_pred"] and sum(reference["num_pred"].values()) > 0


@pytest.mark.parametrize("horizon, expected", [(None, "011"), (2, "010"), (1, "000")])
def test_eval_map_memory_horizon_drops_the_memory_every_n_frames(dataset, monkeypatch, horizon, expected):
    cfg = tiny("streammapnet")
    frames = MapFrames(dataset)
    model = MapModel(cfg)
    had_memory = []
    encode = FastEncoder.encode

    def recording(self, images, intrinsics, cam_to_ego, memory=None, memory_valid=None, timings=None):
        had_memory.append(memory is not None and bool(memory_valid.any()))
        return encode(self, images, intrinsics, cam_to_ego, memory, memory_valid, timings)

    monkeypatch.setattr(FastEncoder, "encode", recording)
    evaluate_map(model, cfg, frames, progress=False, memory_horizon=horizon)
    assert len(had_memory) == len(frames) == 3  # one episode of three frames
    assert "".join(str(int(m)) for m in had_memory) == expected
    with pytest.raises(ValueError, match="memory_horizon"):
        evaluate_map(model, cfg, frames, progress=False, memory_horizon=0)


def test_eval_map_reports_both_ap_variants_from_one_pass(dataset):
    from bevenv.agents.perception.evaluate import format_metrics
    from bevenv.eval.metrics import AP_VARIANTS

    cfg = tiny("maptrv2-cl")
    frames = MapFrames(dataset)
    torch.manual_seed(0)
    model = MapModel(cfg)
    both = evaluate_map(model, cfg, frames, progress=False, ap_variants=AP_VARIANTS)
    assert set(both["variants"]) == {"maptr", "all-pairs"} and both["ap_variant"] == "maptr"
    for variant in AP_VARIANTS:
        alone = evaluate_map(model, cfg, frames, progress=False, ap_variants=(variant,))
        assert "variants" not in alone and alone["ap_variant"] == variant
        keys = [k for k in alone if k.startswith(("AP_", "mAP"))]
        assert {k: alone[k] for k in keys} == {k: both["variants"][variant][k] for k in keys}
    assert {k: both[k] for k in both["variants"]["maptr"]} == both["variants"]["maptr"]
    text = format_metrics(both, cfg.classes)
    assert "MapTR's AP" in text and "all-pairs AP" in text


def _checkpoint(tmp_path, name):
    torch.manual_seed(0)
    cfg = tiny(name)
    from bevenv.agents.perception.checkpoint import FORMAT, save_atomic

    path = tmp_path / f"{name}.pt"
    save_atomic({"format": FORMAT, "config": cfg.to_dict(), "model": MapModel(cfg).state_dict()}, path)
    return path


def test_perception_keeps_memory_and_drops_it_on_reset(tmp_path):
    p = MapPerception(_checkpoint(tmp_path, "streammapnet"), score_threshold=0.0)
    assert isinstance(p, Perception)
    env = gym.make("bevenv/Highway-v0", ego="autopilot")  # 160 x 96 images: resized to the model's 64 x 32
    obs, _ = env.reset(seed=0)
    from bevenv.observation import camera_frame

    cams = camera_frame(obs, env.unwrapped.rig.names)
    first = p.encode(cams, obs["ego_pose"])
    assert first.shape == (p.cfg.channels, p.cfg.bev_h, p.cfg.bev_w) and p.has_memory
    second = p.encode(cams, obs["ego_pose"])  # same frame again, now with memory
    assert not np.allclose(first, second)
    p.reset()
    assert not p.has_memory
    np.testing.assert_allclose(p.encode(cams, obs["ego_pose"]), first, rtol=1e-5, atol=1e-6)
    vmap = p.decode(first)
    assert vmap.points.shape[1:] == (20, 2) and vmap.laplace_scale.shape == vmap.points.shape
    assert len(vmap.scores) == vmap.num_elements and set(p.last_timings) == {"backbone", "pv2bev", "decode"}
    env.close()


def test_wrapper_runs_perception_every_step(tmp_path):
    p = MapPerception(_checkpoint(tmp_path, "maptrv2-cl"), score_threshold=0.0)
    env = ForecastingWrapper(gym.make("bevenv/Highway-v0", ego="autopilot"), "lane_following", perception=p, map_source="perception")
    obs, info = env.reset(seed=1)
    for _ in range(2):
        obs, _, _, _, info = env.step(1)
        assert env.last_timings["encode"] > 0 and env.last_timings["decode"] > 0
        assert p.last_timings["backbone"] > 0 and p.last_timings["pv2bev"] > 0
    env.close()


def test_cli_registers_the_commands():
    import argparse

    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command"))
    for cmd in ("train-map", "eval-map", "bench-map", "bev-figure"):
        assert parser.parse_args([cmd] + {"train-map": ["--config", "maptr", "--data", "x", "--out", "y"],
                                          "eval-map": ["--checkpoint", "c", "--data", "d"],
                                          "bench-map": [], "bev-figure": ["--checkpoints", "c"]}[cmd]).command == cmd
    eval_map = ["eval-map", "--checkpoint", "c", "--data", "d"]
    assert parser.parse_args(eval_map).ap_variant == "maptr"
    assert parser.parse_args(eval_map + ["--ap-variant", "both"]).ap_variant == "both"
    with pytest.raises(SystemExit):
        parser.parse_args(eval_map + ["--ap-variant", "nearest"])


def test_bench_reports_every_stage():
    from bevenv.agents.perception.bench import bench_model, format_bench

    from bevenv.agents.perception.onnx_runtime import available

    row = bench_model(MapModel(tiny("maptr")), warmup=1, iters=2)
    paths = ("reference", "fast", "fast-bf16") + (("fast-ort",) if available() else ())
    assert tuple(row["paths"]) == paths
    assert all(row[f"{p}_{s}_ms"] > 0 for p in paths for s in ("backbone", "pv2bev", "decoder", "total"))
    assert row["fast_encode_speedup"] > 0 and row["reference_rel_error"] == 0.0 and row["fast_rel_error"] < 1e-4
    assert not available() or row["fast-ort_rel_error"] < 1e-4  # ONNX Runtime: float tolerance
    text = format_bench([row])
    assert "maptr" in text and "ratio fp32" in text and ("ratio ort" in text) == available()


def test_bench_ablation_times_every_step():
    from bevenv.agents.perception.bench import ABLATION, ablation_steps, bench_ablation, format_ablation

    row = bench_ablation(MapModel(tiny("streammapnet")), warmup=1, iters=2)
    assert list(row["encode_ms"]) == list(ablation_steps()) and set(ABLATION) <= set(row["encode_ms"])
    assert "bf16 backbone" in row["encode_ms"] and all(v > 0 for v in row["encode_ms"].values())
    assert "step" in format_ablation([row])
