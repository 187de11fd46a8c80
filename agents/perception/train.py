"""``bevenv train-map``: train a map-BEV model on ``bevenv generate`` datasets, on a CPU.

- Deterministic: the batch of step s is a function of (seed, s) (one fixed permutation per
  epoch), weights are seeded, so a resumed run sees exactly the batches it would have.
- Resumable: ``<out>/checkpoint.pt`` (model, optimizer, step, training seconds, RNG state,
  config, options) is written atomically every ``ckpt_every`` steps and at the end; a run
  finding one continues from it (``resume=False`` refuses to overwrite it). The CSV log is
  cut back to the checkpoint's step on resume, so no row is doubled.
- Logs: ``<out>/log.csv`` (one row per ``log_every`` steps: losses, lr, s/step), optional
  TensorBoard, a tqdm progress bar.
- Temporal configs train on clips of ``clip_len`` consecutive dataset frames: the older
  frames run without gradient (eval mode, as BEVFormer does) and build the memory, which is
  warped into the last frame; with probability ``1 - memory_prob`` a batch starts fresh.
- Losses: the set loss of every decoder layer (:class:`.losses.SetCriterion`), auxiliary BEV
  segmentation (MapTRv2), and for LSS the depth distribution against the renderer's depth.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from bevenv.types import MapClass

from ..training import (LoopState, batch_indices, open_log, restore, set_lr, start_run, train_loop, training_state,
                        warmup_cosine)
from .checkpoint import FORMAT, export_weights, load_checkpoint, save_atomic
from .config import MapModelConfig
from .data import MapFrames, collate
from .grid import BevGrid, rasterise
from .losses import SetCriterion, seg_loss
from .lss import depth_loss, depth_targets
from .model import MapModel
from .temporal import align_memory

LOG_FIELDS = ["step", "lr", "loss", "cls", "pts", "dir", "nll", "seg", "depth", "sec_per_step", "train_minutes"]


@dataclass(frozen=True)
class TrainOptions:
    steps: int = 4000
    batch_size: int = 4
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup: int = 200
    min_lr_ratio: float = 0.05
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 2
    ckpt_every: int = 200
    log_every: int = 10
    max_minutes: float | None = None  # stop (and checkpoint) once this much training time is spent
    clip_len: int = 2  # frames per training clip for temporal configs
    memory_prob: float = 0.85
    ped_repeat: int = 1  # frames with a ped crossing appear this many times per epoch (class balancing)

    def lr_at(self, step: int) -> float:
        return warmup_cosine(step, self.lr, self.warmup, self.steps, self.min_lr_ratio)


def sampling_pool(frames: MapFrames, ped_repeat: int) -> np.ndarray | None:
    """Every frame once, plus ``ped_repeat - 1`` more copies of the frames with a crossing."""
    if ped_repeat <= 1:
        return None
    from bevenv.types import MapClass

    ped = [i for i, c in enumerate(frames.map_classes) if (c == int(MapClass.PED_CROSSING)).any()]
    return np.concatenate([np.arange(len(frames)), np.repeat(np.asarray(ped, np.int64), ped_repeat - 1)])


def seg_targets(batch: dict, cfg: MapModelConfig, grid: BevGrid) -> torch.Tensor:
    return torch.as_tensor(np.stack([rasterise(p, c, cfg.classes, grid) for p, c in zip(batch["map_points"], batch["map_classes"])]))


def build_memory(model: MapModel, frames: MapFrames, idx: list[int], cfg: MapModelConfig, clip_len: int):
    """Run the ``clip_len - 1`` frames before each of ``idx`` (within its episode) without
    gradient, oldest first, and return the per-item memory (BEV list, pose list)."""
    chains = []
    for i in idx:
        chain = [i]
        for _ in range(clip_len - 1):
            chain.insert(0, frames.prev[chain[0]] if chain[0] >= 0 else -1)
        chains.append(chain[:-1])
    bevs: list = [None] * len(idx)
    poses: list = [None] * len(idx)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for j in range(clip_len - 1):
            have = [b for b in range(len(idx)) if chains[b][j] >= 0]
            if not have:
                continue
            batch = collate([frames[chains[b][j]] for b in have], cfg.image_size)
            memory, valid = align_memory([bevs[b] for b in have], [poses[b] for b in have], batch["ego_pose"], model.grid)
            bev = model.encode(batch["images"], batch["intrinsics"], batch["cam_to_ego"], memory, valid)["bev"]
            for k, b in enumerate(have):
                bevs[b], poses[b] = bev[k], batch["ego_pose"][k]
    model.train(was_training)
    return bevs, poses


def compute_loss(model: MapModel, criterion: SetCriterion, batch: dict, cfg: MapModelConfig,
                 memory=None, memory_valid=None) -> tuple[torch.Tensor, dict[str, float]]:
    out = model.encode(batch["images"], batch["intrinsics"], batch["cam_to_ego"], memory, memory_valid)
    dec = model.decode(out["bev"])
    targets = criterion.targets(batch["map_points"], batch["map_classes"])
    loss, logs = criterion(dec, targets)
    w = cfg.loss
    if w.seg > 0:
        ls = seg_loss(model.segment(out["bev"]), seg_targets(batch, cfg, model.grid))
        loss = loss + w.seg * ls
        logs["seg"] = float(ls.detach())
    if w.depth > 0 and cfg.depth_supervision and "depth_logits" in out and "depth" in batch:
        ld = depth_loss(out["depth_logits"], depth_targets(batch["depth"], cfg))
        loss = loss + w.depth * ld
        logs["depth"] = float(ld.detach())
    logs["loss"] = float(loss.detach())
    return loss, logs


def _needs_depth(cfg: MapModelConfig) -> bool:
    return cfg.pv2bev == "lss" and cfg.depth_supervision and cfg.loss.depth > 0


def init_from(model: MapModel, path, prefixes: tuple[str, ...] | None = None) -> dict:
    """Copy every tensor of checkpoint ``path`` whose name (under ``prefixes``) and shape
    match into ``model``; returns what was done, for the record."""
    src = load_checkpoint(path)["model"]
    own = model.state_dict()
    take = {k: v.float() if v.is_floating_point() else v for k, v in src.items()
            if k in own and own[k].shape == v.shape and (prefixes is None or k.startswith(tuple(prefixes)))}
    model.load_state_dict(take, strict=False)
    groups = sorted({k.split(".")[0] for k in take})
    return {"from": str(path), "loaded": len(take), "of": len(own), "modules": groups, "prefixes": list(prefixes) if prefixes else None}


def train(cfg: MapModelConfig, train_roots, out_dir, options: TrainOptions = TrainOptions(), val_root=None,
          val_frames: int | None = 300, resume: bool = True, progress: bool = True, tensorboard: bool = False,
          frames: MapFrames | None = None, command: str | None = None, init: str | None = None,
          init_prefixes: tuple[str, ...] | None = None) -> dict:
    """Train (or continue training) and return a summary dict (steps, minutes, val metrics).

    ``init``: a checkpoint whose weights seed a *fresh* run wherever name and shape match
    (optionally only those under ``init_prefixes``, e.g. ``("backbone.",)``), as an
    ImageNet-pretrained backbone seeds the paper's models; ignored when resuming."""
    out_dir, ckpt_path, log_path = start_run(out_dir, options.threads, options.seed)
    model = MapModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=options.lr, weight_decay=options.weight_decay)
    state = LoopState()
    if ckpt_path.exists():
        if not resume:
            raise ValueError(f"{ckpt_path} exists; pass --resume to continue it or use another --out")
        ckpt = load_checkpoint(ckpt_path)
        if ckpt["config"] != cfg.to_dict():
            raise ValueError(f"{ckpt_path} was trained with another config; use another --out")
        state.step, state.train_seconds = restore(ckpt, model, opt)
        init_info = ckpt.get("init")
    elif init is not None:
        init_info = init_from(model, init, init_prefixes)
        if progress:
            print(f"initialised {init_info['loaded']} tensors from {init}")
    else:
        init_info = None
    (out_dir / "config.json").write_text(json.dumps({"model": cfg.to_dict(), "train": asdict(options), "command": command}, indent=1))
    if frames is None:
        frames = MapFrames(train_roots, depth=_needs_depth(cfg), progress=progress)
    criterion = SetCriterion(cfg)
    pool = sampling_pool(frames, options.ped_repeat) if int(MapClass.PED_CROSSING) in cfg.classes else None
    writer = None
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter  # needs the tensorboard package

        writer = SummaryWriter(str(out_dir / "tb"))
    log_file, log = open_log(log_path, LOG_FIELDS, state.step)

    def save():
        save_atomic({"format": FORMAT, "config": cfg.to_dict(), "train": asdict(options), "command": command,
                     "init": init_info, **training_state(model, opt, state.step, state.train_seconds)}, ckpt_path)

    def one_step(step: int) -> dict:
        lr = options.lr_at(step)
        set_lr(opt, lr)
        idx = batch_indices(len(frames), step, options.batch_size, options.seed, pool)
        memory = valid = None
        if cfg.temporal_model and options.clip_len > 1:
            g = torch.Generator().manual_seed(options.seed * 7919 + step)
            if torch.rand((), generator=g).item() < options.memory_prob:
                bevs, poses = build_memory(model, frames, idx, cfg, options.clip_len)
                poses_now = np.stack([frames.poses[i] for i in idx])
                memory, valid = align_memory(bevs, poses, poses_now, model.grid)
        batch = collate([frames[i] for i in idx], cfg.image_size)
        loss, logs = compute_loss(model, criterion, batch, cfg, memory, valid)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if options.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
        opt.step()
        return {**logs, "lr": lr}

    def log_row(st: LoopState, logs: dict, dt: float) -> None:
        row = {k: logs.get(k, "") for k in LOG_FIELDS}
        row.update(step=st.step, lr=f"{logs['lr']:.3g}", sec_per_step=f"{dt:.3f}", train_minutes=f"{st.train_seconds / 60:.2f}")
        log.writerow({k: (f"{v:.5f}" if isinstance(v, float) else v) for k, v in row.items()})
        log_file.flush()
        if writer is not None:
            for k, v in logs.items():
                writer.add_scalar(f"train/{k}", v, st.step)

    model.train()
    try:
        train_loop(state, steps=options.steps, max_minutes=options.max_minutes, log_every=options.log_every,
                   ckpt_every=options.ckpt_every, one_step=one_step, log_row=log_row, save=save,
                   desc=f"train-map {cfg.name}", progress=progress)
    finally:
        log_file.close()
        if writer is not None:
            writer.close()
    summary = {"config": cfg.name, "steps": state.step, "train_minutes": state.train_seconds / 60.0,
               "stopped_for_time": state.stopped_for_time, "init": init_info, "interrupted": state.interrupted}
    if val_root is not None and not state.interrupted:
        from .evaluate import evaluate_map

        val = MapFrames(val_root, depth=False)
        summary["val"] = evaluate_map(model, cfg, val, max_frames=val_frames, progress=progress)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    return summary


def export(out_dir, dst, half: bool = False, metrics: dict | None = None, command: str | None = None) -> Path:
    return export_weights(Path(out_dir) / "checkpoint.pt", dst, half=half, metrics=metrics or {}, command=command)
