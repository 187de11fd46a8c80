"""``bevenv train-predictor``: train the HiVT-style predictor for one map setup, on a CPU.

Deterministic and resumable like ``train-map`` (:mod:`bevenv.agents.training`): the batch
of step s is a function of (seed, s); ``<out>/checkpoint.pt`` (model, optimizer, step,
training seconds, RNG state, config, options, validation history) is written atomically
every ``ckpt_every`` steps and at the end, and a run finding one continues from it.
``<out>/log.csv`` holds one row per ``log_every`` steps and per validation, with samples/s.
AdamW with warm-up and cosine decay, as HiVT.

The convergence rule (``val_samples`` given): every ``eval_every`` steps (default once per
epoch) the model is scored on the validation samples as the table scores the test split
(:func:`.validation.val_min_fde`: minFDE_6 over the scored agents); ``<out>/best.pt`` is the
best so far (a weights-only checkpoint, loadable as ``hivt:PATH``), and the run stops once
``patience`` validations in a row have not improved on it, or after ``max_epochs``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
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
from .scene import StackedScenes
from .validation import val_min_fde

FORMAT = "bevenv-predictor/1"


@dataclass(frozen=True)
class PredictorTrainOptions:
    steps: int = 1000  # the run's length (and the cosine's) when max_epochs is not set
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
    max_epochs: float | None = None  # the run's length (and the cosine's) in epochs of the training pool
    patience: int | None = None  # stop after this many validations in a row without a new best (needs val_samples)
    eval_every: int | None = None  # steps between validations; default once per epoch

    def __post_init__(self):
        for name in ("steps", "batch_size", "ckpt_every", "log_every", "patience", "eval_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.max_epochs is not None and self.max_epochs <= 0:
            raise ValueError(f"max_epochs must be > 0, got {self.max_epochs}")

    def total_steps(self, num_items: int) -> int:
        return self.steps if self.max_epochs is None else math.ceil(self.max_epochs * num_items / self.batch_size)

    def eval_interval(self, num_items: int) -> int:
        return self.eval_every or math.ceil(num_items / self.batch_size)


@dataclass
class Validation:
    """The validation history of a run (kept in its checkpoint, so a resume continues it)."""

    history: list[dict] = field(default_factory=list)  # {step, epoch, val_minFDE6} per validation
    best: float = math.inf
    best_step: int | None = None
    since_best: int = 0  # validations in a row without a new best
    stopped_early: bool = False

    def record(self, step: int, epoch: float, value: float) -> bool:
        """Add a validation; True when it is a new best."""
        self.history.append({"step": step, "epoch": epoch, "val_minFDE6": value})
        improved = value < self.best
        if improved:
            self.best, self.best_step, self.since_best = value, step, 0
        else:
            self.since_best += 1
        return improved


def load_predictor_checkpoint(path: str | Path) -> dict:
    return read_checkpoint(path, FORMAT, "predictor")


def model_from_checkpoint(path_or_ckpt) -> tuple[HivtModel, HivtConfig, dict]:
    ckpt = path_or_ckpt if isinstance(path_or_ckpt, dict) else load_predictor_checkpoint(path_or_ckpt)
    return (*build_model(ckpt, HivtConfig.from_dict, HivtModel), ckpt)


WEIGHTS_ONLY_KEYS = ("format", "config", "train", "step", "train_seconds", "perception", "command", "num_samples")


def weights_only(ckpt: dict, half: bool) -> dict:
    """A checkpoint without the optimizer (what ``hivt:PATH`` loads); fp16 weights if ``half``."""
    state = {k: (v.half() if half and v.is_floating_point() else v.clone()) for k, v in ckpt["model"].items()}
    return {**{k: ckpt[k] for k in WEIGHTS_ONLY_KEYS if k in ckpt}, "model": state}


def fit(model: torch.nn.Module, config: dict, batch_loss: Callable[[list[int]], dict], num_items: int,
        run: tuple[Path, Path, Path], options: PredictorTrainOptions, *, fmt: str, loss_parts: tuple[str, ...],
        meta: dict, desc: str, progress: bool, validate: Callable[[], float] | None = None) -> tuple[LoopState, Validation]:
    """The loop every predictor trainer here shares: AdamW, warm-up and cosine decay, the batch
    of step s a function of (seed, s), resume from ``<out>/checkpoint.pt`` (refused when the
    config, options or ``meta["data"]`` differ), a CSV log of ``loss`` (``batch_loss``'s
    ``total``), ``loss_parts`` and samples/s. With ``validate`` (the validation metric, lower
    is better) it runs the convergence rule of :class:`PredictorTrainOptions` and keeps
    ``<out>/best.pt``. ``run`` is :func:`start_run`'s (called before the model was built, so
    the weights are seeded)."""
    out_dir, ckpt_path, log_path = run
    if options.patience is not None and validate is None:
        raise ValueError("patience needs validation samples (val_samples / --val-data)")
    # fused: the same AdamW update in one kernel over all parameters (5x faster than the per-tensor loop here)
    opt = torch.optim.AdamW(model.parameters(), lr=options.lr, weight_decay=options.weight_decay, fused=True)
    state, val = LoopState(), Validation()
    if ckpt_path.exists():
        ckpt = read_checkpoint(ckpt_path, fmt, "predictor")
        budget_free = lambda d: {k: v for k, v in d.items() if k != "max_minutes"}  # a budget, not a hyperparameter
        if (ckpt["config"] != config or budget_free(ckpt["train"]) != budget_free(asdict(options))
                or ckpt.get("data") != meta.get("data")):
            raise ValueError(f"{ckpt_path} was trained with another config, options or data; use another --out")
        state.step, state.train_seconds = restore(ckpt, model, opt)
        val = Validation(**ckpt["validation"])
        state.converged = val.stopped_early
    total = options.total_steps(num_items)
    interval = options.eval_interval(num_items)

    def one_step(step: int) -> dict:
        lr = warmup_cosine(step, options.lr, options.warmup, total, options.min_lr_ratio)
        set_lr(opt, lr)
        losses = batch_loss(batch_indices(num_items, step, options.batch_size, options.seed))
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip, foreach=True)
        opt.step()
        return {"lr": lr, "loss": losses["total"].item(), **{k: losses[k].item() for k in loss_parts}}

    def checkpoint() -> dict:
        return {"format": fmt, "config": config, "train": asdict(options), **meta, "validation": asdict(val),
                **training_state(model, opt, state.step, state.train_seconds)}

    def save():
        save_atomic(checkpoint(), ckpt_path)

    def after_step(st: LoopState, logs: dict) -> bool:
        if validate is None or (st.step % interval and st.step != total):
            return False
        model.eval()
        value = validate()
        model.train()
        logs["val"] = value
        if val.record(st.step, st.step * options.batch_size / num_items, value):
            save_atomic(weights_only(checkpoint(), half=False), out_dir / "best.pt")
        val.stopped_early = options.patience is not None and val.since_best >= options.patience
        return val.stopped_early

    fields = ["step", "lr", "loss", *loss_parts, "val_minFDE6", "sec_per_step", "samples_per_second", "train_minutes"]
    log_file, log = open_log(log_path, fields, state.step)

    def log_row(st: LoopState, logs: dict, dt: float) -> None:
        log.writerow({"step": st.step, "lr": f"{logs['lr']:.3g}", **{k: f"{logs[k]:.5f}" for k in ("loss", *loss_parts)},
                      "val_minFDE6": f"{logs['val']:.4f}" if "val" in logs else "", "sec_per_step": f"{dt:.4f}",
                      "samples_per_second": f"{options.batch_size / dt:.1f}", "train_minutes": f"{st.train_seconds / 60:.2f}"})
        log_file.flush()

    model.train()
    with log_file:
        train_loop(state, steps=total, max_minutes=options.max_minutes, log_every=options.log_every,
                   ckpt_every=options.ckpt_every, one_step=one_step, log_row=log_row, save=save, desc=desc,
                   progress=progress, items_per_step=options.batch_size, after_step=after_step)
    return state, val


def run_summary(state: LoopState, model: torch.nn.Module, options: PredictorTrainOptions, num_items: int,
                val: Validation, out_dir: Path, **extra) -> dict:
    best = [h for h in val.history if h["step"] == val.best_step]
    return {**extra, "steps": state.step, "epochs": state.step * options.batch_size / num_items,
            "train_minutes": state.train_seconds / 60.0,
            "samples_per_second": state.step * options.batch_size / state.train_seconds if state.train_seconds else None,
            "stopped_for_time": state.stopped_for_time, "interrupted": state.interrupted,
            "stopped_early": val.stopped_early, "best_checkpoint": str(out_dir / "best.pt") if best else None,
            "best_step": val.best_step, "best_epoch": best[0]["epoch"] if best else None,
            "best_val_minFDE6": val.best if best else None, "validation": val.history,
            "parameters": model.num_parameters()}


def data_fingerprint(pool: list[Sample], val_samples: list[Sample] | None) -> dict:
    """What a run trained and validated on, as hashes of its frames (a resume on other samples is refused)."""
    frames = lambda ss: hashlib.sha256("\n".join(f"{s.episode}:{s.step}" for s in ss).encode()).hexdigest()
    return {"train": frames(pool), "val": None if val_samples is None else frames(val_samples)}


def train_predictor(cfg: HivtConfig, samples: list[Sample], out_dir: str | Path,
                    options: PredictorTrainOptions = PredictorTrainOptions(), *, perception: str | None = None,
                    command: str = "", progress: bool = True, val_samples: list[Sample] | None = None) -> dict:
    """Train on ``samples`` (those with at least one agent to learn from), validating on
    ``val_samples`` if given (the convergence rule); returns a summary (also ``<out>/summary.json``)."""
    pool = [s for s in samples if s.train_mask.any()]
    if not pool:
        raise ValueError("no sample has an agent to train on (present now, in range, with a future)")
    run = start_run(out_dir, options.threads, options.seed)
    model = HivtModel(cfg)
    scenes = StackedScenes.of([training_scene(s, cfg) for s in pool])
    validate = None if val_samples is None else val_min_fde(model, cfg, val_samples)

    def batch_loss(indices: list[int]) -> dict:
        batch = scenes.batch(indices)
        return prediction_loss(model(batch), future_in_agent_frame(batch), batch.future_valid, batch.target)

    meta = {"perception": perception, "command": command, "num_samples": len(pool),
            "data": data_fingerprint(pool, val_samples)}
    state, val = fit(model, cfg.to_dict(), batch_loss, len(scenes), run, options, fmt=FORMAT, loss_parts=("reg", "cls"),
                     meta=meta, desc=f"train-predictor {cfg.setup}", progress=progress, validate=validate)
    summary = run_summary(state, model, options, len(pool), val, run[0], setup=cfg.setup, perception=perception,
                          num_samples=len(pool), num_val_samples=None if val_samples is None else len(val_samples))
    (run[0] / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def export(out_dir: str | Path, dst: str | Path, half: bool = True, fmt: str = FORMAT, **extra) -> Path:
    """A weights-only copy (no optimizer; fp16 by default) of a run of format ``fmt``: its
    ``best.pt`` when it was validated, else its last ``checkpoint.pt``."""
    best = Path(out_dir) / "best.pt"
    source = best if best.exists() else Path(out_dir) / "checkpoint.pt"
    save_atomic({**weights_only(read_checkpoint(source, fmt, "predictor"), half), **extra}, dst)
    return dst
