"""Checkpoints: plain dicts of tensors and Python primitives, written atomically.

Every checkpoint holds ``format``, ``config`` (:meth:`MapModelConfig.to_dict`) and
``model`` (a state dict); training checkpoints add ``optimizer``, ``step``,
``train_seconds``, ``rng`` and ``train`` (the training options), exported ones
``metrics`` and ``command``. All of it loads with ``torch.load(weights_only=True)``: no
code runs on load.

Every checkpoint written by :func:`save_atomic` carries ``content_sha256``
(:func:`content_hash`: every tensor's bytes and every other value, in a canonical order)
and :func:`read_checkpoint` refuses one whose content no longer matches it, so bytes
flipped inside the tensor data cannot load silently. A checkpoint from before hashes were
written loads with a warning; :func:`add_content_hash` gives it one without changing a
weight. Every problem with the file is a :class:`bevenv.integrity.BadFileError` naming it.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from pathlib import Path

import torch

from bevenv.integrity import ZIP_MAGIC, BadFileError  # torch.save writes zip files since PyTorch 1.6

from .config import MapModelConfig
from .model import MapModel

FORMAT = "bevenv-map-model/1"
HASH_KEY = "content_sha256"


def _feed(h, value) -> None:
    """Hash ``value`` unambiguously: a type tag and a length before every part."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        h.update(b"D%d" % len(value))
        for key in sorted(value, key=lambda k: (type(k).__name__, str(k))):
            _feed(h, key)
            _feed(h, value[key])
    elif isinstance(value, (list, tuple)):
        h.update(b"L%d" % len(value))
        for item in value:
            _feed(h, item)
    elif value is None or isinstance(value, (bool, int, float, str)):
        text = f"{type(value).__name__}:{value!r}".encode()
        h.update(b"S%d:" % len(text) + text)
    else:
        raise TypeError(f"a checkpoint holds tensors and plain data, not {type(value).__name__}")


def content_hash(ckpt: dict) -> str:
    """sha256 over everything a checkpoint holds but its own hash: every tensor's dtype,
    shape and bytes and every other value, dict keys in sorted order."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in ckpt.items() if k != HASH_KEY})
    return h.hexdigest()


def checkpoint_hash(path_or_ckpt: str | Path | dict) -> str:
    """The content hash of a checkpoint file (verified as it loads) or of a loaded one."""
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, dict) else read_checkpoint(path_or_ckpt)
    return content_hash(ckpt)


def save_atomic(obj: dict, path: str | Path) -> None:
    """Write a checkpoint with its content hash; a crash leaves the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({**obj, HASH_KEY: content_hash(obj)}, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load(path: Path) -> dict:
    if not path.is_file():
        raise BadFileError(path, "does not exist" if not path.exists() else "is not a file")
    if path.stat().st_size == 0:
        raise BadFileError(path, "is empty (0 bytes)")
    with open(path, "rb") as f:
        if f.read(4) != ZIP_MAGIC:
            raise BadFileError(path, "is not a PyTorch checkpoint (no zip header): another kind of file, or its first bytes are corrupt")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch reports a damaged or foreign file with many exception types
        reason = str(err).strip().split(". ")[0][:160] or type(err).__name__
        raise BadFileError(path, f"is not a readable checkpoint ({reason}): truncated or corrupt") from err


def read_checkpoint(path: str | Path, fmt: str | None = None, what: str = "") -> dict:
    """A weights-only checkpoint dict whose content matches its hash, refused unless its
    ``format`` is ``fmt`` (any bevenv checkpoint with None)."""
    path = Path(path)
    ckpt = _load(path)
    if not isinstance(ckpt, dict) or (fmt is not None and ckpt.get("format") != fmt):
        raise BadFileError(path, f"is not a bevenv {what} checkpoint (format {fmt})" if fmt else "is not a bevenv checkpoint")
    stored = ckpt.get(HASH_KEY)
    if stored is None:
        warnings.warn(f"{path} carries no content hash, so damage to its tensors cannot be detected; give it one with "
                      f"bevenv.agents.perception.checkpoint.add_content_hash({str(path)!r})", stacklevel=2)
    elif content_hash(ckpt) != stored:
        raise BadFileError(path, f"its content no longer matches the hash it was saved with ({stored[:16]}...): "
                                 "tensor data or settings were altered (a corrupt file)")
    return ckpt


def add_content_hash(path: str | Path) -> str:
    """Give a checkpoint written before hashes were its content hash; nothing else changes
    (every tensor and value loads back identical). Check the file first: the hash vouches for
    what it holds now. Returns the hash."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the missing hash is what this adds
        ckpt = read_checkpoint(path)
    if HASH_KEY not in ckpt:
        save_atomic(ckpt, path)
    return content_hash(ckpt)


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
