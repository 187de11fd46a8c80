"""``bevenv bench-stack``: the paper's runtime claim, measured on this machine.

Two paths from camera images to forecasts, at batch 1, side by side on the same scenes:

- decode path: map encoder -> map decoder (vector map) -> HiVT with agent-lane attention
- direct path: map encoder -> HiVT with agent-BEV attention (no map decoding)

or, for DenseTNT (``predictor="densetnt"``), its ``baseline`` against its strategy 3
(``bev-agents``: agent-BEV attention instead of the agent-history subgraphs). DenseTNT's goals
lie on the vector map, so its direct path still decodes the map: what it saves is the
history encoding, not the decoder. A path runs the map decoder exactly when its predictor
requires the vector map.

Each path has its own map-model instance (so temporal memory is each path's own) and they
alternate scene by scene over the frames of a generated dataset, in order, resetting at
episode starts. Per stage and in total: medians after ``warmup`` scenes. Then how each path
scales: the predictor timed on one scene with the agents (and, for the decode path, the map
elements) multiplied, added to the measured encoder and decoder medians; drawn as the
paper's runtime figure. Predictor weights do not change the timing, so untrained models of
the right shape are used unless checkpoints are given.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..dataset import FrameDataset
from ..predictor import PredictionInputs
from ..types import AgentHistory, CameraFrame, VectorMap

PREDICTOR_LABELS = {"hivt": "HiVT", "densetnt": "DenseTNT"}
AGENT_COUNTS = (1, 2, 4, 8, 16, 32)
ELEMENT_COUNTS = (5, 10, 20, 40, 80)


PATH_SETUPS = {"hivt": {"decode": "baseline", "direct": "bev"}, "densetnt": {"decode": "baseline", "direct": "bev-agents"}}


def _predictor_parts(predictor: str):
    """(config class, model class, predictor class, checkpoint format) of a benched predictor."""
    if predictor == "densetnt":
        from ..agents.predictors.densetnt import config, model, predictor as wrapper, train

        return config.DenseTntConfig, model.DenseTntModel, wrapper.DenseTntPredictor, train.FORMAT
    from ..agents.predictors.hivt import config, model, predictor as wrapper, train

    return config.HivtConfig, model.HivtModel, wrapper.HivtPredictor, train.FORMAT


def _fresh_predictor(predictor: str, setup: str, perception):
    config_cls, model_cls, predictor_cls, fmt = _predictor_parts(predictor)
    cfg = config_cls(setup=setup, bev_channels=perception.cfg.channels, bev_size=(perception.cfg.bev_h, perception.cfg.bev_w),
                     x_range=perception.cfg.x_range, y_range=perception.cfg.y_range)
    torch.manual_seed(0)
    return predictor_cls({"format": fmt, "config": cfg.to_dict(), "model": model_cls(cfg).state_dict()})


def _scene_inputs(frame: dict, perception) -> tuple[CameraFrame, AgentHistory, np.ndarray]:
    cams = CameraFrame(images=frame["images"], intrinsics=frame["intrinsics"], cam_to_ego=frame["cam_to_ego"],
                       names=tuple(str(k) for k in range(len(frame["intrinsics"]))))
    history = AgentHistory(**{k: frame[f"agents_{k}"] for k in ("track_ids", "xy", "heading", "velocity", "size", "valid")})
    (x0, x1), (y0, y1) = perception.cfg.x_range, perception.cfg.y_range
    now = history.xy[:, -1]
    inside = history.present & (now[:, 0] >= x0) & (now[:, 0] < x1) & (now[:, 1] >= y0) & (now[:, 1] < y1)
    return cams, history, history.track_ids[inside]


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1e3


def _inputs(predictor, history, targets, vmap, bev) -> PredictionInputs:
    """What ``predictor`` reads: the vector map (without scales) and the BEV only where it requires them."""
    wants = predictor.requires
    return PredictionInputs(history, targets, vector_map=replace(vmap, laplace_scale=None) if "vector_map" in wants else None,
                            bev=bev if "bev" in wants else None)


def _path(perception, predictor, cams, pose, history, targets) -> dict[str, float]:
    """One scene through encoder, decoder (only if the predictor reads the vector map) and predictor, in ms."""
    bev, encode = _timed(perception.encode, cams, pose)
    vmap, decode = _timed(perception.decode, bev) if "vector_map" in predictor.requires else (None, 0.0)
    _, predict = _timed(predictor.predict, _inputs(predictor, history, targets, vmap, bev))
    return {"encode": encode, "decode": decode, "predict": predict}


def _more_agents(history: AgentHistory, n: int, rng) -> AgentHistory:
    """``n`` agents: the scene's, then jittered copies (new ids) spread over the range."""
    present = np.flatnonzero(history.present)
    rows = np.resize(present, n)
    shift = rng.uniform(-12, 12, (n, 1, 2)).astype(np.float32)
    shift[: len(present)] = 0.0
    return AgentHistory(track_ids=np.arange(n, dtype=np.int64), xy=history.xy[rows] + shift, heading=history.heading[rows],
                        velocity=history.velocity[rows], size=history.size[rows], valid=history.valid[rows])


def _more_elements(vmap: VectorMap, m: int, rng) -> VectorMap:
    rows = np.resize(np.arange(max(1, vmap.num_elements)), m) if vmap.num_elements else np.zeros(m, int)
    pts = vmap.points[rows] if vmap.num_elements else rng.uniform(-15, 15, (m, vmap.points.shape[1], 2)).astype(np.float32)
    pts = pts + rng.normal(0, 0.5, (m, 1, 2)).astype(np.float32)
    return VectorMap(pts, vmap.classes[rows] if vmap.num_elements else np.zeros(m, np.int64), np.full(m, -1, np.int64))


def _median_ms(fn, repeats: int) -> float:
    fn()
    return statistics.median(_timed(fn)[1] for _ in range(repeats))


def run_stack_bench(map_checkpoint: str, data: str, scenes: int = 100, warmup: int = 10, threads: int = 1,
                    vector_checkpoint: str | None = None, bev_checkpoint: str | None = None, repeats: int = 15,
                    progress: bool = True, predictor: str = "hivt") -> dict:
    """Both paths of ``predictor`` (hivt or densetnt) behind the map model ``map_checkpoint``."""
    from ..agents.perception.runtime import MapPerception

    if predictor not in PATH_SETUPS:
        raise ValueError(f"bench-stack predictor must be one of {list(PATH_SETUPS)}, got {predictor!r}")
    torch.set_num_threads(max(1, threads))
    paths = {"decode": MapPerception(map_checkpoint), "direct": MapPerception(map_checkpoint)}
    name = paths["decode"].name
    predictor_cls = _predictor_parts(predictor)[2]
    given = {"decode": vector_checkpoint, "direct": bev_checkpoint}
    predictors = {p: predictor_cls(given[p]) if given[p] else _fresh_predictor(predictor, PATH_SETUPS[predictor][p], paths[p])
                  for p in paths}
    frames = FrameDataset(data, cache_shards=1)
    order = [(k == 0, i) for _, rows in frames.episodes() for k, i in enumerate(rows)][: warmup + scenes]
    if len(order) < warmup + scenes:
        raise ValueError(f"{data} has {len(order)} frames; --scenes {scenes} with --warmup {warmup} needs {warmup + scenes}")
    times = {p: {s: [] for s in ("encode", "decode", "predict", "total")} for p in paths}
    sample = None
    for j, (first, i) in enumerate(tqdm(order, desc=f"bench-stack {name}", unit="scene", disable=not progress)):
        frame = frames[i]
        cams, history, targets = _scene_inputs(frame, paths["decode"])
        for p in (("decode", "direct") if j % 2 == 0 else ("direct", "decode")):
            if first:
                paths[p].reset()
            stage = _path(paths[p], predictors[p], cams, frame["ego_pose"], history, targets)
            if j >= warmup:
                for s, v in stage.items():
                    times[p][s].append(v)
                times[p]["total"].append(sum(stage.values()))
        if len(targets) and sample is None and j >= warmup:
            sample = (cams, frame["ego_pose"], history)
    med = {p: {s: statistics.median(v) for s, v in d.items()} for p, d in times.items()}
    scaling = _scaling(paths, predictors, med, sample, repeats)
    return {"config": name, "predictor": predictor, "scenes": scenes, "warmup": warmup, "threads": torch.get_num_threads(),
            "median_ms": med, "speedup": med["decode"]["total"] / med["direct"]["total"], "scaling": scaling}


def _scaling(paths, predictors, med, sample, repeats: int) -> dict:
    """Totals (ms) of both paths as the agents, then the map elements (for the paths that read the map), grow."""
    rng = np.random.default_rng(0)
    cams, pose, history = sample
    bev = paths["direct"].encode(cams, pose)
    vmap = paths["decode"].decode(paths["decode"].encode(cams, pose))
    fixed = {p: med[p]["encode"] + med[p]["decode"] for p in paths}
    total = lambda p, h, ids, vm: fixed[p] + _median_ms(lambda: predictors[p].predict(_inputs(predictors[p], h, ids, vm, bev)), repeats)
    agents = {p: [] for p in paths}
    for n in AGENT_COUNTS:
        h = _more_agents(history, n, rng)
        for p in paths:
            agents[p].append(total(p, h, h.track_ids, vmap))
    ids = history.track_ids[history.present]
    elements = {p: [] for p in paths}
    for p in paths:
        if "vector_map" not in predictors[p].requires:  # flat: it never sees the map
            elements[p] = [total(p, history, ids, vmap)] * len(ELEMENT_COUNTS)
    for m in ELEMENT_COUNTS:
        vm = _more_elements(vmap, m, rng)
        for p in (p for p in paths if "vector_map" in predictors[p].requires):
            elements[p].append(total(p, history, ids, vm))
    return {"agents": list(AGENT_COUNTS), "by_agents": agents, "elements": list(ELEMENT_COUNTS), "by_elements": elements}


def format_stack_bench(rows: list[dict]) -> str:
    head = (f"{'config':14s} {'predictor':9s} {'path':7s} | {'encode':>8s} {'decode':>8s} {'predict':>8s} {'total':>8s} ms"
            f" (median, batch 1) | decode/direct")
    lines = [head, "-" * len(head)]
    for r in rows:
        for p in ("decode", "direct"):
            m = r["median_ms"][p]
            ratio = f"{r['speedup']:.2f}x" if p == "direct" else ""
            lines.append(f"{r['config']:14s} {r.get('predictor', 'hivt'):9s} {p:7s} | {m['encode']:8.1f} {m['decode']:8.1f} {m['predict']:8.1f} {m['total']:8.1f}"
                         f"    {'':17s} | {ratio}")
    return "\n".join(lines)


def stack_figure(rows: list[dict], path: str | Path) -> Path:
    from .plot import line_plot, save_rgb

    panels = []
    for r in rows:
        s, title = r["scaling"], f"{r['config']} + {PREDICTOR_LABELS[r.get('predictor', 'hivt')]}"
        a = line_plot({"decode path": (s["agents"], s["by_agents"]["decode"]),
                       "direct path": (s["agents"], s["by_agents"]["direct"])},
                      f"{title}: runtime vs agents", "number of agents", "ms")
        e = line_plot({"decode path": (s["elements"], s["by_elements"]["decode"]),
                       "direct path": (s["elements"], s["by_elements"]["direct"])},
                      f"{title}: runtime vs map elements", "map elements", "ms")
        panels.append(np.concatenate([a, e], 1))
    return save_rgb(np.concatenate(panels, 0), path)
