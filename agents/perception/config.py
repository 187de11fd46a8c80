"""Typed configuration of the map-BEV models: four named configs after the paper.

=============  =================  =========================  ==========================
name           PV2BEV             temporal                   classes
=============  =================  =========================  ==========================
maptr          BEVFormer-style    temporal self-attention    divider, boundary, ped
maptrv2        LSS (+depth sup.)  none (single frame)        divider, boundary, ped
maptrv2-cl     LSS (+depth sup.)  none (single frame)        + centerline
streammapnet   BEVFormer-style    streaming memory (GRU)     divider, boundary, ped
=============  =================  =========================  ==========================

Every config has a small CPU default (60 x 30 BEV cells of 1 m, 64 channels, 160 x 96
images) and a ``paper=True`` variant with the paper's sizes (200 x 100 BEV for the MapTR
family, 100 x 50 for StreamMapNet, 256 channels, 6 decoder layers, 800 x 450 images).

The BEV grid follows DESIGN.md: rows along y with row 0 at the front (``y_range[1]``),
columns along x with column 0 at the left (``x_range[0]``). The cell size is *derived*
(:attr:`MapModelConfig.cell_size`), never stored.

A config is stored in every checkpoint as a plain dict (:meth:`to_dict`), so checkpoints
load with ``torch.load(weights_only=True)``; :meth:`from_dict` rebuilds it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from bevenv.types import MAP_POINTS, MapClass

CONFIG_NAMES = ("maptr", "maptrv2", "maptrv2-cl", "streammapnet")
# How FastEncoder runs the convolutions (.fast, .onnx_runtime); the same outputs to float rounding.
RUNTIMES = ("torch", "onnxruntime")
PV2BEV_KINDS = ("lss", "bevformer")
TEMPORAL_KINDS = ("none", "tsa", "stream")
DECODER_ATTN = ("deformable", "global")
CLS_LOSSES = ("focal", "ce")

THREE_CLASSES = (int(MapClass.DIVIDER), int(MapClass.BOUNDARY), int(MapClass.PED_CROSSING))
FOUR_CLASSES = THREE_CLASSES + (int(MapClass.CENTERLINE),)


@dataclass(frozen=True)
class LossWeights:
    cls: float = 2.0  # focal (or CE) classification, MapTR's weight
    pts: float = 5.0  # L1 on normalised points, MapTR's weight
    nll: float = 0.5  # Laplace negative log-likelihood of the per-vertex scale (metres)
    dir: float = 0.05  # edge-direction cosine loss (MapTR's "dir" term)
    seg: float = 1.0  # auxiliary BEV segmentation (MapTRv2's dense supervision)
    depth: float = 1.0  # LSS depth distribution vs the renderer's depth (MapTRv2)


@dataclass(frozen=True)
class MapModelConfig:
    name: str = "maptrv2"
    pv2bev: str = "lss"  # "lss" | "bevformer"
    temporal: str = "none"  # "none" | "tsa" (BEVFormer temporal self-attention) | "stream"
    classes: tuple[int, ...] = THREE_CLASSES  # MapClass values the decoder predicts
    # perception range and BEV grid
    x_range: tuple[float, float] = (-15.0, 15.0)
    y_range: tuple[float, float] = (-30.0, 30.0)
    bev_h: int = 60  # rows, along y
    bev_w: int = 30  # columns, along x
    channels: int = 64  # BEV feature channels
    # cameras / image backbone
    image_size: tuple[int, int] = (160, 96)  # width, height
    num_cameras: int = 6
    backbone_channels: tuple[int, int, int] = (32, 64, 96)  # strides 2, 4, 8
    feat_channels: int = 64  # image feature channels (output stride 4)
    feat_stride: int = 4
    # LSS
    depth_range: tuple[float, float, float] = (1.0, 41.0, 1.0)  # min, max, step (z-depth, m)
    lss_z_range: tuple[float, float] = (-2.0, 4.0)  # frustum points kept between these heights
    depth_supervision: bool = True
    # BEVFormer-style encoder
    bevformer_layers: int = 1
    pillar_heights: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5)  # reference points per BEV cell (m)
    sca_points: int = 2  # sampling offsets per reference point
    tsa_points: int = 4  # sampling offsets per value in temporal self-attention
    attn_heads: int = 4
    ffn_channels: int = 128
    bev_neck_blocks: int = 2  # residual conv blocks after PV2BEV
    # MapTR-style decoder
    num_queries: int = 30  # instance queries
    num_points: int = MAP_POINTS
    decoder_layers: int = 3
    decoder_attn: str = "deformable"  # "deformable" (MapTR) | "global" (nn.MultiheadAttention)
    decoder_points: int = 4  # deformable sampling points per head
    cls_loss: str = "focal"  # "focal" (sigmoid, background = all classes low) | "ce" (+ no-object)
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    no_object_weight: float = 0.1  # CE only
    log_scale_range: tuple[float, float] = (-4.0, 3.0)  # clamp of log b (b in metres)
    nll_detach_mean: bool = True  # the NLL trains the scale head, L1 trains the points
    undirected_classes: tuple[int, ...] = FOUR_CLASSES  # polylines matched in both directions
    loss: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self):
        if self.pv2bev not in PV2BEV_KINDS:
            raise ValueError(f"pv2bev must be one of {list(PV2BEV_KINDS)}, got {self.pv2bev!r}")
        if self.temporal not in TEMPORAL_KINDS:
            raise ValueError(f"temporal must be one of {list(TEMPORAL_KINDS)}, got {self.temporal!r}")
        if self.temporal == "tsa" and self.pv2bev != "bevformer":
            raise ValueError("temporal='tsa' (temporal self-attention) needs pv2bev='bevformer'")
        if self.decoder_attn not in DECODER_ATTN:
            raise ValueError(f"decoder_attn must be one of {list(DECODER_ATTN)}, got {self.decoder_attn!r}")
        if self.cls_loss not in CLS_LOSSES:
            raise ValueError(f"cls_loss must be one of {list(CLS_LOSSES)}, got {self.cls_loss!r}")
        known = {int(c) for c in MapClass}
        if not self.classes or any(int(c) not in known for c in self.classes) or len(set(self.classes)) != len(self.classes):
            raise ValueError(f"classes must be distinct MapClass values {sorted(known)}, got {self.classes}")
        if self.bev_h < 2 or self.bev_w < 2:
            raise ValueError(f"the BEV grid needs at least 2 x 2 cells, got {self.bev_h} x {self.bev_w}")
        if not (self.x_range[0] < self.x_range[1] and self.y_range[0] < self.y_range[1]):
            raise ValueError(f"ranges must be (lo, hi) with lo < hi, got x {self.x_range}, y {self.y_range}")
        lo, hi, step = self.depth_range
        if not (0 < lo < hi and step > 0):
            raise ValueError(f"depth_range must be (min > 0, max > min, step > 0), got {self.depth_range}")
        if self.channels % self.attn_heads:
            raise ValueError(f"channels ({self.channels}) must be divisible by attn_heads ({self.attn_heads})")
        w, h = self.image_size
        if w % self.feat_stride or h % self.feat_stride:
            raise ValueError(f"image_size {self.image_size} must be divisible by feat_stride {self.feat_stride}")
        if self.feat_stride not in (4, 8):
            raise ValueError(f"feat_stride must be 4 or 8, got {self.feat_stride}")
        if self.num_points < 3:
            raise ValueError("num_points must be >= 3")

    # ---- derived sizes (the one place the cell size is computed)
    @property
    def cell_size(self) -> tuple[float, float]:
        """(dx, dy) in metres: the range divided by the grid, along x (columns) and y (rows)."""
        return ((self.x_range[1] - self.x_range[0]) / self.bev_w, (self.y_range[1] - self.y_range[0]) / self.bev_h)

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    @property
    def num_depth_bins(self) -> int:
        lo, hi, step = self.depth_range
        return int(round((hi - lo) / step))

    @property
    def feat_size(self) -> tuple[int, int]:
        """(h, w) of the image feature map."""
        return self.image_size[1] // self.feat_stride, self.image_size[0] // self.feat_stride

    @property
    def temporal_model(self) -> bool:
        return self.temporal != "none"

    # ---- plain-dict round trip (checkpoints load with weights_only=True)
    def to_dict(self) -> dict:
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, tuple):
                out[k] = list(v)
        return out

    @staticmethod
    def from_dict(d: dict) -> "MapModelConfig":
        names = {f.name for f in fields(MapModelConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        kwargs = {}
        for k, v in d.items():
            if k == "loss":
                kwargs[k] = LossWeights(**v) if isinstance(v, dict) else v
            elif isinstance(v, list):
                kwargs[k] = tuple(v)
            else:
                kwargs[k] = v
        return MapModelConfig(**kwargs)

    def replace(self, **changes) -> "MapModelConfig":
        if "loss" in changes and isinstance(changes["loss"], dict):
            changes["loss"] = replace(self.loss, **changes["loss"])
        return replace(self, **changes)


def get_config(name: str, paper: bool = False, **overrides) -> MapModelConfig:
    """One of the four named configs (:data:`CONFIG_NAMES`), CPU-sized or ``paper`` sized."""
    if name not in CONFIG_NAMES:
        raise ValueError(f"unknown map config {name!r}; accepted: {list(CONFIG_NAMES)}")
    base: dict = {"name": name}
    if name == "maptr":
        base.update(pv2bev="bevformer", temporal="tsa", loss={"depth": 0.0})
    elif name == "maptrv2":
        base.update(pv2bev="lss", temporal="none")
    elif name == "maptrv2-cl":
        base.update(pv2bev="lss", temporal="none", classes=FOUR_CLASSES, num_queries=50)
    elif name == "streammapnet":
        base.update(pv2bev="bevformer", temporal="stream", loss={"depth": 0.0})
    if paper:
        grid = (100, 50) if name == "streammapnet" else (200, 100)
        base.update(
            bev_h=grid[0], bev_w=grid[1], channels=256, image_size=(800, 450), feat_stride=8,
            backbone_channels=(64, 128, 256), feat_channels=256, ffn_channels=512, attn_heads=8,
            decoder_layers=6, num_queries=100 if name in ("streammapnet", "maptrv2-cl") else 50,
            depth_range=(1.0, 60.0, 0.5), bev_neck_blocks=2,
        )
        # 800 x 450 is not divisible by 8: the paper variant uses 800 x 448 (crop 2 rows).
        base["image_size"] = (800, 448)
    loss = base.pop("loss", {})
    cfg = MapModelConfig(**{k: v for k, v in base.items()})
    if loss:
        cfg = cfg.replace(loss=loss)
    if overrides:
        cfg = cfg.replace(**overrides)
    return cfg
