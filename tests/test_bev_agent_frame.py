"""Agent-BEV attention in each agent's frame (``bev_frame="agent"``): window geometry by hand,
invariance to rotating the scene and the BEV together, and that it learns."""

import math

import numpy as np
import pytest
import torch

from bevenv.agents.predictors.hivt.bev_attention import sample_windows
from bevenv.agents.predictors.hivt.config import HivtConfig
from bevenv.agents.predictors.hivt.losses import prediction_loss
from bevenv.agents.predictors.hivt.model import HivtModel, future_in_agent_frame
from bevenv.agents.predictors.hivt.scene import collate, scene_from_arrays
from bevenv.types import FUTURE_STEPS, HISTORY_STEPS

TINY = dict(setup="bev", bev_frame="agent", embed_dim=16, heads=2, bev_heads=2, bev_mlp_dim=16, bev_channels=2)
SQUARE = dict(bev_size=(20, 20), x_range=(-10.0, 10.0), y_range=(-10.0, 10.0), bev_window=(6, 4), patch=(3, 2))


def index_bev(rows=60, cols=30) -> torch.Tensor:
    """(1, 2, rows, cols): channel 0 holds row + 1, channel 1 column + 1 (0 is the padding)."""
    r, c = torch.meshgrid(torch.arange(rows, dtype=torch.float32), torch.arange(cols, dtype=torch.float32), indexing="ij")
    return torch.stack([r + 1, c + 1])[None]


def window_of(bev, x, y, heading, cfg):
    xy = torch.tensor([[[x, y]]], dtype=torch.float32)
    h = torch.tensor([[heading]], dtype=torch.float32)
    windows, inside = sample_windows(bev, xy, h.cos(), h.sin(), cfg)
    return windows[0, 0], inside[0, 0]


def test_an_agent_facing_the_egos_way_reads_the_cells_around_it():
    # 60 x 30 grid of 1 m cells over x in [-15, 15], y in [-30, 30]; a 6 x 4 window at the origin
    # facing +y (as the ego does) covers x in [-2, 2], y in [-3, 3]: rows 27..32, columns 13..16.
    cfg = HivtConfig(**{**TINY, "bev_window": (6, 4), "patch": (3, 2)})
    bev = index_bev()
    window, inside = window_of(bev, 0.0, 0.0, math.pi / 2, cfg)
    assert torch.allclose(window, bev[0, :, 27:33, 13:17], atol=1e-4) and inside.all()


def test_a_turned_agent_reads_its_window_turned_with_it():
    cfg = HivtConfig(**{**TINY, "bev_window": (6, 4), "patch": (3, 2)})
    bev = index_bev()
    # Facing +x: window cell (0, 0) is 2.5 m ahead (x = 2.5) and 1.5 m to the left (y = 1.5):
    # column 2.5 + 14.5 = 17, row 29.5 - 1.5 = 28; cell (5, 3) is at (-2.5, -1.5): column 12, row 31.
    window, _ = window_of(bev, 0.0, 0.0, 0.0, cfg)
    assert window[:, 0, 0].tolist() == pytest.approx([28 + 1, 17 + 1], abs=1e-4)
    assert window[:, 5, 3].tolist() == pytest.approx([31 + 1, 12 + 1], abs=1e-4)
    # Facing -x, the same cell (0, 0) is at (-2.5, -1.5).
    window, _ = window_of(bev, 0.0, 0.0, math.pi, cfg)
    assert window[:, 0, 0].tolist() == pytest.approx([31 + 1, 12 + 1], abs=1e-4)
    # Moved 3 m forward along +y, facing +y: the same window three rows further up.
    window, _ = window_of(bev, 0.0, 3.0, math.pi / 2, cfg)
    assert torch.allclose(window, bev[0, :, 24:30, 13:17], atol=1e-4)


def test_window_cells_off_the_grid_read_zeros_and_are_marked():
    cfg = HivtConfig(**{**TINY, "bev_window": (6, 4), "patch": (3, 2)})
    # At (-14, 29) facing +y: rows of the window 2.5 and 1.5 m ahead (y = 31.5, 30.5) and the
    # column 1.5 m to the left (x = -15.5) are off the grid; the rest is inside.
    window, inside = window_of(index_bev(), -14.0, 29.0, math.pi / 2, cfg)
    expected = torch.zeros(6, 4, dtype=torch.bool)
    expected[2:, 1:] = True
    assert torch.equal(inside, expected)
    assert window[:, 2, 1].tolist() == pytest.approx([0 + 1, 0 + 1], abs=1e-4)  # y = 29.5, x = -14.5: cell (0, 0)
    assert window[:, 0, 0].tolist() == [0.0, 0.0]


def test_rotating_the_scene_and_the_bev_together_leaves_every_window_unchanged():
    cfg = HivtConfig(**{**TINY, **SQUARE})
    rng = np.random.default_rng(0)
    bev = torch.tensor(rng.normal(size=(1, 2, 20, 20)), dtype=torch.float32)
    xy = torch.tensor(rng.uniform(-6, 6, (1, 5, 2)), dtype=torch.float32)
    heading = torch.tensor(rng.uniform(-3, 3, (1, 5)), dtype=torch.float32)
    before, inside_before = sample_windows(bev, xy, heading.cos(), heading.sin(), cfg)
    for quarter_turns in (1, 2, 3):
        angle = quarter_turns * math.pi / 2
        c, s = round(math.cos(angle)), round(math.sin(angle))
        turned_xy = torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)
        turned_bev = torch.rot90(bev, quarter_turns, (-2, -1))  # the grid's content turned counter-clockwise
        after, inside_after = sample_windows(turned_bev, turned_xy, (heading + angle).cos(), (heading + angle).sin(), cfg)
        assert torch.allclose(before, after, atol=1e-4) and torch.equal(inside_before, inside_after)
    # an ego-frame reading (the window not turned with the agent) would change
    still, _ = sample_windows(torch.rot90(bev, 1, (-2, -1)), xy, heading.cos(), heading.sin(), cfg)
    assert not torch.allclose(before, still, atol=1e-2)


def square_scene(rng, n=4, quarter_turns=0):
    """A random scene on the square grid, turned ``quarter_turns`` x 90 degrees with its BEV."""
    t = np.arange(HISTORY_STEPS, dtype=np.float32)
    start = rng.uniform(-6, 6, (n, 2)).astype(np.float32)
    vel = rng.uniform(-5, 5, (n, 2)).astype(np.float32)
    xy = start[:, None] + vel[:, None] * 0.1 * (t[None, :, None] - HISTORY_STEPS + 1)
    future = xy[:, -1:] + vel[:, None] * 0.1 * np.arange(1, FUTURE_STEPS + 1, dtype=np.float32)[None, :, None]
    heading = np.repeat(np.arctan2(vel[:, 1], vel[:, 0])[:, None], HISTORY_STEPS, 1).astype(np.float32)
    bev = rng.normal(size=(2, 20, 20)).astype(np.float32)
    angle = quarter_turns * math.pi / 2
    rot = np.array([[round(math.cos(angle)), -round(math.sin(angle))], [round(math.sin(angle)), round(math.cos(angle))]],
                   np.float32)
    return scene_from_arrays({"xy": xy @ rot.T, "valid": np.ones((n, HISTORY_STEPS), bool), "heading": heading + angle},
                             np.zeros((0, 20, 2), np.float32), np.zeros(0, np.int64), None, np.ones(n, bool), 10,
                             bev=np.rot90(bev, quarter_turns, (-2, -1)).copy(), future=future @ rot.T,
                             future_valid=np.ones((n, FUTURE_STEPS), bool))


def test_the_agent_frame_model_is_invariant_to_turning_scene_and_bev():
    torch.manual_seed(0)
    model = HivtModel(HivtConfig(**{**TINY, **SQUARE})).eval()
    with torch.no_grad():
        outs = [model(collate([square_scene(np.random.default_rng(1), quarter_turns=k)])) for k in (0, 1, 3)]
    for other in outs[1:]:
        for key in ("loc", "scale", "logits"):
            assert torch.allclose(outs[0][key], other[key], atol=1e-4), key


def test_the_agent_frame_model_learns():
    torch.manual_seed(0)
    model = HivtModel(HivtConfig(**{**TINY, **SQUARE}))
    batch = collate([square_scene(np.random.default_rng(k)) for k in range(4)])
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss = prediction_loss(model(batch), future_in_agent_frame(batch), batch.future_valid, batch.target)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.agent_bev.patches.parameters())


def test_bad_bev_frame_and_untiled_window_are_refused():
    with pytest.raises(ValueError, match="bev_frame must be one of"):
        HivtConfig(setup="bev", bev_frame="world")
    with pytest.raises(ValueError, match="agent's BEV window"):
        HivtConfig(setup="bev", bev_frame="agent", bev_window=(7, 4), patch=(3, 2))


def test_padding_agents_changes_nothing_and_the_chosen_agents_match_the_padded_form():
    torch.manual_seed(0)
    model = HivtModel(HivtConfig(**{**TINY, **SQUARE})).eval()
    small, big = square_scene(np.random.default_rng(2), n=3), square_scene(np.random.default_rng(3), n=6)
    with torch.no_grad():
        alone = model(collate([small]))["loc"][0, :3]
        batched = model(collate([small, big]))["loc"][0, :3]
        batch = collate([small, big])
        cos, sin = batch.heading.cos(), batch.heading.sin()
        which = (torch.tensor([0, 1, 1]), torch.tensor([2, 0, 5]))
        padded = model.agent_bev(batch.bev, batch.xy[:, :, -1], cos, sin)
        chosen = model.agent_bev(batch.bev, batch.xy[:, :, -1], cos, sin, which)
    assert torch.allclose(alone, batched, atol=1e-5)
    assert torch.allclose(chosen, padded[which], atol=1e-6)
