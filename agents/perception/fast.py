"""The inference path of a map model: the same weights and outputs as ``MapModel.encode``, faster.

:class:`FastEncoder` wraps a trained :class:`.model.MapModel` in eval mode and runs

- the image backbone with every BatchNorm folded into the convolution before it (eval-mode
  BatchNorm is an affine map per channel, so conv + BN is one conv with rescaled weights),
  in channels-last memory format;
- the BEVFormer-style spatial cross-attention sampling only the cameras that see each BEV
  cell (:class:`.bevformer.SamplingPlan`), one ``grid_sample`` per layer;
- everything under ``torch.inference_mode``.

Outputs equal the reference forward's to float rounding (tested against it on every
committed checkpoint). The folded backbone is a copy made at construction: a model whose
weights change afterwards needs a new ``FastEncoder``.

``precision="bfloat16"`` (opt-in) also runs the image backbone (most of the encoder's
multiply-adds) under CPU autocast to bfloat16, which this machine's AMX units multiply
about 3x faster; that is *not* float tolerance (the BEV moves by about 1 % of its scale),
so it is off by default and its error is measured next to its speed by ``bevenv bench-map``.

``runtime="onnxruntime"`` (opt-in, ``pip install 'bevenv[onnx]'``) runs the folded backbone
and the BEV neck (with StreamMapNet's fusion) through ONNX Runtime
(:mod:`.onnx_runtime`), still float32 and the same outputs to float rounding; the
attention between them stays in PyTorch.
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .config import RUNTIMES
from .model import MapModel, _Timer
from .onnx_runtime import OrtModule


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """A copy of ``module`` (eval mode) in which every ``Conv2d`` directly followed by a
    ``BatchNorm2d`` inside an ``nn.Sequential`` is replaced by the fused conv, the BN by
    ``Identity``."""
    folded = copy.deepcopy(module).eval()
    for seq in [m for m in folded.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                seq[i] = fuse_conv_bn_eval(seq[i], seq[i + 1])
                seq[i + 1] = nn.Identity()
    return folded


PRECISIONS = ("float32", "bfloat16")


class _NeckAndStream(nn.Module):
    """``MapModel.neck_and_stream`` with the memory always given (zeros on a first frame,
    which is what the fusion uses without one), for export; a model without the fusion never
    reads it, and the exported graph has no such input."""

    def __init__(self, model: MapModel):
        super().__init__()
        self.model = model

    def forward(self, bev: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self.model.neck_and_stream(bev, memory)


class FastEncoder:
    """``encode`` with :meth:`MapModel.encode`'s arguments and results, for inference."""

    def __init__(self, model: MapModel, precision: str = "float32", runtime: str = "torch"):
        if model.training:
            raise ValueError("FastEncoder runs a model in eval mode; call model.eval() first")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {list(RUNTIMES)}, got {runtime!r}")
        if runtime != "torch" and precision != "float32":
            raise ValueError(f"the {runtime} runtime runs float32 only, got precision {precision!r}")
        self.model = model
        self.cfg = model.cfg
        self.precision, self.runtime = precision, runtime
        folded = fold_batchnorm(model.backbone)
        self.backbone = folded.to(memory_format=torch.channels_last)
        self.neck_and_stream = None  # the model's own
        if runtime == "onnxruntime":
            (w, h), c = self.cfg.image_size, self.cfg.channels
            bev = torch.zeros(1, c, self.cfg.bev_h, self.cfg.bev_w)
            self.backbone = OrtModule(folded, (torch.zeros(self.cfg.num_cameras, 3, h, w),))
            ort_neck = OrtModule(_NeckAndStream(model).eval(), (bev, bev))
            self.neck_and_stream = lambda x, memory: ort_neck(x, torch.zeros_like(x) if memory is None else memory)

    @torch.inference_mode()
    def encode(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor,
               memory: torch.Tensor | None = None, memory_valid: torch.Tensor | None = None,
               timings: dict | None = None) -> dict[str, torch.Tensor]:
        with _Timer(timings, "backbone"):
            b, k = images.shape[:2]
            x = images.flatten(0, 1).contiguous(memory_format=torch.channels_last)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bfloat16"):
                feats = self.backbone(x)
            feats = feats.float().contiguous().view(b, k, *feats.shape[1:])
        return self.model.features_to_bev(feats, intrinsics, cam_to_ego, memory, memory_valid, timings, sparse=True,
                                          neck_and_stream=self.neck_and_stream)
