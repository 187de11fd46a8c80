"""A DenseTNT-style trajectory predictor (Gu et al., ICCV 2021) with the paper's strategies 2 and 3.

Modules, in the order data flows: :mod:`.views` (one agent-centric view per target; VectorNet
vectors), :mod:`.vectornet` (polyline subgraphs, global graph), :mod:`.goals` (dense goal
candidates, NMS goal-set selection), :mod:`.decoder` (dense goal probability, trajectory
completion), :mod:`.model`; then :mod:`.losses`, :mod:`.data`, :mod:`.validation` (the
convergence rule's metric), :mod:`.train` and
:mod:`.predictor` (the registered ``densetnt`` predictor, ``densetnt:PATH`` on command lines).
HiVT's package provides the scene container, the data loading, the agent-BEV attention
(strategy 3 reuses strategy 1's module) and the training loop. Importing this package
registers ``densetnt`` without importing torch.
"""

from __future__ import annotations

from pathlib import Path

from bevenv.predictor import register_predictor


def make_densetnt(checkpoint: str | Path | None = None, threads: int | None = None):
    """``make_predictor("densetnt", checkpoint=...)``: no checkpoint is committed, so one is required."""
    from .predictor import DenseTntPredictor

    if checkpoint is None or not Path(checkpoint).exists():
        raise ValueError(f"no densetnt checkpoint at {checkpoint}; train one with "
                         "`bevenv train-predictor --model densetnt` and pass checkpoint= (densetnt:PATH)")
    return DenseTntPredictor(checkpoint, threads=threads)


register_predictor("densetnt", make_densetnt)
