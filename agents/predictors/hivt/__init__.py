"""A HiVT-style trajectory predictor (Zhou et al., CVPR 2022) with the paper's map setups.

Modules, in the order data flows: :mod:`.scene` (inputs as tensors), :mod:`.embedding`
(rotations, attention), :mod:`.local_encoder` (agent-agent, temporal, agent-lane),
:mod:`.bev_attention` (strategy 1: agent-BEV attention), :mod:`.global_interactor`,
:mod:`.decoder`, :mod:`.model`; then :mod:`.losses`, :mod:`.data`, :mod:`.train` and
:mod:`.predictor` (the registered ``hivt`` predictor). Importing this package registers
``hivt`` without importing torch.
"""

from __future__ import annotations

from pathlib import Path

from bevenv.predictor import register_predictor

CHECKPOINTS = Path(__file__).resolve().parents[3] / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINTS / "hivt-unc-streammapnet.pt"  # the default stack: see checkpoints/README.md


def make_hivt(checkpoint: str | Path = DEFAULT_CHECKPOINT, threads: int | None = None):
    """``make_predictor("hivt", checkpoint=...)``; the default is the committed default stack's."""
    from .predictor import HivtPredictor

    if not Path(checkpoint).exists():
        raise ValueError(f"no hivt checkpoint at {checkpoint}; train one with `bevenv train-predictor` or pass checkpoint=")
    return HivtPredictor(checkpoint, threads=threads)


register_predictor("hivt", make_hivt)
