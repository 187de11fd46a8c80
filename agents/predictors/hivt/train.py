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
from typing import Callable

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


def fit(model: torch.nn.Module, config: dict, batch_loss: Callable[[list[int]], dict], num_items: int,
        run: tuple[Path, Path, Path], options: PredictorTrainOptions, *, fmt: str, loss_parts: tuple[str, ...],
        meta: dict, desc: str, progress: bool) -> LoopState:
    """The loop every predictor trainer here shares: AdamW, warm-up and cosine decay, the batch
    of step s a function of (seed, s), resume from ``<out>/checkpoint.pt`` (refused when the
    config or options differ), a CSV log of ``loss`` (``batch_loss``'s ``total``) and
    ``loss_parts``. ``run`` is :func:`start_run`'s (called before the model was built, so the
    weights are seeded)."""
    out_dir, ckpt_path, log_path = run
    opt = torch.optim.AdamW(model.parameters(), lr=options.lr, weight_decay=options.weight_decay)
    state = LoopState()
    if ckpt_path.exists():
        ckpt = read_checkpoint(ckpt_path, fmt, "predictor")
        budget_free = lambda d: {k: v for k, v in d.items() if k != "max_minutes"}  # a budget, not a hyperparameter
        if ckpt["config"] != config or budget_free(ckpt["train"]) != budget_free(asdict(options)):
            raise ValueError(f"{ckpt_path} was trained with another config or options; use another --out")
        state.step, state.train_seconds = restore(ckpt, model, opt)

    def one_step(step: int) -> dict:
        lr = warmup_cosine(step, options.lr, options.warmup, options.steps, options.min_lr_ratio)
        set_lr(opt, lr)
        losses = batch_loss(batch_indices(num_items, step, options.batch_size, options.seed))
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
        opt.step()
        return {"lr": lr, "loss": losses["total"].item(), **{k: losses[k].item() for k in loss_parts}}

    def save():
        save_atomic({"format": fmt, "config": config, "train": asdict(options), **meta,
                     **training_state(model, opt, state.step, state.train_seconds)}, ckpt_path)

    log_file, log = open_log(log_path, ["step", "lr", "loss", *loss_parts, "sec_per_step", "train_minutes"], state.step)

    def log_row(st: LoopState, logs: dict, dt: float) -> None:
        log.writerow({"step": st.step, "lr": f"{logs['lr']:.3g}", **{k: f"{logs[k]:.5f}" for k in ("loss", *loss_parts)},
                      "sec_per_step": f"{dt:.4f}", "train_minutes": f"{st.train_seconds / 60:.2f}"})
        log_file.flush()

    model.train()
    with log_file:
        train_loop(state, steps=options.steps, max_minutes=options.max_minutes, log_every=options.log_every,
                   ckpt_every=options.ckpt_every, one_step=one_step, log_row=log_row, save=save, desc=desc,
                   progress=progress)
    return state


def run_summary(state: LoopState, model: torch.nn.Module, **extra) -> dict:
    return {**extra, "steps": state.step, "train_minutes": state.train_seconds / 60.0,
            "stopped_for_time": state.stopped_for_time, "interrupted": state.interrupted,
            "parameters": model.num_parameters()}


def train_predictor(cfg: HivtConfig, samples: list[Sample], out_dir: str | Path,
                    options: PredictorTrainOptions = PredictorTrainOptions(), *, perception: str | None = None,
                    command: str = "", progress: bool = True) -> dict:
    """Train on ``samples`` (those with at least one agent to learn from); returns a summary."""
    pool = [s for s in samples if s.train_mask.any()]
    if not pool:
        raise ValueError("no sample has an agent to train on (present now, in range, with a future)")
    run = start_run(out_dir, options.threads, options.seed)
    model = HivtModel(cfg)
    scenes = [training_scene(s, cfg) for s in pool]

    def batch_loss(indices: list[int]) -> dict:
        batch = collate([scenes[i] for i in indices])
        return prediction_loss(model(batch), future_in_agent_frame(batch), batch.future_valid, batch.target)

    state = fit(model, cfg.to_dict(), batch_loss, len(scenes), run, options, fmt=FORMAT, loss_parts=("reg", "cls"),
                meta={"perception": perception, "command": command, "num_samples": len(pool)},
                desc=f"train-predictor {cfg.setup}", progress=progress)
    summary = run_summary(state, model, setup=cfg.setup, perception=perception, num_samples=len(pool))
    (run[0] / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def export(out_dir: str | Path, dst: str | Path, half: bool = True, fmt: str = FORMAT, **extra) -> Path:
    """A weights-only copy of a training checkpoint of format ``fmt`` (no optimizer), fp16 by default."""
    ckpt = read_checkpoint(Path(out_dir) / "checkpoint.pt", fmt, "predictor")
    state = {k: (v.half() if half and v.is_floating_point() else v.clone()) for k, v in ckpt["model"].items()}
    keep = ("format", "config", "train", "step", "train_seconds", "perception", "command", "num_samples")
    save_atomic({**{k: ckpt[k] for k in keep}, "model": state, **extra}, dst)
    return dst
