"""``bevenv train-predictor``: train the HiVT-style predictor for one map setup, on a CPU.

Deterministic and resumable like ``train-map`` (:mod:`bevenv.agents.training`): the batch
of step s is a function of (seed, s); ``<out>/checkpoint.pt`` (model, optimizer, step,
training seconds, RNG state, config, options) is written atomically every ``ckpt_every``
steps and at the end, and a run finding one continues from it. ``<out>/log.csv`` holds one
row per ``log_every`` steps. AdamW with warm-up and cosine decay, as HiVT.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ...perception.checkpoint import build_model, read_checkpoint, save_atomic
from ...training import (LoopState, batch_indices, open_log, restore, set_lr, start_run, train_loop,
                         training_state, warmup_cosine)
from .config import HivtConfig
from .data import Sample, training_scene
from .losses import prediction_loss
from .model import HivtModel, future_in_agent_frame
from .scene import collate

FORMAT = "bevenv-predictor/1"
LOG_FIELDS = ["step", "lr", "loss", "reg", "cls", "sec_per_step", "train_minutes"]


@dataclass(frozen=True)
class PredictorTrainOptions:
    steps: int = 1000
    batch_size: int = 16
    lr: float = 1e-3  # HiVT's 5e-4 at batch 32 learns too slowly for a few CPU minutes
    weight_decay: float = 1e-4  # HiVT's
    warmup: int = 100
    min_lr_ratio: float = 0.02
    grad_clip: float = 5.0
    seed: int = 0
    threads: int = 1
    ckpt_every: int = 500
    log_every: int = 50
    max_minutes: float | None = None


def load_predictor_checkpoint(path: str | Path) -> dict:
    return read_checkpoint(path, FORMAT, "predictor")


def model_from_checkpoint(path_or_ckpt) -> tuple[HivtModel, HivtConfig, dict]:
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, dict) else load_predictor_checkpoint(path_or_ckpt)
    return (*build_model(ckpt, HivtConfig.from_dict, HivtModel), ckpt)


def train_predictor(cfg: HivtConfig, samples: list[Sample], out_dir: str | Path,
                    options: PredictorTrainOptions = PredictorTrainOptions(), *, perception: str | None = None,
                    command: str = "", progress: bool = True) -> dict:
    """Train on ``samples`` (those with at least one agent to learn from); returns a summary."""
    pool = [s for s in samples if s.train_mask.any()]
    if not pool:
        raise ValueError("no sample has an agent to train on (present now, in range, with a future)")
    out_dir, ckpt_path, log_path = start_run(out_dir, options.threads, options.seed)
    model = HivtModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=options.lr, weight_decay=options.weight_decay)
    state = LoopState()
    if ckpt_path.exists():
        ckpt = load_predictor_checkpoint(ckpt_path)
        budget_free = lambda d: {k: v for k, v in d.items() if k != "max_minutes"}  # a budget, not a hyperparameter
        if ckpt["config"] != cfg.to_dict() or budget_free(ckpt["train"]) != budget_free(asdict(options)):
            raise ValueError(f"{ckpt_path} was trained with another config or options; use another --out")
        state.step, state.train_seconds = restore(ckpt, model, opt)
    scenes = [training_scene(s, cfg) for s in pool]

    def one_step(step: int) -> dict:
        lr = warmup_cosine(step, options.lr, options.warmup, options.steps, options.min_lr_ratio)
        set_lr(opt, lr)
        batch = collate([scenes[i] for i in batch_indices(len(scenes), step, options.batch_size, options.seed)])
        losses = prediction_loss(model(batch), future_in_agent_frame(batch), batch.future_valid, batch.target)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
        opt.step()
        return {"lr": lr, "loss": losses["total"].item(), "reg": losses["reg"].item(), "cls": losses["cls"].item()}

    def save():
        save_atomic({"format": FORMAT, "config": cfg.to_dict(), "train": asdict(options), "perception": perception,
                     "command": command, "num_samples": len(pool),
                     **training_state(model, opt, state.step, state.train_seconds)}, ckpt_path)

    log_file, log = open_log(log_path, LOG_FIELDS, state.step)

    def log_row(st: LoopState, logs: dict, dt: float) -> None:
        log.writerow({"step": st.step, "lr": f"{logs['lr']:.3g}", **{k: f"{logs[k]:.5f}" for k in ("loss", "reg", "cls")},
                      "sec_per_step": f"{dt:.4f}", "train_minutes": f"{st.train_seconds / 60:.2f}"})
        log_file.flush()

    model.train()
    with log_file:
        train_loop(state, steps=options.steps, max_minutes=options.max_minutes, log_every=options.log_every,
                   ckpt_every=options.ckpt_every, one_step=one_step, log_row=log_row, save=save,
                   desc=f"train-predictor {cfg.setup}", progress=progress)
    summary = {"setup": cfg.setup, "perception": perception, "steps": state.step, "train_minutes": state.train_seconds / 60.0,
               "stopped_for_time": state.stopped_for_time, "interrupted": state.interrupted, "num_samples": len(pool),
               "parameters": model.num_parameters()}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def export(out_dir: str | Path, dst: str | Path, half: bool = True, **extra) -> Path:
    """A weights-only copy of a training checkpoint (no optimizer), fp16 by default."""
    ckpt = load_predictor_checkpoint(Path(out_dir) / "checkpoint.pt")
    state = {k: (v.half() if half and v.is_floating_point() else v.clone()) for k, v in ckpt["model"].items()}
    keep = ("format", "config", "train", "step", "train_seconds", "perception", "command", "num_samples")
    save_atomic({**{k: ckpt[k] for k in keep}, "model": state, **extra}, dst)
    return dst
