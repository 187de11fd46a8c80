"""Typed configuration of the HiVT-style predictor and its four map setups.

==========  ==================================================================
setup       what the agent-map part of the local encoder sees
==========  ==================================================================
gt-map      the privileged GT vector map (lane segments; an upper bound)
baseline    the map model's decoded vector map
unc         the decoded map plus each vertex's Laplace scale as lane features
bev         no vector map: agent-BEV attention over ViT-style BEV patches (``bev_frame``:
            of the ego-frame grid, or of a window turned to each agent's heading)
none        nothing: the agents' histories alone (what the map is worth at all)
==========  ==================================================================

The small default (embedding 64, one layer per stage) trains on a 2-core CPU; the paper's
HiVT-64 has more layers (``temporal_layers=4``, ``global_layers=3``) and its BEV attention
the sizes of the paper's Table 6 (``PAPER_BEV_ATTENTION``). The patch size is counted in
BEV cells (rows along y, columns along x): (6, 3) cuts the 60 x 30 CPU grid into the
same 10 x 10 patches as the paper's (20, 10) on its 200 x 100 grid.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..dict_config import DictConfig

SETUPS = ("gt-map", "baseline", "unc", "bev", "none")
BEV_FRAMES = ("ego", "agent")
MAP_SETUPS = ("gt-map", "baseline", "unc")  # the ones that read a vector map
FEATURE_SETUPS = ("baseline", "unc", "bev")  # the ones that read the map model's outputs (bevenv cache-features)
NUM_MAP_CLASSES = 4  # bevenv.types.MapClass
# The convergence rule (train-predictor --val-data; docs/prediction.md, "Training"): cosine over
# MAX_EPOCHS, validation minFDE_6 once per epoch, stop after PATIENCE epochs without a new best.
# 12 epochs of the 20,942-sample training split are ~16,000 steps at batch 16 (the 2-core CPU's
# budget: ~20 CPU minutes a gt-map run); a GPU user may pass --max-epochs 40 --patience 5.
MAX_EPOCHS = 12
PATIENCE = 4

# Table 6 of the paper: (patch size in cells on its grid, MLP dim, depth, heads, head dim)
PAPER_BEV_ATTENTION = {
    "maptr": dict(patch=(20, 10), mlp_dim=512, depth=6, heads=16, head_dim=64, lr=5e-4, weight_decay=1e-4),
    "maptrv2": dict(patch=(20, 10), mlp_dim=64, depth=6, heads=16, head_dim=64, lr=3.5e-4, weight_decay=1e-2),
    "maptrv2-cl": dict(patch=(20, 20), mlp_dim=64, depth=4, heads=12, head_dim=32, lr=3.5e-4, weight_decay=1e-2),
    "streammapnet": dict(patch=(10, 5), mlp_dim=128, depth=6, heads=16, head_dim=64, lr=3.5e-4, weight_decay=1e-3),
}


@dataclass(frozen=True)
class BevAttentionFields:
    """The map model's BEV grid and the agent-BEV attention over it (the ``bev`` setup here,
    DenseTNT's ``bev-agents``)."""

    bev_channels: int = 64
    bev_size: tuple[int, int] = (60, 30)  # rows (y), columns (x)
    x_range: tuple[float, float] = (-15.0, 15.0)
    y_range: tuple[float, float] = (-30.0, 30.0)
    patch: tuple[int, int] = (6, 3)  # cells per patch: rows, columns
    bev_depth: int = 1
    bev_heads: int = 4
    bev_mlp_dim: int = 128


@dataclass(frozen=True)
class HivtConfig(BevAttentionFields, DictConfig):
    setup: str = "baseline"
    embed_dim: int = 64
    heads: int = 4
    dropout: float = 0.1
    local_radius: float = 50.0  # m: agent-agent and agent-lane neighbourhoods (HiVT's 50 m)
    temporal_layers: int = 1
    global_layers: int = 1
    lane_points: int = 10  # each map element resampled to this many vertices (lane_points - 1 segments)
    lane_neighbors: int = 48  # the nearest lane segments (within local_radius) each agent attends to
    bev_frame: str = "ego"  # "ego": patches of the ego-frame grid; "agent": each agent's own window (bev_attention.py)
    bev_window: tuple[int, int] = (36, 18)  # bev_frame="agent": window cells along the heading, across it

    def __post_init__(self):
        if self.setup not in SETUPS:
            raise ValueError(f"setup must be one of {list(SETUPS)}, got {self.setup!r}")
        if self.embed_dim % self.heads or self.embed_dim % self.bev_heads:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by heads ({self.heads}, {self.bev_heads})")
        if self.bev_frame not in BEV_FRAMES:
            raise ValueError(f"bev_frame must be one of {list(BEV_FRAMES)}, got {self.bev_frame!r}")
        tiled, what = (self.bev_window, "the agent's BEV window") if self.bev_frame == "agent" else (self.bev_size, "the BEV grid")
        if tiled[0] % self.patch[0] or tiled[1] % self.patch[1]:
            raise ValueError(f"patch {self.patch} must tile {what} {tiled} (rows, columns)")
        if self.lane_points < 2:
            raise ValueError(f"lane_points must be >= 2, got {self.lane_points}")

    @property
    def uses_map(self) -> bool:
        return self.setup in MAP_SETUPS

    @property
    def uses_bev(self) -> bool:
        return self.setup == "bev"

    @property
    def lane_features(self) -> int:
        """Per-segment inputs: segment vector and midpoint (2 + 2), plus 4 Laplace scales for ``unc``."""
        return 8 if self.setup == "unc" else 4

    @property
    def num_patches(self) -> int:
        return (self.bev_size[0] // self.patch[0]) * (self.bev_size[1] // self.patch[1])

    @property
    def num_window_patches(self) -> int:
        return (self.bev_window[0] // self.patch[0]) * (self.bev_window[1] // self.patch[1])
