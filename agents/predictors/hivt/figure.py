"""``bevenv prediction-figure``: the paper's prediction picture (its Figs. 3-5).

For chosen held-out scenes: the map model's BEV grid reduced by PCA to grayscale, the GT
map over it, each agent's 2 s history (white), its GT future (green) and the six predicted
trajectories (the darker and thicker, the more probable), one panel per predictor checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ...perception.figure import bev_canvas, side_by_side, titled
from ...perception.grid import BevGrid
from .config import FEATURE_SETUPS
from .data import gt_maps, load_samples
from .predictor import HivtPredictor

HISTORY_COLOR = (255, 255, 255)
FUTURE_COLOR = (40, 200, 60)
MODE_COLOR = np.array([60, 120, 255])  # blue-ish; darker for the more probable modes


def _draw_forecasts(img, px, sample, forecast) -> None:
    rows = np.flatnonzero(sample.scored_mask)
    for r in rows:
        hist = sample.agents["xy"][r][sample.agents["valid"][r]]
        cv2.polylines(img, [px(hist)], False, HISTORY_COLOR, 2, cv2.LINE_AA, shift=2)
        cv2.polylines(img, [px(np.vstack([hist[-1:], sample.future[r]]))], False, FUTURE_COLOR, 2, cv2.LINE_AA, shift=2)
    for i, prob in enumerate(forecast.probabilities):
        order = np.argsort(prob)  # least probable first, so the best is drawn on top
        start = sample.agents["xy"][rows[i], -1]
        for k in order:
            shade = tuple(int(c) for c in MODE_COLOR * (1.0 - 0.6 * prob[k] / max(prob.max(), 1e-9)))
            traj = np.vstack([start[None], forecast.trajectories[i, k]])
            cv2.polylines(img, [px(traj)], False, shade, 3 if k == order[-1] else 1, cv2.LINE_AA, shift=2)


def prediction_figure(checkpoints, data: str, features: str, scenes: list[int], out: str | Path) -> Path:
    """One row per scene (index among the scenes with scored agents), one panel per checkpoint."""
    backgrounds = load_samples(data, features, "bev")
    scored = [i for i, s in enumerate(backgrounds) if s.scored_mask.any()]
    bad = [k for k in scenes if not 0 <= k < len(scored)]
    if bad:
        raise ValueError(f"scene indices {bad} out of range: {data} has {len(scored)} scenes with scored agents")
    picked = [scored[k] for k in scenes]
    maps = gt_maps(data, [backgrounds[i] for i in picked])
    predictors = [HivtPredictor(c) for c in checkpoints]
    by_setup = {p.cfg.setup: load_samples(data, features if p.cfg.setup in FEATURE_SETUPS else None, p.cfg.setup)
                for p in predictors}
    first = backgrounds[picked[0]].bev
    cfg = predictors[0].cfg
    grid = BevGrid(cfg.x_range, cfg.y_range, first.shape[1], first.shape[2])
    rows = []
    for i, gt in zip(picked, maps):
        panels = []
        for predictor in predictors:
            sample = by_setup[predictor.cfg.setup][i]
            img, px = bev_canvas(backgrounds[i].bev.astype(np.float32), grid, gt)
            _draw_forecasts(img, px, sample, predictor.predict(sample.inputs(predictor.requires)))
            setup = predictor.cfg.setup + ("-agent" if predictor.cfg.uses_bev and predictor.cfg.bev_frame == "agent" else "")
            label = f"{predictor.checkpoint.get('perception')} {setup}" if predictor.checkpoint.get("perception") else setup
            panels.append(titled(img, f"{label}, {sample.scenario} t={sample.step}"))
        rows.append(side_by_side(panels))
    fig = np.vstack([x for r in rows for x in (r, np.full((6, r.shape[1], 3), 255, np.uint8))][:-1])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), fig[..., ::-1])
    return out
