"""Typed configuration of the DenseTNT-style predictor and its five setups.

============  ======================================================================
setup         what the VectorNet encoder reads
============  ======================================================================
gt-map        agent histories + the privileged GT vector map (an upper bound)
baseline      agent histories + the map model's decoded vector map
unc           the same, each map vector also carrying the Laplace scales of its ends
bev-vertices  strategy 2: each decoded map vertex concatenated with the BEV features
              bilinearly sampled under it (1x1 conv-reduced); a 2x wider map subgraph
bev-agents    strategy 3: no agent history at all; each agent node is HiVT's
              agent-BEV attention at the agent's current pose; the decoded map as in
              ``baseline``
============  ======================================================================

The default (hidden 64, 3 subgraph layers, 1 global layer) trains on a 2-core CPU;
``paper=True`` sets DenseTNT's / VectorNet's sizes (hidden 128) and, for the two BEV
strategies, the paper's appendix (dropout 0.2; Table 6's BEV attention for ``bev-agents``).
The paper's learning rates and weight decays are :func:`paper_training` (train options).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..dict_config import DictConfig

from ..hivt.config import NUM_MAP_CLASSES, PAPER_BEV_ATTENTION, BevAttentionFields, HivtConfig

SETUPS = ("gt-map", "baseline", "unc", "bev-vertices", "bev-agents")
BEV_SETUPS = ("bev-vertices", "bev-agents")  # the ones that read the map model's BEV grid

# DenseTNT (Gu et al. 2021) / VectorNet sizes, and the paper's appendix (its Tables 7 and 8).
PAPER_SIZES = dict(hidden=128, subgraph_layers=3, global_layers=1, heads=2, goal_points=20)
PAPER_TRAINING = {  # (setup, map model) -> (lr, weight decay); strategies 2 and 3 also dropout 0.2
    ("bev-vertices", "maptr"): (1.5e-4, 0.05),
    ("bev-vertices", "maptrv2"): (1.5e-4, 0.05),
    ("bev-vertices", "maptrv2-cl"): (2e-4, 0.05),
    ("bev-agents", "streammapnet"): (5e-4, 1e-2),
}
DENSETNT_TRAINING = (1e-3, 1e-2)  # DenseTNT's own (the appendix: weight decay "increased to 0.05 from 0.01")


def paper_training(setup: str, map_model: str | None) -> tuple[float, float]:
    """(lr, weight decay) the paper trained ``setup`` with on ``map_model``'s outputs; DenseTNT's
    own for the vector setups and for pairs the paper did not train (e.g. strategy 2 on StreamMapNet)."""
    return PAPER_TRAINING.get((setup, map_model), DENSETNT_TRAINING)


@dataclass(frozen=True)
class DenseTntConfig(BevAttentionFields, DictConfig):
    """The BEV grid (both BEV setups) and the agent-BEV attention (``bev-agents``) are HiVT's fields."""

    setup: str = "baseline"
    paper: bool = False  # DenseTNT's sizes and the paper's appendix; overrides the sizes below
    hidden: int = 64
    subgraph_layers: int = 3
    global_layers: int = 1
    heads: int = 2
    dropout: float = 0.1
    map_points: int = 10  # map elements resampled to this many vertices (map_points - 1 vectors)
    # goal candidates, in the target agent's frame (see .goals)
    goal_points: int = 10  # candidates along each map element (resampled vertices; 1.6 m apart on the median element)
    goal_lateral: tuple[float, ...] = (-2.0, 0.0, 2.0)  # m, "around": offsets along each element's normal (lanes are 4 m)
    goal_radius: float = 60.0  # m, candidates farther from the agent are dropped
    free_goals: bool = True  # also an agent-centric grid of candidates, for goals off the decoded map
    free_grid: tuple[float, float, float, float, float] = (-6.0, 60.0, -24.0, 24.0, 3.0)  # x0, x1, y0, y1, step (m)
    nms_radius: float = 8.0  # m, the goal-set NMS (decode only): lowest minFDE_6 on the training split (2 m: +26 %)
    kinematic_prior: bool = True  # candidates also see their offset from the last velocity held 3 s (see .decoder)
    # bev-vertices: BEV channels reduced per vertex by a 1x1 convolution
    bev_vertex_channels: int = 16

    def __post_init__(self):
        if self.setup not in SETUPS:
            raise ValueError(f"setup must be one of {list(SETUPS)}, got {self.setup!r}")
        if self.paper:
            self._apply_paper_sizes()
        if self.hidden % self.heads or self.hidden % self.bev_heads:
            raise ValueError(f"hidden {self.hidden} must be divisible by heads ({self.heads}, {self.bev_heads})")
        if self.map_points < 2 or self.goal_points < 2:
            raise ValueError(f"map_points and goal_points must be >= 2, got {self.map_points}, {self.goal_points}")
        if self.free_grid[4] <= 0 or self.free_grid[0] >= self.free_grid[1] or self.free_grid[2] >= self.free_grid[3]:
            raise ValueError(f"free_grid (x0, x1, y0, y1, step) needs x0 < x1, y0 < y1, step > 0, got {self.free_grid}")
        if self.setup == "bev-agents":
            self.bev_attention_config()  # checks the patch tiles the grid

    def _apply_paper_sizes(self) -> None:
        sizes = dict(PAPER_SIZES)
        if self.setup in BEV_SETUPS:
            sizes["dropout"] = 0.2  # the paper's appendix, for both BEV strategies
        if self.setup == "bev-agents":  # Table 6's StreamMapNet row; its patch is on a 100 x 50 grid: keep the patch count
            row, scale = PAPER_BEV_ATTENTION["streammapnet"], self.bev_size[0] / 100
            sizes.update(bev_depth=row["depth"], bev_heads=row["heads"], bev_mlp_dim=row["mlp_dim"],
                         patch=tuple(max(1, round(p * scale)) for p in row["patch"]))
        for k, v in sizes.items():
            object.__setattr__(self, k, v)

    @property
    def uses_bev(self) -> bool:
        return self.setup in BEV_SETUPS

    @property
    def uses_history(self) -> bool:
        return self.setup != "bev-agents"

    @property
    def map_source(self) -> str:
        """Which map :func:`bevenv.agents.predictors.hivt.data.load_samples` loads for this setup."""
        return {"gt-map": "gt-map", "unc": "unc"}.get(self.setup, "baseline")

    @property
    def map_features(self) -> int:
        """Per map vector: start, end (4), class one-hot; + 4 Laplace scales (unc); + BEV at both ends (bev-vertices)."""
        extra = {"unc": 4, "bev-vertices": 2 * self.bev_vertex_channels}.get(self.setup, 0)
        return 4 + NUM_MAP_CLASSES + extra

    @property
    def map_hidden(self) -> int:
        """The map subgraph's width: doubled for bev-vertices, as the paper's appendix does."""
        return 2 * self.hidden if self.setup == "bev-vertices" else self.hidden

    def bev_attention_config(self) -> HivtConfig:
        """HiVT's config for its agent-BEV attention module (reused by ``bev-agents``)."""
        return HivtConfig(setup="bev", embed_dim=self.hidden, heads=self.heads, dropout=self.dropout,
                          bev_channels=self.bev_channels, bev_size=self.bev_size, x_range=self.x_range,
                          y_range=self.y_range, patch=self.patch, bev_depth=self.bev_depth, bev_heads=self.bev_heads,
                          bev_mlp_dim=self.bev_mlp_dim)
