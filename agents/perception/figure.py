"""``bevenv bev-figure``: the paper's BEV picture (Gu et al., ECCV 2024, Figs. 3-5).

The BEV feature grid (C, H, W) is reduced by PCA to its first principal component,
min-max normalised to grayscale (the sign chosen so the component correlates positively
with the mean activation), upscaled, and the GT vector map drawn over it (boundaries red,
dividers orange, crossings green, centerlines grey, as the top-down panel draws them);
optionally the decoded map too (thin white lines). One panel per checkpoint, side by side.
Forward is up; the ego sits at the centre.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np

from bevenv.render.palette import MAP_CLASSES
from bevenv.types import CameraFrame, VectorMap

from .grid import BevGrid

PX_PER_M = 8


def bev_pca(bev: np.ndarray) -> np.ndarray:
    """(C, H, W) features -> (H, W) uint8: the first principal component, min-max scaled."""
    c, h, w = bev.shape
    x = bev.reshape(c, -1).T.astype(np.float64)
    x = x - x.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    comp = x @ vt[0]
    if np.corrcoef(comp, bev.reshape(c, -1).mean(0))[0, 1] < 0:
        comp = -comp
    lo, hi = np.percentile(comp, 1), np.percentile(comp, 99)
    img = np.clip((comp - lo) / max(hi - lo, 1e-9), 0, 1)
    return (img.reshape(h, w) * 255).astype(np.uint8)


def bev_canvas(bev: np.ndarray, grid: BevGrid, gt: VectorMap, pred: VectorMap | None = None):
    """The PCA picture with the GT map (and the decoded one) drawn over it, and the function
    that maps ego-frame metres to its pixels (cv2 fixed point, ``shift=2``) for more drawing."""
    h_px, w_px = int(round((grid.y1 - grid.y0) * PX_PER_M)), int(round((grid.x1 - grid.x0) * PX_PER_M))
    gray = cv2.resize(bev_pca(bev), (w_px, h_px), interpolation=cv2.INTER_NEAREST)
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB)
    sx, sy = w_px / grid.w, h_px / grid.h

    def px(points):
        cols = (points[..., 0] - grid.x0) / grid.dx * sx
        rows = (grid.y1 - points[..., 1]) / grid.dy * sy
        return np.round(np.stack([cols, rows], -1) * 4).astype(np.int32)  # 2 bits of sub-pixel
    for pts, cls in zip(gt.points, gt.classes):
        cv2.polylines(img, [px(pts)], False, MAP_CLASSES[int(cls)], 3, cv2.LINE_AA, shift=2)
    if pred is not None:
        for pts in pred.points:
            cv2.polylines(img, [px(pts)], False, (255, 255, 255), 1, cv2.LINE_AA, shift=2)
    ego = px(np.array([[-1.0, -2.5], [1.0, -2.5], [1.0, 2.5], [-1.0, 2.5]]))
    cv2.fillPoly(img, [ego], (230, 80, 60), cv2.LINE_AA, shift=2)
    return img, px


def titled(img: np.ndarray, title: str) -> np.ndarray:
    bar = np.full((28, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, title, (4, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def side_by_side(panels: list[np.ndarray], gap_px: int = 6) -> np.ndarray:
    height = max(pn.shape[0] for pn in panels)
    panels = [np.vstack([pn, np.full((height - pn.shape[0], pn.shape[1], 3), 255, np.uint8)]) for pn in panels]
    gap = np.full((height, gap_px, 3), 255, np.uint8)
    return np.hstack([x for pn in panels for x in (pn, gap)][:-1])


def _frames_from_data(data, frame: int):
    from .data import MapFrames

    frames = MapFrames(data)
    ep = frames.episode[frame]
    seq = [i for i in frames.episode_frames(ep) if i <= frame]
    for i in seq:
        item = frames[i]
        cams = CameraFrame(item["images"], item["intrinsics"], item["cam_to_ego"], tuple(f"cam{k}" for k in range(len(item["images"]))))
        gt = VectorMap(item["map_points"], item["map_classes"], np.full(len(item["map_classes"]), -1, np.int64))
        yield cams, item["ego_pose"], gt, item["scenario"]


def _frames_from_env(scenario: str, seed: int, steps: int):
    from bevenv.env import BevEnv, idle_action
    from bevenv.observation import camera_frame, vector_map

    env = BevEnv(scenario, ego="autopilot")
    action = idle_action(env.action_space)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, _ = env.reset(seed=seed)
        for _ in range(steps + 1):
            yield camera_frame(obs, env.rig.names), np.asarray(obs["ego_pose"]), vector_map(obs), scenario
            obs, *_ = env.step(action)
    env.close()


def bev_figure(checkpoints, out, data=None, frame: int = 0, scenario: str = "Intersection", seed: int = 0,
               steps: int = 20, predictions: bool = True) -> Path:
    from .runtime import MapPerception

    perceptions = [MapPerception(c, score_threshold=0.4) for c in checkpoints]
    for p in perceptions:
        p.reset()
    source = _frames_from_data(data, frame) if data else _frames_from_env(scenario, seed, steps)
    last = None
    for cams, pose, gt, scen in source:
        bevs = [p.encode(cams, pose) for p in perceptions]
        last = (bevs, gt, scen)
    bevs, gt, scen = last
    panels = []
    for p, bev in zip(perceptions, bevs):
        keep = np.isin(gt.classes, np.asarray(p.cfg.classes))
        g = VectorMap(gt.points[keep], gt.classes[keep], gt.instance_ids[keep])
        pred = p.decode(bev) if predictions else None
        panels.append(titled(bev_canvas(bev, BevGrid.from_config(p.cfg), g, pred)[0], f"{p.cfg.name} ({scen})"))
    fig = side_by_side(panels)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), fig[..., ::-1])
    return out
