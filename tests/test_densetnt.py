"""The DenseTNT-style predictor: shapes, goal candidates and NMS by hand, invariance, the
setups' inputs, training (loss goes down, resumes exactly) and the predictor contract."""

import json
import math

import numpy as np
import pytest
import torch

from bevenv import cli
from bevenv.agents.predictors.densetnt.config import SETUPS, DenseTntConfig, paper_training
from bevenv.agents.predictors.densetnt.data import load_setup_samples, training_scene
from bevenv.agents.predictors.densetnt.goals import free_grid, goal_candidates, select_goals
from bevenv.agents.predictors.densetnt.model import DenseTntModel, sample_bev
from bevenv.agents.predictors.densetnt.train import batch_loss, export_densetnt, train_densetnt
from bevenv.agents.predictors.densetnt.views import kinematic_goal, target_views
from bevenv.agents.predictors.hivt.scene import collate
from bevenv.agents.predictors.hivt.train import PredictorTrainOptions
from bevenv.predictor import make_predictor, validate_forecast
from bevenv.types import FUTURE_STEPS, NUM_MODES
from training_checks import assert_resumes_exactly
from perception_tiny import one_thread  # noqa: F401  (autouse fixture)
from test_hivt import pred_data, random_scene, transform  # noqa: F401  (pred_data: the tiny dataset fixture)

BEV = dict(bev_channels=4, bev_size=(12, 6), patch=(6, 3))
SMALL = dict(hidden=16, heads=2, bev_heads=2, bev_mlp_dim=16, subgraph_layers=2, bev_vertex_channels=4, **BEV)


def small(setup: str, **over) -> DenseTntConfig:
    return DenseTntConfig(setup=setup, **{**SMALL, **over})


def batch_of(*scenes):
    return collate(list(scenes))


def decoded(model, batch):
    with torch.no_grad():
        out = model(batch, target_views(batch))
        return out, *model.decode(out)


# ---------------------------------------------------------------------- shapes and geometry
@pytest.mark.parametrize("setup", SETUPS)
def test_every_setup_gives_six_goal_conditioned_modes_per_target(setup):
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    model = DenseTntModel(small(setup)).eval()
    batch = batch_of(random_scene(rng, n=4, lanes=5), random_scene(rng, n=3, lanes=2))
    out, loc, prob = decoded(model, batch)
    views = int(batch.target.sum())
    assert loc.shape == (views, NUM_MODES, FUTURE_STEPS, 2) and prob.shape == (views, NUM_MODES)
    assert torch.allclose(prob.sum(-1), torch.ones(views)) and (prob >= 0).all()
    assert torch.isfinite(loc).all()
    grid = len(free_grid(model.cfg))
    assert out["candidates"].shape == (views, 5 * model.cfg.goal_points * 3 + grid, 2)
    assert torch.isfinite(batch_loss(model, batch)["total"])


def test_goal_candidates_lie_along_and_beside_a_lane_by_hand():
    cfg = DenseTntConfig(goal_lateral=(-2.0, 0.0, 2.0), goal_radius=6.5, free_goals=False)
    lane = torch.stack([torch.arange(10.0), torch.zeros(10)], -1)[None, None]  # along +x, 1 m apart
    points, valid = goal_candidates(lane, torch.ones(1, 1, dtype=torch.bool), cfg)
    pts = points[0].view(10, 3, 2)
    assert torch.allclose(pts[3], torch.tensor([[3.0, -2.0], [3.0, 0.0], [3.0, 2.0]]))  # left normal of +x is +y
    assert valid[0].view(10, 3)[:, 1].tolist() == [True] * 7 + [False] * 3  # beyond 6.5 m dropped
    assert valid[0].view(10, 3)[6].tolist() == [True] * 3  # (6, +-2) is 6.32 m away
    assert valid[0].view(10, 3)[7].tolist() == [False] * 3


def test_free_grid_covers_its_box_with_its_step():
    cfg = DenseTntConfig(free_grid=(0.0, 6.0, -3.0, 3.0, 3.0))
    grid = free_grid(cfg)
    assert len(grid) == 3 * 3
    assert {tuple(p) for p in grid.tolist()} == {(x, y) for x in (0.0, 3.0, 6.0) for y in (-3.0, 0.0, 3.0)}
    with pytest.raises(ValueError, match="free_grid"):
        DenseTntConfig(free_grid=(0.0, 6.0, -3.0, 3.0, 0.0))


def test_nms_goal_selection_by_hand():
    points = torch.tensor([[[0.0, 0], [1.0, 0], [2.5, 0], [5.0, 0], [5.5, 0], [9.0, 0]]])
    scores = torch.tensor([[5.0, 4.0, 3.0, 2.0, 1.0, 0.0]])
    valid = torch.ones(1, 6, dtype=torch.bool)
    # 0 taken, 1 m suppressed (< 2 m), 2.5 taken, 5 taken (2.5 m from 2.5), 5.5 suppressed, 9 taken
    assert select_goals(points, scores, valid, 4, 2.0).tolist() == [[0, 2, 3, 5]]
    # NMS runs out after four: the most probable of the rest fill the set
    assert select_goals(points, scores, valid, 6, 2.0).tolist() == [[0, 2, 3, 5, 1, 4]]
    # an invalid candidate is never taken, however probable; 1 m then suppresses 2.5
    valid[0, 0] = False
    assert select_goals(points, scores, valid, 3, 2.0).tolist() == [[1, 3, 5]]
    # fewer valid candidates than modes: the best one repeats
    few = torch.tensor([[False, False, True, False, True, False]])
    assert select_goals(points, scores, few, 4, 2.0).tolist() == [[2, 4, 2, 2]]
    with pytest.raises(ValueError, match="at least one valid"):
        select_goals(points, scores, torch.zeros(1, 6, dtype=torch.bool), 2, 2.0)


def test_kinematic_goal_holds_the_last_velocity_in_the_target_frame_by_hand():
    rng = np.random.default_rng(4)
    scene = random_scene(rng, n=2, lanes=1)
    scene["heading"][:] = math.pi / 2  # both face +y
    scene["xy"][0, -2:] = [[5.0, 1.0], [5.0, 2.0]]  # 1 m per step along +y: straight ahead, 30 m in 3 s
    scene["xy"][1, -2:] = [[0.0, 0.0], [0.5, 0.0]]  # 0.5 m per step along +x: to the target's right (-y)
    scene["valid"][1, -2] = True
    batch = batch_of(scene)
    goal = kinematic_goal(batch, target_views(batch), FUTURE_STEPS)
    assert torch.allclose(goal, torch.tensor([[30.0, 0.0], [0.0, -15.0]]), atol=1e-4)
    batch.valid[0, 1, -2] = False  # no second observed step: no velocity
    assert torch.allclose(kinematic_goal(batch, target_views(batch), FUTURE_STEPS)[1], torch.zeros(2))


def test_sample_bev_reads_cell_centres_and_interpolates_between_them():
    cfg = DenseTntConfig(x_range=(-3.0, 3.0), y_range=(-6.0, 6.0), bev_size=(4, 2), bev_channels=1)  # 3 m cells
    bev = torch.arange(8.0).view(1, 1, 4, 2)  # value = row * 2 + col; row 0 at the front (y = +6)
    centre = torch.tensor([[[1.5, 1.5]]])  # row 1 (y in [0, 3)), column 1 (x in [0, 3))
    assert sample_bev(bev, centre, cfg).item() == pytest.approx(3.0)
    between = torch.tensor([[[0.0, 1.5]]])  # halfway between columns 0 and 1 of row 1
    assert sample_bev(bev, between, cfg).item() == pytest.approx(2.5)


# ---------------------------------------------------------------------- invariance and inputs
@pytest.mark.parametrize("setup", ["gt-map", "baseline"])
def test_vector_setups_are_invariant_to_rotating_and_moving_the_scene(setup):
    """Everything decode() reads (candidates, their logits and offsets, the target node; all in
    the target's frame) is unchanged, so are its goals and trajectories. (Its outputs are
    not compared directly: an untrained model's near-equal logits let NMS break ties on 1e-7.)"""
    rng = np.random.default_rng(1)
    torch.manual_seed(1)
    model = DenseTntModel(small(setup)).eval()
    scene = random_scene(rng, n=4, lanes=5)
    out = decoded(model, batch_of(scene))[0]
    moved = decoded(model, batch_of(transform(scene, 1.1, (30.0, -12.0))))[0]
    for key in ("candidates", "logits", "offsets", "target"):
        assert torch.allclose(out[key], moved[key], atol=1e-4), key
    assert torch.equal(out["candidate_valid"], moved["candidate_valid"])


def test_bev_agents_reads_no_history_and_the_others_do():
    rng = np.random.default_rng(2)
    scene = random_scene(rng, n=4, lanes=3)
    noisy = dict(scene, xy=scene["xy"].copy(), valid=scene["valid"].copy())
    noisy["xy"][:, :-1] += rng.normal(0, 3.0, noisy["xy"][:, :-1].shape).astype(np.float32)
    noisy["valid"][2, :10] = False
    for setup, same in (("bev-agents", True), ("baseline", False)):
        torch.manual_seed(2)
        model = DenseTntModel(small(setup)).eval()
        a, b = decoded(model, batch_of(scene))[0]["logits"], decoded(model, batch_of(noisy))[0]["logits"]
        assert torch.allclose(a, b) == same, setup


@pytest.mark.parametrize("setup", ["bev-vertices", "bev-agents"])
def test_bev_strategies_read_the_bev_and_refuse_to_run_without_it(setup):
    rng = np.random.default_rng(3)
    torch.manual_seed(3)
    model = DenseTntModel(small(setup)).eval()
    scene = random_scene(rng, n=3, lanes=4)
    other = dict(scene, bev=scene["bev"] + rng.normal(0, 1, scene["bev"].shape).astype(np.float32))
    assert not torch.allclose(decoded(model, batch_of(scene))[0]["logits"], decoded(model, batch_of(other))[0]["logits"])
    with pytest.raises(ValueError, match="needs scene.bev"):
        decoded(model, batch_of(dict(scene, bev=None)))


def test_config_names_what_is_accepted():
    with pytest.raises(ValueError, match="bev-vertices"):
        DenseTntConfig(setup="bev")
    with pytest.raises(ValueError, match="unknown DenseTntConfig fields"):
        DenseTntConfig.from_dict({"setup": "baseline", "embed_dim": 64})
    paper = DenseTntConfig(setup="bev-vertices", paper=True)
    assert (paper.hidden, paper.map_hidden, paper.dropout) == (128, 256, 0.2)  # the appendix: a 2x wider lane subgraph
    assert DenseTntConfig.from_dict(paper.to_dict()) == paper
    assert paper_training("bev-vertices", "maptrv2-cl") == (2e-4, 0.05) and paper_training("gt-map", None) == (1e-3, 1e-2)
    s3 = DenseTntConfig(setup="bev-agents", paper=True)
    assert (s3.bev_depth, s3.bev_heads, s3.bev_mlp_dim, s3.patch) == (6, 16, 128, (6, 3))  # Table 6's StreamMapNet row


# ---------------------------------------------------------------------- training and the predictor
def test_a_tiny_training_run_lowers_the_loss(pred_data, tmp_path):
    root, _, _ = pred_data
    samples = load_setup_samples(root, None, "gt-map")
    cfg = small("gt-map")
    opts = PredictorTrainOptions(steps=40, batch_size=2, lr=3e-3, warmup=2, log_every=10)
    fixed = collate([training_scene(s, cfg) for s in samples[:2]])
    torch.manual_seed(0)
    before = batch_loss(DenseTntModel(cfg).eval(), fixed)  # the weights train_densetnt starts from
    train_densetnt(cfg, samples, tmp_path / "run", opts, progress=False)
    predictor = make_predictor("densetnt", checkpoint=export_densetnt(tmp_path / "run", tmp_path / "d.pt", half=False))
    after = batch_loss(predictor.model, fixed)
    assert all(after[k] < before[k] for k in ("goal", "offset", "traj")), (before, after)  # every part learns
    assert after["total"] < 0.9 * before["total"], (before, after)


def test_validated_training_keeps_the_best_by_validation_as_best_pt_and_it_loads_as_densetnt(pred_data, tmp_path):
    from bevenv.eval.prediction_table import score_episodes

    root, _, _ = pred_data
    samples = load_setup_samples(root, None, "gt-map")
    opts = PredictorTrainOptions(max_epochs=6, batch_size=1, lr=3e-3, warmup=1, eval_every=1, patience=2)
    summary = train_densetnt(small("gt-map"), samples, tmp_path / "run", opts, val_samples=samples, progress=False)
    history = summary["validation"]
    values = [h["val_minFDE6"] for h in history]
    best_at = values.index(min(values))
    assert len(values) >= 3 and summary["best_val_minFDE6"] == min(values)
    assert summary["best_step"] == history[best_at]["step"] and summary["num_val_samples"] == len(samples)
    assert summary["stopped_early"] == (len(values) - 1 - best_at >= 2)  # patience 2, counted by hand
    best = torch.load(summary["best_checkpoint"], weights_only=True)
    assert best["step"] == summary["best_step"] and "optimizer" not in best
    # paper-table's scorer through the densetnt:PATH predictor gives best.pt the validation's number
    predictor = make_predictor(f"densetnt:{summary['best_checkpoint']}")
    episodes = score_episodes(predictor, samples)["all"]
    assert sum(e["minFDE_6"] for e in episodes) / sum(e["n"] for e in episodes) == pytest.approx(min(values), rel=1e-5)
    assert export_densetnt(tmp_path / "run", tmp_path / "best16.pt") and \
        torch.load(tmp_path / "best16.pt", weights_only=True)["step"] == summary["best_step"]  # a validated run exports best.pt


def test_training_resumes_to_the_same_weights_and_the_predictor_keeps_the_contract(pred_data, tmp_path):
    root, features, cfg_map = pred_data
    samples = load_setup_samples(root, features, "bev-vertices")
    cfg = small("bev-vertices", bev_channels=cfg_map.channels, bev_size=(cfg_map.bev_h, cfg_map.bev_w))
    opts = PredictorTrainOptions(steps=4, batch_size=2, warmup=1)
    assert_resumes_exactly(train_densetnt, cfg, samples, tmp_path, opts)

    path = export_densetnt(tmp_path / "full", tmp_path / "densetnt.pt")
    predictor = make_predictor(f"densetnt:{path}")
    assert predictor.requires == frozenset({"history", "vector_map", "bev"})
    smp = next(s for s in samples if s.scored_mask.any())
    inputs = smp.inputs(predictor.requires)
    forecast = validate_forecast(predictor.predict(inputs), "densetnt", inputs.target_ids)
    assert forecast.trajectories.shape == (int(smp.scored_mask.sum()), NUM_MODES, FUTURE_STEPS, 2)
    with pytest.raises(ValueError, match="BEV grid"):
        predictor.predict(smp.inputs(frozenset({"history", "vector_map"})))
    with pytest.raises(ValueError, match="not a bevenv"):
        make_predictor(f"hivt:{path}")
    from bevenv.eval.runner import evaluate  # in the loop, behind a map model: its decoded map and its BEV

    result = evaluate(["Intersection"], [f"densetnt:{path}"], episodes=1, steps=25, out=tmp_path / "eval", progress=False,
                      env_kwargs={"image_size": [64, 32]}, perception=str(root / "maptr-tiny.pt"))
    assert {r["predictor"] for r in result.records} == {f"densetnt:{path}@maptr-tiny"}
    assert all(r["timings_ms"]["predict"] > 0 and r["timings_ms"]["decode"] > 0 for r in result.records)  # it ran on the decoded map
    with pytest.raises(ValueError, match="train one"):
        make_predictor("densetnt")


def test_train_predictor_cli_trains_densetnt_and_keeps_hivt_the_default(pred_data, tmp_path):
    root, _, _ = pred_data
    args = ["train-predictor", "--setup", "gt-map", "--data", str(root), "--steps", "2", "--batch-size", "2", "--quiet"]
    assert cli.main([*args, "--model", "densetnt", "--embed-dim", "16", "--out", str(tmp_path / "d"),
                     "--export", str(tmp_path / "d.pt")]) == 0
    assert make_predictor("densetnt", checkpoint=tmp_path / "d.pt").cfg.hidden == 16
    assert cli.main([*args, "--model", "densetnt", "--embed-dim", "16", "--val-data", str(root), "--max-epochs", "1", "--eval-every", "1",
                     "--out", str(tmp_path / "v")]) == 0  # the convergence rule: validated, best.pt kept
    summary = json.loads((tmp_path / "v" / "summary.json").read_text())
    assert len(summary["validation"]) == summary["steps"] and make_predictor(f"densetnt:{tmp_path / 'v' / 'best.pt'}").cfg.hidden == 16
    assert cli.main([*args, "--embed-dim", "16", "--out", str(tmp_path / "h"), "--export", str(tmp_path / "h.pt")]) == 0
    assert make_predictor("hivt", checkpoint=tmp_path / "h.pt").cfg.setup == "gt-map"
    assert cli.main([*args, "--model", "densetnt", "--setup", "bev", "--out", str(tmp_path / "x")]) == 2
    assert cli.main([*args, "--model", "densetnt", "--paper", "--lr", "0.5", "--out", str(tmp_path / "p")]) == 0
    paper = torch.load(tmp_path / "p" / "checkpoint.pt", weights_only=True)
    assert paper["config"]["hidden"] == 128 and (paper["train"]["lr"], paper["train"]["weight_decay"]) == (1e-3, 1e-2)


def test_the_table_builds_densetnt_rows_end_to_end_and_resumes(pred_data, tmp_path):
    from bevenv.eval.prediction_table import DENSETNT_ROWS

    root, features, _ = pred_data
    data = tmp_path / "data"  # the tiny dataset, its map model's features under streammapnet's name (strategy 3's)
    (data / "features").mkdir(parents=True)
    for path in root.iterdir():
        if path.suffix in (".npz", ".json"):
            (data / path.name).symlink_to(path)
    (data / "features" / "streammapnet").symlink_to(features, target_is_directory=True)
    out = tmp_path / "table"
    args = ["paper-table", "--train", str(data), "--val", str(data), "--test", str(data), "--configs", "streammapnet",
            "--predictors", "densetnt", "--seeds", "1", "--curve-config", "off", "--max-epochs", "1", "--patience", "1",
            "--out", str(out), "--doc", str(tmp_path / "table.md"), "--quiet"]
    assert cli.main(args) == 0
    page = (tmp_path / "table.md").read_text()
    for row in ("densetnt-baseline", "densetnt-unc", "densetnt-bev-vertices", "densetnt-bev-agents"):
        assert f"| streammapnet | {row} | 1 |" in page
    assert "| — | densetnt-gt-map | 1 |" in page and "| gt-map |" not in page  # no HiVT row without hivt in --predictors
    assert "| streammapnet densetnt-bev-vertices | streammapnet densetnt-baseline |" in page
    assert "| streammapnet densetnt-bev-agents | streammapnet densetnt-baseline |" in page
    assert {p.name for p in (out / "streammapnet").iterdir()} | {p.name for p in (out / "no-map-model").iterdir()} == set(DENSETNT_ROWS)
    record = json.loads((out / "streammapnet" / "densetnt-bev-agents" / "seed0" / "scores.json").read_text())
    assert record["checkpoint"].endswith("best.pt") and record["producer"]["predictor"]["spec"] == "densetnt"
    assert record["train"]["best_step"] is not None and record["train"]["setup"] == "bev-agents"
    assert make_predictor(f"densetnt:{record['checkpoint']}").cfg.setup == "bev-agents"
    done = {p: p.stat().st_mtime_ns for p in out.rglob("scores.json")}
    assert cli.main(args) == 0 and {p: p.stat().st_mtime_ns for p in out.rglob("scores.json")} == done  # resumed: nothing redone


def test_bench_stack_times_densetnts_both_paths_and_its_direct_path_still_decodes_the_map(pred_data, tmp_path):
    from bevenv.eval.bench_stack import format_stack_bench, run_stack_bench

    root, _, _ = pred_data
    row = run_stack_bench(str(root / "maptr-tiny.pt"), str(root), scenes=2, warmup=1, repeats=1, progress=False,
                          predictor="densetnt")
    med = row["median_ms"]
    assert row["predictor"] == "densetnt" and med["direct"]["decode"] > 0.0 and med["decode"]["decode"] > 0.0  # goals need the map
    assert row["speedup"] == pytest.approx(med["decode"]["total"] / med["direct"]["total"])
    scaling = row["scaling"]
    assert all(len(scaling["by_elements"][p]) == len(scaling["elements"]) for p in ("decode", "direct"))
    assert "maptr" in format_stack_bench([row]) and " densetnt " in format_stack_bench([row])
    with pytest.raises(ValueError, match="must be one of"):
        run_stack_bench(str(root / "maptr-tiny.pt"), str(root), predictor="tnt")


def test_candidate_attention_equals_the_masked_attention_it_fuses():
    from bevenv.agents.predictors.densetnt.decoder import candidate_attention
    from bevenv.agents.predictors.hivt.embedding import MaskedAttention

    torch.manual_seed(0)
    attn = MaskedAttention(16, 2)
    query, nodes = torch.randn(3, 50, 16), torch.randn(3, 7, 16)
    valid = torch.rand(3, 7) > 0.4
    valid[:, 0] = True
    assert torch.allclose(candidate_attention(attn, query, nodes, valid), attn(query, nodes, valid), atol=1e-6)
    valid[1] = False  # a view with nothing to attend to gets what MaskedAttention gives it
    assert torch.allclose(candidate_attention(attn, query, nodes, valid), attn(query, nodes, valid), atol=1e-6)
