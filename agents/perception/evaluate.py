"""``bevenv eval-map``: Chamfer AP / mAP of a map model on held-out episodes.

Episodes are run in order, frame by frame; temporal models carry their memory through an
episode (aligned by ego motion) and drop it at the next. Every frame's prediction (all
queries' top-k (query, class) pairs above ``score_threshold``, MapTR's protocol) is
matched against its GT map with :class:`bevenv.eval.metrics.map_ap.MapAPAccumulator`.
Classes scored are the model's own (centerlines included for ``maptrv2-cl``); for a model
with centerlines the MapTR three-class mAP is reported too (``mAP_3class``). Several AP
variants (``ap_variants``, MapTR's buffer-filtered headline first by default) come from one
forward pass: the top-level keys are the first's, ``variants`` holds each one's.
The encoder is the inference path (:class:`.fast.FastEncoder`: the same outputs to float
rounding, about 1.8x faster), as the loop runs it; ``fast=False`` runs the reference forward.
``memory_horizon=N`` drops a temporal model's memory every N frames of an episode (1: every
frame encoded alone), which separates what the memory contributes from what the frames hold.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tqdm import tqdm

from bevenv.eval.metrics.map_ap import AP_VARIANTS, MAP_AP_CLASSES, MapAPAccumulator
from bevenv.types import VectorMap

from .config import MapModelConfig
from .data import MapFrames, collate
from .fast import FastEncoder
from .model import MapModel, postprocess
from .temporal import align_memory


def gt_map(frame: dict, classes) -> VectorMap:
    keep = np.isin(frame["map_classes"], np.asarray(classes))
    return VectorMap(points=frame["map_points"][keep], classes=frame["map_classes"][keep],
                     instance_ids=np.full(int(keep.sum()), -1, np.int64))


@torch.no_grad()
def evaluate_map(model: MapModel, cfg: MapModelConfig, frames: MapFrames, score_threshold: float = 0.0,
                 max_frames: int | None = None, batch_size: int = 8, progress: bool = True,
                 ap_variants: tuple[str, ...] = AP_VARIANTS[:1], fast: bool = True,
                 memory_horizon: int | None = None) -> dict:
    """Metrics dict: the accumulator's keys (``mAP``, ``AP_<class>``, ``AP_<class>@<t>``, ...) of
    ``ap_variants[0]``, ``ap_variant`` (its name), ``variants`` (variant -> its keys, when
    several), ``num_frames``, ``num_gt``, ``num_pred`` and ``ms_per_frame`` (model forward time)."""
    if memory_horizon is not None and memory_horizon < 1:
        raise ValueError(f"memory_horizon must be a whole number of frames >= 1 (1: no memory), got {memory_horizon}")
    was_training = model.training
    model.eval()
    encoder = FastEncoder(model) if fast else model
    classes = tuple(cfg.classes)
    acc = MapAPAccumulator(classes=classes, variants=ap_variants)
    acc3 = (MapAPAccumulator(classes=MAP_AP_CLASSES, variants=ap_variants)
            if set(classes) != set(int(c) for c in MAP_AP_CLASSES) else None)
    order = [i for e in range(frames.num_episodes) for i in frames.episode_frames(e)]
    if max_frames is not None and max_frames < len(order):
        # evenly spread over the set, keeping each chosen episode's frames contiguous for temporal models
        if cfg.temporal_model:
            per_ep = [frames.episode_frames(e) for e in range(frames.num_episodes)]
            take = max(1, max_frames // max(1, len(per_ep)))
            order = [i for ep in per_ep for i in ep[:take]][:max_frames]
        else:
            order = order[:: max(1, len(order) // max_frames)][:max_frames]
    step = 1 if cfg.temporal_model else batch_size
    model_seconds = 0.0
    memory_bev, memory_pose, memory_episode, memory_age = None, None, None, 0
    bar = tqdm(total=len(order), desc="eval-map", unit="frame", disable=not progress)
    for start in range(0, len(order), step):
        idx = order[start : start + step]
        items = [frames[i] for i in idx]
        batch = collate(items, cfg.image_size)
        t0 = time.perf_counter()
        memory = valid = None
        if cfg.temporal_model:
            if memory_episode != items[0]["episode"] or memory_age == memory_horizon:
                memory_bev, memory_age = None, 0
            memory, valid = align_memory([memory_bev], [memory_pose], batch["ego_pose"], model.grid)
        out = encoder.encode(batch["images"], batch["intrinsics"], batch["cam_to_ego"], memory, valid)
        dec = model.decode(out["bev"])[-1]
        model_seconds += time.perf_counter() - t0
        if cfg.temporal_model:
            memory_bev, memory_pose, memory_episode = out["bev"][0], batch["ego_pose"][0], items[0]["episode"]
            memory_age += 1
        preds = postprocess(dec, cfg, score_threshold)
        for pred, item in zip(preds, items):
            acc.add(pred, gt_map(item, classes))
            if acc3 is not None:
                keep = np.isin(pred.classes, np.asarray([int(c) for c in MAP_AP_CLASSES]))
                acc3.add(VectorMap(pred.points[keep], pred.classes[keep], pred.instance_ids[keep], pred.scores[keep]),
                         gt_map(item, MAP_AP_CLASSES))
        bar.update(len(idx))
    bar.close()
    by_variant = {}
    for variant in acc.variants:
        by_variant[variant] = acc.compute(variant)
        if acc3 is not None:
            by_variant[variant]["mAP_3class"] = acc3.compute(variant)["mAP"]
    metrics = {**by_variant[acc.variants[0]], "ap_variant": acc.variants[0]}
    if len(by_variant) > 1:
        metrics["variants"] = by_variant
    metrics.update(num_frames=acc.num_frames, num_gt=acc.num_gt, num_pred=acc.num_pred,
                   ms_per_frame=1e3 * model_seconds / max(1, len(order)))
    model.train(was_training)
    return metrics


_VARIANT_TITLES = {"maptr": "MapTR's AP (buffer-filtered pairs, absent classes count 0)",
                   "all-pairs": "all-pairs AP (every pair scored, absent classes left out)"}


def format_metrics(metrics: dict, classes) -> str:
    """The AP table of each variant in ``metrics`` (as ``evaluate_map`` returns it)."""
    variants = metrics.get("variants", {metrics.get("ap_variant", "maptr"): metrics})
    tables = [f"{_VARIANT_TITLES[name]}:\n{_ap_table(values, classes)}" for name, values in variants.items()]
    tables.append(f"{metrics['num_frames']} frames, {metrics['ms_per_frame']:.1f} ms/frame (model)")
    return "\n".join(tables)


def _ap_table(metrics: dict, classes) -> str:
    from bevenv.types import MapClass

    names = [MapClass(int(c)).name.lower() for c in classes]
    head = "  ".join(f"{n:>12s}" for n in names)
    row = "  ".join(f"{metrics.get(f'AP_{n}', float('nan')):12.3f}" for n in names)
    lines = [f"{'':6s}{head}  {'mAP':>7s}", f"{'AP':6s}{row}  {metrics['mAP']:7.3f}"]
    for t in ("0.5", "1.0", "1.5"):
        row = "  ".join(f"{metrics.get(f'AP_{n}@{t}', float('nan')):12.3f}" for n in names)
        lines.append(f"{'@' + t:6s}{row}  {metrics.get(f'mAP@{t}', float('nan')):7.3f}")
    if "mAP_3class" in metrics:
        lines.append(f"mAP over divider/boundary/ped_crossing only: {metrics['mAP_3class']:.3f}")
    return "\n".join(lines)
