"""``bevenv bench-map``: per-stage CPU latency of each map config at batch 1, reference vs fast.

Each config runs ``warmup`` untimed and ``iters`` timed frames through the full inference
path (backbone, PV2BEV with its temporal fusion and BEV neck, decoder) on the nuScenes rig
at the config's image size, in eval mode; temporal configs carry their memory from frame
to frame (steady state) with a small ego motion each frame. Two encoders of the same
weights alternate frame by frame on the same inputs: the reference forward
(``MapModel.encode``) and the inference path (:class:`.fast.FastEncoder`), each with its
own memory. Reported: medians in milliseconds per stage and of the total for both, their
ratio, the largest BEV difference from the reference (relative to its scale), and the
parameter count. Two more encoders are timed beside them: ``FastEncoder(precision="bfloat16")``
and, where onnx and onnxruntime are installed, ``FastEncoder(runtime="onnxruntime")``.
Timings of the project's own 2-core CPU share it with other processes: only ratios of one
run mean much.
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
from .fast import FastEncoder
from .model import MapModel, _Timer
from .onnx_runtime import available as onnx_available
from .temporal import align_memory

STAGES = ("backbone", "pv2bev", "decoder")
PATH_LABELS = {"fast": "fp32", "fast-bf16": "bf16", "fast-ort": "ort"}  # each fast path's ratio row


def bench_paths() -> tuple[str, ...]:
    return ("reference", "fast", "fast-bf16") + (("fast-ort",) if onnx_available() else ())


def _encoders(model: MapModel, paths: tuple[str, ...]) -> dict:
    make = {"reference": lambda: model, "fast": lambda: FastEncoder(model), "fast-bf16": lambda: FastEncoder(model, "bfloat16"),
            "fast-ort": lambda: FastEncoder(model, runtime="onnxruntime")}
    return {p: make[p]() for p in paths}


@torch.no_grad()
def bench_model(model: MapModel, warmup: int = 5, iters: int = 20, seed: int = 0) -> dict:
    cfg = model.cfg
    model.eval()
    paths = bench_paths()
    encoders = _encoders(model, paths)
    rig = CameraRig().with_size(cfg.image_size)
    rng = np.random.default_rng(seed)
    images = images_to_tensor(rng.integers(0, 256, (1, cfg.num_cameras, cfg.image_size[1], cfg.image_size[0], 3), dtype=np.uint8))
    intr = torch.as_tensor(rig.intrinsics()[: cfg.num_cameras][None])
    c2e = torch.as_tensor(rig.cam_to_ego()[: cfg.num_cameras][None])
    times = {p: {s: [] for s in STAGES + ("total",)} for p in paths}
    memory_bev = {p: None for p in paths}
    memory_pose = None
    error = {p: 0.0 for p in paths}  # largest |BEV - reference BEV| / max |reference BEV| over the frames
    for i in range(warmup + iters):
        pose = np.array([0.0, -1.0 * i, -np.pi / 2])  # driving 1 m per frame
        bevs = {}
        for path in (paths if i % 2 == 0 else paths[::-1]):
            t0 = time.perf_counter()
            timings: dict[str, float] = {}
            memory = valid = None
            if cfg.temporal_model and memory_bev[path] is not None:
                memory, valid = align_memory([memory_bev[path]], [memory_pose], pose[None], model.grid)
            out = encoders[path].encode(images, intr, c2e, memory, valid, timings=timings)
            model.decode(out["bev"], timings=timings)
            total = (time.perf_counter() - t0) * 1e3
            bevs[path] = out["bev"]
            if cfg.temporal_model:
                memory_bev[path] = out["bev"][0]
            if i >= warmup:
                for s in STAGES:
                    times[path][s].append(timings[s])
                times[path]["total"].append(total)
        memory_pose = pose
        scale = bevs["reference"].abs().max().item()
        for p in paths:
            error[p] = max(error[p], (bevs[p] - bevs["reference"]).abs().max().item() / scale)
    row = {f"{p}_{s}_ms": statistics.median(v) for p in paths for s, v in times[p].items()}
    row.update({f"{p}_rel_error": error[p] for p in paths})
    row.update(paths=list(paths), config=cfg.name, params=model.num_parameters(), bev=f"{cfg.bev_h}x{cfg.bev_w}x{cfg.channels}",
               image=f"{cfg.image_size[0]}x{cfg.image_size[1]}", iters=iters, threads=torch.get_num_threads())
    for p in paths[1:]:
        row[f"{p}_encode_speedup"] = _encode_ms(row, "reference") / _encode_ms(row, p)
    return row


def _encode_ms(row: dict, path: str) -> float:
    return row[f"{path}_backbone_ms"] + row[f"{path}_pv2bev_ms"]


def run_bench(configs, paper: bool = False, warmup: int = 5, iters: int = 20, threads: int = 2, checkpoints=None,
              ablation: bool = False) -> list[dict]:
    torch.set_num_threads(max(1, threads))
    bench = bench_ablation if ablation else bench_model
    rows = []
    if checkpoints:
        for path in checkpoints:
            model, _, _ = model_from_checkpoint(path)
            rows.append({**bench(model, warmup, iters), "checkpoint": str(path)})
        return rows
    for name in configs:
        torch.manual_seed(0)
        rows.append(bench(MapModel(get_config(name, paper=paper)), warmup, iters))
    return rows


def format_bench(rows: list[dict]) -> str:
    head = (f"{'config':14s} {'BEV':>12s} {'image':>9s} {'params':>8s} {'path':>10s} | {'backbone':>9s} {'pv2bev':>9s}"
            f" {'decoder':>9s} {'total':>9s}  ms (median, batch 1)")
    lines = [head, "-" * len(head)]
    for r in rows:
        paths = r["paths"]
        for p in paths:
            lead = f"{r['config']:14s} {r['bev']:>12s} {r['image']:>9s} {r['params'] / 1e6:7.2f}M" if p == paths[0] else " " * 46
            lines.append(f"{lead} {p:>10s} | " + " ".join(f"{r[f'{p}_{s}_ms']:9.1f}" for s in STAGES + ("total",)))
        for p in paths[1:]:
            ratios = " ".join(f"{r[f'reference_{s}_ms'] / r[f'{p}_{s}_ms']:8.2f}x" for s in STAGES + ("total",))
            lines.append(f"{'':46s} {'ratio ' + PATH_LABELS[p]:>10s} | {ratios}   encode {r[f'{p}_encode_speedup']:.2f}x,"
                         f" BEV error {r[f'{p}_rel_error']:.1e} of its scale")
    lines.append(f"threads {rows[0]['threads'] if rows else '-'}; reference = MapModel.encode, fast = FastEncoder (float32;"
                 " bf16: its backbone in bfloat16; ort: its backbone and BEV neck in ONNX Runtime), all alternating frame"
                 " by frame on the same inputs")
    return "\n".join(lines)


class _FoldedBackboneOnly(FastEncoder):
    """The ablation's middle step: the fast backbone, then the reference (dense) PV2BEV."""

    @torch.inference_mode()
    def encode(self, images, intrinsics, cam_to_ego, memory=None, memory_valid=None, timings=None):
        with _Timer(timings, "backbone"):
            b, k = images.shape[:2]
            feats = self.backbone(images.flatten(0, 1).contiguous(memory_format=torch.channels_last)).contiguous()
            feats = feats.view(b, k, *feats.shape[1:])
        return self.model.features_to_bev(feats, intrinsics, cam_to_ego, memory, memory_valid, timings)


class _InferenceMode:
    def __init__(self, model: MapModel):
        self.model = model

    @torch.inference_mode()
    def encode(self, *args, **kwargs):
        return self.model.encode(*args, **kwargs)


ABLATION = ("reference", "+inference_mode", "+folded BN, channels-last", "+sparse SCA, short softmax")
ALTERNATIVES = {"ONNX Runtime convs": "fast-ort", "bf16 backbone": "fast-bf16"}  # each beside the last step


def ablation_steps() -> tuple[str, ...]:
    return ABLATION + tuple(n for n, p in ALTERNATIVES.items() if p in bench_paths())


@torch.no_grad()
def bench_ablation(model: MapModel, warmup: int = 5, iters: int = 20, seed: int = 0) -> dict:
    """Encode ms (median, batch 1) of each cumulative step of the fast path and of the
    alternatives to its last step, all alternating frame by frame on the same inputs (no
    temporal memory: every frame a first frame)."""
    cfg = model.cfg
    model.eval()
    names = ablation_steps()
    others = _encoders(model, tuple(ALTERNATIVES[n] for n in names[len(ABLATION):]))
    steps = dict(zip(names, (model, _InferenceMode(model), _FoldedBackboneOnly(model), FastEncoder(model), *others.values())))
    rig = CameraRig().with_size(cfg.image_size)
    rng = np.random.default_rng(seed)
    images = images_to_tensor(rng.integers(0, 256, (1, cfg.num_cameras, cfg.image_size[1], cfg.image_size[0], 3), dtype=np.uint8))
    intr = torch.as_tensor(rig.intrinsics()[: cfg.num_cameras][None])
    c2e = torch.as_tensor(rig.cam_to_ego()[: cfg.num_cameras][None])
    times = {name: [] for name in names}
    for i in range(warmup + iters):
        for name in (names if i % 2 == 0 else names[::-1]):
            t0 = time.perf_counter()
            steps[name].encode(images, intr, c2e)
            if i >= warmup:
                times[name].append((time.perf_counter() - t0) * 1e3)
    return {"config": cfg.name, "encode_ms": {name: statistics.median(v) for name, v in times.items()}}


def format_ablation(rows: list[dict]) -> str:
    names = list(rows[0]["encode_ms"]) if rows else list(ABLATION)
    previous = dict(zip(ABLATION, (ABLATION[0],) + ABLATION[:-1])) | {n: ABLATION[-1] for n in ALTERNATIVES}
    lines = [f"{'config':14s} " + " | ".join(f"{n:>27s}" for n in names), "-" * (15 + 30 * len(names))]
    for r in rows:
        ms = r["encode_ms"]
        cells = [f"{ms[n]:8.1f} ms {ms['reference'] / ms[n]:5.2f}x {ms[previous[n]] / ms[n]:5.2f}x step" for n in names]
        lines.append(f"{r['config']:14s} " + " | ".join(f"{c:>27s}" for c in cells))
    lines.append("encode (backbone + pv2bev) medians, batch 1; x: vs reference, then vs the step before"
                 f" ({', '.join(ALTERNATIVES)}: vs the float32 fast path, '{ABLATION[-1]}')")
    return "\n".join(lines)
