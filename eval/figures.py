"""Figures a person would rather look at than read: forecasts over the top-down map, the learning curve."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

from ..env import BevEnv, idle_action
from ..observation import agent_history, vector_map
from ..predictor import Predictor
from ..render.topdown import camera_mosaic, compose, topdown_panel
from ..wrappers import ForecastingModule

PANEL_SCALE = 8.0  # px per metre


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return out


def forecast_figure(scenario: str, predictors: Mapping[str, Predictor], out_path: str | Path, seed: int = 0,
                    step: int = 30, env_kwargs: dict | None = None, perception: str | None = None,
                    map_source: str | None = None) -> Path:
    """One scene ``step`` steps into an episode: the camera mosaic, then one top-down panel
    per predictor with its six modes (the most probable one darker) over the GT map.
    ``perception`` (a map-model checkpoint) runs in front of the predictors as in the loop."""
    from .runner import load_perception, resolve_map_source

    env = BevEnv(scenario, **(env_kwargs or {}))
    module = ForecastingModule.for_env(env, predictors, load_perception(perception), resolve_map_source(perception, map_source))
    action = idle_action(env.action_space)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, _ = env.reset(seed=seed)
        module.reset()
        for _ in range(step):
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    forecasts = module(obs).forecasts
    c = env.config
    panels = [
        _label(topdown_panel(vector_map(obs), agent_history(obs), c.x_range, c.y_range, PANEL_SCALE, forecast), name)
        for name, forecast in forecasts.items()
    ]
    gap = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
    strip = np.concatenate([p for panel in panels for p in (panel, gap)][:-1], axis=1)
    figure = compose(camera_mosaic(obs["cameras"]["images"], env.rig.names), strip, height=strip.shape[0])
    env.close()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_path), figure[..., ::-1])
    return out_path


def learning_curve_figure(points: Mapping[str, list], out_path: str | Path, map_model: str) -> Path:
    """Test minFDE_6 against training samples, a line per row (``prediction_report.curve_points``)."""
    from .plot import line_plot, save_rgb

    series = {row: ([n for _, n, _ in pts], [m.value for _, _, m in pts]) for row, pts in points.items()}
    img = line_plot(series, f"learning curve ({map_model} for the map-model rows)", "training samples", "test minFDE_6 (m)")
    return save_rgb(img, out_path)
