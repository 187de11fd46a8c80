"""Checkpoints: plain dicts of tensors and Python primitives, written atomically.

Every checkpoint holds ``format``, ``config`` (:meth:`MapModelConfig.to_dict`) and
``model`` (a state dict); training checkpoints add ``optimizer``, ``step``,
``train_seconds``, ``rng`` and ``train`` (the training options), exported ones
``metrics`` and ``command``. All of it loads with ``torch.load(weights_only=True)``: no
code runs on load.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from .config import MapModelConfig
from .model import MapModel

FORMAT = "bevenv-map-model/1"


def save_atomic(obj: dict, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_checkpoint(path: str | Path, fmt: str, what: str) -> dict:
    """A weights-only checkpoint dict, refused unless its ``format`` is ``fmt``."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise ValueError(f"{path} is not a bevenv {what} checkpoint (format {fmt})")
    return ckpt


def float_weights(state: dict) -> dict:
    """A state dict with fp16 (exported) tensors back in fp32."""
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def load_checkpoint(path: str | Path) -> dict:
    return read_checkpoint(path, FORMAT, "map-model")


def build_model(ckpt: dict, config_from_dict, model_cls):
    """(model in eval mode with the checkpoint's weights, its config)."""
    cfg = config_from_dict(ckpt["config"])
    model = model_cls(cfg)
    model.load_state_dict(float_weights(ckpt["model"]))
    model.eval()
    return model, cfg


def model_from_checkpoint(path_or_ckpt) -> tuple[MapModel, MapModelConfig, dict]:
    """(model in eval mode, its config, the checkpoint dict)."""
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, dict) else load_checkpoint(path_or_ckpt)
    return (*build_model(ckpt, MapModelConfig.from_dict, MapModel), ckpt)


def export_weights(src: str | Path | dict, dst: str | Path, half: bool = False, **extra) -> Path:
    """A small, weights-only copy (no optimizer) of a training checkpoint, optionally fp16."""
    ckpt = src if isinstance(src, dict) else load_checkpoint(src)
    state = {k: (v.half() if half and v.is_floating_point() else v.clone()) for k, v in ckpt["model"].items()}
    out = {"format": FORMAT, "config": ckpt["config"], "model": state, "step": ckpt.get("step", 0),
           "train_seconds": ckpt.get("train_seconds", 0.0), "train": ckpt.get("train", {}), **extra}
    save_atomic(out, dst)
    return Path(dst)
