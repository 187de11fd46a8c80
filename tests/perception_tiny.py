"""Tiny map-model configs and a tiny generated dataset shared by the test_perception_* files."""

from bevenv.agents.perception.config import get_config

TINY = dict(
    image_size=(64, 32), backbone_channels=(8, 16, 16), feat_channels=16, channels=16, attn_heads=2,
    ffn_channels=32, bev_h=12, bev_w=6, num_queries=6, decoder_layers=1, depth_range=(1.0, 41.0, 4.0),
    bev_neck_blocks=1, pillar_heights=(0.0, 1.0),
)


def tiny(name: str, **over):
    extra = {"num_queries": 8} if name == "maptrv2-cl" else {}
    return get_config(name, **{**TINY, **extra, **over})


import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models run fastest on one thread (and never oversubscribe a shared CPU)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
