"""``bevenv bench-map``: per-stage CPU latency of each map config at batch 1.

Each config runs ``warmup`` untimed and ``iters`` timed frames through the full inference
path (backbone, PV2BEV with its temporal fusion and BEV neck, decoder) on the nuScenes rig
at the config's image size, in ``torch.no_grad`` and eval mode; temporal configs carry their
memory from frame to frame (steady state) with a small ego motion each frame. Reported:
medians in milliseconds per stage and of the total, and the parameter count. Timings of the
project's own 2-core CPU share it with other processes: compare rows of one run only.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from bevenv.camera import CameraRig

from .backbone import images_to_tensor
from .checkpoint import model_from_checkpoint
from .config import get_config
from .model import MapModel
from .temporal import align_memory

STAGES = ("backbone", "pv2bev", "decoder")


@torch.no_grad()
def bench_model(model: MapModel, warmup: int = 5, iters: int = 20, seed: int = 0) -> dict:
    cfg = model.cfg
    model.eval()
    rig = CameraRig().with_size(cfg.image_size)
    rng = np.random.default_rng(seed)
    images = images_to_tensor(rng.integers(0, 256, (1, cfg.num_cameras, cfg.image_size[1], cfg.image_size[0], 3), dtype=np.uint8))
    intr = torch.as_tensor(rig.intrinsics()[: cfg.num_cameras][None])
    c2e = torch.as_tensor(rig.cam_to_ego()[: cfg.num_cameras][None])
    times = {s: [] for s in STAGES + ("total",)}
    memory_bev, memory_pose = None, None
    for i in range(warmup + iters):
        pose = np.array([0.0, -1.0 * i, -np.pi / 2])  # driving 1 m per frame
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        memory = valid = None
        if cfg.temporal_model and memory_bev is not None:
            memory, valid = align_memory([memory_bev], [memory_pose], pose[None], model.grid)
        out = model.encode(images, intr, c2e, memory, valid, timings=timings)
        model.decode(out["bev"], timings=timings)
        total = (time.perf_counter() - t0) * 1e3
        if cfg.temporal_model:
            memory_bev, memory_pose = out["bev"][0], pose
        if i >= warmup:
            for s in STAGES:
                times[s].append(timings[s])
            times["total"].append(total)
    row = {f"{s}_ms": statistics.median(v) for s, v in times.items()}
    row.update(config=cfg.name, params=model.num_parameters(), bev=f"{cfg.bev_h}x{cfg.bev_w}x{cfg.channels}",
               image=f"{cfg.image_size[0]}x{cfg.image_size[1]}", iters=iters, threads=torch.get_num_threads())
    return row


def run_bench(configs, paper: bool = False, warmup: int = 5, iters: int = 20, threads: int = 2, checkpoints=None) -> list[dict]:
    torch.set_num_threads(max(1, threads))
    rows = []
    if checkpoints:
        for path in checkpoints:
            model, _, _ = model_from_checkpoint(path)
            rows.append({**bench_model(model, warmup, iters), "checkpoint": str(path)})
        return rows
    for name in configs:
        torch.manual_seed(0)
        rows.append(bench_model(MapModel(get_config(name, paper=paper)), warmup, iters))
    return rows


def format_bench(rows: list[dict]) -> str:
    head = f"{'config':14s} {'BEV':>12s} {'image':>9s} {'params':>8s} | {'backbone':>9s} {'pv2bev':>9s} {'decoder':>9s} {'total':>9s}  ms (median, batch 1)"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['config']:14s} {r['bev']:>12s} {r['image']:>9s} {r['params'] / 1e6:7.2f}M | "
                     f"{r['backbone_ms']:9.1f} {r['pv2bev_ms']:9.1f} {r['decoder_ms']:9.1f} {r['total_ms']:9.1f}")
    return "\n".join(lines)
